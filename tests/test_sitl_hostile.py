"""Hostile input never crashes the SITL's MAVLink endpoint nor moves the vehicle.

First the parser on its own (a real bound UDP link, datagrams fed to it), then a flying SITL hit over
the wire with garbage, bad-CRC frames, unknown message ids, commands for other systems and NaN or
out-of-range setpoints: each is counted, and the vehicle keeps flying where it was.
"""

from __future__ import annotations

import math
import random
import socket
import struct
import time
from pathlib import Path

from sitl_fixtures import OFFBOARD_MODE, WireClient, free_udp_port, mavlink2, write_empty_mission

from sim.mavlink.identity import VehicleIdentity
from sim.mavlink.instance import InstanceConfig, MavlinkInstance
from sim.mavlink.px4 import VELOCITY_YAW_TYPE_MASK
from sim.sitl.runner import SitlConfig, SitlServer

M = mavlink2


def _client() -> M.MAVLink:
    return M.MAVLink(None, 255, 190)


def _heartbeat_frame() -> bytes:
    enc = _client()
    return bytes(enc.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(enc))


def _unknown_id_frame(msg_id: int = 0xABCDE) -> bytes:
    """A well-formed MAVLink 2 frame of a message id no dialect defines (the CRC cannot be checked)."""
    payload = b"\x01\x02\x03\x04"
    header = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, 7, 255, 190, msg_id & 0xFFFF, msg_id >> 16)
    return header + payload + b"\x00\x00"


def _link() -> MavlinkInstance:
    return MavlinkInstance(InstanceConfig("test", 0, 9), VehicleIdentity())


def test_garbage_bad_crc_and_unknown_ids_are_counted_not_raised() -> None:
    link = _link()
    try:
        good = _heartbeat_frame()
        assert [m.get_type() for m in link.parse_datagram(good)] == ["HEARTBEAT"]

        assert link.parse_datagram(b"") == []
        assert link.parse_datagram(b"hello, this is not mavlink" * 10) == []
        assert link.counters.rx_bad_data >= 1

        bad_crc = bytearray(good)
        bad_crc[-1] ^= 0xFF
        assert link.parse_datagram(bytes(bad_crc)) == []
        assert link.counters.rx_bad_crc == 1

        assert link.parse_datagram(_unknown_id_frame()) == []
        assert link.counters.rx_unknown == 1

        # A frame cut short: counted, and it must not swallow the next datagram.
        assert link.parse_datagram(good[:7]) == []
        assert link.counters.rx_truncated == 1
        assert [m.get_type() for m in link.parse_datagram(good)] == ["HEARTBEAT"]

        # Garbage, a bad frame and a good one in one datagram: the good one still comes out.
        mixed = b"\x00\x11junk" + bytes(bad_crc) + good
        assert [m.get_type() for m in link.parse_datagram(mixed)] == ["HEARTBEAT"]
        assert link.counters.rx_bad_crc == 2
        assert link.counters.rx_messages == 3
    finally:
        link.close()


def test_random_bytes_never_raise() -> None:
    link = _link()
    try:
        rng = random.Random(1234)
        good = _heartbeat_frame()
        for _ in range(3000):
            n = rng.randrange(0, 300)
            data = bytes(rng.randrange(256) for _ in range(n))
            if rng.random() < 0.3:  # start with a real MAVLink 2 marker so the parser goes deeper
                data = b"\xfd" + data
            if rng.random() < 0.2:  # a real frame with flipped bytes
                frame = bytearray(good)
                frame[rng.randrange(len(frame))] ^= 1 << rng.randrange(8)
                data = bytes(frame)
            for msg in link.parse_datagram(data):
                assert msg.get_msgId() >= 0
        c = link.counters
        assert c.rx_errors == 0  # robust parsing: nothing escaped as an exception
        assert c.rx_bad_data + c.rx_bad_crc + c.rx_truncated + c.rx_unknown > 1000
    finally:
        link.close()


