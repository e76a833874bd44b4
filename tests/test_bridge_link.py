"""The bridge's MAVLink link: connection strings, PX4 modes, TIMESYNC maths, and the link against the
real SITL (`sim.sitl.runner.SitlServer`: JSBSim vehicle + PX4-dialect endpoint) over UDP on 127.0.0.1.

Serial ports cannot be opened on this machine, so serial connection strings are tested for parsing only.
One test uses a minimal MAVLink peer on a real UDP socket instead of the SITL: it drops the first copy
of a command, which the SITL (a loss-free local vehicle) never does, to show the retry.
"""

from __future__ import annotations

import logging
import math
import socket
import struct
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from bridge.command import CommandError
from bridge.config import LinkConfig
from bridge.connection import ConnectionSpec, ConnectionStringError, parse_connection_string
from bridge.link import MavlinkLink
from bridge.link_status import LinkEventKind
from bridge.vehicle_clock import RestartDetector, TimeSync
from sim.mavlink.px4 import (
    PX4_MAIN_AUTO,
    PX4_SUB_AUTO_LOITER,
    px4_custom_mode,
)

M = mavlink2

# -- connection strings -------------------------------------------------------------------------------


@pytest.mark.parametrize(("text", "expected"), [
    ("udpin:0.0.0.0:14540", ConnectionSpec("udpin", "0.0.0.0", 14540)),
    ("udp:127.0.0.1:14540", ConnectionSpec("udpin", "127.0.0.1", 14540)),
    ("udpout:127.0.0.1:14580", ConnectionSpec("udpout", "127.0.0.1", 14580)),
    ("tcp:127.0.0.1:5760", ConnectionSpec("tcp", "127.0.0.1", 5760)),
    ("tcp:localhost:5760", ConnectionSpec("tcp", "localhost", 5760)),
    ("udpin://0.0.0.0:14540", ConnectionSpec("udpin", "0.0.0.0", 14540)),
    ("udp://:14540", ConnectionSpec("udpin", "0.0.0.0", 14540)),
    ("udp://192.168.1.5:14550", ConnectionSpec("udpin", "192.168.1.5", 14550)),
    ("udpout://10.0.0.2:14580", ConnectionSpec("udpout", "10.0.0.2", 14580)),
    ("tcpout://127.0.0.1:5760", ConnectionSpec("tcp", "127.0.0.1", 5760)),
    ("tcp://127.0.0.1:5760", ConnectionSpec("tcp", "127.0.0.1", 5760)),
    # Serial: parsing only (no serial port can be opened here).
    ("/dev/ttyACM0,57600", ConnectionSpec("serial", device="/dev/ttyACM0", baud=57600)),
    ("/dev/ttyACM0:57600", ConnectionSpec("serial", device="/dev/ttyACM0", baud=57600)),
    ("/dev/serial/by-id/usb-PX4_FMU-if00:921600",
     ConnectionSpec("serial", device="/dev/serial/by-id/usb-PX4_FMU-if00", baud=921600)),
    ("serial:///dev/ttyACM0:57600", ConnectionSpec("serial", device="/dev/ttyACM0", baud=57600)),
    ("serial://COM3:115200", ConnectionSpec("serial", device="COM3", baud=115200)),
    ("COM3,57600", ConnectionSpec("serial", device="COM3", baud=57600)),
    ("  udpin:0.0.0.0:14540  ", ConnectionSpec("udpin", "0.0.0.0", 14540)),
])
def test_connection_strings_parse(text: str, expected: ConnectionSpec) -> None:
    assert parse_connection_string(text) == expected


def test_connection_spec_gives_pymavlink_device_strings() -> None:
    assert parse_connection_string("udp://:14540").pymavlink_device == "udpin:0.0.0.0:14540"
    assert parse_connection_string("tcpout://127.0.0.1:5760").pymavlink_device == "tcp:127.0.0.1:5760"
    assert parse_connection_string("serial:///dev/ttyACM0:57600").pymavlink_device == "/dev/ttyACM0"


