"""The offboard setpoints the autopilot takes, and the rules a setpoint must keep to be taken.

`TrajectorySetpoint` is PX4's trajectory_setpoint (NED position, velocity, acceleration, yaw, yaw rate; NaN =
not controlled), `AttitudeSetpoint` its vehicle_attitude_setpoint; `SetpointLimits` and the `*_problem`
functions say why one is refused (None: it is fine). The offboard intake (`sim.autopilot.offboard`) checks
what it is given with them, and the MAVLink side (`sim.mavlink.setpoints`) checks the fields as sent before
it decodes a message into these types. Nothing here loads flight code: the SITL's MAVLink side imports it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

from sim.validation import require_fields_positive

NAN = math.nan
Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]
MAX_SETPOINT_YAW_RAD = 4.0 * math.pi
"""A yaw setpoint beyond two turns either way is refused (PX4 wraps any yaw; a larger one is garbage)."""
UNIT_QUATERNION_TOLERANCE = 1e-2
"""An attitude quaternion whose norm is further than this from 1 is refused."""


@dataclass(frozen=True)
class TrajectorySetpoint:
    """PX4's trajectory_setpoint: NED position, velocity, acceleration (NaN = free), yaw and yaw rate."""

    position_ned_m: Vec3 = (NAN, NAN, NAN)
    velocity_ned_mps: Vec3 = (NAN, NAN, NAN)
    acceleration_ned_mps2: Vec3 = (NAN, NAN, NAN)
    yaw_rad: float = NAN
    yaw_rate_radps: float = NAN


@dataclass(frozen=True)
class AttitudeSetpoint:
    """Attitude (body FRD -> NED), optional body-rate override per axis (NaN = from attitude), thrust."""

    quaternion_wxyz: Quat
    collective_thrust: float
    """Fraction of maximum total thrust, 0..1."""
    body_rates_frd_radps: Vec3 = (NAN, NAN, NAN)


class PositionTarget(NamedTuple):
    """What the position controller flies (PX4's vehicle_local_position_setpoint, which PX4 streams as
    POSITION_TARGET_LOCAL_NED): the position setpoint, the velocity setpoint after the position loop and the
    acceleration setpoint after the velocity loop (NED, NaN = not controlled), the yaw and yaw rate it holds."""

    position_ned_m: Vec3
    velocity_ned_mps: Vec3
    acceleration_ned_mps2: Vec3
    yaw_rad: float
    yaw_rate_radps: float


@dataclass(frozen=True)
class SetpointLimits:
    """The largest magnitude an offboard setpoint's controlled component may have (units in the names)."""

    position_m: float = 10_000.0
    velocity_mps: float = 50.0
    acceleration_mps2: float = 50.0
    rate_radps: float = 20.0
    """Yaw rate of a trajectory setpoint, each body rate of an attitude setpoint."""

    def __post_init__(self) -> None:
        require_fields_positive(self, ("position_m", "velocity_mps", "acceleration_mps2", "rate_radps"))


def component_problem(what: str, value: float, limit: float) -> str | None:
    """Why a controlled setpoint component is refused (NaN, infinite or beyond `limit`), else None."""
    if math.isfinite(value) and abs(value) <= limit:
        return None
    return f"{what} component {value!r} is NaN or beyond {limit}"


def yaw_problem(yaw_rad: float) -> str | None:
    """Why a controlled yaw is refused, else None."""
    if math.isfinite(yaw_rad) and abs(yaw_rad) <= MAX_SETPOINT_YAW_RAD:
        return None
    return f"yaw {yaw_rad!r} is NaN or out of range"


def yaw_rate_problem(yaw_rate_radps: float, limits: SetpointLimits) -> str | None:
    """Why a controlled yaw rate is refused, else None."""
    if math.isfinite(yaw_rate_radps) and abs(yaw_rate_radps) <= limits.rate_radps:
        return None
    return f"yaw rate {yaw_rate_radps!r} is NaN or out of range"


def body_rate_problem(rate_radps: float, limits: SetpointLimits) -> str | None:
    """Why a controlled body rate is refused, else None."""
    if math.isfinite(rate_radps) and abs(rate_radps) <= limits.rate_radps:
        return None
    return f"body rate {rate_radps!r} is NaN or out of range"


def thrust_problem(thrust: float) -> str | None:
    """Why a collective thrust is refused (it must be 0..1), else None."""
    if math.isfinite(thrust) and 0.0 <= thrust <= 1.0:
        return None
    return f"thrust {thrust!r} must be within 0..1"


def quaternion_norm(q: Sequence[float]) -> float:
    """Norm of a quaternion; NaN if a component is not finite."""
    return math.sqrt(sum(c * c for c in q)) if all(math.isfinite(c) for c in q) else NAN


def quaternion_problem(q: Sequence[float]) -> str | None:
    """Why an attitude quaternion is refused (not finite or not unit), else None."""
    if abs(quaternion_norm(q) - 1.0) < UNIT_QUATERNION_TOLERANCE:
        return None
    return f"quaternion {list(q)} is not a unit quaternion"


def trajectory_problem(sp: TrajectorySetpoint, limits: SetpointLimits) -> str | None:
    """Why a trajectory setpoint is refused, else None. NaN components are free, any other must be in range."""
    try:
        groups = ((tuple(float(v) for v in sp.position_ned_m), limits.position_m, "position"),
                  (tuple(float(v) for v in sp.velocity_ned_mps), limits.velocity_mps, "velocity"),
                  (tuple(float(v) for v in sp.acceleration_ned_mps2), limits.acceleration_mps2, "acceleration"))
        yaw, yaw_rate = float(sp.yaw_rad), float(sp.yaw_rate_radps)
    except (TypeError, ValueError):
        return "fields are not numbers"
    if any(len(values) != 3 for values, _, _ in groups):
        return "position, velocity and acceleration need three components"
    if all(v != v for values, _, _ in groups for v in values):
        return "the setpoint controls no position, velocity or acceleration"
    for values, limit, what in groups:
        for value in values:
            if value == value and (why := component_problem(what, value, limit)) is not None:
                return why
    if yaw == yaw and (why := yaw_problem(yaw)) is not None:
        return why
    if yaw_rate == yaw_rate:
        return yaw_rate_problem(yaw_rate, limits)
    return None


def attitude_problem(sp: AttitudeSetpoint, limits: SetpointLimits) -> str | None:
    """Why an attitude setpoint is refused, else None. A NaN body rate is taken from the attitude."""
    try:
        q = tuple(float(c) for c in sp.quaternion_wxyz)
        rates = tuple(float(r) for r in sp.body_rates_frd_radps)
        thrust = float(sp.collective_thrust)
    except (TypeError, ValueError):
        return "fields are not numbers"
    if len(q) != 4 or len(rates) != 3:
        return "attitude setpoint needs a quaternion (4) and body rates (3)"
    if (why := thrust_problem(thrust)) is not None or (why := quaternion_problem(q)) is not None:
        return why
    for rate in rates:
        if rate == rate and (why := body_rate_problem(rate, limits)) is not None:
            return why
    return None
