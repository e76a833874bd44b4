"""The world: missions and their scenes, exact geometry, the depth camera, scene generation, frames, metrics.

Everything here is the same for training, the SITL and the bridge, and nothing here knows of a vehicle: a
mission file (`mission`, `mission_model`), its compiled geometry (`geometry`, kernels in `_raycast`), the
depth renderer (`render`), generated training scenes (`scenegen`), the mission <-> NED conversion (`frames`)
and the route frame (`route`), the margin zones (`margins`) and geofence box (`geofence`) derived from a
scene, the trial rules every pipeline shares (`trials`: the jittered start draw, arrival in the goal ball),
the paper's metrics (`metrics`) and the roughness of the commanded setpoints beside them
(`setpoint_metrics`), the ground-truth log (`truth_log`) and the top-view plot (`scene_plot`).
"""
