"""The bridge's guards, one by one (bridge/safety.py), with real MAVLink messages from pymavlink's encoder.

The end-to-end behaviour (a guard trips -> zero velocity, HOLD, land) is flown against the SITL in
tests/test_bridge_flight.py; here each guard's decision is checked at and around its limit.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from bridge.config import SafetyConfig
from bridge.ekf import EkfHealth
from bridge.safety import ActionGuard, Corridor, VehicleMonitor, VelocityLimiter, Watchdog
from sim.mavlink.px4 import PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD, PX4_SUB_AUTO_LAND, PX4_SUB_AUTO_LOITER, px4_custom_mode
from sim.world.frames import mission_to_ned
from sim.world.mission import Container, Route
from sim.world.route import RouteFrame

HEALTHY = EkfHealth(True, False, (), 0.0, 0, 0.01)
ENCODER = mavlink2.MAVLink(None, 1, 1)


def _decode(msg: mavlink2.MAVLink_message) -> mavlink2.MAVLink_message:
    """Through the wire format and back, as the bridge receives it."""
    parser = mavlink2.MAVLink(None, 0, 0)
    return parser.parse_buffer(msg.pack(ENCODER))[0]


def _heartbeat(main: int, sub: int = 0, armed: bool = True) -> mavlink2.MAVLink_message:
    base = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink2.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
    return _decode(ENCODER.heartbeat_encode(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4, base,
                                            px4_custom_mode(main, sub), mavlink2.MAV_STATE_ACTIVE))


def test_watchdog_state_age_limit() -> None:
    dog = Watchdog(SafetyConfig(max_state_age_s=0.35))
    assert dog.check_state(0.0, HEALTHY) is not None  # nothing fused yet: stale
    dog.note_fused(10.0)
    assert dog.check_state(10.35, HEALTHY) is None
    reason = dog.check_state(10.36, HEALTHY)
    assert reason is not None and "stale" in reason and "0.35" in reason
    dog.note_fused(9.0)  # an older arrival does not make the state younger
    assert dog.state_age_s(10.36) == pytest.approx(0.36)


def test_watchdog_unhealthy_ekf_and_slow_inference() -> None:
    dog = Watchdog(SafetyConfig(max_inference_s=0.1))
    dog.note_fused(0.0)
    sick = EkfHealth(False, True, ("diverged: x",), 2.0, 25, 150.0)
    assert "diverged" in dog.check_state(0.01, sick)
    assert dog.check_inference(0.1) is None
    assert "inference" in dog.check_inference(0.1001)


@pytest.mark.parametrize("action, ok", [
    ((0.0, 0.0), True), ((1.0, -1.0), True), ((math.nan, 0.0), False), ((0.0, math.inf), False),
    ((1.01, 0.0), False), ((0.5,), False), (None, False),
])
def test_action_guard(action: tuple[float, ...] | None, ok: bool) -> None:
    guard = ActionGuard()
    assert (guard.check(action) is None) == ok


def test_action_guard_persistence_and_reset() -> None:
    guard = ActionGuard(SafetyConfig(max_consecutive_bad_actions=3))
    for _ in range(2):
        assert guard.check((math.nan, math.nan)) is not None
    assert not guard.persistent
    assert guard.check((0.1, 0.1)) is None  # a good action in between resets the run
    for _ in range(3):
        guard.check(None, "the actor returned NaN")
    assert guard.persistent and guard.total_rejections == 5


def test_velocity_limiter_clamps_speed_climb_and_acceleration() -> None:
    lim = VelocityLimiter(SafetyConfig(max_horizontal_speed_mps=3.0, max_vertical_speed_mps=1.0,
                                       max_acceleration_mps2=6.0))
    v, clamped = lim.limit((6.0, 8.0, -4.0), 0.1)  # no previous command: speed limits only
    assert clamped and math.hypot(v[0], v[1]) == pytest.approx(3.0) and v[2] == -1.0
    lim.reset(np.zeros(3))
    v, clamped = lim.limit((2.0, 0.0, 0.0), 0.1)
    assert clamped and np.linalg.norm(v) == pytest.approx(0.6)  # 6 m/s^2 * 0.1 s
    v, clamped = lim.limit((1.0, 0.0, 0.0), 0.1)  # within reach of the previous command
    assert not clamped and v.tolist() == [1.0, 0.0, 0.0]


def test_corridor() -> None:
    route = RouteFrame.from_route(Route(start=(2.0, 0.0, 5.0), goal=(18.0, 0.0, 5.0)))
    fence = Corridor(route, 5.0)
    assert fence.check(mission_to_ned((10.0, 4.9, 5.0))) is None
    assert "corridor" in fence.check(mission_to_ned((10.0, -5.1, 5.0)))
    assert fence.check(mission_to_ned((23.5, 0.0, 5.0))) is not None  # beyond the goal end of the segment
    assert fence.deviation_m(mission_to_ned((10.0, 0.0, 8.0))) == pytest.approx(3.0)


def test_the_default_corridor_is_the_missions_geofence() -> None:
    """Without a half width the bridge checks the mission's own geofence (the container less 1 m), whatever the
    container's width: a 20 m wide one allows a detour 8.9 m off the route, a 7 m one stops the vehicle at 2.4 m."""
    for width_m, inside_y, outside_y in ((20.0, 8.9, 9.1), (7.0, 2.4, 2.6)):
        container = Container(length_m=30.0, width_m=width_m, height_m=10.0)
        route = RouteFrame.from_route(Route(start=(3.0, 0.0, 5.0), goal=(27.0, 0.0, 5.0)))
        corridor = Corridor.for_mission(route, container, SafetyConfig())
        assert corridor.check(mission_to_ned((15.0, inside_y, 5.0))) is None
        assert corridor.check(mission_to_ned((15.0, -inside_y, 5.0))) is None
        assert "geofence" in corridor.check(mission_to_ned((15.0, outside_y, 5.0)))
        assert "geofence" in corridor.check(mission_to_ned((15.0, 0.0, 9.2)))  # above the fence's ceiling
        assert "geofence" in corridor.check(mission_to_ned((0.5, 0.0, 5.0)))  # behind the start wall's fence
    # A half width narrows it to a tube again.
    # Predicted, as the autopilot's fence: 2 m/s towards the side fence 0.5 m away stops 0.67 m further at 3 m/s^2.
    assert "geofence" in corridor.check(mission_to_ned((15.0, inside_y - 0.5, 5.0)), mission_to_ned((0.0, 2.0, 0.0)))
    assert corridor.check(mission_to_ned((15.0, inside_y - 0.8, 5.0)), mission_to_ned((0.0, 2.0, 0.0))) is None
    assert corridor.check(mission_to_ned((15.0, inside_y - 0.5, 5.0)), mission_to_ned((0.0, -2.0, 0.0))) is None
    tube = Corridor.for_mission(route, container, SafetyConfig(corridor_half_width_m=1.5))
    assert "corridor" in tube.check(mission_to_ned((15.0, 1.6, 5.0)))


