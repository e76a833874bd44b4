"""MAVLink 2 signing on the REAL SITL (`--signing-key`): JSBSim, the Autopilot and its endpoint on UDP
sockets on 127.0.0.1, against stock pymavlink clients (`mavutil`'s own `setup_signing`).

What is proved: a signed client flies; at least 1,000 unsigned and wrongly signed arm commands are
rejected before any handler sees them (the vehicle stays disarmed, no COMMAND_ACK goes out) and each is
counted; a replayed signed packet is rejected; and the SITL's signing timestamps survive a restart, so a
packet captured before it cannot be replayed after it (pymavlink alone accepts a replay to a restarted
receiver when the capture is under a minute old).
"""

from __future__ import annotations

import logging
import math
import socket
import time
from pathlib import Path

import pytest
from sitl_fixtures import WireClient, free_udp_port, mavlink2, write_empty_mission

from sim.mavlink.signing import create_key_file, load_key
from sim.sitl.runner import SitlConfig, SitlServer

M = mavlink2
ARM = M.MAV_CMD_COMPONENT_ARM_DISARM
SIGNED_SPEED = 2.0
CLIENT_LINK_ID = 7


def _config(tmp_path: Path, remote: int, key: Path, state_dir: Path | None = None) -> SitlConfig:
    return SitlConfig(mission=str(write_empty_mission(tmp_path)), speed=SIGNED_SPEED, seed=3,
                      offboard_local_port=0, offboard_remote_port=remote, gcs_local_port=None,
                      signing_key=key, signing_state_dir=state_dir)


def _signed_client(remote: int, key: bytes) -> WireClient:
    """A pymavlink client that signs and accepts signed packets only (no allow-unsigned callback)."""
    c = WireClient(remote)
    c.conn.setup_signing(key, sign_outgoing=True, link_id=CLIENT_LINK_ID)
    return c


def _wait_armable(c: WireClient) -> None:
    c.wait_for(lambda m: m.get_type() == "SYS_STATUS"
               and m.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK, 30, "armable")


def _send_signed(c: WireClient, msg: mavlink2.MAVLink_message, address: tuple[str, int]) -> bytes:
    """Pack `msg` with the client's signing state, send it, and return the bytes (a capture)."""
    buf = bytes(msg.pack(c.mav))
    c.mav.seq = (c.mav.seq + 1) % 256
    c.conn.port.sendto(buf, address)
    return buf


def _arm_msg(arm: bool) -> mavlink2.MAVLink_command_long_message:
    return M.MAVLink_command_long_message(1, 1, ARM, 0, 1.0 if arm else 0.0, 0, 0, 0, 0, 0, 0)


def _ack(c: WireClient, command: int, timeout_s: float = 5.0) -> int:
    return int(c.wait_for(lambda m: m.get_type() == "COMMAND_ACK" and m.command == command, timeout_s,
                          f"COMMAND_ACK of {command}").result)


def _no_ack_for(c: WireClient, command: int, wall_s: float) -> None:
    end = time.monotonic() + wall_s
    while time.monotonic() < end:
        m = c.poll(0.05)
        assert not (m is not None and m.get_type() == "COMMAND_ACK" and m.command == command), \
            f"a COMMAND_ACK for {command} went out: a rejected packet reached the handler"


def _wait_counter(sitl: SitlServer, name: str, value: int, timeout_s: float = 10.0) -> dict[str, int]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        counters = sitl.runner.endpoint.counters()
        if counters[name] >= value:
            return counters
        time.sleep(0.01)
    raise AssertionError(f"counter {name} stayed at {sitl.runner.endpoint.counters()[name]} < {value}")


def _wait_rejected(sitl: SitlServer, count: int, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        got = sitl.runner.endpoint.counters()
        if got["rx_unsigned_rejected"] + got["rx_bad_signature"] >= count:
            return
        time.sleep(0.005)
    raise AssertionError(f"only {got['rx_unsigned_rejected'] + got['rx_bad_signature']} of {count} counted")


@pytest.fixture()
def key_file(tmp_path: Path) -> Path:
    return create_key_file(tmp_path / "vehicle.key")


def test_signed_client_arms_and_takes_off_and_sees_only_signed_packets(tmp_path: Path, key_file: Path) -> None:
    remote = free_udp_port()
    with SitlServer(_config(tmp_path, remote, key_file)) as sitl:
        c = _signed_client(remote, load_key(key_file))
        try:
            hb = c.wait_heartbeat(20)
            assert hb._signed, "the SITL's HEARTBEAT is not signed"
            _wait_armable(c)
            assert c.command(ARM, 1) == M.MAV_RESULT_ACCEPTED
            assert c.command(M.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 7)) == M.MAV_RESULT_ACCEPTED
            c.wait_for(lambda m: m.get_type() == "LOCAL_POSITION_NED" and m.z < -2.0, 30, "take-off")
            c.wait_heartbeat()
            assert c.armed() and sitl.runner.autopilot.armed
            # The client's parser has no allow-unsigned callback, so all it got was signed: also the
            # high-rate streams the endpoint packs with its struct fast path when it does not sign.
            for name in ("LOCAL_POSITION_NED", "ATTITUDE", "HIGHRES_IMU", "HEARTBEAT"):
                assert c.latest[name]._signed, name
            assert c.mav.signing.goodsig_count > 100 and c.mav.signing.badsig_count == 0
            counters = sitl.runner.endpoint.counters()
        finally:
            c.close()
    # ... and the SITL accepted the client's signed packets and rejected none.
    assert counters["rx_messages"] >= 2  # arm and take-off
    assert counters["rx_unsigned_rejected"] == counters["rx_bad_signature"] == counters["rx_replay_rejected"] == 0