@pytest.mark.parametrize(("text", "why"), [
    ("", "empty"),
    ("udpin:0.0.0.0", "HOST:PORT"),
    ("udpin:0.0.0.0:port", "not a number"),
    ("udpin:0.0.0.0:70000", "outside 1..65535"),
    ("udpin:0.0.0.0:0", "outside 1..65535"),
    ("udpout://:14580", "host is missing"),
    ("tcpout://:5760", "host is missing"),
    ("udpin:[::1]:14540", "not a host name"),
    ("bluetooth://aa:bb", "unknown scheme"),
    ("tcpin://0.0.0.0:5760", "TCP client"),
    ("/dev/ttyACM0", "baud rate"),
    ("/dev/ttyACM0:fast", "baud rate"),
    ("serial:///dev/ttyACM0:0", "baud rate"),
    ("14540", "no scheme"),
])
def test_bad_connection_strings_say_why(text: str, why: str) -> None:
    with pytest.raises(ConnectionStringError, match=why) as info:
        parse_connection_string(text)
    assert "udpin://0.0.0.0:14540" in str(info.value)  # the accepted forms are listed


# -- TIMESYNC and restart maths -----------------------------------------------------------------------


def test_timesync_offset_from_round_trips() -> None:
    sync = TimeSync(LinkConfig())
    # Vehicle clock = local - 100 s; each round trip 2 ms, the vehicle stamps in the middle.
    for k in range(20):
        t0 = 200.0 + k
        assert sync.add_round_trip(t0, t0 + 0.001 - 100.0, t0 + 0.002)
    assert sync.offset_s == pytest.approx(-100.0, abs=1e-9)
    assert sync.vehicle_time_s(250.0) == pytest.approx(150.0, abs=1e-9)
    # A long round trip is not used.
    assert not sync.add_round_trip(300.0, 200.5, 300.05)
    assert sync.rejected_rtt == 1


def test_timesync_resets_after_a_run_of_deviating_samples() -> None:
    cfg = LinkConfig()
    sync = TimeSync(cfg)
    sync.add_round_trip(10.0, 5.001, 10.002)
    for k in range(cfg.timesync_max_consecutive_deviations):
        assert not sync.add_round_trip(11.0 + k, 100.0 + k, 11.002 + k)  # vehicle clock jumped by ~95 s
    assert sync.offset_s == pytest.approx(-5.0, abs=1e-3)
    assert sync.add_round_trip(20.0, 109.001, 20.002)  # one more: the filter restarts on the new clock
    assert sync.offset_s == pytest.approx(89.0, abs=1e-6)
    assert sync.resets == 1


def test_timesync_warns_once_on_a_drifting_clock(caplog: pytest.LogCaptureFixture) -> None:
    """A vehicle clock at 5x real time (SITL --speed 5) resets the estimate again and again: one warning."""
    cfg = LinkConfig()
    sync = TimeSync(cfg)
    with caplog.at_level(logging.DEBUG, logger="bridge.vehicle_clock"):
        for k in range(200):
            t0 = 10.0 + 0.1 * k
            sync.add_round_trip(t0, 5.0 * (t0 + 0.001), t0 + 0.002)
    assert sync.resets >= 3
    records = [r for r in caplog.records if "resetting the estimate" in r.getMessage()]
    assert [r.levelno for r in records] == [logging.WARNING] + [logging.DEBUG] * (sync.resets - 1)
    assert "faster than real time" in records[0].getMessage()


def test_restart_detector_compares_each_message_type_with_itself() -> None:
    det = RestartDetector(0.05)
    assert not det.observe(1, 10.00)
    assert not det.observe(2, 9.99)  # another type a little older: not a restart
    assert not det.observe(1, 9.98)  # small step back of one type (within tolerance)
    assert det.observe(1, 0.2)


# -- the link against the real SITL -------------------------------------------------------------------


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# Rates different from the SITL's defaults (HIGHRES_IMU 50, ATTITUDE_QUATERNION 50, LOCAL_POSITION_NED 30),
# so that the observed rates prove that SET_MESSAGE_INTERVAL worked.
TEST_RATES_HZ = {M.MAVLINK_MSG_ID_HEARTBEAT: 1.0, M.MAVLINK_MSG_ID_HIGHRES_IMU: 20.0,
                 M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 25.0, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 10.0,
                 M.MAVLINK_MSG_ID_GPS_RAW_INT: 5.0, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 5.0,
                 M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 2.0}
