"""The SITL's MAVLink endpoint against a plain pymavlink client (mavutil), on real UDP sockets.

First the wire encodings that clients depend on (PX4 custom modes, bytewise INT32 parameters, stream
rates), then a full flight scripted in pymavlink: health, arm, take-off, offboard velocity, hold, land,
auto-disarm; the parameter protocol; the streams PX4 sends on its offboard link (rates and contents); and
the offboard-loss failsafe measured in simulated time.
"""

from __future__ import annotations

import math
import signal
import struct
import time
from pathlib import Path
from typing import Any

import pytest
from sitl_fixtures import (
    HOLD_MODE,
    OFFBOARD_MODE,
    POSCTL_MODE,
    WireClient,
    free_udp_port,
    mavlink2,
    write_empty_mission,
)

from sim.mavlink.param_protocol import decode_param_value, encode_param_value
from sim.mavlink.px4 import (
    PT_IGNORE_POSITION,
    PX4_MAIN_OFFBOARD,
    Px4AutoSubMode,
    Px4MainMode,
    px4_base_mode,
    px4_custom_mode,
    px4_mode_parts,
)
from sim.mavlink.streams import NORMAL_RATES_HZ, ONBOARD_RATES_HZ, StreamScheduler
from sim.sitl.runner import READY_LINE, LockstepConfig, SitlConfig, SitlProcess, SitlServer
from sim.world.truth_log import read_truth_log

M = mavlink2

# --------------------------------------------------------------------------------------------------
# Encodings
# --------------------------------------------------------------------------------------------------


def test_px4_custom_mode_matches_px4_numbers() -> None:
    # px4_custom_mode.h: main mode in byte 2, sub mode in byte 3.
    assert px4_custom_mode(Px4MainMode.OFFBOARD) == 6 << 16 == 393216
    assert px4_custom_mode(Px4MainMode.AUTO, Px4AutoSubMode.LOITER) == 0x03040000
    assert px4_custom_mode(Px4MainMode.AUTO, Px4AutoSubMode.TAKEOFF) == 0x02040000
    assert px4_custom_mode(Px4MainMode.AUTO, Px4AutoSubMode.LAND) == 0x06040000
    for main in Px4MainMode:
        for sub in (0, *Px4AutoSubMode):
            assert px4_mode_parts(px4_custom_mode(main, sub)) == (int(main), int(sub))


def test_px4_base_mode_flags() -> None:
    disarmed = px4_base_mode(Px4MainMode.AUTO, armed=False)
    armed = px4_base_mode(Px4MainMode.OFFBOARD, armed=True)
    assert disarmed & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and not disarmed & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert armed & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and armed & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert armed & M.MAV_MODE_FLAG_AUTO_ENABLED and armed & M.MAV_MODE_FLAG_GUIDED_ENABLED
    assert px4_base_mode(Px4MainMode.POSCTL, armed=False) & M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED


@pytest.mark.parametrize("value", [0, 1, 5, 7, -1, -123456, 2**31 - 1])
def test_int32_parameters_are_encoded_bytewise_like_px4(value: int) -> None:
    wire = encode_param_value(value, M.MAV_PARAM_TYPE_INT32)
    # The float field carries the int's bytes (not the number converted to float) ...
    assert struct.pack("<f", wire) == struct.pack("<i", value)
    # ... and survives a real PARAM_VALUE frame through pymavlink.
    enc = M.MAVLink(None, 1, 1)
    frame = enc.param_value_encode(b"COM_OBL_RC_ACT", wire, M.MAV_PARAM_TYPE_INT32, 60, 2).pack(enc)
    dec = M.MAVLink(None, 0, 0)
    (msg,) = dec.parse_buffer(frame)
    assert decode_param_value(msg.param_value, msg.param_type) == value


