"""Real PX4 in the loop: snakefly's vehicle and world as PX4 SITL's simulator (docs/px4.md).

`build` finds a PX4 SITL build (`--px4 DIR`, SNAKEFLY_PX4_DIR), `process` starts the PX4 binary in a fresh
working directory, `simulator` serves PX4's simulator MAVLink interface (TCP 4560 + instance) in lockstep
from the JSBSim vehicle and its sensor models, and `cli` is `snakefly sitl --autopilot px4`.
"""