TEST_LINK_CONFIG = LinkConfig(link_lost_timeout_s=1.0, timesync_period_s=0.2, message_rates_hz=TEST_RATES_HZ)


def start_sitl(bridge_port: int):
    from sim.sitl.runner import SitlConfig, SitlServer  # loads JSBSim: only the tests, never the bridge, do this

    config = SitlConfig(mission="ts1", speed=1.0, offboard_local_port=0, offboard_remote_port=bridge_port,
                        gcs_local_port=None)
    return SitlServer(config).start()


def poll_until(link: MavlinkLink, done: Callable[[], bool], timeout_s: float,
               on_message: Callable[[mavlink2.MAVLink_message], None] | None = None) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for msg in link.poll(0.05):
            if on_message is not None:
                on_message(msg)
        if done():
            return True
    return done()


def observed_rates_hz(link: MavlinkLink, duration_s: float) -> dict[int, float]:
    """Rates of the vehicle's stamped messages, from their own vehicle timestamps."""
    stamps: dict[int, list[float]] = {}

    def note(msg: mavlink2.MAVLink_message) -> None:
        if msg.get_msgId() in (M.MAVLINK_MSG_ID_HIGHRES_IMU, M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
                               M.MAVLINK_MSG_ID_LOCAL_POSITION_NED):
            t = msg.time_usec * 1e-6 if msg.get_msgId() == M.MAVLINK_MSG_ID_HIGHRES_IMU else msg.time_boot_ms * 1e-3
            stamps.setdefault(msg.get_msgId(), []).append(t)

    poll_until(link, lambda: False, duration_s, note)
    return {k: (len(v) - 1) / (v[-1] - v[0]) for k, v in stamps.items() if len(v) > 2}


def wait_rates_accepted(link: MavlinkLink, timeout_s: float = 3.0) -> None:
    assert poll_until(link, lambda: len(link.rate_requests) == len(TEST_RATES_HZ)
                      and all(c.done for c in link.rate_requests.values()), timeout_s)
    results = {msg_id: c.result_name for msg_id, c in link.rate_requests.items()}
    assert all(c.accepted for c in link.rate_requests.values()), results


@pytest.fixture(scope="module")
def sitl_link() -> Iterator[tuple[object, MavlinkLink, list[tuple[int, bytes]]]]:
    port = free_udp_port()
    server = start_sitl(port)
    packets: list[tuple[int, bytes]] = []
    link = MavlinkLink(f"udpin://127.0.0.1:{port}", TEST_LINK_CONFIG, tlog=lambda t, b: packets.append((t, b)))
    try:
        yield server, link, packets
    finally:
        link.close()
        server.stop()


def test_discovers_the_sitl_sets_rates_and_syncs_time(sitl_link) -> None:
    _server, link, _ = sitl_link
    info = link.wait_for_autopilot(10.0)
    assert (info.system_id, info.component_id) == (1, 1)
    assert info.autopilot == M.MAV_AUTOPILOT_PX4 and info.mav_type == M.MAV_TYPE_QUADROTOR
    events = link.pop_events()
    assert [e.kind for e in events] == [LinkEventKind.AUTOPILOT_DISCOVERED]
    wait_rates_accepted(link)
    rates = observed_rates_hz(link, 2.0)
    for msg_id, name in ((M.MAVLINK_MSG_ID_HIGHRES_IMU, "HIGHRES_IMU"),
                         (M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, "ATTITUDE_QUATERNION"),
                         (M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, "LOCAL_POSITION_NED")):
        assert rates.get(msg_id) == pytest.approx(TEST_RATES_HZ[msg_id], rel=0.1), (name, rates)
    # TIMESYNC: short round trips; the vehicle's clock now matches its newest message stamps (real time).
    assert link.timesync.synced and link.timesync.samples >= 3
    assert link.timesync.last_rtt_s is not None and link.timesync.last_rtt_s < TEST_LINK_CONFIG.timesync_max_rtt_s
    lag_s = link.vehicle_time_now_s() - link.status.latest_vehicle_time_s
    # Within 0.1 s either way: a real-time SITL that stalled on a loaded machine catches up in a burst, so
    # its clock runs ahead of the wall clock for a moment (-35 ms seen); a wrong sync is off by seconds.
    assert -0.1 < lag_s < 0.1, (lag_s, link.timesync.last_rtt_s)
    assert link.connected and not link.link_lost
    assert link.time_since_heartbeat_s() < 1.5
    # The SITL saw our heartbeat as a client (it learnt our address from it and sends to us).
    assert link.status.mode_name.startswith("AUTO.")