# --------------------------------------------------------------------------------------------------
# A flying vehicle under attack
# --------------------------------------------------------------------------------------------------

HOSTILE_SPEED = 2.0


def _hostile_frames(enc: M.MAVLink, rng: random.Random) -> dict[str, list[bytes]]:
    """Every kind of hostile input, as raw datagrams (bytes), by what they test."""
    nan = math.nan
    force_disarm = enc.command_long_encode(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0)
    bad_crc = bytearray(force_disarm.pack(enc))
    bad_crc[-2] ^= 0x5A
    mask = VELOCITY_YAW_TYPE_MASK
    frames: dict[str, list[bytes]] = {
        "garbage": [rng.randbytes(n) for n in (1, 7, 64, 280, 1500)] + [b"\xfd" * 300, b"\xfe\x09" + b"\x00" * 5],
        "bad_crc": [bytes(bad_crc)],
        "unknown": [_unknown_id_frame(0x0F0F0), _unknown_id_frame(60000)],
        "other_system": [
            # Force-disarm and a 5 m/s setpoint for system 2, a land for component 100 of system 1.
            enc.command_long_encode(2, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0).pack(enc),
            enc.set_position_target_local_ned_encode(0, 2, 1, 1, mask, 0, 0, 0, 5.0, 0, 0, 0, 0, 0, 0, 0).pack(enc),
            enc.command_long_encode(1, 100, M.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0).pack(enc),
        ],
        "bad_setpoints": [
            enc.set_position_target_local_ned_encode(0, 1, 1, 1, mask, 0, 0, 0, nan, 0, 0, 0, 0, 0, 0, 0).pack(enc),
            enc.set_position_target_local_ned_encode(0, 1, 1, 1, mask, 0, 0, 0, 1e6, 0, 0, 0, 0, 0, 0, 0).pack(enc),
            enc.set_position_target_local_ned_encode(0, 1, 1, 1, 0x0DF8, 1e9, 0, -3, 0, 0, 0, 0, 0, 0, 0, 0)
            .pack(enc),
            enc.set_position_target_local_ned_encode(0, 1, 1, 1, mask, 0, 0, 0, 0, 0, 0, 0, 0, 0, math.inf, 0)
            .pack(enc),
            enc.set_position_target_local_ned_encode(0, 1, 1, 99, mask, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0).pack(enc),
            enc.set_attitude_target_encode(0, 1, 1, 0, [nan, 0, 0, 0], 0, 0, 0, 0.5).pack(enc),
            enc.set_attitude_target_encode(0, 1, 1, 0, [1, 0, 0, 0], 0, 0, 0, 7.0).pack(enc),
        ],
    }
    return frames


def _hostile_commands(c: WireClient) -> None:
    """Commands with bad arguments: each is answered (DENIED / UNSUPPORTED), none changes anything.

    A valid setpoint goes before each, so that the offboard stream never pauses for COM_OF_LOSS_T.
    """
    nan = math.nan
    cases = [
        ((M.MAV_CMD_COMPONENT_ARM_DISARM, nan, 21196), M.MAV_RESULT_DENIED),
        ((M.MAV_CMD_DO_SET_MODE, nan, 4, 3), M.MAV_RESULT_DENIED),
        ((M.MAV_CMD_DO_SET_MODE, 1, 1e9, 0), M.MAV_RESULT_DENIED),
        ((31337, 1, 2, 3), M.MAV_RESULT_UNSUPPORTED),
        ((M.MAV_CMD_SET_MESSAGE_INTERVAL, nan, 1000), M.MAV_RESULT_DENIED),
        ((M.MAV_CMD_REQUEST_MESSAGE, 99999), M.MAV_RESULT_DENIED),
        # DO_REPOSITION with the switch-to-Hold flag: a DENIED one must not switch either.
        ((M.MAV_CMD_DO_REPOSITION, -1, 1, 0, nan, 123.0, 8.0, 500.0), M.MAV_RESULT_DENIED),  # latitude
        ((M.MAV_CMD_DO_REPOSITION, -1, 1, 0, math.inf, nan, nan, nan), M.MAV_RESULT_DENIED),  # yaw
        ((M.MAV_CMD_DO_REPOSITION, -1, 1, 0, nan, 47.5, 8.6, 500.0), M.MAV_RESULT_DENIED),  # 11 km: fence
    ]
    for args, expected in cases:
        c.send_velocity_ned(0.0, 0.0, 0.0)
        assert c.command(*args) == expected, args


