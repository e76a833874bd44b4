"""Fuzz targets: the mission loader, pymavlink's parser, a UDP endpoint, and the real SITL.

`mission_target` (fed by `harness.fuzz_documents.mission_texts`) and `mavlink_parser_target` (fed by
`frame_inputs`) call the code under test directly. Network endpoints plug in as `UdpPingTarget`: it sends
the input to the endpoint's UDP port, then a PING, and raises `EndpointUnresponsiveError` (a crash) unless
the endpoint answers; `SitlEndpointTarget` does that against a real SITL it starts on free ports and
reports whether the vehicle moved or armed. `as_sender` re-addresses inputs so they reach handlers that
only trust one sender. The bridge's targets are `harness.bridge_target`'s (policy code lives above sim).
"""

from __future__ import annotations

import math
import socket
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from harness.fuzz_frames import (
    MAVLINK2_HEADER_BYTES,
    MAX_FRAME_BYTES,
    frame_layout,
    mutated_frames,
    random_bytes,
    repair_crc,
    valid_frames,
)

# ------------------------------------------------------------------------------------------ targets


def mission_target(data: bytes) -> None:
    """The mission loader: `parse_mission` on the input decoded as UTF-8 (undecodable bytes replaced).

    Its contract: return a `Mission` or raise `sim.world.mission.MissionError`, nothing else, quickly.
    """
    from sim.world.mission import parse_mission  # late: the fuzz module must not need pydantic to import

    parse_mission(data.decode("utf-8", errors="replace"), source="<fuzz>")


def mavlink_parser_target(data: bytes) -> None:
    """pymavlink's common-dialect MAVLink 2 parser in robust mode, as the SITL endpoint and the bridge use it.

    Its contract: never raise, whatever the bytes (bad frames come back as BAD_DATA messages). A fresh
    parser per input, so one input's leftover bytes cannot hide the next one's effect.
    """
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    parser.parse_buffer(data)


def frame_inputs(rng: np.random.Generator, count: int) -> Iterator[bytes]:
    """A mix for MAVLink targets: a third each of random bytes, valid frames and CRC-repaired mutated frames."""
    sources = (random_bytes(rng, count), valid_frames(rng, count), mutated_frames(rng, count))
    for i in range(count):
        yield next(sources[i % 3])


class EndpointUnresponsiveError(Exception):
    """The endpoint did not answer a PING after an input: it died or hangs (a crash for the fuzzer)."""


@dataclass(frozen=True)
class UdpPingConfig:
    """Where the endpoint listens and how long to wait for its PING answer."""

    address: tuple[str, int]
    answer_timeout_s: float = 1.0
    system_id: int = 245      # as MAVSDK, a ground-station-like client
    component_id: int = 190


class UdpPingTarget:
    """A target that sends each input to a UDP endpoint, then a MAVLink 2 PING, and waits for the answer.

    A MAVLink PING with target_system/component 0 asks every system to answer with a PING addressed
    back to the sender carrying the same `seq` (the ping protocol); anything else the endpoint sends
    meanwhile is skipped. Use as `fuzz_target(UdpPingTarget(cfg), ..., expected=())`; close it after.
    """

    def __init__(self, config: UdpPingConfig) -> None:
        self.config = config
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self._mav = mavlink2.MAVLink(None, srcSystem=config.system_id, srcComponent=config.component_id)
        self._mav.robust_parsing = True
        self._ping_seq = 0

    def __call__(self, data: bytes) -> None:
        self.sock.sendto(data, self.config.address)
        # A parser that keeps state across datagrams (as PX4's does) may be inside a frame the input began:
        # a frame's worth of zero bytes completes that frame (it fails its CRC), so the PING parses cleanly.
        self.sock.sendto(bytes(MAX_FRAME_BYTES), self.config.address)
        self._ping_seq = (self._ping_seq + 1) & 0xFFFFFFFF
        ping = mavlink2.MAVLink_ping_message(int(time.time() * 1e6), self._ping_seq, 0, 0)
        self.sock.sendto(ping.pack(self._mav), self.config.address)
        deadline = time.monotonic() + self.config.answer_timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                host, port = self.config.address
                raise EndpointUnresponsiveError(f"no PING answer from {host}:{port} within "
                                                f"{self.config.answer_timeout_s} s after the input")
            self.sock.settimeout(remaining)
            try:
                reply, _ = self.sock.recvfrom(65536)
            except TimeoutError:
                continue
            for m in self._mav.parse_buffer(reply) or []:
                if (m.get_type() == "PING" and m.seq == self._ping_seq and m.target_system == self.config.system_id):
                    return

    def close(self) -> None:
        """Close the socket."""
        self.sock.close()