def test_real32_parameters_are_plain_floats() -> None:
    assert encode_param_value(2.5, M.MAV_PARAM_TYPE_REAL32) == 2.5
    assert decode_param_value(2.5, M.MAV_PARAM_TYPE_REAL32) == 2.5
    with pytest.raises(ValueError, match="MAV_PARAM_TYPE"):
        encode_param_value(1.0, 42)


def test_stream_scheduler_default_rates_follow_simulated_time() -> None:
    sched = StreamScheduler(ONBOARD_RATES_HZ)
    dt = 1.0 / 250.0
    counts: dict[int, int] = {}
    for k in range(2500):  # 10 s of simulated time
        for msg_id in sched.due(k * dt):
            counts[msg_id] = counts.get(msg_id, 0) + 1
    assert counts[M.MAVLINK_MSG_ID_ATTITUDE] == pytest.approx(1000, abs=2)
    assert counts[M.MAVLINK_MSG_ID_HIGHRES_IMU] == pytest.approx(500, abs=2)
    assert counts[M.MAVLINK_MSG_ID_LOCAL_POSITION_NED] == pytest.approx(300, abs=2)
    assert counts[M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT] == pytest.approx(500, abs=2)
    assert counts[M.MAVLINK_MSG_ID_HEARTBEAT] == 10
    assert counts[M.MAVLINK_MSG_ID_BATTERY_STATUS] == 5


def test_stream_scheduler_set_message_interval_semantics() -> None:
    sched = StreamScheduler(NORMAL_RATES_HZ)
    hb = M.MAVLINK_MSG_ID_HEARTBEAT
    assert sched.interval_us(hb) == 1_000_000
    sched.set_interval_us(hb, 50_000, now_s=0.0)       # 20 Hz
    assert sched.interval_us(hb) == 50_000
    n = sum(hb in sched.due(k * 0.004) for k in range(250))
    assert n == pytest.approx(20, abs=1)
    sched.set_interval_us(hb, -1, now_s=1.0)           # off
    assert sched.interval_us(hb) == -1
    assert not any(hb in sched.due(1.0 + k * 0.004) for k in range(500))
    sched.set_interval_us(hb, 0, now_s=3.0)            # back to the default
    assert sched.interval_us(hb) == 1_000_000
    # A stream with no default (HIGHRES_IMU is not on the normal link) can be switched on, and 0 turns it off.
    imu = M.MAVLINK_MSG_ID_HIGHRES_IMU
    assert sched.interval_us(imu) == -1
    sched.set_interval_us(imu, 10_000, now_s=3.0)
    assert imu in sched.due(3.0)
    sched.set_interval_us(imu, 0, now_s=3.0)
    assert sched.interval_us(imu) == -1


def test_scheduler_rejects_bad_rates() -> None:
    with pytest.raises(ValueError, match="positive"):
        StreamScheduler({M.MAVLINK_MSG_ID_ATTITUDE: 0.0})
    with pytest.raises(ValueError, match="positive"):
        StreamScheduler({M.MAVLINK_MSG_ID_ATTITUDE: math.nan})


# --------------------------------------------------------------------------------------------------
# Flights over the wire
# --------------------------------------------------------------------------------------------------

MAV_RESULT_ACCEPTED = M.MAV_RESULT_ACCEPTED
PX4_OFFBOARD = OFFBOARD_MODE
PX4_HOLD = HOLD_MODE


@pytest.fixture
def mission_path(tmp_path: Path) -> Path:
    return write_empty_mission(tmp_path)


def _config(mission: Path, remote_port: int, **kw: object) -> SitlConfig:
    return SitlConfig(mission=str(mission), offboard_local_port=0, offboard_remote_port=remote_port,
                      gcs_local_port=None, **kw)  # type: ignore[arg-type]


def _health_ok(c: WireClient) -> bool:
    s = c.latest.get("SYS_STATUS")
    return s is not None and bool(s.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK) \
        and bool(s.onboard_control_sensors_health & M.MAV_SYS_STATUS_SENSOR_GPS)


