"""Helpers for the SITL tests: free ports, an empty test mission, and a plain pymavlink client.

Nothing here replaces a real part: the SITL runs for real (JSBSim, the Autopilot, UDP sockets on
127.0.0.1) and the client is pymavlink's `mavutil`, the stock way to script a PX4 vehicle.
"""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

os.environ.setdefault("MAVLINK20", "1")  # mavutil picks MAVLink 2 when it loads a dialect

from pymavlink import mavutil  # after MAVLINK20 is set
from pymavlink.dialects.v20 import common as mavlink2

from sim.mavlink.px4 import (
    PX4_MAIN_AUTO,
    PX4_MAIN_OFFBOARD,
    PX4_MAIN_POSCTL,
    PX4_SUB_AUTO_LOITER,
    VELOCITY_YAW_TYPE_MASK,
)

# A box with nothing in it, big enough for every test flight (mission frame: x along, z up).
EMPTY_MISSION_YAML = """\
name: sitl_test_empty
description: Empty container for the SITL protocol tests.
container: {length_m: 40.0, width_m: 20.0, height_m: 12.0}
route: {start: [2.0, 0.0, 3.0], goal: [30.0, 0.0, 3.0], goal_radius_m: 1.0}
obstacles: []
"""


# PX4 modes as (main, sub), as `SitlClient.px4_mode` reads them from HEARTBEAT.custom_mode.
HOLD_MODE = (PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER)
OFFBOARD_MODE = (PX4_MAIN_OFFBOARD, 0)
POSCTL_MODE = (PX4_MAIN_POSCTL, 0)


def free_udp_port() -> int:
    """A UDP port that was free a moment ago on 127.0.0.1."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def free_tcp_port() -> int:
    """A TCP port that was free a moment ago on 127.0.0.1 (MAVSDK's gRPC server)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def write_empty_mission(directory: Path) -> Path:
    """Write the empty test mission into `directory`; returns its path."""
    path = Path(directory) / "sitl_test_empty.yaml"
    path.write_text(EMPTY_MISSION_YAML, encoding="utf-8")
    return path


class WireClient:
    """A pymavlink ground station / offboard script listening on `listen_port` (the SITL's remote port).

    It keeps the newest message of each type and the newest simulated time seen (`sim_time_s`, from
    time_boot_ms / time_usec), so tests can measure in simulated time.
    """

    def __init__(self, listen_port: int, *, system_id: int = 255, component_id: int = 190) -> None:
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{listen_port}", dialect="common",
                                               source_system=system_id, source_component=component_id)
        self.mav: mavlink2.MAVLink = self.conn.mav
        self.latest: dict[str, Any] = {}
        self.sim_time_s = 0.0
        self.status_texts: list[str] = []
        self.boundary_ns = -1  # newest TIMESYNC request from the SITL (a lockstep boundary)
        self.answered_ns = -1

    def close(self) -> None:
        """Close the socket."""
        self.conn.close()

    def poll(self, timeout_s: float = 0.05) -> Any | None:
        """Receive one message (or None after `timeout_s`), recording it."""
        msg = self.conn.recv_match(blocking=True, timeout=timeout_s)
        if msg is None:
            return None
        kind = msg.get_type()
        self.latest[kind] = msg
        if hasattr(msg, "time_boot_ms"):
            self.sim_time_s = max(self.sim_time_s, msg.time_boot_ms / 1000.0)
        if kind == "STATUSTEXT":
            self.status_texts.append(msg.text)
        if kind == "TIMESYNC" and msg.tc1 == 0:
            self.boundary_ns = max(self.boundary_ns, int(msg.ts1))
        return msg

    def lockstep_advance(self, until_s: float, on_boundary: Callable[[float], None] | None = None,
                         timeout_s: float = 60.0) -> None:
        """Be a lockstep client up to simulated time `until_s`.

        At each boundary before `until_s`, call `on_boundary(t)` (send setpoints there) and answer the
        SITL's TIMESYNC so that it goes on. Return at the first boundary >= `until_s` *without* answering
        it: the SITL holds there, so whatever the caller sends next takes effect at a fixed simulated
        time (the next call answers it).
        """
        deadline = time.monotonic() + timeout_s
        while True:
            while self.boundary_ns <= self.answered_ns:
                if time.monotonic() > deadline:
                    raise AssertionError(f"no lockstep boundary after t = {self.answered_ns / 1e9:.3f} s")
                self.poll(0.05)
            t_s = self.boundary_ns / 1e9
            if t_s >= until_s - 1e-9:
                return
            if on_boundary is not None:
                on_boundary(t_s)
            self.mav.timesync_send(1, self.boundary_ns)  # tc1 != 0: an answer echoing the boundary
            self.answered_ns = self.boundary_ns

    def wait_for(self, predicate: Callable[[Any], bool], timeout_s: float, what: str) -> Any:
        """Receive until a message satisfies `predicate`; AssertionError naming `what` after `timeout_s` wall."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            msg = self.poll(0.05)
            if msg is not None and predicate(msg):
                return msg
        raise AssertionError(f"timed out after {timeout_s} s waiting for {what}; last messages: "
                             f"{sorted(self.latest)}")

    def wait_heartbeat(self, timeout_s: float = 10.0) -> Any:
        """The next HEARTBEAT from the autopilot."""
        return self.wait_for(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1,
                             timeout_s, "HEARTBEAT")

    def command(self, command: int, *params: float, target_system: int = 1, timeout_s: float = 5.0) -> int:
        """Send COMMAND_LONG (missing params are 0) and return the COMMAND_ACK result."""
        p = [*params, *([0.0] * (7 - len(params)))]
        self.mav.command_long_send(target_system, 1, command, 0, *p)
        ack = self.wait_for(lambda m: m.get_type() == "COMMAND_ACK" and m.command == command, timeout_s,
                            f"COMMAND_ACK of command {command}")
        return int(ack.result)

    def px4_mode(self) -> tuple[int, int]:
        """(main, sub) of the newest HEARTBEAT's custom_mode."""
        hb = self.latest["HEARTBEAT"]
        return (hb.custom_mode >> 16) & 0xFF, (hb.custom_mode >> 24) & 0xFF

    def armed(self) -> bool:
        """Armed flag of the newest HEARTBEAT."""
        return bool(self.latest["HEARTBEAT"].base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)

    def send_velocity_ned(self, vn: float, ve: float, vd: float, yaw_rad: float = 0.0,
                          time_boot_ms: int | None = None, target_system: int = 1) -> None:
        """SET_POSITION_TARGET_LOCAL_NED: velocity and yaw, as MAVSDK's set_velocity_ned sends it."""
        stamp = round(self.sim_time_s * 1000) if time_boot_ms is None else time_boot_ms
        self.mav.set_position_target_local_ned_send(stamp, target_system, 1, mavlink2.MAV_FRAME_LOCAL_NED,
                                                    VELOCITY_YAW_TYPE_MASK, 0.0, 0.0, 0.0, vn, ve, vd,
                                                    0.0, 0.0, 0.0, yaw_rad, 0.0)

    def position_ned(self) -> tuple[float, float, float]:
        """Newest LOCAL_POSITION_NED position."""
        m = self.latest["LOCAL_POSITION_NED"]
        return float(m.x), float(m.y), float(m.z)
