"""The world of snakefly and the simulated vehicle that flies in it.

* `sim.world`: missions, exact geometry and ray casting, the depth renderer, scene generation, the mission and
  NED frames, the paper's metrics, the truth log, plots.
* `sim.vehicle`: the physical quadrotor: JSBSim rigid body and rotors, its sensors, injected sensor faults.
* `sim.autopilot`: what PX4's firmware does on that vehicle: estimator, flight controller, commander,
  navigator, offboard intake, parameters. With real PX4 in the loop, this is the part PX4 replaces.
* `sim.mavlink`: the vehicle on the wire: the MAVLink endpoint, message signing and PX4's MAVLink vocabulary
  (modes, type masks), which the bridge speaks too.
* `sim.sitl`: the SITL runner that joins them, `sim.sitl.cli` its command line (`snakefly sitl`); `sim.warmup`
  readies its compiled kernels.

Nothing here imports from `policy`, `bridge`, `harness` or `lab`: dependencies flow
sim <- policy <- bridge <- harness <- lab <- snakefly.
"""