def test_vehicle_monitor_failsafe_only_when_not_commanded() -> None:
    mon = VehicleMonitor()
    mon.handle(_heartbeat(PX4_MAIN_OFFBOARD))
    assert mon.in_offboard and mon.failsafe_reason is None
    mon.handle(_heartbeat(PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER))  # OFFBOARD not expected yet: the checklist changed it
    assert mon.failsafe_reason is None
    mon.handle(_heartbeat(PX4_MAIN_OFFBOARD))
    mon.expect_offboard(True)
    mon.handle(_heartbeat(PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER))
    assert mon.failsafe_reason is not None and "AUTO.LOITER" in mon.failsafe_reason
    assert [m for _, m in mon.mode_changes] == ["OFFBOARD", "AUTO.LOITER", "OFFBOARD", "AUTO.LOITER"]


def test_vehicle_monitor_crash_from_statustext_and_from_disarm() -> None:
    mon = VehicleMonitor()
    mon.handle(_decode(ENCODER.statustext_encode(mavlink2.MAV_SEVERITY_INFO, b"Takeoff detected")))
    assert mon.crash_reason is None
    mon.handle(_decode(ENCODER.statustext_encode(mavlink2.MAV_SEVERITY_CRITICAL, b"Crash detected")))
    assert "Crash detected" in mon.crash_reason
    mon = VehicleMonitor()
    mon.handle(_heartbeat(PX4_MAIN_OFFBOARD, armed=True))
    mon.handle(_heartbeat(PX4_MAIN_OFFBOARD, armed=False))
    assert mon.crash_reason == "the vehicle disarmed in flight"
    mon = VehicleMonitor()
    mon.handle(_heartbeat(PX4_MAIN_AUTO, PX4_SUB_AUTO_LAND, armed=True))
    mon.expect_disarm()
    mon.handle(_heartbeat(PX4_MAIN_AUTO, PX4_SUB_AUTO_LAND, armed=False))  # the disarm after landing is expected
    assert mon.crash_reason is None


def test_vehicle_monitor_sys_status_bits() -> None:
    mon = VehicleMonitor()
    assert mon.sensor_healthy(mavlink2.MAV_SYS_STATUS_SENSOR_GPS) is None
    bits = mavlink2.MAV_SYS_STATUS_SENSOR_GPS
    mon.handle(_decode(ENCODER.sys_status_encode(bits, bits, bits, 0, 12000, -1, -1, 0, 0, 0, 0, 0, 0)))
    assert mon.sensor_healthy(mavlink2.MAV_SYS_STATUS_SENSOR_GPS) is True
    assert mon.sensor_healthy(mavlink2.MAV_SYS_STATUS_PREARM_CHECK) is False


def test_safety_config_rejects_nonsense() -> None:
    with pytest.raises(ValueError, match="max_state_age_s"):
        SafetyConfig(max_state_age_s=0.0)
    with pytest.raises(ValueError, match="max_consecutive_bad_actions"):
        SafetyConfig(max_consecutive_bad_actions=0)