def test_commands_are_acked_and_take_effect(sitl_link, tmp_path: Path) -> None:
    server, link, packets = sitl_link
    link.wait_for_autopilot(10.0)
    assert poll_until(link, lambda: link.status.home is not None and link.status.landed_state is not None, 5.0)
    arm = link.arm()
    assert arm.accepted, arm
    assert poll_until(link, lambda: link.status.armed, 2.5)
    takeoff = link.takeoff(3.0)
    assert takeoff.accepted, takeoff
    assert poll_until(link, lambda: link.status.mode_name == "AUTO.TAKEOFF", 2.5), link.status.mode_name
    # Offboard: stream velocity setpoints, then switch (PX4 needs a fresh setpoint first).
    deadline = time.monotonic() + 0.3
    while time.monotonic() < deadline:
        link.send_velocity_setpoint_ned(0.0, 0.0, -0.5, yaw_rad=0.0)
        link.poll(0.05)
    link.send_velocity_setpoint_ned(0.0, 0.0, -0.5, yaw_rad=0.0)
    offboard = link.start_offboard()
    assert offboard.accepted, offboard
    assert poll_until(link, lambda: link.status.mode_name == "OFFBOARD", 2.5), link.status.mode_name
    assert server.runner.endpoint.counters()["rx_rejected_setpoints"] == 0
    hold = link.hold()
    assert hold.accepted, hold
    assert poll_until(link, lambda: link.status.mode_name == "AUTO.LOITER", 2.5), link.status.mode_name
    land = link.land()
    assert land.accepted, land
    assert poll_until(link, lambda: link.status.mode_name == "AUTO.LAND", 2.5), link.status.mode_name
    # Every packet both ways went to the tlog hook: written as a .tlog, pymavlink reads it back.
    path = tmp_path / "flight.tlog"
    with path.open("wb") as f:
        for stamp_us, frame in packets:
            f.write(struct.pack(">Q", stamp_us) + frame)
    seen: dict[tuple[str, int], int] = {}
    log = mavutil.mavlink_connection(str(path), dialect="common")
    while (msg := log.recv_match()) is not None:
        key = (msg.get_type(), msg.get_srcComponent())
        seen[key] = seen.get(key, 0) + 1
    log.close()
    assert seen.get(("HEARTBEAT", M.MAV_COMP_ID_ONBOARD_COMPUTER), 0) >= 1  # ours
    assert seen.get(("HEARTBEAT", 1), 0) >= 1  # the vehicle's
    assert seen.get(("COMMAND_LONG", M.MAV_COMP_ID_ONBOARD_COMPUTER), 0) >= 5
    assert seen.get(("COMMAND_ACK", 1), 0) >= 5
    assert seen.get(("SET_POSITION_TARGET_LOCAL_NED", M.MAV_COMP_ID_ONBOARD_COMPUTER), 0) >= 2


def test_link_loss_is_detected_and_a_restarted_vehicle_is_recovered() -> None:
    port = free_udp_port()
    server = start_sitl(port)
    link = MavlinkLink(f"udpin:127.0.0.1:{port}", TEST_LINK_CONFIG)
    try:
        link.wait_for_autopilot(10.0)
        wait_rates_accepted(link)
        assert poll_until(link, lambda: link.timesync.synced, 2.0)
        poll_until(link, lambda: False, 0.5)
        link.pop_events()
        server.stop()
        stopped = time.monotonic()
        assert poll_until(link, lambda: link.link_lost, 3.0)
        lost_after = time.monotonic() - stopped
        # Lost within the timeout after the last heartbeat (up to one heartbeat period before the stop).
        assert TEST_LINK_CONFIG.link_lost_timeout_s - 1.0 <= lost_after <= TEST_LINK_CONFIG.link_lost_timeout_s + 0.3
        assert [e.kind for e in link.pop_events()] == [LinkEventKind.LINK_LOST]
        assert not link.connected
        server = start_sitl(port)  # the vehicle comes back with its clock at zero
        assert poll_until(link, lambda: link.connected, 5.0)
        assert poll_until(link, lambda: link.counters.restarts == 1, 2.0)
        kinds = [e.kind for e in link.pop_events()]
        assert kinds == [LinkEventKind.LINK_REGAINED, LinkEventKind.VEHICLE_RESTARTED], kinds
        wait_rates_accepted(link)  # re-requested from the new vehicle
        rates = observed_rates_hz(link, 1.5)
        assert rates.get(M.MAVLINK_MSG_ID_HIGHRES_IMU) == pytest.approx(20.0, rel=0.1), rates
        assert link.timesync.synced  # reset at the restart, then learnt again
        assert link.status.latest_vehicle_time_s < 5.0
    finally:
        link.close()
        server.stop()