def test_unsigned_and_wrongly_signed_arm_commands_are_never_acted_on(tmp_path: Path, key_file: Path,
                                                                     caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.WARNING, logger="sim.mavlink.instance")
    remote = free_udp_port()
    n_unsigned_v2, n_unsigned_v1, n_wrong_key = 400, 200, 600  # 1,200 in all
    with SitlServer(_config(tmp_path, remote, key_file)) as sitl:
        c = _signed_client(remote, load_key(key_file))
        stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            address = ("127.0.0.1", sitl.offboard_port)
            c.wait_heartbeat(20)
            _wait_armable(c)
            _send_signed(c, M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3),
                         address)  # the genuine client speaks first: the SITL answers it, not the attackers
            unsigned2 = M.MAVLink(None, 245, 190)
            unsigned1 = M.MAVLink(None, 245, 190)  # packed as MAVLink 1 below: v1 cannot be signed
            wrong = M.MAVLink(None, 245, 190)
            wrong.signing.secret_key = bytes(range(32))
            wrong.signing.sign_outgoing = True
            wrong.signing.link_id = 0
            wrong.signing.timestamp = c.mav.signing.timestamp + 1000
            senders = [(unsigned2, False, n_unsigned_v2), (unsigned1, True, n_unsigned_v1), (wrong, False, n_wrong_key)]
            sent = 0
            t_start = time.monotonic()
            for mav, v1, count in senders:
                for i in range(count):
                    buf = _arm_msg(True).pack(mav, force_mavlink1=v1)
                    mav.seq = (mav.seq + 1) % 256
                    # Half from the genuine client's own address (spoofed source), half from a stranger.
                    (c.conn.port if i % 2 else stranger).sendto(buf, address)
                    sent += 1
                    if sent % 100 == 0:  # let the SITL drain its socket, so that none is lost unread
                        _wait_rejected(sitl, sent)
            _no_ack_for(c, ARM, 1.5)
            elapsed_s = time.monotonic() - t_start
            c.wait_heartbeat()
            assert not c.armed() and not sitl.runner.autopilot.armed
            counters = sitl.runner.endpoint.counters()
            # Control: the genuine signed client can still arm, so the vehicle *was* armable all along.
            assert c.command(ARM, 1) == M.MAV_RESULT_ACCEPTED
            assert c.command(ARM, 0) == M.MAV_RESULT_ACCEPTED
        finally:
            stranger.close()
            c.close()
    assert counters["rx_unsigned_rejected"] == n_unsigned_v2 + n_unsigned_v1, counters
    assert counters["rx_bad_signature"] == n_wrong_key, counters
    assert counters["rx_replay_rejected"] == 0 and counters["rx_bad_data"] == 0, counters
    assert counters["rx_rejected_commands"] == 0  # no handler ever saw them
    lines = [r for r in caplog.records if "signing rejected" in r.getMessage()]
    assert 1 <= len(lines) <= math.ceil(elapsed_s) + 1, (len(lines), elapsed_s)


def _arm_and_disarm_signed(c: WireClient, address: tuple[str, int]) -> bytes:
    """Arm and disarm with signed commands, both ACCEPTED; the arm frame as sent (for replaying it)."""
    capture = _send_signed(c, _arm_msg(True), address)
    assert _ack(c, ARM) == M.MAV_RESULT_ACCEPTED
    _send_signed(c, _arm_msg(False), address)
    assert _ack(c, ARM) == M.MAV_RESULT_ACCEPTED
    return capture


def test_replayed_signed_arm_is_rejected(tmp_path: Path, key_file: Path) -> None:
    remote = free_udp_port()
    with SitlServer(_config(tmp_path, remote, key_file)) as sitl:
        c = _signed_client(remote, load_key(key_file))
        try:
            address = ("127.0.0.1", sitl.offboard_port)
            c.wait_heartbeat(20)
            _wait_armable(c)
            capture = _arm_and_disarm_signed(c, address)
            c.wait_for(lambda m: m.get_type() == "HEARTBEAT" and not m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED,
                       5, "disarmed")
            for _ in range(3):
                c.conn.port.sendto(capture, address)
            _wait_counter(sitl, "rx_replay_rejected", 3)
            _no_ack_for(c, ARM, 1.0)
            assert not sitl.runner.autopilot.armed
        finally:
            c.close()


