"""The bridge's MAVLink link as a fuzz target: hostile datagrams into `MavlinkLink`'s receive path.

A real `MavlinkLink` listens on a free UDP port on 127.0.0.1 (`udpin`), as the bridge does for the
vehicle. The target first plays a PX4 autopilot's HEARTBEAT so that the link discovers an autopilot;
then, per input, it sends the input from the autopilot's address, then a sentinel PING, and calls
`poll()` until the sentinel comes back. `poll()` raising is a crash (the fuzzer reports it); no sentinel
within the timeout means the link stopped reading (`LinkUnresponsiveError`, a crash too).

Half of the fuzz inputs are re-addressed as sent by the discovered autopilot (`sim.fuzz.as_sender`), so
that they reach the handlers the link runs only for its autopilot (COMMAND_ACK, TIMESYNC, HOME_POSITION,
restart detection), not only the parser.
"""

from __future__ import annotations

import socket
import time
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from bridge.config import LinkConfig
from bridge.link import MavlinkLink
from sim.fuzz import as_sender, frame_inputs

AUTOPILOT_SYSTEM_ID = 1
AUTOPILOT_COMPONENT_ID = mavlink2.MAV_COMP_ID_AUTOPILOT1
# The sentinel's sender: not the autopilot, so the link returns it without acting on it.
SENTINEL_SYSTEM_ID = 77
SENTINEL_COMPONENT_ID = 1


class LinkUnresponsiveError(Exception):
    """The link did not hand back the sentinel after an input: it stopped reading or lost datagrams."""


@dataclass(frozen=True)
class BridgeFuzzConfig:
    """How long the target waits for its sentinel after each input."""

    answer_timeout_s: float = 1.0


def bridge_link_inputs(rng: np.random.Generator, count: int) -> Iterator[bytes]:
    """`sim.fuzz.frame_inputs`, every other one re-addressed as sent by the autopilot the link discovered."""
    for i, data in enumerate(frame_inputs(rng, count)):
        yield as_sender(data, AUTOPILOT_SYSTEM_ID, AUTOPILOT_COMPONENT_ID) if i % 2 else data


class BridgeLinkTarget:
    """A real `MavlinkLink` on a free port, fed through a real UDP socket; a context manager."""

    def __init__(self, config: BridgeFuzzConfig | None = None, link_config: LinkConfig | None = None) -> None:
        self.config = config or BridgeFuzzConfig()
        self._link_config = link_config or LinkConfig()
        self.link: MavlinkLink | None = None
        self.sock: socket.socket | None = None
        self._autopilot = mavlink2.MAVLink(None, AUTOPILOT_SYSTEM_ID, AUTOPILOT_COMPONENT_ID)
        self._sentinel = mavlink2.MAVLink(None, SENTINEL_SYSTEM_ID, SENTINEL_COMPONENT_ID)
        self._seq = 0
        self.address: tuple[str, int] | None = None

    def __enter__(self) -> BridgeLinkTarget:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            probe.bind(("127.0.0.1", 0))
            port = int(probe.getsockname()[1])
        self.link = MavlinkLink(f"udpin:127.0.0.1:{port}", self._link_config)
        self.address = ("127.0.0.1", port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        heartbeat = mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4,
                                                       mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0,
                                                       mavlink2.MAV_STATE_STANDBY, 3)
        self.sock.sendto(heartbeat.pack(self._autopilot), self.address)
        deadline = time.monotonic() + self.config.answer_timeout_s
        while self.link.autopilot is None:
            if time.monotonic() > deadline:
                raise LinkUnresponsiveError(f"the link on port {port} did not discover the autopilot HEARTBEAT")
            self.link.poll(0.05)
        return self

    def __call__(self, data: bytes) -> None:
        assert self.link is not None and self.sock is not None and self.address is not None, \
            "use BridgeLinkTarget as a context manager"
        self.sock.sendto(data, self.address)
        self._seq = (self._seq + 1) & 0xFFFFFFFF
        sentinel = mavlink2.MAVLink_ping_message(0, self._seq, SENTINEL_SYSTEM_ID, SENTINEL_COMPONENT_ID)
        self.sock.sendto(sentinel.pack(self._sentinel), self.address)
        self._drain()
        deadline = time.monotonic() + self.config.answer_timeout_s
        while True:
            for msg in self.link.poll(0.02):
                if msg.get_type() == "PING" and msg.get_srcSystem() == SENTINEL_SYSTEM_ID and msg.seq == self._seq:
                    return
            if time.monotonic() > deadline:
                raise LinkUnresponsiveError(f"the link did not return the sentinel PING within "
                                            f"{self.config.answer_timeout_s} s after the input")

    def _drain(self) -> None:
        """Throw away what the link sent us (heartbeats, TIMESYNC, command retries): only its reading matters."""
        assert self.sock is not None
        while True:
            try:
                self.sock.recv(65535)
            except (BlockingIOError, InterruptedError):
                return

    def still_tracks_autopilot(self) -> bool:
        """Whether the link still knows the autopilot it discovered at the start (ids unchanged)."""
        ap = self.link.autopilot if self.link is not None else None
        return ap is not None and (ap.system_id, ap.component_id) == (AUTOPILOT_SYSTEM_ID, AUTOPILOT_COMPONENT_ID)

    def after_run_problems(self) -> list[str]:
        """What is wrong with the link after the run."""
        return [] if self.still_tracks_autopilot() else ["the link lost or replaced its autopilot"]

    def __exit__(self, *exc: object) -> None:
        if self.sock is not None:
            self.sock.close()
        if self.link is not None:
            self.link.close()