# -- retries, against a minimal MAVLink peer on a real UDP socket -------------------------------------


def test_unacknowledged_command_is_resent_with_a_confirmation_count() -> None:
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle.bind(("127.0.0.1", 0))
    vehicle.settimeout(0.05)
    enc = mavlink2.MAVLink(None, 1, 1)
    parser = mavlink2.MAVLink(None, 0, 0)
    cfg = LinkConfig(command_timeout_s=0.1, command_retries=3)
    link = MavlinkLink(f"udpout:127.0.0.1:{vehicle.getsockname()[1]}", cfg)
    try:
        hold = px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER)
        heartbeat = enc.heartbeat_encode(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, 0, hold, 3)
        link.poll(0.0)  # our heartbeat tells the peer where we are
        data, bridge_addr = vehicle.recvfrom(1024)
        vehicle.sendto(heartbeat.pack(enc), bridge_addr)
        link.wait_for_autopilot(2.0)
        pending = link.arm(wait_ack=False)
        confirmations = []
        deadline = time.monotonic() + 2.0
        while not pending.done and time.monotonic() < deadline:
            link.poll(0.01)
            try:
                data, _ = vehicle.recvfrom(4096)
            except TimeoutError:
                continue
            for msg in parser.parse_buffer(data) or []:
                if msg.get_type() == "COMMAND_LONG" and msg.command == M.MAV_CMD_COMPONENT_ARM_DISARM:
                    confirmations.append(msg.confirmation)
                    if len(confirmations) == 2:  # the first copy is "lost"; answer the second
                        vehicle.sendto(enc.command_ack_encode(msg.command, M.MAV_RESULT_ACCEPTED, 0, 0, 1, 191)
                                       .pack(enc), bridge_addr)
        assert pending.accepted, pending
        assert pending.attempts == 2 and confirmations == [0, 1]
        # A command nobody answers times out after the retries.
        silent = link.takeoff(wait_ack=True)
        assert silent.timed_out and silent.result is None and silent.attempts == cfg.command_retries + 1
    finally:
        link.close()
        vehicle.close()


def test_commands_and_setpoints_refuse_bad_input() -> None:
    link = MavlinkLink(f"udpin:127.0.0.1:{free_udp_port()}", LinkConfig())
    try:
        with pytest.raises(CommandError, match="no autopilot discovered"):
            link.arm()
        with pytest.raises(CommandError, match="exactly one of yaw_rad and yaw_rate_radps"):
            link.send_velocity_setpoint_ned(1.0, 0.0, 0.0)
        with pytest.raises(CommandError, match="must be finite"):
            link.send_velocity_setpoint_ned(math.nan, 0.0, 0.0, yaw_rad=0.0)
        with pytest.raises(CommandError, match="must be finite"):
            link.send_position_setpoint_ned(0.0, 0.0, -2.0, yaw_rate_radps=math.inf)
    finally:
        link.close()


def test_bridge_modules_import_neither_torch_nor_jsbsim() -> None:
    code = ("import sys, bridge.link, bridge.ekf, bridge.depth_source, bridge.config; "
            "bad = [m for m in ('torch', 'jsbsim') if m in sys.modules]; "
            "print(bad); sys.exit(1 if bad else 0)")
    root = Path(__file__).resolve().parent.parent
    result = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr
