"""Offboard setpoint messages decoded into the autopilot's typed setpoints, as PX4's mavlink_receiver does.

PX4's mavlink_receiver reads SET_POSITION_TARGET_LOCAL_NED's type_mask and coordinate_frame and publishes a
`trajectory_setpoint` (NED position, velocity, acceleration, yaw, yaw rate; NaN = not controlled), and turns
SET_ATTITUDE_TARGET into a `vehicle_attitude_setpoint`; the autopilot never sees a type mask. Here:
* `decode_position_target`: the ignore bits of the type mask become NaN; frames LOCAL_NED (1),
  LOCAL_OFFSET_NED (7: the position relative to the current estimate), BODY_NED (8: vectors rotated by
  the estimated heading only, as PX4 does) and BODY_OFFSET_NED (9: both); the FORCE bit, other frames, a
  mask that controls nothing, and a controlled field that is NaN, infinite or beyond the autopilot's
  `SetpointLimits` are refused with the reason;
* `decode_attitude_target`: a unit quaternion (normalised) and a thrust 0..1, the body rates ignored with
  an attitude; without one all three body rates; a missing thrust or bad values are refused;
* `receive_position_target` / `receive_attitude_target`: decode, then hand the typed setpoint to the
  autopilot (which checks it again and takes it) or tell it of the refusal (counted there, with a
  STATUSTEXT). The MAVLink endpoint's two handlers call them.
The checks run on the fields as sent, in the sender's frame, before any rotation or offset.

The setpoint types and their rules are `sim.autopilot.setpoints`, which loads no flight code: importing
the endpoint (and with it `sim.sitl`) pulls in neither JSBSim nor the compiled kernels.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

from sim.autopilot.setpoints import (
    AttitudeSetpoint,
    SetpointLimits,
    TrajectorySetpoint,
    body_rate_problem,
    component_problem,
    quaternion_norm,
    quaternion_problem,
    thrust_problem,
    yaw_problem,
    yaw_rate_problem,
)
from sim.mavlink.px4 import (
    AT_IGNORE_ATTITUDE,
    AT_IGNORE_PITCH_RATE,
    AT_IGNORE_ROLL_RATE,
    AT_IGNORE_THROTTLE,
    AT_IGNORE_YAW_RATE,
    MAV_FRAME_BODY_NED,
    MAV_FRAME_BODY_OFFSET_NED,
    MAV_FRAME_LOCAL_NED,
    MAV_FRAME_LOCAL_OFFSET_NED,
    POSITION_TARGET_FRAMES,
    PT_FORCE_SET,
    PT_IGNORE_AX,
    PT_IGNORE_AY,
    PT_IGNORE_AZ,
    PT_IGNORE_VX,
    PT_IGNORE_VY,
    PT_IGNORE_VZ,
    PT_IGNORE_X,
    PT_IGNORE_Y,
    PT_IGNORE_YAW,
    PT_IGNORE_YAW_RATE,
    PT_IGNORE_Z,
)

if TYPE_CHECKING:
    from sim.autopilot.estimator import VehicleEstimate
    from sim.autopilot.stack import Autopilot

NAN = math.nan
POSITION_TARGET_MASK_MAX = 0xFFFF
ATTITUDE_TARGET_MASK_MAX = 0xFF
BODY_FRAMES = (MAV_FRAME_BODY_NED, MAV_FRAME_BODY_OFFSET_NED)
"""Frames whose vectors are rotated by the estimated heading."""
OFFSET_FRAMES = (MAV_FRAME_LOCAL_OFFSET_NED, MAV_FRAME_BODY_OFFSET_NED)
"""Frames whose position is relative to the estimated position."""


@dataclass(frozen=True)
class SetpointRefusal:
    """A setpoint message the decoder refused, and why (the STATUSTEXT's reason)."""

    reason: str


def decode_position_target(type_mask: int, position_ned_m: Sequence[float], velocity_ned_mps: Sequence[float],
                           acceleration_ned_mps2: Sequence[float], yaw_rad: float, yaw_rate_radps: float,
                           frame: int = MAV_FRAME_LOCAL_NED, *, estimate: VehicleEstimate,
                           limits: SetpointLimits) -> TrajectorySetpoint | SetpointRefusal:
    """SET_POSITION_TARGET_LOCAL_NED's fields as PX4 reads them: the trajectory setpoint, or the refusal.

    `estimate` gives the heading (body frames) and the position (offset frames) the setpoint is relative
    to; `limits` the largest controlled components accepted.
    """
    try:
        mask = int(type_mask)
        frame = int(frame)
        pos = [float(v) for v in position_ned_m]
        vel = [float(v) for v in velocity_ned_mps]
        acc = [float(v) for v in acceleration_ned_mps2]
        yaw = float(yaw_rad)
        yaw_rate = float(yaw_rate_radps)
    except (TypeError, ValueError):
        return SetpointRefusal("fields are not numbers")
    if len(pos) != 3 or len(vel) != 3 or len(acc) != 3:
        return SetpointRefusal("position, velocity and acceleration need three components")
    if not 0 <= mask <= POSITION_TARGET_MASK_MAX:
        return SetpointRefusal(f"type_mask {type_mask} out of range")
    if frame not in POSITION_TARGET_FRAMES:
        return SetpointRefusal(f"frame {frame} not supported (use 1 LOCAL_NED, 7, 8 or 9)")
    if mask & PT_FORCE_SET:
        return SetpointRefusal("force setpoints are not supported")
    use_p = [not mask & b for b in (PT_IGNORE_X, PT_IGNORE_Y, PT_IGNORE_Z)]
    use_v = [not mask & b for b in (PT_IGNORE_VX, PT_IGNORE_VY, PT_IGNORE_VZ)]
    use_a = [not mask & b for b in (PT_IGNORE_AX, PT_IGNORE_AY, PT_IGNORE_AZ)]
    use_yaw = not mask & PT_IGNORE_YAW
    use_yaw_rate = not mask & PT_IGNORE_YAW_RATE
    if not (any(use_p) or any(use_v) or any(use_a)):
        return SetpointRefusal("type_mask ignores position, velocity and acceleration")
    for used, values, limit, what in ((use_p, pos, limits.position_m, "position"),
                                      (use_v, vel, limits.velocity_mps, "velocity"),
                                      (use_a, acc, limits.acceleration_mps2, "acceleration")):
        for u, value in zip(used, values, strict=True):
            if u and (why := component_problem(what, value, limit)) is not None:
                return SetpointRefusal(why)
    if use_yaw and (why := yaw_problem(yaw)) is not None:
        return SetpointRefusal(why)
    if use_yaw_rate and (why := yaw_rate_problem(yaw_rate, limits)) is not None:
        return SetpointRefusal(why)
    if frame in BODY_FRAMES:
        # PX4 rotates body-frame setpoints by the current heading only.
        psi = float(estimate.euler_rad[2])
        c, s = math.cos(psi), math.sin(psi)
        pos = [c * pos[0] - s * pos[1], s * pos[0] + c * pos[1], pos[2]]
        vel = [c * vel[0] - s * vel[1], s * vel[0] + c * vel[1], vel[2]]
        acc = [c * acc[0] - s * acc[1], s * acc[0] + c * acc[1], acc[2]]
    if frame in OFFSET_FRAMES:
        est_pos = [float(p) for p in estimate.position_ned_m]
        pos = [pos[i] + est_pos[i] for i in range(3)]
    return TrajectorySetpoint(
        position_ned_m=tuple(pos[i] if use_p[i] else NAN for i in range(3)),
        velocity_ned_mps=tuple(vel[i] if use_v[i] else NAN for i in range(3)),
        acceleration_ned_mps2=tuple(acc[i] if use_a[i] else NAN for i in range(3)),
        yaw_rad=yaw if use_yaw else NAN,
        yaw_rate_radps=yaw_rate if use_yaw_rate else NAN,
    )


def decode_attitude_target(type_mask: int, quaternion_wxyz: Sequence[float], body_rates_frd_radps: Sequence[float],
                           thrust: float, *, limits: SetpointLimits) -> AttitudeSetpoint | SetpointRefusal:
    """SET_ATTITUDE_TARGET's fields as PX4 reads them (attitude and/or body rates, collective thrust 0..1):
    the attitude setpoint, its quaternion normalised, or the refusal."""
    try:
        mask = int(type_mask)
        q = [float(v) for v in quaternion_wxyz]
        rates = [float(v) for v in body_rates_frd_radps]
        thr = float(thrust)
    except (TypeError, ValueError):
        return SetpointRefusal("fields are not numbers")
    if len(q) != 4 or len(rates) != 3 or not 0 <= mask <= ATTITUDE_TARGET_MASK_MAX:
        return SetpointRefusal("attitude target needs a quaternion (4), rates (3) and a type_mask 0..255")
    if mask & AT_IGNORE_THROTTLE:
        return SetpointRefusal("a thrust value is required")
    if (why := thrust_problem(thr)) is not None:
        return SetpointRefusal(why)
    use_att = not mask & AT_IGNORE_ATTITUDE
    use_rate = [not mask & b for b in (AT_IGNORE_ROLL_RATE, AT_IGNORE_PITCH_RATE, AT_IGNORE_YAW_RATE)]
    if use_att:
        if (why := quaternion_problem(q)) is not None:
            return SetpointRefusal(why)
        n = quaternion_norm(q)
        qn = (q[0] / n, q[1] / n, q[2] / n, q[3] / n)
    else:
        if not all(use_rate):
            return SetpointRefusal("attitude ignored: all three body rates are required")
        qn = (1.0, 0.0, 0.0, 0.0)
    for u, r in zip(use_rate, rates, strict=True):
        if u and (why := body_rate_problem(r, limits)) is not None:
            return SetpointRefusal(why)
    # With an attitude, PX4 ignores the body rates; without one, all three rates are the setpoint.
    return AttitudeSetpoint(qn, thr) if use_att else AttitudeSetpoint(qn, thr, (rates[0], rates[1], rates[2]))


def receive_position_target(autopilot: Autopilot, type_mask: int, position_ned_m: Sequence[float],
                            velocity_ned_mps: Sequence[float], acceleration_ned_mps2: Sequence[float],
                            yaw_rad: float, yaw_rate_radps: float, frame: int = MAV_FRAME_LOCAL_NED) -> bool:
    """Decode a SET_POSITION_TARGET_LOCAL_NED and give it to `autopilot`; False (counted there) if refused."""
    decoded = decode_position_target(type_mask, position_ned_m, velocity_ned_mps, acceleration_ned_mps2, yaw_rad,
                                     yaw_rate_radps, frame, estimate=autopilot.estimate,
                                     limits=autopilot.setpoint_limits)
    if isinstance(decoded, SetpointRefusal):
        return autopilot.refuse_setpoint(decoded.reason)
    return autopilot.set_trajectory_setpoint(decoded)


def receive_attitude_target(autopilot: Autopilot, type_mask: int, quaternion_wxyz: Sequence[float],
                            body_rates_frd_radps: Sequence[float], thrust: float) -> bool:
    """Decode a SET_ATTITUDE_TARGET and give it to `autopilot`; False (counted there) if refused."""
    decoded = decode_attitude_target(type_mask, quaternion_wxyz, body_rates_frd_radps, thrust,
                                     limits=autopilot.setpoint_limits)
    if isinstance(decoded, SetpointRefusal):
        return autopilot.refuse_setpoint(decoded.reason)
    return autopilot.set_attitude_setpoint(decoded)