def test_pymavlink_script_flies_arm_takeoff_offboard_land(mission_path: Path) -> None:
    remote = free_udp_port()
    with SitlServer(_config(mission_path, remote, speed=2.0, seed=1)) as sitl:
        c = WireClient(remote)
        try:
            hb = c.wait_heartbeat()
            assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1)
            assert (hb.type, hb.autopilot) == (M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4)
            assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            assert hb.system_status == M.MAV_STATE_STANDBY

            c.wait_for(lambda m: m.get_type() == "SYS_STATUS" and _health_ok(c), 20, "GPS and pre-arm health")
            assert c.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION) == MAV_RESULT_ACCEPTED
            home = c.wait_for(lambda m: m.get_type() == "HOME_POSITION", 5, "HOME_POSITION")
            assert home.latitude == pytest.approx(47.397742e7, abs=2) and home.altitude == 488000
            assert c.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == MAV_RESULT_ACCEPTED
            ver = c.wait_for(lambda m: m.get_type() == "AUTOPILOT_VERSION", 5, "AUTOPILOT_VERSION")
            for cap in (M.MAV_PROTOCOL_CAPABILITY_MAVLINK2, M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT,
                        M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED,
                        M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT):
                assert ver.capabilities & cap
            # The mission protocol is spoken in its int form only (an empty plan; tests/test_sitl_mission_protocol.py);
            # no float form, no FTP: not implemented, not claimed.
            assert ver.capabilities & M.MAV_PROTOCOL_CAPABILITY_MISSION_INT
            assert not ver.capabilities & (M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | M.MAV_PROTOCOL_CAPABILITY_FTP)
            # Unsupported commands are answered, never ignored.
            assert c.command(M.MAV_CMD_NAV_RETURN_TO_LAUNCH) == M.MAV_RESULT_UNSUPPORTED  # no RTL mode
            assert c.command(M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1) == M.MAV_RESULT_UNSUPPORTED
            # Message intervals.
            assert c.command(M.MAV_CMD_GET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE) == MAV_RESULT_ACCEPTED
            mi = c.wait_for(lambda m: m.get_type() == "MESSAGE_INTERVAL", 5, "MESSAGE_INTERVAL")
            assert (mi.message_id, mi.interval_us) == (M.MAVLINK_MSG_ID_ATTITUDE, 10_000)
            # TIMESYNC and PING are answered.
            c.mav.timesync_send(0, 123456789)
            ts = c.wait_for(lambda m: m.get_type() == "TIMESYNC" and m.tc1 != 0, 5, "TIMESYNC answer")
            assert ts.ts1 == 123456789 and ts.tc1 > 0
            c.mav.ping_send(777, 42, 0, 0)
            ping = c.wait_for(lambda m: m.get_type() == "PING", 5, "PING answer")
            assert (ping.time_usec, ping.seq, ping.target_system) == (777, 42, 255)

            assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == MAV_RESULT_ACCEPTED
            c.wait_for(lambda m: m.get_type() == "HEARTBEAT" and c.armed(), 5, "armed HEARTBEAT")
            nan = math.nan
            assert c.command(M.MAV_CMD_NAV_TAKEOFF, nan, nan, nan, nan, nan, nan, nan) == MAV_RESULT_ACCEPTED
            c.wait_for(lambda m: m.get_type() == "LOCAL_POSITION_NED" and m.z < -2.2, 20, "take-off to 2.5 m")
            c.wait_for(lambda m: m.get_type() == "HEARTBEAT" and c.px4_mode() == PX4_HOLD, 15, "HOLD")
            assert c.latest["EXTENDED_SYS_STATE"].landed_state == M.MAV_LANDED_STATE_IN_AIR

            c.send_velocity_ned(0.0, 0.0, 0.0)
            assert c.command(M.MAV_CMD_DO_SET_MODE, 1 | 128, 6) == MAV_RESULT_ACCEPTED  # armed bit ignored
            c.wait_for(lambda m: m.get_type() == "HEARTBEAT" and c.px4_mode() == PX4_OFFBOARD, 5, "OFFBOARD")
            start = c.position_ned()
            t0 = c.sim_time_s
            next_send = 0.0
            while c.sim_time_s < t0 + 4.0:  # 1 m/s north for 4 simulated seconds, setpoints at 20 Hz wall
                if time.monotonic() >= next_send:
                    c.send_velocity_ned(1.0, 0.0, 0.0)
                    next_send = time.monotonic() + 0.05
                c.poll(0.01)
            moved = [a - b for a, b in zip(c.position_ned(), start, strict=True)]
            assert 3.0 < moved[0] < 4.6 and abs(moved[1]) < 0.5 and abs(moved[2]) < 0.5, moved
            assert c.latest["LOCAL_POSITION_NED"].vx == pytest.approx(1.0, abs=0.25)

            assert c.command(M.MAV_CMD_DO_SET_MODE, 1, *HOLD_MODE) == MAV_RESULT_ACCEPTED  # hold
            c.wait_for(lambda m: m.get_type() == "HEARTBEAT" and c.px4_mode() == PX4_HOLD, 5, "HOLD")
            assert c.command(M.MAV_CMD_NAV_LAND) == MAV_RESULT_ACCEPTED
            c.wait_for(lambda m: m.get_type() == "EXTENDED_SYS_STATE"
                       and m.landed_state == M.MAV_LANDED_STATE_ON_GROUND, 30, "touchdown")
            c.wait_for(lambda m: m.get_type() == "HEARTBEAT" and not c.armed(), 15, "auto-disarm")
        finally:
            c.close()
        counters = sitl.runner.endpoint.counters()
    assert counters["rx_bad_crc"] == counters["rx_errors"] == counters["tx_errors"] == 0, counters