# ------------------------------------------------------------------------------------------ endpoint targets


def as_sender(frame: bytes, system_id: int, component_id: int) -> bytes:
    """The frame re-addressed as sent by (system_id, component_id), CRC repaired; other bytes unchanged.

    Receivers act only on some senders (the bridge on the autopilot it discovered): re-addressed frames
    reach those handlers. Inputs that are not MAVLink frames come back unchanged.
    """
    try:
        header, _length, _msg_id = frame_layout(frame)
    except ValueError:
        return frame
    buf = bytearray(frame)
    # v2 header: marker, len, incompat, compat, seq, SYS, COMP, id; v1: marker, len, seq, SYS, COMP, id.
    at = 5 if header == MAVLINK2_HEADER_BYTES else 3
    buf[at], buf[at + 1] = system_id & 0xFF, component_id & 0xFF
    return repair_crc(bytes(buf))


@dataclass(frozen=True)
class SitlFuzzConfig:
    """The SITL a `SitlEndpointTarget` starts: a bundled mission, real time, on free ports on 127.0.0.1."""

    mission: str = "train"
    seed: int = 0
    speed: float = 1.0            # real time: the vehicle sits on the ground, the loop waits on its sockets
    answer_timeout_s: float = 1.0


class SitlEndpointTarget:
    """The SITL's MAVLink endpoint (`sim.sitl.runner.SitlServer`, the real one) behind a `UdpPingTarget`.

    Each input goes to the offboard link's port, then a PING; no answer within the timeout is a crash
    (`EndpointUnresponsiveError`). `vehicle_state()` tells whether the inputs moved or armed the vehicle.
    A context manager: the SITL starts on enter and stops (re-raising any error of its loop) on exit.
    """

    def __init__(self, config: SitlFuzzConfig | None = None) -> None:
        self.config = config or SitlFuzzConfig()
        self.server: Any = None
        self.ping: UdpPingTarget | None = None
        self.start_position_ned_m: tuple[float, float, float] | None = None

    def __enter__(self) -> SitlEndpointTarget:
        from sim.sitl.runner import SitlConfig, SitlServer  # late: JSBSim loads only for this target

        cfg = self.config
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:  # a port nobody listens on until the
            probe.bind(("127.0.0.1", 0))                                  # fuzzer speaks (then the SITL learns it)
            remote = int(probe.getsockname()[1])
        self.server = SitlServer(SitlConfig(mission=cfg.mission, speed=cfg.speed, seed=cfg.seed, offboard_local_port=0,
                                            offboard_remote_port=remote, gcs_local_port=None)).start()
        self.ping = UdpPingTarget(UdpPingConfig(("127.0.0.1", self.server.offboard_port), cfg.answer_timeout_s))
        self.start_position_ned_m = self._position()
        return self

    def _position(self) -> tuple[float, float, float]:
        p = self.server.runner.autopilot.truth.position_ned_m  # read-only, from the loop thread's last step
        return float(p[0]), float(p[1]), float(p[2])

    def __call__(self, data: bytes) -> None:
        assert self.ping is not None, "use SitlEndpointTarget as a context manager"
        self.ping(data)

    def vehicle_state(self) -> tuple[float, bool]:
        """(metres the vehicle moved since the start, whether it is armed) by the simulation's ground truth."""
        assert self.start_position_ned_m is not None
        return math.dist(self.start_position_ned_m, self._position()), bool(self.server.runner.autopilot.armed)

    def counters(self) -> dict[str, int]:
        """The endpoint's receive and send counters."""
        return self.server.runner.endpoint.counters()

    def after_run_problems(self, max_move_m: float = 0.1) -> list[str]:
        """What is wrong with the vehicle after the run: moved more than `max_move_m`, armed."""
        moved_m, armed = self.vehicle_state()
        problems = []
        if moved_m > max_move_m:
            problems.append(f"the vehicle moved {moved_m:.3f} m (limit {max_move_m} m)")
        if armed:
            problems.append("the vehicle is armed")
        return problems

    def __exit__(self, *exc: object) -> None:
        if self.ping is not None:
            self.ping.close()
        if self.server is not None:
            self.server.stop()
