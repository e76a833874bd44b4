"""The simulated PX4 firmware on the vehicle: estimator, flight controller, commander, navigator, offboard.

`stack.Autopilot` steps it in lockstep with the vehicle; `estimator` is what EKF2 would publish,
`controller` PX4's position, attitude and rate cascade and mixer, `params` the PX4 parameters implemented.
"""