def _read_param(c: WireClient, name: str) -> Any:
    c.mav.param_request_read_send(1, 1, name.encode(), -1)
    return c.wait_for(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name, 5, f"PARAM_VALUE {name}")


def test_parameter_protocol_speaks_px4(mission_path: Path) -> None:
    remote = free_udp_port()
    with SitlServer(_config(mission_path, remote, speed=4.0)) as sitl:
        c = WireClient(remote)
        try:
            c.wait_heartbeat()
            names = sitl.runner.autopilot.params.names()
            c.mav.param_request_list_send(1, 1)
            seen: dict[str, Any] = {}
            while len(seen) < len(names):
                m = c.wait_for(lambda m: m.get_type() == "PARAM_VALUE", 5, "PARAM_VALUE list")
                seen[m.param_id] = m
                assert m.param_count == len(names)
            assert sorted(seen) == sorted(names)
            assert [seen[n].param_index for n in names] == list(range(len(names)))

            v = _read_param(c, "MIS_TAKEOFF_ALT")
            assert (v.param_type, v.param_value) == (M.MAV_PARAM_TYPE_REAL32, pytest.approx(2.5))
            v = _read_param(c, "GF_ACTION")
            assert v.param_type == M.MAV_PARAM_TYPE_INT32
            assert decode_param_value(v.param_value, v.param_type) == 2  # bytewise, not 2.0
            v = _read_param(c, "COM_OBL_RC_ACT")
            assert (v.param_type, decode_param_value(v.param_value, v.param_type)) == (M.MAV_PARAM_TYPE_INT32, 0)
            c.mav.param_request_read_send(1, 1, b"", 0)
            v = c.wait_for(lambda m: m.get_type() == "PARAM_VALUE" and m.param_index == 0, 5, "param #0")
            assert v.param_id == names[0]

            # PARAM_SET an INT32 bytewise: echoed with the new value; land = 4.
            c.mav.param_set_send(1, 1, b"COM_OBL_RC_ACT", encode_param_value(4, M.MAV_PARAM_TYPE_INT32),
                                 M.MAV_PARAM_TYPE_INT32)
            v = c.wait_for(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "COM_OBL_RC_ACT", 5, "echo")
            assert decode_param_value(v.param_value, v.param_type) == 4
            # An out-of-range value is refused: the echo carries the value still held.
            c.mav.param_set_send(1, 1, b"MPC_XY_VEL_MAX", 1e6, M.MAV_PARAM_TYPE_REAL32)
            v = c.wait_for(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "MPC_XY_VEL_MAX", 5, "echo")
            assert v.param_value == pytest.approx(12.0)
            # An unknown name: a STATUSTEXT, no PARAM_VALUE.
            c.mav.param_set_send(1, 1, b"NO_SUCH_PARAM", 1.0, M.MAV_PARAM_TYPE_REAL32)
            c.wait_for(lambda m: m.get_type() == "STATUSTEXT" and "NO_SUCH_PARAM" in m.text, 5, "unknown param text")
        finally:
            c.close()
        assert sitl.runner.autopilot.params.get("COM_OBL_RC_ACT") == 4
        assert sitl.runner.endpoint.counters()["rx_unknown_params"] == 1