def test_signing_timestamps_survive_a_sitl_restart(tmp_path: Path, key_file: Path) -> None:
    remote = free_udp_port()
    state_dir = tmp_path / "state"
    state_dir.mkdir()
    c = _signed_client(remote, load_key(key_file))
    try:
        with SitlServer(_config(tmp_path, remote, key_file, state_dir)) as sitl:
            address = ("127.0.0.1", sitl.offboard_port)
            c.wait_heartbeat(20)
            _wait_armable(c)
            capture = _arm_and_disarm_signed(c, address)
        state_file = state_dir / f"{key_file.name}.offboard.timestamp.json"
        assert state_file.is_file()
        # The same key and state folder: a new process would read the same files.
        with SitlServer(_config(tmp_path, remote, key_file, state_dir)) as sitl:
            address = ("127.0.0.1", sitl.offboard_port)
            c.latest.clear()
            c.wait_heartbeat(20)
            _wait_armable(c)
            c.conn.port.sendto(capture, address)  # a pre-restart capture, seconds old
            _wait_counter(sitl, "rx_replay_rejected", 1)
            _no_ack_for(c, ARM, 1.0)
            assert not sitl.runner.autopilot.armed
            _send_signed(c, _arm_msg(True), address)  # the client's later packets are still accepted
            assert _ack(c, ARM) == M.MAV_RESULT_ACCEPTED
            assert sitl.runner.endpoint.counters()["rx_replay_rejected"] == 1
    finally:
        c.close()


def test_bad_signing_key_is_a_clear_error(tmp_path: Path) -> None:
    from sim.errors import UserInputError

    remote = free_udp_port()
    bad = tmp_path / "short.key"
    bad.write_text("abcd\n")
    bad.chmod(0o600)
    with pytest.raises(UserInputError, match=r"short\.key.*2 bytes"):
        SitlServer(_config(tmp_path, remote, bad))
    with pytest.raises(UserInputError, match="no such key file"):
        SitlServer(_config(tmp_path, remote, tmp_path / "missing.key"))


def test_fly_with_signing_key_flies_end_to_end_signed_both_ways(tmp_path: Path, key_file: Path) -> None:
    """`snakefly fly --signing-key K` as a user runs it: the SITL child and the bridge both sign."""
    import json
    import subprocess
    import sys

    from bundles import write_constant_bundle, write_open_mission

    from bridge.mission_log import read_tlog

    root = Path(__file__).resolve().parent.parent
    bundle = write_constant_bundle(tmp_path / "forward.snakefly", (0.75, 0.0))
    log_dir = tmp_path / "fly"
    proc = subprocess.run([sys.executable, "-m", "lab.cli", "fly", "--json", "--mission",
                           str(write_open_mission(tmp_path)), "--policy", str(bundle), "--log-dir", str(log_dir),
                           "--signing-key", str(key_file)], capture_output=True, text=True, cwd=root, timeout=240)
    lines = [ln for ln in proc.stdout.splitlines() if ln.strip()]
    assert len(lines) == 1, (proc.stdout, proc.stderr[-3000:])
    summary = json.loads(lines[0])
    assert proc.returncode == 0 and summary["success"] is True, (summary.get("bridge"), proc.stderr[-3000:])
    assert summary["bridge"]["landed"] and summary["bridge"]["disarmed"]
    # Every MAVLink 2 frame in the tlog, both ways, carries a signature (incompat flag 1, 13 bytes more).
    frames = [rec.frame for rec in read_tlog(Path(summary["tlog"]))]
    sent_by_bridge = [f for f in frames if f[0] == 0xFD and f[6] == M.MAV_COMP_ID_ONBOARD_COMPUTER]
    from_vehicle = [f for f in frames if f[0] == 0xFD and f[6] == 1]
    assert len(sent_by_bridge) > 100 and len(from_vehicle) > 1000
    assert all(f[2] & 0x01 and len(f) == 12 + f[1] + 13 for f in sent_by_bridge + from_vehicle)
    assert all(f[0] == 0xFD for f in frames), "a MAVLink 1 (unsignable) frame went through"
    # Both sides kept their own timestamp file beside the key, and the SITL rejected nothing.
    assert (tmp_path / "vehicle.key.offboard.timestamp.json").is_file()
    assert (tmp_path / "vehicle.key.bridge.timestamp.json").is_file()
    sitl_output = (log_dir / "sitl_output.txt").read_text()
    assert "MAVLink signing with" in sitl_output
    for counter in ("rx_unsigned_rejected", "rx_bad_signature", "rx_replay_rejected"):
        assert counter not in sitl_output, sitl_output[-2000:]
