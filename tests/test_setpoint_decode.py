"""The MAVLink side's setpoint decoder: type masks and frames in, the autopilot's typed setpoints out.

Each supported SET_POSITION_TARGET_LOCAL_NED mask and frame becomes the `TrajectorySetpoint` PX4's
mavlink_receiver would publish (NaN = not controlled; body frames rotated by the estimated heading, offset
frames added to the estimated position); SET_ATTITUDE_TARGET becomes an `AttitudeSetpoint`. Unsupported
masks and frames, and NaN or infinite controlled fields, are refused with the reason, and the autopilot counts
every refusal.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.autopilot.estimator import VehicleEstimate
from sim.autopilot.setpoints import AttitudeSetpoint, SetpointLimits, TrajectorySetpoint
from sim.autopilot.stack import Autopilot
from sim.mavlink.px4 import (
    AT_IGNORE_ATTITUDE,
    AT_IGNORE_THROTTLE,
    AT_IGNORE_YAW_RATE,
    ATTITUDE_THRUST_TYPE_MASK,
    MAV_FRAME_BODY_NED,
    MAV_FRAME_BODY_OFFSET_NED,
    MAV_FRAME_LOCAL_NED,
    MAV_FRAME_LOCAL_OFFSET_NED,
    POSITION_YAW_RATE_TYPE_MASK,
    POSITION_YAW_TYPE_MASK,
    PT_FORCE_SET,
    PT_IGNORE_ACCELERATION,
    PT_IGNORE_POSITION,
    PT_IGNORE_VELOCITY,
    PT_IGNORE_X,
    PT_IGNORE_Y,
    PT_IGNORE_YAW,
    PT_IGNORE_YAW_RATE,
    VELOCITY_YAW_RATE_TYPE_MASK,
    VELOCITY_YAW_TYPE_MASK,
)
from sim.mavlink.setpoints import (
    SetpointRefusal,
    decode_attitude_target,
    decode_position_target,
    receive_attitude_target,
    receive_position_target,
)
from sim.world.mission import parse_mission

NAN = math.nan
LIMITS = SetpointLimits()
HEADING_RAD = math.pi / 2  # facing east: body forward is NED east, body right is NED south
HERE_NED_M = (3.0, -2.0, -4.0)
ESTIMATE = VehicleEstimate(
    time_s=1.0, position_ned_m=np.array(HERE_NED_M), velocity_ned_mps=np.zeros(3),
    acceleration_ned_mps2=np.zeros(3),
    quaternion_wxyz=np.array([math.cos(HEADING_RAD / 2), 0.0, 0.0, math.sin(HEADING_RAD / 2)]),
    euler_rad=np.array([0.0, 0.0, HEADING_RAD]), angular_velocity_frd_radps=np.zeros(3), position_valid=True,
    velocity_valid=True, eph_m=0.1, epv_m=0.1)
ACCELERATION_ONLY = PT_IGNORE_POSITION | PT_IGNORE_VELOCITY | PT_IGNORE_YAW | PT_IGNORE_YAW_RATE
NOTHING = PT_IGNORE_POSITION | PT_IGNORE_VELOCITY | PT_IGNORE_ACCELERATION

OPEN = parse_mission("""
name: open_decode
container: {length_m: 30.0, width_m: 20.0, height_m: 10.0}
route: {start: [5.0, 0.0, 2.0], goal: [25.0, 0.0, 2.0]}
obstacles: []
""")


def _decode(mask: int, pos=(1.0, 2.0, -3.0), vel=(0.5, -0.25, 0.125), acc=(0.2, 0.1, -0.3), yaw: float = 0.5,
            yaw_rate: float = 0.25, frame: int = MAV_FRAME_LOCAL_NED) -> TrajectorySetpoint | SetpointRefusal:
    return decode_position_target(mask, pos, vel, acc, yaw, yaw_rate, frame, estimate=ESTIMATE, limits=LIMITS)


def _fields(sp: TrajectorySetpoint) -> list[float]:
    return [*sp.position_ned_m, *sp.velocity_ned_mps, *sp.acceleration_ned_mps2, sp.yaw_rad, sp.yaw_rate_radps]


def _same(a: TrajectorySetpoint | SetpointRefusal, b: TrajectorySetpoint) -> bool:
    """Equal field by field, NaN equal to NaN (a free component on both)."""
    assert isinstance(a, TrajectorySetpoint), a
    return np.array_equal(_fields(a), _fields(b), equal_nan=True)


# --------------------------------------------------------------------------------------------------
# SET_POSITION_TARGET_LOCAL_NED
# --------------------------------------------------------------------------------------------------

@pytest.mark.parametrize(("mask", "expected"), [
    (VELOCITY_YAW_TYPE_MASK, TrajectorySetpoint(velocity_ned_mps=(0.5, -0.25, 0.125), yaw_rad=0.5)),
    (VELOCITY_YAW_RATE_TYPE_MASK, TrajectorySetpoint(velocity_ned_mps=(0.5, -0.25, 0.125), yaw_rate_radps=0.25)),
    (POSITION_YAW_TYPE_MASK, TrajectorySetpoint(position_ned_m=(1.0, 2.0, -3.0), yaw_rad=0.5)),
    (POSITION_YAW_RATE_TYPE_MASK, TrajectorySetpoint(position_ned_m=(1.0, 2.0, -3.0), yaw_rate_radps=0.25)),
    (ACCELERATION_ONLY, TrajectorySetpoint(acceleration_ned_mps2=(0.2, 0.1, -0.3))),
    # Height held by position, horizontal by velocity (a per-axis mask, as PX4 accepts it).
    (PT_IGNORE_X | PT_IGNORE_Y | PT_IGNORE_ACCELERATION | PT_IGNORE_YAW_RATE,
     TrajectorySetpoint(position_ned_m=(NAN, NAN, -3.0), velocity_ned_mps=(0.5, -0.25, 0.125), yaw_rad=0.5)),
    (0, TrajectorySetpoint((1.0, 2.0, -3.0), (0.5, -0.25, 0.125), (0.2, 0.1, -0.3), 0.5, 0.25)),
], ids=["velocity-yaw", "velocity-yaw-rate", "position-yaw", "position-yaw-rate", "acceleration", "mixed", "all"])
def test_each_supported_mask_gives_its_trajectory_setpoint_in_local_ned(mask: int,
                                                                        expected: TrajectorySetpoint) -> None:
    assert _same(_decode(mask), expected)


def test_local_offset_ned_adds_the_estimated_position_to_the_position_only() -> None:
    sp = _decode(0, frame=MAV_FRAME_LOCAL_OFFSET_NED)
    assert _same(sp, TrajectorySetpoint((4.0, 0.0, -7.0), (0.5, -0.25, 0.125), (0.2, 0.1, -0.3), 0.5, 0.25))


def test_body_ned_rotates_the_vectors_by_the_heading_only() -> None:
    sp = _decode(0, pos=(1.0, 0.0, -3.0), vel=(2.0, 1.0, 0.5), acc=(0.0, 0.4, -0.3), frame=MAV_FRAME_BODY_NED)
    assert isinstance(sp, TrajectorySetpoint)
    # Facing east: forward is east, right is south; down stays down; no offset.
    assert sp.position_ned_m == pytest.approx((0.0, 1.0, -3.0), abs=1e-12)
    assert sp.velocity_ned_mps == pytest.approx((-1.0, 2.0, 0.5), abs=1e-12)
    assert sp.acceleration_ned_mps2 == pytest.approx((-0.4, 0.0, -0.3), abs=1e-12)
    assert (sp.yaw_rad, sp.yaw_rate_radps) == (0.5, 0.25)  # yaw is not rotated


def test_body_offset_ned_rotates_then_adds_the_estimated_position() -> None:
    sp = _decode(POSITION_YAW_TYPE_MASK, pos=(1.0, 0.0, -3.0), frame=MAV_FRAME_BODY_OFFSET_NED)
    assert isinstance(sp, TrajectorySetpoint)
    assert sp.position_ned_m == pytest.approx((3.0, -1.0, -7.0), abs=1e-12)
    assert all(v != v for v in sp.velocity_ned_mps + sp.acceleration_ned_mps2)


@pytest.mark.parametrize(("kwargs", "reason"), [
    ({"mask": VELOCITY_YAW_TYPE_MASK, "frame": 3}, "frame 3 not supported (use 1 LOCAL_NED, 7, 8 or 9)"),
    ({"mask": VELOCITY_YAW_TYPE_MASK, "frame": 0}, "frame 0 not supported (use 1 LOCAL_NED, 7, 8 or 9)"),
    ({"mask": VELOCITY_YAW_TYPE_MASK | PT_FORCE_SET}, "force setpoints are not supported"),
    ({"mask": NOTHING}, "type_mask ignores position, velocity and acceleration"),
    ({"mask": 0x10000}, "type_mask 65536 out of range"),
    ({"mask": -1}, "type_mask -1 out of range"),
    ({"mask": VELOCITY_YAW_TYPE_MASK, "vel": (1.0, 2.0)}, "position, velocity and acceleration need three components"),
    ({"mask": VELOCITY_YAW_TYPE_MASK, "vel": ("fast", 0.0, 0.0)}, "fields are not numbers"),
    ({"mask": "2503x"}, "fields are not numbers"),
], ids=["frame-global", "frame-0", "force", "nothing", "mask-too-big", "mask-negative", "two-components",
        "text", "mask-text"])
def test_unsupported_messages_are_refused_with_the_reason(kwargs: dict, reason: str) -> None:
    assert _decode(**kwargs) == SetpointRefusal(reason)


@pytest.mark.parametrize(("kwargs", "reason"), [
    ({"mask": VELOCITY_YAW_TYPE_MASK, "vel": (NAN, 0.0, 0.0)}, "velocity component nan is NaN or beyond 50.0"),
    ({"mask": VELOCITY_YAW_TYPE_MASK, "vel": (0.0, math.inf, 0.0)}, "velocity component inf is NaN or beyond 50.0"),
    ({"mask": VELOCITY_YAW_TYPE_MASK, "vel": (1e6, 0.0, 0.0)}, "velocity component 1000000.0 is NaN or beyond 50.0"),
    ({"mask": POSITION_YAW_TYPE_MASK, "pos": (NAN, 0.0, -3.0)}, "position component nan is NaN or beyond 10000.0"),
    ({"mask": ACCELERATION_ONLY, "acc": (0.0, 0.0, -math.inf)},
     "acceleration component -inf is NaN or beyond 50.0"),
    ({"mask": VELOCITY_YAW_TYPE_MASK, "yaw": math.inf}, "yaw inf is NaN or out of range"),
    ({"mask": VELOCITY_YAW_RATE_TYPE_MASK, "yaw_rate": NAN}, "yaw rate nan is NaN or out of range"),
], ids=["nan-velocity", "inf-velocity", "huge-velocity", "nan-position", "inf-acceleration", "inf-yaw",
        "nan-yaw-rate"])
def test_nan_infinite_or_huge_controlled_fields_are_refused(kwargs: dict, reason: str) -> None:
    assert _decode(**kwargs) == SetpointRefusal(reason)


def test_ignored_fields_may_hold_anything() -> None:
    """MAVSDK fills ignored fields with NaN or 0; neither matters (they become NaN: not controlled)."""
    sp = _decode(VELOCITY_YAW_TYPE_MASK, pos=(NAN, math.inf, 1e9), acc=(NAN, NAN, NAN), yaw_rate=math.inf)
    assert _same(sp, TrajectorySetpoint(velocity_ned_mps=(0.5, -0.25, 0.125), yaw_rad=0.5))


def test_the_mavsdk_velocity_message_decodes_to_what_the_env_commands() -> None:
    """The SITL's MAVLink path and the policy env give the autopilot the same object, field for field."""
    decoded = _decode(VELOCITY_YAW_TYPE_MASK, pos=(0.0, 0.0, 0.0), vel=(1.25, -0.5, 0.0), acc=(0.0, 0.0, 0.0),
                      yaw=0.3, yaw_rate=0.0)
    assert _same(decoded, TrajectorySetpoint(velocity_ned_mps=(1.25, -0.5, 0.0), yaw_rad=0.3))


# --------------------------------------------------------------------------------------------------
# SET_ATTITUDE_TARGET
# --------------------------------------------------------------------------------------------------

def test_attitude_and_thrust_give_a_normalised_attitude_setpoint_without_rates() -> None:
    roll = 0.2
    q = (1.004 * math.cos(roll / 2), 1.004 * math.sin(roll / 2), 0.0, 0.0)  # a little off unit: normalised
    sp = decode_attitude_target(ATTITUDE_THRUST_TYPE_MASK, q, (5.0, 5.0, 5.0), 0.6, limits=LIMITS)
    assert isinstance(sp, AttitudeSetpoint)
    assert sp.quaternion_wxyz == pytest.approx((math.cos(roll / 2), math.sin(roll / 2), 0.0, 0.0), abs=1e-12)
    assert sp.collective_thrust == 0.6
    assert all(r != r for r in sp.body_rates_frd_radps)  # with an attitude PX4 ignores the body rates


def test_body_rates_without_attitude_give_a_rate_setpoint() -> None:
    sp = decode_attitude_target(AT_IGNORE_ATTITUDE, (NAN, NAN, NAN, NAN), (0.1, -0.2, 0.3), 0.5, limits=LIMITS)
    assert sp == AttitudeSetpoint((1.0, 0.0, 0.0, 0.0), 0.5, (0.1, -0.2, 0.3))