def lockstep_takeoff_to_offboard(c: WireClient, setpoint: list[float]) -> None:
    """As a lockstep client: boot, arm, take off, enter offboard streaming `setpoint` (NED m/s) each boundary."""
    c.lockstep_advance(0.0)
    assert c.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HEARTBEAT, 50_000) == MAV_RESULT_ACCEPTED
    c.lockstep_advance(3.0)  # GPS fix and estimator
    assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == MAV_RESULT_ACCEPTED
    assert c.command(M.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 7)) == MAV_RESULT_ACCEPTED
    c.lockstep_advance(c.sim_time_s + 10.0)  # spool-up, ramp and climb as PX4's take-off: about 8.5 s
    assert c.position_ned()[2] < -2.2 and c.px4_mode() == PX4_HOLD

    def stream(t_s: float) -> None:
        c.send_velocity_ned(*setpoint, time_boot_ms=round(t_s * 1000))

    c.lockstep_advance(c.sim_time_s + 0.2, stream)
    assert c.command(M.MAV_CMD_DO_SET_MODE, 1, PX4_MAIN_OFFBOARD) == MAV_RESULT_ACCEPTED
    c.lockstep_advance(c.sim_time_s + 0.2, stream)
    assert c.px4_mode() == PX4_OFFBOARD


TRACE_VELOCITY_NED_MPS = (0.8, -0.3, 0.0)


def scripted_lockstep_trace(c: WireClient, duration_s: float = 2.0) -> list[tuple[int, float, float, float]]:
    """Take off, enter offboard, fly TRACE_VELOCITY_NED_MPS for `duration_s` with setpoints sent only at lockstep
    boundaries (so the simulation is deterministic); the LOCAL_POSITION_NED seen at each: (time ms, x, y, z)."""
    lockstep_takeoff_to_offboard(c, list(TRACE_VELOCITY_NED_MPS))
    trace: list[tuple[int, float, float, float]] = []

    def record(t_s: float) -> None:
        c.send_velocity_ned(*TRACE_VELOCITY_NED_MPS, time_boot_ms=round(t_s * 1000))
        m = c.latest["LOCAL_POSITION_NED"]
        trace.append((m.time_boot_ms, m.x, m.y, m.z))

    c.lockstep_advance(c.sim_time_s + duration_s, record)
    return trace


PX4_ONBOARD_SETPOINT_STREAMS_HZ = {"ALTITUDE": 10.0, "VFR_HUD": 10.0, "ATTITUDE_TARGET": 10.0,
                                   "POSITION_TARGET_LOCAL_NED": 10.0, "ODOMETRY": 30.0}
"""What PX4 v1.16.1 sends on its offboard link besides the rest, as measured on it (docs/px4.md)."""


