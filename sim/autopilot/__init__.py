"""The simulated PX4 firmware on the vehicle, split as PX4 splits it.

`stack.Autopilot` owns the parts and steps them in lockstep with the vehicle: `commander` (arming, modes,
failsafes), `navigator` (take-off, hold, land, reposition), `offboard` (the typed offboard setpoints),
`land_detector`, `crash` (collisions from the exact geometry), `mavlink_log` (status texts), `estimator`
(what EKF2 would publish), `controller` (PX4's position, attitude and rate cascade and mixer), `params`
(the PX4 parameters implemented) and `config` (the settings that are not PX4 parameters).
"""
