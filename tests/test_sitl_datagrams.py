"""At --speed max the SITL sends several MAVLink frames per UDP datagram; clients see the same messages.

Coalescing (sim/mavlink/instance.py, InstanceConfig.coalesce_datagrams) saves a sendto and a wake-up of the
client per frame, which is what limits the fast mode. It must not change what a client receives: the
same lockstep flight flown once at --speed max (coalesced) and once at a finite speed (one frame per
datagram, as PX4 sends) gives the same telemetry, message for message, through pymavlink's mavudp parser.
A raw socket shows that the datagrams really carry several frames, within one Ethernet MTU.
"""

from __future__ import annotations

import math
import socket
from pathlib import Path
from typing import Any

from sitl_fixtures import WireClient, free_udp_port, mavlink2, write_empty_mission

from sim.mavlink.instance import COALESCED_DATAGRAM_MAX_BYTES
from sim.sitl.runner import LockstepConfig, SitlConfig, SitlServer

M = mavlink2
# The streams stamped with simulated time (HEARTBEAT and the boundary TIMESYNC are also sent while the
# SITL waits for the client, i.e. on wall-clock time, so their count is not a property of the flight).
TELEMETRY = ("ATTITUDE", "ATTITUDE_QUATERNION", "HIGHRES_IMU", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT",
             "GPS_RAW_INT", "SYS_STATUS", "EXTENDED_SYS_STATE", "BATTERY_STATUS", "STATUSTEXT")
NOT_COALESCED_SPEED = 1000.0  # finite: real-time pacing, one frame per datagram (and lockstep still rules)


class RecordingClient(WireClient):
    """A WireClient that keeps every telemetry message it parses, in order, once `recording` is set."""

    def __init__(self, listen_port: int) -> None:
        super().__init__(listen_port)
        self.record: list[tuple[str, dict[str, Any]]] = []
        self.recording = False

    def poll(self, timeout_s: float = 0.05) -> Any | None:
        msg = super().poll(timeout_s)
        if self.recording and msg is not None and msg.get_type() in TELEMETRY:
            self.record.append((msg.get_type(), msg.to_dict()))
        return msg


def _flight(mission: Path, speed: float) -> tuple[list[tuple[str, dict[str, Any]]], dict[str, int]]:
    remote = free_udp_port()
    cfg = SitlConfig(mission=str(mission), speed=speed, seed=8, offboard_local_port=0, offboard_remote_port=remote,
                     gcs_local_port=None, lockstep=LockstepConfig(timeout_s=5.0))
    with SitlServer(cfg) as sitl:
        c = RecordingClient(remote)
        try:
            # The SITL holds at t = 0 until the client answers; what it sent before the client's socket
            # existed is lost or not, by chance. From the first boundary on, everything arrives.
            c.lockstep_advance(0.0)
            c.recording = True
            c.lockstep_advance(3.0)
            assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
            assert c.command(M.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 7)) == M.MAV_RESULT_ACCEPTED
            c.lockstep_advance(5.0)
        finally:
            c.close()
        counters = sitl.runner.endpoint.counters()
    return c.record, counters


def test_coalesced_datagrams_carry_the_same_messages(tmp_path: Path) -> None:
    mission = write_empty_mission(tmp_path)
    coalesced, fast = _flight(mission, math.inf)
    single, paced = _flight(mission, NOT_COALESCED_SPEED)
    assert fast["tx_datagrams"] * 3 < fast["tx_messages"], fast  # several frames per datagram ...
    assert paced["tx_datagrams"] == paced["tx_messages"], paced  # ... and one each when paced
    kinds = {kind for kind, _ in coalesced}
    assert {"ATTITUDE", "HIGHRES_IMU", "GLOBAL_POSITION_INT", "GPS_RAW_INT", "STATUSTEXT"} <= kinds, kinds
    assert len(coalesced) > 1000
    first_difference = next((i for i, (a, b) in enumerate(zip(coalesced, single, strict=False)) if a != b), None)
    assert first_difference is None, (coalesced[first_difference], single[first_difference])
    assert len(coalesced) == len(single)


def test_coalesced_datagrams_hold_several_whole_frames(tmp_path: Path) -> None:
    listener = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    listener.bind(("127.0.0.1", 0))
    listener.settimeout(10.0)
    cfg = SitlConfig(mission=str(write_empty_mission(tmp_path)), speed=math.inf, offboard_local_port=0,
                     offboard_remote_port=listener.getsockname()[1], gcs_local_port=None, duration_s=3.0)
    parser = M.MAVLink(None, 0, 0)
    sizes, frames_per_datagram = [], []
    try:
        with SitlServer(cfg):
            for _ in range(60):
                data = listener.recv(65535)
                msgs = parser.parse_buffer(data) or []
                assert parser.buf_len() == 0, "a frame was split across datagrams"
                assert all(m.get_msgId() >= 0 for m in msgs)  # no BAD_DATA
                sizes.append(len(data))
                frames_per_datagram.append(len(msgs))
    finally:
        listener.close()
    assert max(sizes) <= COALESCED_DATAGRAM_MAX_BYTES
    assert max(frames_per_datagram) >= 4, frames_per_datagram