def test_onboard_link_streams_px4s_odometry_altitude_and_setpoints(mission_path: Path) -> None:
    """ALTITUDE, VFR_HUD, ATTITUDE_TARGET, POSITION_TARGET_LOCAL_NED and ODOMETRY at PX4's rates, filled as PX4
    fills them: ODOMETRY in MAV_FRAME_LOCAL_NED with the velocity in NED (child_frame_id LOCAL_NED), the same
    estimate as LOCAL_POSITION_NED; POSITION_TARGET_LOCAL_NED echoes the velocity setpoint with the position
    ignored; ATTITUDE_TARGET the attitude and hover thrust that fly it."""
    remote = free_udp_port()
    cfg = _config(mission_path, remote, speed=math.inf, seed=3, lockstep=LockstepConfig(timeout_s=5.0))
    velocity, yaw = (1.0, 0.5, 0.0), 0.5
    seen: list[Any] = []
    with SitlServer(cfg):
        c = WireClient(remote)
        poll = c.poll

        def recording_poll(timeout_s: float = 0.05) -> Any:
            m = poll(timeout_s)
            if m is not None:
                seen.append(m)
            return m

        c.poll = recording_poll  # type: ignore[method-assign]
        try:
            lockstep_takeoff_to_offboard(c, [0.0, 0.0, 0.0])

            def stream(t_s: float) -> None:
                c.send_velocity_ned(*velocity, yaw_rad=yaw, time_boot_ms=round(t_s * 1000))

            c.lockstep_advance(c.sim_time_s + 4.0, stream)  # up to speed and turned
            seen.clear()
            t0 = c.sim_time_s
            c.lockstep_advance(t0 + 5.0, stream)
        finally:
            c.close()
    by_type: dict[str, list[Any]] = {}
    for m in seen:
        by_type.setdefault(m.get_type(), []).append(m)
    for name, hz in PX4_ONBOARD_SETPOINT_STREAMS_HZ.items():
        assert len(by_type.get(name, [])) == pytest.approx(5.0 * hz, abs=2), (name, len(by_type.get(name, [])))
    # ODOMETRY: the same estimate as LOCAL_POSITION_NED (both at 30 Hz, on the same steps), velocity in NED.
    lpn = {m.time_boot_ms: m for m in by_type["LOCAL_POSITION_NED"]}
    pairs = [(o, lpn[o.time_usec // 1000]) for o in by_type["ODOMETRY"] if o.time_usec // 1000 in lpn]
    assert len(pairs) > 100
    for o, p in pairs:
        assert (o.frame_id, o.child_frame_id) == (M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_LOCAL_NED)
        assert o.estimator_type == M.MAV_ESTIMATOR_TYPE_AUTOPILOT
        assert (o.x, o.y, o.z, o.vx, o.vy, o.vz) == (p.x, p.y, p.z, p.vx, p.vy, p.vz)
        assert math.fsum(q * q for q in o.q) == pytest.approx(1.0, abs=1e-5)
        assert o.pose_covariance[0] > 0 and o.velocity_covariance[0] > 0 and math.isnan(o.pose_covariance[1])
    o = by_type["ODOMETRY"][-1]
    assert (o.vx, o.vy) == (pytest.approx(1.0, abs=0.15), pytest.approx(0.5, abs=0.15))  # NED, not body
    w, x, y, z = o.q
    assert math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)) == pytest.approx(yaw, abs=0.05)
    # POSITION_TARGET_LOCAL_NED: the velocity setpoint, the position ignored, as PX4's stream.
    for t in by_type["POSITION_TARGET_LOCAL_NED"]:
        assert t.coordinate_frame == M.MAV_FRAME_LOCAL_NED and t.type_mask == PT_IGNORE_POSITION
        assert (t.vx, t.vy, t.vz, t.yaw) == (1.0, 0.5, 0.0, pytest.approx(yaw, abs=1e-6)), t
        assert all(math.isnan(v) for v in (t.x, t.y, t.z)) and t.yaw_rate == 0.0
    a = by_type["ATTITUDE_TARGET"][-1]
    w, x, y, z = a.q
    assert a.type_mask == 0 and math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)) == pytest.approx(yaw, abs=0.01)
    assert a.thrust == pytest.approx(0.587, abs=0.08)  # MPC_THR_HOVER, level flight at constant speed
    # ALTITUDE and VFR_HUD from the same estimate.
    home_alt_m = 488.0  # the empty mission's home (sitl_fixtures)
    for alt in by_type["ALTITUDE"]:
        assert alt.altitude_amsl - alt.altitude_local == pytest.approx(home_alt_m, abs=1e-3)
        assert alt.altitude_relative == alt.altitude_local and abs(alt.altitude_monotonic - alt.altitude_amsl) < 1.0
        assert math.isnan(alt.altitude_terrain) and math.isnan(alt.bottom_clearance)
    assert by_type["ALTITUDE"][-1].altitude_local == pytest.approx(-lpn[max(lpn)].z, abs=0.05)
    hud = by_type["VFR_HUD"][-1]
    assert hud.groundspeed == pytest.approx(math.hypot(1.0, 0.5), abs=0.15) and hud.heading in (27, 28, 29)
    assert 50 <= hud.throttle <= 70 and abs(hud.climb) < 0.3 and hud.airspeed == 0.0
    assert hud.alt == pytest.approx(by_type["ALTITUDE"][-1].altitude_amsl, abs=0.1)


