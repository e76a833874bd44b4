"""The same pymavlink client script on the built-in autopilot and on real PX4: first fidelity figures.

    python -m sim.px4.fidelity --autopilot builtin
    python -m sim.px4.fidelity --autopilot px4 --px4 DIR

Each run starts `python -m sim.sitl` (the empty test box, a seed, --speed 2), and a plain pymavlink
script on the offboard link: wait for the pre-arm checks (SYS_STATUS), arm, MAV_CMD_NAV_TAKEOFF (no
altitude: MIS_TAKEOFF_ALT), hold; OFFBOARD with a zero-velocity setpoint stream at 20 Hz of the autopilot's
time; stop the stream and poll HEARTBEAT (MAV_CMD_REQUEST_MESSAGE every 20 ms of its time) until the mode
is no longer OFFBOARD. All times are the autopilot's (newest time_boot_ms seen). Printed as one JSON line:

* ready_s: time of the first SYS_STATUS with the pre-arm check bit;
* takeoff_alt_m: altitude above the start (LOCAL_POSITION_NED, -z) 15 s after the take-off command, and
  takeoff_peak_m its maximum in those 15 s; liftoff_s: command to 0.2 m; takeoff_rise_s: command to 90 % of
  MIS_TAKEOFF_ALT;
* offboard_loss_s: last setpoint to the first HEARTBEAT that is not OFFBOARD, and the mode it went to.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import socket
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from sim.mavlink.px4 import PX4_MAIN_OFFBOARD, px4_mode_parts

EMPTY_BOX = """\
name: fidelity_empty
description: Empty container for the fidelity client script.
container: {length_m: 40.0, width_m: 20.0, height_m: 12.0}
route: {start: [2.0, 0.0, 3.0], goal: [30.0, 0.0, 3.0], goal_radius_m: 1.0}
obstacles: []
"""
TAKEOFF_ALT_M = 2.5


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class _Client:
    def __init__(self, port: int, sysid: int) -> None:
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", dialect="common", source_system=255,
                                               source_component=190)
        self.mav = self.conn.mav
        self.sysid = sysid
        self.t = 0.0
        self.latest: dict[str, Any] = {}
        self.texts: list[tuple[float, str]] = []

    def poll(self, timeout: float = 0.005) -> Any:
        m = self.conn.recv_match(blocking=True, timeout=timeout)
        if m is None or m.get_srcSystem() != self.sysid:
            return m
        self.latest[m.get_type()] = m
        if hasattr(m, "time_boot_ms"):
            self.t = max(self.t, m.time_boot_ms / 1000.0)
        if m.get_type() == "STATUSTEXT":
            self.texts.append((self.t, m.text))
        return m

    def drain(self) -> None:
        """Read everything already received, so that `t` is the autopilot's time now (not a backlog's)."""
        while self.poll(0.0005) is not None:
            pass

    def wait(self, pred: Any, timeout_s: float, what: str) -> Any:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            m = self.poll(0.02)
            if m is not None and m.get_srcSystem() == self.sysid and pred(m):
                return m
        raise RuntimeError(f"timed out waiting for {what}")

    def command(self, cmd: int, *p: float) -> int:
        q = [*p, *([0.0] * (7 - len(p)))]
        self.mav.command_long_send(self.sysid, 1, cmd, 0, *q)
        ack = self.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd, 5, f"ack of {cmd}")
        return int(ack.result)

    def velocity(self) -> None:
        self.mav.set_position_target_local_ned_send(round(self.t * 1000), self.sysid, 1, mavlink2.MAV_FRAME_LOCAL_NED,
                                                    0b0000_1001_1100_0111, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)

    def mode(self) -> tuple[int, int]:
        return px4_mode_parts(self.latest["HEARTBEAT"].custom_mode)


def fly(port: int, sysid: int) -> dict[str, Any]:
    """The client script; the figures as a dict."""
    c = _Client(port, sysid)
    out: dict[str, Any] = {}
    try:
        hb_next = 0.0

        def ready(m: Any) -> bool:
            nonlocal hb_next
            if time.monotonic() > hb_next:
                c.mav.heartbeat_send(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                hb_next = time.monotonic() + 1.0
            return m.get_type() == "SYS_STATUS" and bool(
                m.onboard_control_sensors_health & mavlink2.MAV_SYS_STATUS_PREARM_CHECK)

        c.wait(ready, 90, "pre-arm checks")
        out["ready_s"] = round(c.t, 3)
        out["arm_result"] = c.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        nan = math.nan
        out["takeoff_result"] = c.command(mavlink2.MAV_CMD_NAV_TAKEOFF, nan, nan, nan, nan, nan, nan, nan)
        t0 = c.t
        z0 = c.latest["LOCAL_POSITION_NED"].z if "LOCAL_POSITION_NED" in c.latest else 0.0
        peak, rise, liftoff = 0.0, None, None
        while c.t < t0 + 15.0:
            m = c.poll()
            if m is not None and m.get_srcSystem() == sysid and m.get_type() == "LOCAL_POSITION_NED":
                alt = z0 - m.z
                peak = max(peak, alt)
                if liftoff is None and alt >= 0.2:
                    liftoff = c.t - t0
                if rise is None and alt >= 0.9 * TAKEOFF_ALT_M:
                    rise = c.t - t0
        out["takeoff_alt_m"] = round(z0 - c.latest["LOCAL_POSITION_NED"].z, 3)
        out["takeoff_peak_m"] = round(peak, 3)
        out["liftoff_s"] = None if liftoff is None else round(liftoff, 3)
        out["takeoff_rise_s"] = None if rise is None else round(rise, 3)
        out["mode_after_takeoff"] = c.mode()

        def stream(until: float, stop: Any = None) -> bool:
            nxt = 0.0
            while c.t < until:
                if c.t >= nxt:
                    c.velocity()
                    nxt = c.t + 0.05
                m = c.poll()
                if m is not None and stop is not None and m.get_srcSystem() == sysid and stop(m):
                    return True
            return False

        stream(c.t + 0.5)
        c.mav.command_long_send(sysid, 1, mavlink2.MAV_CMD_DO_SET_MODE, 0, 1, PX4_MAIN_OFFBOARD, 0, 0, 0, 0, 0)
        if not stream(c.t + 5.0, lambda m: m.get_type() == "HEARTBEAT" and c.mode() == (PX4_MAIN_OFFBOARD, 0)):
            raise RuntimeError("did not enter OFFBOARD")
        stream(c.t + 2.0)
        c.drain()
        c.velocity()
        t_last = c.t
        nxt = 0.0
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            if c.t >= nxt:
                c.mav.command_long_send(sysid, 1, mavlink2.MAV_CMD_REQUEST_MESSAGE, 0,
                                        mavlink2.MAVLINK_MSG_ID_HEARTBEAT, 0, 0, 0, 0, 0, 0)
                nxt = c.t + 0.02
            m = c.poll()
            if m is not None and m.get_srcSystem() == sysid and m.get_type() == "HEARTBEAT" \
                    and c.mode() != (PX4_MAIN_OFFBOARD, 0):
                out["offboard_loss_s"] = round(c.t - t_last, 3)
                out["mode_after_loss"] = c.mode()
                break
        out["status_texts"] = [t for _, t in c.texts][-6:]
    finally:
        c.conn.close()
    return out


def main(argv: list[str] | None = None) -> int:
    from sim.px4.process import free_instance, px4_ports
    from sim.sitl.runner import SitlProcess

    p = argparse.ArgumentParser(prog="python -m sim.px4.fidelity", description=__doc__.split("\n\n")[0])
    p.add_argument("--autopilot", choices=("builtin", "px4"), default="builtin")
    p.add_argument("--px4", default=None, metavar="DIR")
    p.add_argument("--seed", type=int, default=3)
    p.add_argument("--speed", default="2")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="snakefly-fidelity-") as tmp:
        mission = Path(tmp) / "empty.yaml"
        mission.write_text(EMPTY_BOX, encoding="utf-8")
        common = ["--mission", str(mission), "--seed", str(args.seed), "--speed", args.speed]
        if args.autopilot == "px4":
            instance = free_instance(1)
            port, sysid = px4_ports(instance)["offboard_remote"], instance + 1
            extra = ["--autopilot", "px4", "--px4-instance", str(instance)] + (["--px4", args.px4] if args.px4 else [])
        else:
            port, sysid = _free_udp_port(), 1
            extra = ["--offboard-port", str(_free_udp_port()), "--offboard-remote-port", str(port), "--no-gcs"]
        with SitlProcess(common + extra, startup_timeout_s=90) as sitl:
            result = fly(port, sysid)
            sitl.stop()
    result = {"autopilot": args.autopilot, "seed": args.seed, "speed": args.speed, **result}
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
