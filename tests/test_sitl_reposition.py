"""MAV_CMD_DO_REPOSITION (192) over real UDP with a pymavlink client, as PX4 handles it.

PX4's commander switches to Hold when param2 has MAV_DO_REPOSITION_FLAGS_CHANGE_MODE and acknowledges
the command; its navigator then flies to the given latitude / longitude / altitude and holds there.
Without the flag the command acts only in Hold. The SITL runs in lockstep (fast and repeatable); every
figure is measured in simulated time from the vehicle's own telemetry.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest
from sitl_fixtures import WireClient, free_udp_port, mavlink2, write_empty_mission

from sim.sitl.runner import LockstepConfig, SitlConfig, SitlServer
from sim.world.frames import GeodeticPoint, ned_to_geodetic

M = mavlink2
PX4_HOLD = (4, 3)
PX4_OFFBOARD = (6, 0)
CHANGE_MODE = M.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE


def _start(mission: Path) -> tuple[SitlServer, WireClient]:
    remote = free_udp_port()
    cfg = SitlConfig(mission=str(mission), speed=math.inf, seed=2, offboard_local_port=0,
                     offboard_remote_port=remote, gcs_local_port=None, lockstep=LockstepConfig(timeout_s=5.0))
    return SitlServer(cfg).start(), WireClient(remote)


def _take_off(c: WireClient) -> GeodeticPoint:
    """Boot, arm, take off to MIS_TAKEOFF_ALT (2.5 m) and settle in Hold; returns the home position."""
    c.lockstep_advance(0.0)
    assert c.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HEARTBEAT, 50_000) == M.MAV_RESULT_ACCEPTED
    c.lockstep_advance(3.0)
    assert c.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION) == M.MAV_RESULT_ACCEPTED
    home_msg = c.wait_for(lambda m: m.get_type() == "HOME_POSITION", 5, "HOME_POSITION")
    assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert c.command(M.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 7)) == M.MAV_RESULT_ACCEPTED
    c.lockstep_advance(c.sim_time_s + 10.0)  # spool-up, ramp and climb as PX4's take-off: about 8.5 s
    assert c.px4_mode() == PX4_HOLD and c.position_ned()[2] < -2.2
    return GeodeticPoint(home_msg.latitude * 1e-7, home_msg.longitude * 1e-7, home_msg.altitude * 1e-3)


def _reposition_int(c: WireClient, home: GeodeticPoint, ned: tuple[float, float, float], flags: int,
                    yaw_rad: float = math.nan) -> int:
    """DO_REPOSITION as COMMAND_INT in MAV_FRAME_GLOBAL (AMSL), as QGroundControl and MAVSDK send it."""
    geo = ned_to_geodetic(ned, home)
    c.mav.command_int_send(1, 1, M.MAV_FRAME_GLOBAL, M.MAV_CMD_DO_REPOSITION, 0, 0, -1.0, float(flags), 0.0,
                           yaw_rad, round(geo.lat_deg * 1e7), round(geo.lon_deg * 1e7), geo.alt_m)
    ack = c.wait_for(lambda m: m.get_type() == "COMMAND_ACK" and m.command == M.MAV_CMD_DO_REPOSITION, 5,
                     "COMMAND_ACK of DO_REPOSITION")
    return int(ack.result)


def _fly(c: WireClient, seconds: float, setpoint: tuple[float, float, float] | None = None) -> list[Any]:
    """Advance `seconds` simulated (streaming a velocity setpoint each boundary if given); the
    LOCAL_POSITION_NED seen at each boundary."""
    track: list[Any] = []

    def on_boundary(t_s: float) -> None:
        if setpoint is not None:
            c.send_velocity_ned(*setpoint, time_boot_ms=round(t_s * 1000))
        track.append(c.latest["LOCAL_POSITION_NED"])

    c.lockstep_advance(c.sim_time_s + seconds, on_boundary)
    return track


def test_reposition_flies_to_the_target_and_holds(tmp_path: Path) -> None:
    sitl, c = _start(write_empty_mission(tmp_path))
    try:
        home = _take_off(c)
        start = c.position_ned()
        target = (start[0] + 6.0, start[1] + 2.0, start[2] - 1.0)  # 6 m north, 2 m east, 1 m up
        assert _reposition_int(c, home, target, CHANGE_MODE) == M.MAV_RESULT_ACCEPTED
        track = _fly(c, 8.0)
        assert c.px4_mode() == PX4_HOLD
        end = c.position_ned()
        assert math.dist(end, target) < 0.3, (end, target)
        speeds = [math.hypot(m.vx, m.vy) for m in track]
        assert 2.0 < max(speeds) < 5.5, max(speeds)  # PX4's cruise speed (MPC_XY_CRUISE 5 m/s) at most
        overshoot = max(m.x for m in track) - target[0]
        assert overshoot < 0.3, overshoot
        assert c.latest["HEARTBEAT"].system_status == M.MAV_STATE_ACTIVE

        # COMMAND_LONG (lat/lon in degrees, AMSL altitude), without the mode flag: acts because it is in
        # Hold; a yaw in radians (what PX4's navigator reads and MAVSDK sends).
        geo = ned_to_geodetic((target[0] - 3.0, target[1], target[2]), home)
        assert c.command(M.MAV_CMD_DO_REPOSITION, -1, 0, 0, 0.5, geo.lat_deg, geo.lon_deg, geo.alt_m) == \
            M.MAV_RESULT_ACCEPTED
        _fly(c, 6.0)
        assert math.dist(c.position_ned(), (target[0] - 3.0, target[1], target[2])) < 0.3
        assert c.latest["ATTITUDE"].yaw == pytest.approx(0.5, abs=0.05)

        # NaN latitude / longitude (COMMAND_INT: INT32_MAX) keeps the position and changes the altitude.
        before = c.position_ned()
        c.mav.command_int_send(1, 1, M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_CMD_DO_REPOSITION, 0, 0, -1.0, 0.0,
                               0.0, math.nan, 2**31 - 1, 2**31 - 1, 2.0)
        ack = c.wait_for(lambda m: m.get_type() == "COMMAND_ACK" and m.command == M.MAV_CMD_DO_REPOSITION, 5, "ack")
        assert ack.result == M.MAV_RESULT_ACCEPTED
        _fly(c, 5.0)
        after = c.position_ned()
        assert math.dist(after[:2], before[:2]) < 0.3 and after[2] == pytest.approx(-2.0, abs=0.2), after

        # A target outside the geofence is refused with PX4's text; nothing moves.
        said = len(c.status_texts)
        assert _reposition_int(c, home, (after[0] + 100.0, after[1], after[2]), CHANGE_MODE) == M.MAV_RESULT_DENIED
        # The text went out before the ACK (as PX4 reports a refusal), while the lockstep SITL still holds.
        assert any("outside geofence" in text for text in c.status_texts[said:]), c.status_texts[said:]
        _fly(c, 2.0)
        assert math.dist(c.position_ned(), after) < 0.3 and c.px4_mode() == PX4_HOLD
        # Bad arguments are answered, never silence: latitude out of range, a float NaN sent as int32.
        assert c.command(M.MAV_CMD_DO_REPOSITION, -1, 1, 0, math.nan, 123.0, 8.0, 500.0) == M.MAV_RESULT_DENIED
        c.mav.command_int_send(1, 1, M.MAV_FRAME_GLOBAL, M.MAV_CMD_DO_REPOSITION, 0, 0, -1.0, 1.0, 0.0, math.nan,
                               0x7FF80000, 0x7FF80000, 500.0)
        ack = c.wait_for(lambda m: m.get_type() == "COMMAND_ACK" and m.command == M.MAV_CMD_DO_REPOSITION, 5, "ack")
        assert ack.result == M.MAV_RESULT_FAILED
    finally:
        c.close()
        sitl.stop()


def test_reposition_in_offboard_needs_the_change_mode_flag(tmp_path: Path) -> None:
    sitl, c = _start(write_empty_mission(tmp_path))
    try:
        home = _take_off(c)
        hover = (0.0, 0.0, 0.0)
        _fly(c, 0.2, hover)
        assert c.command(M.MAV_CMD_DO_SET_MODE, 1, 6) == M.MAV_RESULT_ACCEPTED
        _fly(c, 1.0, hover)
        assert c.px4_mode() == PX4_OFFBOARD
        start = c.position_ned()
        target = (start[0] + 4.0, start[1], start[2])
        # Without the flag PX4 acknowledges it and the offboard flight goes on unchanged.
        assert _reposition_int(c, home, target, 0) == M.MAV_RESULT_ACCEPTED
        _fly(c, 3.0, hover)
        assert c.px4_mode() == PX4_OFFBOARD and math.dist(c.position_ned(), start) < 0.3
        # With it: Hold, and the vehicle flies to the target (the setpoint stream may go on: Hold ignores it).
        assert _reposition_int(c, home, target, CHANGE_MODE) == M.MAV_RESULT_ACCEPTED
        _fly(c, 6.0, hover)
        assert c.px4_mode() == PX4_HOLD
        assert math.dist(c.position_ned(), target) < 0.3
    finally:
        c.close()
        sitl.stop()