def test_offboard_loss_failsafe_leaves_offboard_in_time_and_holds(mission_path: Path) -> None:
    remote = free_udp_port()
    cfg = _config(mission_path, remote, speed=math.inf, seed=5, lockstep=LockstepConfig(timeout_s=5.0))
    with SitlServer(cfg) as sitl:
        c = WireClient(remote)
        try:
            lockstep_takeoff_to_offboard(c, [0.5, 0.0, 0.0])
            last_setpoint_s = {"t": 0.0}

            def stream(t_s: float) -> None:
                c.send_velocity_ned(0.5, 0.0, 0.0, time_boot_ms=round(t_s * 1000))
                last_setpoint_s["t"] = t_s

            c.lockstep_advance(c.sim_time_s + 2.0, stream)
            t_last = last_setpoint_s["t"]
            assert c.latest["HEARTBEAT"].system_status == M.MAV_STATE_ACTIVE  # armed, no failsafe
            # The stream stops; the client keeps answering the lockstep boundaries (alive but silent).
            switch_s = None
            failsafe_mode: tuple[int, int] | None = None
            track: list[tuple[float, tuple[float, float, float]]] = []

            def watch(t_s: float) -> None:
                nonlocal switch_s, failsafe_mode
                if switch_s is None and c.px4_mode() != PX4_OFFBOARD:
                    switch_s, failsafe_mode = t_s, c.px4_mode()
                track.append((t_s, c.position_ned()))

            c.lockstep_advance(t_last + 8.0, watch)
            # PX4 reports an active failsafe as MAV_STATE_CRITICAL, until the user takes over.
            failsafe_status = c.latest["HEARTBEAT"].system_status
            assert c.command(M.MAV_CMD_DO_SET_MODE, 1, *HOLD_MODE) == MAV_RESULT_ACCEPTED  # the user: hold
            c.lockstep_advance(c.sim_time_s + 0.2)
            status_after_takeover = c.latest["HEARTBEAT"].system_status
        finally:
            c.close()
        assert sitl.runner.stats.lockstep_timeouts == 0  # the client stayed in lockstep throughout
    assert failsafe_status == M.MAV_STATE_CRITICAL, failsafe_status
    assert status_after_takeover == M.MAV_STATE_ACTIVE, status_after_takeover
    loss_t = 1.0  # COM_OF_LOSS_T default
    assert switch_s is not None, "the vehicle never left OFFBOARD"
    # Mode seen at the first boundary (50 ms) after a 20 Hz HEARTBEAT: the switch is within 0.1 s before.
    assert loss_t - 0.05 <= switch_s - t_last <= loss_t + 0.2, (t_last, switch_s)
    assert failsafe_mode == POSCTL_MODE  # COM_OBL_RC_ACT 0, PX4's default: Position mode, which holds
    hold = [p for t, p in track if switch_s + 1.5 <= t <= switch_s + 6.5]
    assert len(hold) > 90
    drift = max(math.dist(p, hold[0]) for p in hold)
    print(f"offboard loss: left OFFBOARD {switch_s - t_last:.3f} s after the last setpoint "
          f"(COM_OF_LOSS_T {loss_t} s); hold drift over 5 s {drift:.3f} m")
    assert drift < 0.5, drift
    assert any("ffboard" in text or "ailsafe" in text for text in c.status_texts), c.status_texts


