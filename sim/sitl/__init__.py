"""The SITL process: the autopilot behind its MAVLink endpoint, stepped in real time, faster, or in lockstep.

`runner` holds the loop (`SitlRunner`), the lockstep with one client, a server thread (`SitlServer`) and a
child process (`SitlProcess`); `cli` is the command line (`snakefly sitl`, `python -m sim.sitl`) and its
console. See docs/sitl.md.
"""
