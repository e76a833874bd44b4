"""Have every numba kernel of the flight code ready before a vehicle arms.

The SITL's physics, sensors, estimator and controllers call numba kernels (`sim._fcu_kernels`,
`sim.world._raycast`) that are compiled on their first call, or loaded from numba's on-disk cache when it
holds them. Some of them run only once the vehicle is armed and flying (the position and attitude
controllers, the mixer), so on a machine with a cold cache their first call came seconds into the
flight: measured on a 2-core machine, the first controlled step after take-off took 2.3 s, while the
bridge declares its state stale after 0.35 s without telemetry. A lockstep SITL stood still for that
long, and the flight was stopped before the actor's first step.

`warm_up_flight_kernels()` flies a throw-away `Autopilot` through every phase the SITL has (disarmed
on the floor, armed with idle motors, take-off, offboard velocity, position and attitude setpoints,
hold, land, an airborne reset as the Gymnasium env does, a collision query, the attitude target the
telemetry reports), so that each kernel has
been compiled or loaded before the caller goes on. `SitlRunner` calls it before it says it is ready.
With a warm cache it costs a few milliseconds; with a cold one it takes the compile time that
would otherwise have come in flight.

The throw-away vehicle flies the bundled training scene whatever mission the caller flies: kernels
are specialised on argument types, not on scenes, and that scene is known to be flyable.
"""

from __future__ import annotations

import time

WARM_UP_MISSION = "train"
"""The bundled mission the throw-away vehicle flies."""
PHASE_S = 0.05
"""Simulated seconds in each phase: a few position-loop periods, so every branch of a phase runs."""


def warm_up_flight_kernels() -> float:
    """Fly a throw-away vehicle through every phase so each flight kernel is ready; wall seconds it took."""
    from sim.autopilot.setpoints import AttitudeSetpoint, TrajectorySetpoint
    from sim.autopilot.stack import Autopilot
    from sim.world.frames import mission_to_ned
    from sim.world.mission import load_mission

    begin = time.perf_counter()
    mission = load_mission(WARM_UP_MISSION)
    ap = Autopilot(mission, seed=0)
    ap.run_for(PHASE_S)                      # disarmed on the floor: sensors, estimator, collision query
    ap.arm(force=True)                       # the estimate may not be valid yet: no pre-arm checks here
    ap.run_for(PHASE_S)                      # armed, motors idle
    start_ned = mission_to_ned(mission.route.start)
    ap.reset_airborne(start_ned, 0.0, seed=0)  # airborne in OFFBOARD, estimate converged (the env's reset)
    ap.run_for(PHASE_S)
    _ = ap.attitude_target                   # ATTITUDE_TARGET's body rates: the attitude controller alone
    ap.set_trajectory_setpoint(TrajectorySetpoint(velocity_ned_mps=(0.5, 0.2, -0.1), yaw_rad=0.1))
    ap.run_for(PHASE_S)
    north, east, down = (float(c) for c in start_ned)
    ap.set_trajectory_setpoint(TrajectorySetpoint(position_ned_m=(north, east, down), yaw_rad=0.0))
    ap.run_for(PHASE_S)
    ap.set_attitude_setpoint(AttitudeSetpoint((1.0, 0.0, 0.0, 0.0), 0.5))
    ap.run_for(PHASE_S)
    ap.hold()
    ap.run_for(PHASE_S)
    ap.takeoff(float(mission.route.start[2]) + 0.5)
    ap.run_for(PHASE_S)
    ap.land()
    ap.run_for(PHASE_S)
    return time.perf_counter() - begin