@pytest.mark.parametrize(("mask", "q", "rates", "thrust", "reason"), [
    (AT_IGNORE_THROTTLE, (1, 0, 0, 0), (0, 0, 0), 0.5, "a thrust value is required"),
    (0, (1, 0, 0, 0), (0, 0, 0), 2.0, "thrust 2.0 must be within 0..1"),
    (0, (1, 0, 0, 0), (0, 0, 0), NAN, "thrust nan must be within 0..1"),
    (0, (NAN, 0, 0, 0), (0, 0, 0), 0.5, "quaternion [nan, 0.0, 0.0, 0.0] is not a unit quaternion"),
    (0, (2, 0, 0, 0), (0, 0, 0), 0.5, "quaternion [2.0, 0.0, 0.0, 0.0] is not a unit quaternion"),
    (0, (1, 0, 0, 0), (0, math.inf, 0), 0.5, "body rate inf is NaN or out of range"),
    (AT_IGNORE_ATTITUDE | AT_IGNORE_YAW_RATE, (1, 0, 0, 0), (0, 0, 0), 0.5,
     "attitude ignored: all three body rates are required"),
    (256, (1, 0, 0, 0), (0, 0, 0), 0.5, "attitude target needs a quaternion (4), rates (3) and a type_mask 0..255"),
    (0, (1, 0, 0), (0, 0, 0), 0.5, "attitude target needs a quaternion (4), rates (3) and a type_mask 0..255"),
    (0, (1, 0, 0, 0), (0, 0, 0), "half", "fields are not numbers"),
], ids=["no-thrust", "thrust-2", "thrust-nan", "nan-quaternion", "long-quaternion", "inf-rate", "rates-missing",
        "mask-too-big", "three-components", "text"])
