"""The offboard intake: the typed setpoints an offboard computer gives, as PX4 takes them in offboard mode.

PX4's mavlink_receiver turns SET_POSITION_TARGET_LOCAL_NED into a `trajectory_setpoint` (NED position,
velocity, acceleration, yaw, yaw rate; NaN = not controlled) and SET_ATTITUDE_TARGET into a
`vehicle_attitude_setpoint`, stamped with the time they came; the commander lets the vehicle into OFFBOARD
only while the newest is younger than COM_OF_LOSS_T and acts COM_OBL_RC_ACT when the stream stops
(`sim.autopilot.commander`). This module is that intake: `OffboardIntake` keeps the newest accepted
setpoint and its time (`fresh`), refuses a malformed one (a controlled component infinite or beyond
`SetpointLimits`, nothing controlled, a thrust outside 0..1, a quaternion that is not unit) and counts the
refusal with a STATUSTEXT, and gives the offboard mode's setpoint to the position or attitude controller
(`mode_setpoint`). Decoding MAVLink's type masks and frames into these types is the MAVLink side's
(`sim.mavlink.setpoints`); it refuses through `refuse` so that every refusal is counted here.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from sim.autopilot.estimator import StateEstimator
from sim.autopilot.mavlink_log import Severity, StatusLog
from sim.autopilot.navigator import wrap_pi
from sim.autopilot.params import ParameterStore
from sim.autopilot.setpoints import (
    AttitudeSetpoint,
    SetpointLimits,
    TrajectorySetpoint,
    attitude_problem,
    trajectory_problem,
)

NAN = math.nan
TAKEOFF_CLIMB_SPEED_MPS = 0.3
TAKEOFF_CLIMB_HEIGHT_M = 0.3
TAKEOFF_CLIMB_ACCELERATION_MPS2 = 0.5
"""An offboard setpoint on the ground spins the motors up only if it asks to climb faster than the speed,
above the position or harder than the acceleration here (PX4 keeps the motors idle for a setpoint that
would not lift off)."""
REFUSAL_TEXTS_FIRST = 5
REFUSAL_TEXTS_EVERY = 100
"""The first refusals each get a STATUSTEXT, later ones one in every REFUSAL_TEXTS_EVERY (no text flood)."""


@dataclass(frozen=True)
class OffboardSetpoint:
    """The newest accepted offboard setpoint (one of the two) and the simulated time it came."""

    time_s: float = -math.inf
    trajectory: TrajectorySetpoint | None = None
    attitude: AttitudeSetpoint | None = None


class OffboardIntake:
    """The newest offboard setpoint, its freshness (COM_OF_LOSS_T) and the refusals counted."""

    def __init__(self, limits: SetpointLimits, params: ParameterStore, log: StatusLog,
                 clock: Callable[[], float]) -> None:
        """`clock` gives the simulated time a setpoint is stamped with."""
        self.limits = limits
        self.params = params
        self.log = log
        self._clock = clock
        self.reset()

    def reset(self) -> None:
        """No setpoint yet, none refused (a vehicle just booted)."""
        self.rejected_setpoints = 0
        """Setpoints refused since boot (malformed, or refused by the MAVLink decoder)."""
        self.current = OffboardSetpoint()

    def start_with(self, trajectory: TrajectorySetpoint, time_s: float) -> None:
        """Take `trajectory` as received at `time_s`, unchecked (a flight that starts in OFFBOARD)."""
        self.current = OffboardSetpoint(time_s=time_s, trajectory=trajectory)

    def refuse(self, why: str) -> bool:
        """Count a refused setpoint and say why (the first few, then one in a hundred); returns False."""
        self.rejected_setpoints += 1
        n = self.rejected_setpoints
        if n <= REFUSAL_TEXTS_FIRST or n % REFUSAL_TEXTS_EVERY == 0:
            self.log.say(Severity.WARNING, f"Offboard setpoint rejected ({n}): {why}")
        return False

    def submit_trajectory(self, sp: TrajectorySetpoint) -> bool:
        """Take a trajectory setpoint as the newest; False (counted, said) if it is refused."""
        why = trajectory_problem(sp, self.limits)
        if why is not None:
            return self.refuse(why)
        self.current = OffboardSetpoint(time_s=self._clock(), trajectory=sp)
        return True

    def submit_attitude(self, sp: AttitudeSetpoint) -> bool:
        """Take an attitude setpoint as the newest; False (counted, said) if it is refused."""
        why = attitude_problem(sp, self.limits)
        if why is not None:
            return self.refuse(why)
        self.current = OffboardSetpoint(time_s=self._clock(), attitude=sp)
        return True

    def fresh(self, now_s: float) -> bool:
        """The newest setpoint is younger than COM_OF_LOSS_T (offboard may be entered and stays)."""
        return now_s - self.current.time_s < self.params.get("COM_OF_LOSS_T")

    @property
    def attitude_active(self) -> bool:
        """The newest setpoint is an attitude (the position controller is bypassed)."""
        return self.current.attitude is not None

    def mode_setpoint(self, yaw_sp_rad: float, dt_s: float, landed: bool, estimator: StateEstimator) \
            -> tuple[TrajectorySetpoint | AttitudeSetpoint | None, float]:
        """What OFFBOARD asks of the controllers this cycle of `dt_s`, and the heading setpoint after it.

        An attitude setpoint goes to the attitude controller as it is. A trajectory setpoint sets the
        heading (its yaw, or `yaw_sp_rad` turned by its yaw rate, else `yaw_sp_rad` held); `landed` (the land
        detector says on the ground) it is None (motors idle) unless it asks to climb (`wants_air`).
        """
        sp = self.current
        if sp.attitude is not None:
            return sp.attitude, yaw_sp_rad
        traj = sp.trajectory
        assert traj is not None
        if traj.yaw_rad == traj.yaw_rad:
            yaw_sp_rad = traj.yaw_rad
        elif traj.yaw_rate_radps == traj.yaw_rate_radps:
            yaw_sp_rad = wrap_pi(yaw_sp_rad + traj.yaw_rate_radps * dt_s)
        if landed and not wants_air(traj, estimator):
            return None, yaw_sp_rad
        return TrajectorySetpoint(traj.position_ned_m, traj.velocity_ned_mps, traj.acceleration_ned_mps2,
                                  yaw_sp_rad, traj.yaw_rate_radps), yaw_sp_rad


def wants_air(traj: TrajectorySetpoint, estimator: StateEstimator) -> bool:
    """A trajectory setpoint given on the ground asks to lift off (climb, a higher position, an upward push)."""
    vz, pz, az = traj.velocity_ned_mps[2], traj.position_ned_m[2], traj.acceleration_ned_mps2[2]
    return ((vz == vz and vz < -TAKEOFF_CLIMB_SPEED_MPS)
            or (pz == pz and pz < estimator.pos[2] - TAKEOFF_CLIMB_HEIGHT_M)
            or (az == az and az < -TAKEOFF_CLIMB_ACCELERATION_MPS2))