def test_hostile_input_is_counted_and_never_moves_the_vehicle(tmp_path: Path) -> None:
    remote = free_udp_port()
    cfg = SitlConfig(mission=str(write_empty_mission(tmp_path)), speed=HOSTILE_SPEED, seed=4,
                     offboard_local_port=0, offboard_remote_port=remote, gcs_local_port=None)
    with SitlServer(cfg) as sitl:
        c = WireClient(remote)
        attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # a second sender on another port
        try:
            c.wait_for(lambda m: m.get_type() == "SYS_STATUS"
                       and m.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK, 20, "armable")
            assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
            assert c.command(M.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 7)) == M.MAV_RESULT_ACCEPTED
            c.wait_for(lambda m: m.get_type() == "LOCAL_POSITION_NED" and m.z < -2.3, 20, "take-off")
            c.send_velocity_ned(0.0, 0.0, 0.0)
            assert c.command(M.MAV_CMD_DO_SET_MODE, 1, 6) == M.MAV_RESULT_ACCEPTED

            def hover_for(sim_s: float) -> None:
                t_end = c.sim_time_s + sim_s
                next_send = 0.0
                while c.sim_time_s < t_end:
                    if time.monotonic() >= next_send:
                        c.send_velocity_ned(0.0, 0.0, 0.0)
                        next_send = time.monotonic() + 0.05
                    c.poll(0.01)

            hover_for(3.0)  # settle
            before = c.position_ned()
            before_counters = sitl.runner.endpoint.counters()
            frames = _hostile_frames(M.MAVLink(None, 66, 1), random.Random(99))
            sitl_addr = ("127.0.0.1", sitl.offboard_port)
            for _ in range(5):
                for datagrams in frames.values():
                    for data in datagrams:
                        c.conn.port.sendto(data, sitl_addr)  # from the client's own address
                        attacker.sendto(data, sitl_addr)     # and from a stranger's
                c.send_velocity_ned(0.0, 0.0, 0.0)           # the real client keeps streaming
                hover_for(0.3)
            attacker.sendto(random.Random(7).randbytes(65000), sitl_addr)  # about the largest UDP payload
            _hostile_commands(c)
            hover_for(2.0)
            after = c.position_ned()
            # Still flying offboard, armed, where it was; and still answering.
            assert c.armed() and c.px4_mode() == OFFBOARD_MODE
            assert math.dist(before, after) < 0.3, (before, after)
            c.mav.ping_send(1, 2, 0, 0)
            c.wait_for(lambda m: m.get_type() == "PING" and m.seq == 2, 5, "PING answer after the attack")
            counters = sitl.runner.endpoint.counters()
            rejected_by_autopilot = sitl.runner.autopilot.rejected_setpoints
        finally:
            attacker.close()
            c.close()
    delta = {k: counters[k] - before_counters[k] for k in counters}
    n = 2 * 5  # every frame went twice (client + stranger), five rounds
    assert delta["rx_bad_crc"] >= n, delta
    assert delta["rx_unknown"] >= 2 * n, delta  # random garbage can add a few more
    assert delta["rx_other_target"] == 3 * n, delta
    assert delta["rx_rejected_setpoints"] == 7 * n, delta
    assert rejected_by_autopilot >= 7 * n
    assert delta["rx_bad_data"] >= n and delta["rx_truncated"] >= 1, delta
    assert delta["rx_unsupported_commands"] == 1 and delta["rx_rejected_commands"] >= 7, delta
    assert counters["rx_errors"] == 0 and counters["tx_errors"] == 0, counters