def test_bad_attitude_targets_are_refused_with_the_reason(mask: int, q, rates, thrust, reason: str) -> None:
    assert decode_attitude_target(mask, q, rates, thrust, limits=LIMITS) == SetpointRefusal(reason)


# --------------------------------------------------------------------------------------------------
# Handing over to the autopilot
# --------------------------------------------------------------------------------------------------

def test_the_autopilot_counts_the_refusals_and_takes_the_rest() -> None:
    ap = Autopilot(OPEN, seed=0)
    ap.run_for(0.1)
    assert not receive_position_target(ap, VELOCITY_YAW_TYPE_MASK, (0, 0, 0), (1, 0, 0), (0, 0, 0), 0.0, 0.0,
                                       frame=3)
    assert not receive_attitude_target(ap, 0, (1, 0, 0, 0), (0, 0, 0), 7.0)
    assert ap.rejected_setpoints == 2
    assert ap.pop_status_texts() == [
        (4, "Offboard setpoint rejected (1): frame 3 not supported (use 1 LOCAL_NED, 7, 8 or 9)"),
        (4, "Offboard setpoint rejected (2): thrust 7.0 must be within 0..1"),
    ]
    assert receive_position_target(ap, VELOCITY_YAW_TYPE_MASK, (0, 0, 0), (1, 0, 0), (0, 0, 0), 0.0, 0.0)
    assert receive_attitude_target(ap, ATTITUDE_THRUST_TYPE_MASK, (1, 0, 0, 0), (0, 0, 0), 0.5)
    assert ap.rejected_setpoints == 2 and ap.pop_status_texts() == []