def test_lockstep_dead_client_times_out_and_failsafe_fires(mission_path: Path) -> None:
    remote = free_udp_port()
    cfg = _config(mission_path, remote, speed=4.0, seed=5, lockstep=LockstepConfig(timeout_s=0.3))
    with SitlServer(cfg) as sitl:
        c = WireClient(remote)
        try:
            lockstep_takeoff_to_offboard(c, [0.0, 0.0, 0.0])
            # The client dies: no answers, no setpoints. After 0.3 s wall the SITL runs on (4x) and the
            # offboard-loss failsafe switches to Position mode.
            time.sleep(1.5)
            c.wait_for(lambda m: m.get_type() == "HEARTBEAT" and c.px4_mode() == POSCTL_MODE, 10, "failsafe POSCTL")
        finally:
            c.close()
        stats = sitl.runner.stats
    assert stats.lockstep_timeouts >= 1


def _lockstep_trace(mission: Path, seed: int) -> list[tuple[int, float, float, float]]:
    remote = free_udp_port()
    cfg = _config(mission, remote, speed=math.inf, seed=seed, lockstep=LockstepConfig(timeout_s=5.0))
    with SitlServer(cfg):
        c = WireClient(remote)
        try:
            return scripted_lockstep_trace(c)
        finally:
            c.close()


def test_seeded_lockstep_flights_are_repeatable(mission_path: Path) -> None:
    first = _lockstep_trace(mission_path, seed=11)
    second = _lockstep_trace(mission_path, seed=11)
    assert len(first) > 30
    assert first == second  # bit for bit: same telemetry at the same simulated times
    other = _lockstep_trace(mission_path, seed=12)
    assert other != first  # and the seed matters (sensor noise)


def test_command_line_stops_cleanly_on_sigterm_and_closes_the_truth_log(mission_path: Path, tmp_path: Path) -> None:
    remote = free_udp_port()
    log_dir = tmp_path / "truth"
    args = ["--mission", str(mission_path), "--speed", "4", "--log", str(log_dir), "--no-gcs",
            "--offboard-port", "0", "--offboard-remote-port", str(remote)]
    with SitlProcess(args) as proc:
        c = WireClient(remote)
        try:
            c.wait_heartbeat()
            c.wait_for(lambda m: m.get_type() == "ATTITUDE" and m.time_boot_ms > 2000, 10, "2 s of simulated time")
        finally:
            c.close()
        assert proc.proc is not None
        proc.proc.send_signal(signal.SIGTERM)
        assert proc.proc.wait(15) == 0
        proc.stop()
    out = "".join(proc.output)
    assert READY_LINE in out and "stopped at t =" in out, out
    (log_path,) = log_dir.glob("*.csv")
    truth = read_truth_log(log_path)
    assert truth.t_s[-1] >= 1.9 and len(truth.t_s) == pytest.approx(50 * truth.t_s[-1], rel=0.05)
