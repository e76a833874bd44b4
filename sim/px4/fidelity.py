"""The same pymavlink client script on the built-in autopilot and on real PX4: the fidelity figures.

    python -m sim.px4.fidelity --autopilot builtin --seed S
    python -m sim.px4.fidelity --autopilot px4 --px4 DIR --seed S [--upload-fence]

Each run starts `python -m sim.sitl` (the empty 40 x 20 x 12 m box, a seed, --speed 2) and flies one plain
pymavlink script on the offboard link. All times are the autopilot's own (the newest time_boot_ms seen, or a
message's own time_boot_ms), so the figures do not depend on the wall clock. The script, in order, with the
name of its part of the JSON line it prints:

* `preflight`: ready_s, the time of the first SYS_STATUS with the pre-arm check bit;
* `params`: the autopilot's values of the parameters that explain the figures (PARAM_REQUEST_READ; a
  parameter the autopilot does not have is missing);
* `fence`: the number of fence items the autopilot reports (with the GF_* values in `params`: whether it
  has a fence at all) and, with --upload-fence, the result of uploading the built-in autopilot's fence (the
  container less 1 m on each wall, sim.world.geofence) as an inclusion polygon (MAVLink mission protocol,
  MAV_MISSION_TYPE_FENCE), before take-off;
* `takeoff`: arm, MAV_CMD_NAV_TAKEOFF (no altitude: MIS_TAKEOFF_ALT), 15 s: alt_m (above the start, 15 s
  after the command), peak_m, liftoff_s (command to 0.2 m), rise_s (to 90 % of MIS_TAKEOFF_ALT), mode;
* OFFBOARD with a zero-velocity setpoint stream at 20 Hz;
* `velocity_step`: 2 m/s north for 8 s from hover, then `velocity_stop`: 0 m/s for 8 s. Of the north
  velocity in LOCAL_POSITION_NED: rise_s (10 % to 90 % of the step), overshoot_pct (beyond the new value,
  in % of the step), settling_s (from the setpoint change until it stays within 5 % of the step of the new
  value), delay_s (to 10 %); with the distance flown after the stop command (stop_distance_m);
* `hover`: 10 s more of zero-velocity setpoints: RMS and max of the horizontal and vertical distance of the
  position estimate (LOCAL_POSITION_NED) from where the window began, and its drift (end - start);
* `rates_hz`: every message the client received in 10 s of autopilot time (still hovering), per second;
* `offboard_loss`: stop the stream and poll HEARTBEAT (MAV_CMD_REQUEST_MESSAGE every 20 ms) until the mode
  is no longer OFFBOARD: loss_s from the last setpoint, and the mode it went to;
* `geofence`: OFFBOARD again, then 2 m/s east (towards the container's wall at y = -10 m, whose fence is at
  y = -9 m) until the autopilot leaves OFFBOARD (the mode polled every 50 ms), then 6 s more: where it
  reacted, its STATUSTEXTs on the way (with where each came), the least and last distance, the time to a
  stop (horizontal speed < 0.1 m/s) and the modes it went through. Distances are to that fence face, in the
  mission frame (the local frame's origin from HOME_POSITION), positive inside. Without a reaction the
  client itself stops (zero velocity) 0.5 m beyond the fence, or 1.5 m before it where the autopilot has
  no fence at all (PX4 without --upload-fence), so that the vehicle does not hit the wall.

Where the SITL reported a crash on its console, `crash` says so.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import socket
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from sim.mavlink.param_protocol import decode_param_value
from sim.mavlink.px4 import PX4_MAIN_OFFBOARD, px4_mode_name, px4_mode_parts

EMPTY_BOX = """\
name: fidelity_empty
description: Empty container for the fidelity client script.
container: {length_m: 40.0, width_m: 20.0, height_m: 12.0}
route: {start: [2.0, 0.0, 3.0], goal: [30.0, 0.0, 3.0], goal_radius_m: 1.0}
obstacles: []
"""
TAKEOFF_ALT_M = 2.5
SETPOINT_PERIOD_S = 0.05
"""20 Hz of the autopilot's time."""
STEP_MPS = 2.0
STEP_WINDOW_S = 8.0
SETTLE_BAND = 0.05
"""Settled: within 5 % of the step of the new value."""
HOVER_WINDOW_S = 10.0
RATES_WINDOW_S = 10.0
FENCE_SPEED_MPS = 2.0
NO_FENCE_STOP_M = 1.5
"""Without any fence the client stops this far inside where the built-in autopilot's fence is."""
LATE_FENCE_STOP_M = -0.5
"""With a fence that has not acted yet, the client stops this far beyond it (negative: outside)."""
PARAMS = ("MPC_XY_VEL_P_ACC", "MPC_XY_VEL_I_ACC", "MPC_XY_VEL_D_ACC", "MPC_XY_P", "MPC_ACC_HOR",
          "MPC_ACC_HOR_MAX", "MPC_JERK_AUTO", "MPC_JERK_MAX", "MPC_TILTMAX_AIR", "MPC_THR_HOVER",
          "MPC_TKO_SPEED", "MPC_TKO_RAMP_T", "COM_SPOOLUP_TIME", "COM_OF_LOSS_T", "COM_OBL_RC_ACT",
          "GF_ACTION", "GF_MAX_HOR_DIST", "GF_MAX_VER_DIST", "GF_PREDICT", "GF_SOURCE")
RATE_MESSAGES = ("HEARTBEAT", "ATTITUDE", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT",
                 "GPS_RAW_INT", "HIGHRES_IMU", "SYS_STATUS", "EXTENDED_SYS_STATE", "ALTITUDE", "HOME_POSITION",
                 "BATTERY_STATUS", "ESTIMATOR_STATUS", "VFR_HUD", "TIMESYNC")
"""Always in `rates_hz` (0 when not received); every other message received is listed too."""

_CRASH_LINE = re.compile(r"\[\s*([0-9.]+) s\] CRITICAL\s+Crash detected")
Sample = tuple[float, float, float, float, float, float, float]
"""One LOCAL_POSITION_NED: its time (s, the autopilot's), x, y, z (m), vx, vy, vz (m/s)."""


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _r(value: float | None, digits: int = 3) -> float | None:
    return None if value is None else round(value, digits)


class _Client:
    """A plain pymavlink offboard client that keeps the autopilot's time, the latest message of each type and
    a count of every message type it received."""

    def __init__(self, port: int, sysid: int) -> None:
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", dialect="common", source_system=255,
                                               source_component=190)
        self.mav = self.conn.mav
        self.sysid = sysid
        self.t = 0.0
        self.latest: dict[str, Any] = {}
        self.texts: list[tuple[float, str]] = []
        self.counts: Counter[str] = Counter()
        self.mode_log: list[tuple[float, str]] = []
        """(time, mode) at every change of HEARTBEAT's mode."""
        self._heartbeat_due = 0.0

    def poll(self, timeout: float = 0.005) -> Any:
        """One message from the vehicle (None if none came). Sends a GCS heartbeat once per wall second, as
        every ground station or companion does; HEARTBEATs of components other than the autopilot (1) are
        left out, so that the mode is the autopilot's."""
        if time.monotonic() >= self._heartbeat_due:
            self.mav.heartbeat_send(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            self._heartbeat_due = time.monotonic() + 1.0
        m = self.conn.recv_match(blocking=True, timeout=timeout)
        if m is None or m.get_srcSystem() != self.sysid or m.get_type() == "BAD_DATA":
            return None
        if m.get_type() == "HEARTBEAT" and m.get_srcComponent() != 1:
            return None
        kind = m.get_type()
        self.latest[kind] = m
        self.counts[kind] += 1
        if hasattr(m, "time_boot_ms"):
            self.t = max(self.t, m.time_boot_ms / 1000.0)
        if kind == "STATUSTEXT":
            self.texts.append((self.t, m.text.strip()))
        elif kind == "HEARTBEAT" and (not self.mode_log or self.mode_log[-1][1] != self.mode_name()):
            self.mode_log.append((self.t, self.mode_name()))
        return m

    def stayed_offboard(self, since: float) -> bool:
        """Whether the vehicle was in OFFBOARD at `since` and every HEARTBEAT after it said so."""
        before = [name for t, name in self.mode_log if t <= since]
        after = [name for t, name in self.mode_log if t > since]
        return bool(before) and before[-1] == "OFFBOARD" and all(name == "OFFBOARD" for name in after)

    def drain(self) -> None:
        """Read everything already received, so that `t` is the autopilot's time now (not a backlog's)."""
        while self.poll(0.0005) is not None:
            pass

    def wait(self, pred: Callable[[Any], bool], timeout_s: float, what: str) -> Any:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            m = self.poll(0.02)
            if m is not None and pred(m):
                return m
        raise RuntimeError(f"timed out waiting for {what}")

    def command(self, cmd: int, *p: float) -> int:
        q = [*p, *([0.0] * (7 - len(p)))]
        self.mav.command_long_send(self.sysid, 1, cmd, 0, *q)
        ack = self.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd, 5, f"ack of {cmd}")
        return int(ack.result)

    def velocity(self, vn: float = 0.0, ve: float = 0.0, vd: float = 0.0) -> None:
        """A velocity setpoint (NED, m/s) with yaw 0 (north)."""
        self.mav.set_position_target_local_ned_send(round(self.t * 1000), self.sysid, 1, mavlink2.MAV_FRAME_LOCAL_NED,
                                                    0b0000_1001_1100_0111, 0, 0, 0, vn, ve, vd, 0, 0, 0, 0, 0)

    def stream(self, until: float, vel: tuple[float, float, float] = (0.0, 0.0, 0.0),
               on_msg: Callable[[Any], None] | None = None, stop: Callable[[Any], bool] | None = None) -> bool:
        """Velocity setpoints every SETPOINT_PERIOD_S of the autopilot's time until `until`; every message to
        `on_msg`; True as soon as `stop` holds for one."""
        nxt = 0.0
        deadline = time.monotonic() + (until - self.t) * 5 + 30
        while self.t < until:
            if time.monotonic() > deadline:
                raise RuntimeError(f"the autopilot's clock stopped at t = {self.t:.3f} s")
            if self.t >= nxt:
                self.velocity(*vel)
                nxt = self.t + SETPOINT_PERIOD_S
            m = self.poll()
            if m is None:
                continue
            if on_msg is not None:
                on_msg(m)
            if stop is not None and stop(m):
                return True
        return False

    def mode(self) -> tuple[int, int]:
        return px4_mode_parts(self.latest["HEARTBEAT"].custom_mode)

    def mode_name(self) -> str:
        return px4_mode_name(self.latest["HEARTBEAT"].custom_mode)

    def is_offboard(self) -> bool:
        return self.mode() == (PX4_MAIN_OFFBOARD, 0)

    def request_heartbeat(self) -> None:
        self.mav.command_long_send(self.sysid, 1, mavlink2.MAV_CMD_REQUEST_MESSAGE, 0,
                                   mavlink2.MAVLINK_MSG_ID_HEARTBEAT, 0, 0, 0, 0, 0, 0)

    def close(self) -> None:
        self.conn.close()


def _sample(m: Any) -> Sample:
    return (m.time_boot_ms / 1000.0, m.x, m.y, m.z, m.vx, m.vy, m.vz)


def _recorder(samples: list[Sample]) -> Callable[[Any], None]:
    def on_msg(m: Any) -> None:
        if m.get_type() == "LOCAL_POSITION_NED":
            samples.append(_sample(m))
    return on_msg


# ---------------------------------------------------------------------------------------------------
# Figures from samples (pure functions)
# ---------------------------------------------------------------------------------------------------


def step_response(times: Iterable[float], values: Iterable[float], t0: float, v0: float, v1: float,
                  band: float = SETTLE_BAND) -> dict[str, float | None]:
    """Rise time (10 % to 90 % of the step), overshoot beyond v1 in % of the step, settling time (from t0
    until the value stays within `band` x step of v1 to the end of the samples; None if it ends outside) and
    delay (t0 to 10 %) of a step from v0 to v1 commanded at t0."""
    step = v1 - v0
    sign = 1.0 if step >= 0 else -1.0
    size = abs(step)
    t10 = t90 = None
    peak = 0.0
    last_outside = t0
    settled = True
    for t, v in zip(times, values, strict=True):
        if t < t0:
            continue
        progress = (v - v0) * sign
        if t10 is None and progress >= 0.1 * size:
            t10 = t
        if t90 is None and progress >= 0.9 * size:
            t90 = t
        peak = max(peak, (v - v1) * sign)
        settled = abs(v - v1) <= band * size
        if not settled:
            last_outside = t
    return {"rise_s": None if t10 is None or t90 is None else _r(t90 - t10),
            "overshoot_pct": _r(100.0 * peak / size, 1),
            "settling_s": _r(last_outside - t0) if settled else None,
            "delay_s": None if t10 is None else _r(t10 - t0)}


def hold_error(samples: list[Sample]) -> dict[str, float | None]:
    """RMS and max distance of the positions from the first one, horizontal and vertical, and the drift."""
    if not samples:
        return {"samples": 0}
    _, x0, y0, z0, *_ = samples[0]
    horiz = [math.hypot(s[1] - x0, s[2] - y0) for s in samples]
    vert = [abs(s[3] - z0) for s in samples]
    rms = lambda v: math.sqrt(sum(e * e for e in v) / len(v))  # noqa: E731
    return {"samples": len(samples), "window_s": _r(samples[-1][0] - samples[0][0], 2),
            "horiz_rms_m": _r(rms(horiz)), "horiz_max_m": _r(max(horiz)),
            "vert_rms_m": _r(rms(vert)), "vert_max_m": _r(max(vert)),
            "drift_m": _r(horiz[-1])}


# ---------------------------------------------------------------------------------------------------
# The measurements, in the order the script flies them
# ---------------------------------------------------------------------------------------------------


def preflight(c: _Client) -> dict[str, Any]:
    """Wait for the pre-arm checks (SYS_STATUS's PREARM_CHECK health bit)."""
    c.wait(lambda m: m.get_type() == "SYS_STATUS"
           and bool(m.onboard_control_sensors_health & mavlink2.MAV_SYS_STATUS_PREARM_CHECK), 90, "pre-arm checks")
    return {"ready_s": round(c.t, 3)}


def read_params(c: _Client, names: Iterable[str] = PARAMS, timeout_s: float = 3.0) -> dict[str, float]:
    """The autopilot's values of `names` (PARAM_REQUEST_READ by name, each asked twice); missing: no answer."""
    wanted = list(names)
    got: dict[str, float] = {}
    for _ in range(2):
        for name in wanted:
            if name not in got:
                c.mav.param_request_read_send(c.sysid, 1, name.encode("ascii"), -1)
        deadline = time.monotonic() + timeout_s / 2
        while time.monotonic() < deadline and len(got) < len(wanted):
            m = c.poll(0.02)
            if m is not None and m.get_type() == "PARAM_VALUE":
                pid = m.param_id if isinstance(m.param_id, str) else m.param_id.decode("ascii", "replace")
                name = pid.rstrip("\x00")
                if name in wanted:
                    got[name] = round(decode_param_value(m.param_value, m.param_type), 4)
    return {n: got[n] for n in wanted if n in got}


def _mission_fence_count(c: _Client) -> int | None:
    """How many fence items the vehicle holds (MISSION_REQUEST_LIST of MAV_MISSION_TYPE_FENCE)."""
    c.mav.mission_request_list_send(c.sysid, 1, mavlink2.MAV_MISSION_TYPE_FENCE)
    try:
        m = c.wait(lambda m: m.get_type() == "MISSION_COUNT"
                   and getattr(m, "mission_type", 0) == mavlink2.MAV_MISSION_TYPE_FENCE, 3, "fence count")
    except RuntimeError:
        return None
    c.mav.mission_ack_send(c.sysid, 1, mavlink2.MAV_MISSION_ACCEPTED, mavlink2.MAV_MISSION_TYPE_FENCE)
    return int(m.count)


def _fence_vertices(mission: Any) -> list[tuple[float, float]]:
    """The built-in autopilot's fence (sim.world.geofence) as (lat, lon) degrees, counter-clockwise."""
    from sim.world.frames import mission_to_ned, ned_to_geodetic
    from sim.world.geofence import Geofence

    f = Geofence.of_container(mission.container)
    home = mission.home.geodetic()
    corners = [(f.x_min_m, f.y_min_m), (f.x_max_m, f.y_min_m), (f.x_max_m, f.y_max_m), (f.x_min_m, f.y_max_m)]
    out = []
    for x, y in corners:
        g = ned_to_geodetic(mission_to_ned((x, y, 0.0)), home)
        out.append((g.lat_deg, g.lon_deg))
    return out


def upload_fence(c: _Client, vertices: list[tuple[float, float]]) -> str:
    """Upload an inclusion polygon (MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION items, as QGroundControl does);
    the MISSION_ACK result's name."""
    fence = mavlink2.MAV_MISSION_TYPE_FENCE
    c.mav.mission_count_send(c.sysid, 1, len(vertices), fence)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        m = c.poll(0.02)
        if m is None or getattr(m, "mission_type", fence) != fence:
            continue
        if m.get_type() in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            lat, lon = vertices[m.seq]
            c.mav.mission_item_int_send(c.sysid, 1, m.seq, mavlink2.MAV_FRAME_GLOBAL,
                                        mavlink2.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, 0, 1,
                                        len(vertices), 0, 0, 0, round(lat * 1e7), round(lon * 1e7), 0.0, fence)
        elif m.get_type() == "MISSION_ACK":
            return mavlink2.enums["MAV_MISSION_RESULT"][m.type].name
    return "no answer"


def fence_setup(c: _Client, mission: Any, upload: bool) -> dict[str, Any]:
    """Before take-off: with `upload` the result of uploading the built-in's fence as a polygon, and the
    number of fence items the vehicle then reports."""
    out: dict[str, Any] = {}
    if upload:
        out["upload"] = upload_fence(c, _fence_vertices(mission))
    out["items"] = _mission_fence_count(c)
    return out


def takeoff(c: _Client) -> dict[str, Any]:
    """Arm, MAV_CMD_NAV_TAKEOFF without an altitude (MIS_TAKEOFF_ALT), and watch the altitude for 15 s."""
    out: dict[str, Any] = {"arm_result": c.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1)}
    nan = math.nan
    out["takeoff_result"] = c.command(mavlink2.MAV_CMD_NAV_TAKEOFF, nan, nan, nan, nan, nan, nan, nan)
    t0 = c.t
    z0 = c.latest["LOCAL_POSITION_NED"].z if "LOCAL_POSITION_NED" in c.latest else 0.0
    peak, rise, liftoff = 0.0, None, None
    while c.t < t0 + 15.0:
        m = c.poll()
        if m is not None and m.get_type() == "LOCAL_POSITION_NED":
            alt = z0 - m.z
            peak = max(peak, alt)
            if liftoff is None and alt >= 0.2:
                liftoff = c.t - t0
            if rise is None and alt >= 0.9 * TAKEOFF_ALT_M:
                rise = c.t - t0
    out.update(alt_m=round(z0 - c.latest["LOCAL_POSITION_NED"].z, 3), peak_m=round(peak, 3),
               liftoff_s=_r(liftoff), rise_s=_r(rise), mode=c.mode_name())
    return out


def enter_offboard(c: _Client, settle_s: float = 2.0) -> None:
    """Zero-velocity setpoints for 0.5 s, DO_SET_MODE OFFBOARD, and `settle_s` more once it is OFFBOARD."""
    c.stream(c.t + 0.5)
    c.mav.command_long_send(c.sysid, 1, mavlink2.MAV_CMD_DO_SET_MODE, 0, 1, PX4_MAIN_OFFBOARD, 0, 0, 0, 0, 0)
    if not c.stream(c.t + 5.0, stop=lambda m: m.get_type() == "HEARTBEAT" and c.is_offboard()):
        raise RuntimeError(f"did not enter OFFBOARD (mode {c.mode_name()})")
    c.stream(c.t + settle_s)


def velocity_step(c: _Client) -> tuple[dict[str, Any], dict[str, Any]]:
    """STEP_MPS north for STEP_WINDOW_S from hover, then 0 for STEP_WINDOW_S: the step response of the north
    velocity (LOCAL_POSITION_NED.vx) to each setpoint change."""
    up: list[Sample] = []
    c.drain()
    t_up = c.t
    c.stream(t_up + STEP_WINDOW_S, (STEP_MPS, 0.0, 0.0), _recorder(up))
    down: list[Sample] = []
    c.drain()
    t_down = c.t
    c.stream(t_down + STEP_WINDOW_S, (0.0, 0.0, 0.0), _recorder(down))
    rise = {"offboard": c.stayed_offboard(t_up),
            **step_response([s[0] for s in up], [s[4] for s in up], t_up, 0.0, STEP_MPS)}
    rise["peak_mps"] = _r(max((s[4] for s in up), default=math.nan))
    rise["alt_dev_max_m"] = _r(max((abs(s[3] - up[0][3]) for s in up), default=math.nan))
    stop = {"offboard": c.stayed_offboard(t_down),
            **step_response([s[0] for s in down], [s[4] for s in down], t_down, STEP_MPS, 0.0)}
    x_cmd = next((s[1] for s in up[::-1] if s[0] <= t_down), up[-1][1]) if up else math.nan
    stop["stop_distance_m"] = _r(max((s[1] for s in down), default=math.nan) - x_cmd)
    return rise, stop


def hover(c: _Client) -> dict[str, Any]:
    """HOVER_WINDOW_S of zero-velocity setpoints (after velocity_stop's settling): hold_error."""
    samples: list[Sample] = []
    c.drain()
    t0 = c.t
    c.stream(t0 + HOVER_WINDOW_S, on_msg=_recorder(samples))
    return {"offboard": c.stayed_offboard(t0), **hold_error(samples)}


def message_rates(c: _Client, window_s: float = RATES_WINDOW_S) -> dict[str, float]:
    """Messages per second of the autopilot's time, by type, over `window_s` of zero-velocity hover."""
    c.drain()
    t0, before = c.t, Counter(c.counts)
    c.stream(t0 + window_s)
    span = c.t - t0
    counts = c.counts - before
    names = list(RATE_MESSAGES) + sorted(set(counts) - set(RATE_MESSAGES))
    return {"window_s": round(span, 2), **{n: round(counts.get(n, 0) / span, 2) for n in names}}


def offboard_loss(c: _Client) -> dict[str, Any]:
    """Stop the setpoint stream; the time until HEARTBEAT says the mode left OFFBOARD (polled every 20 ms)."""
    c.drain()
    if not c.is_offboard():
        return {"loss_s": None, "mode": c.mode_name(), "offboard": False}
    c.velocity()
    t_last = c.t
    nxt = 0.0
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        if c.t >= nxt:
            c.request_heartbeat()
            nxt = c.t + 0.02
        m = c.poll()
        if m is not None and m.get_type() == "HEARTBEAT" and not c.is_offboard():
            return {"loss_s": round(c.t - t_last, 3), "mode": c.mode_name()}
    return {"loss_s": None, "mode": c.mode_name()}


def _local_origin_in_mission(c: _Client, mission: Any) -> tuple[float, float, float]:
    """Where the vehicle's local frame (LOCAL_POSITION_NED 0, 0, 0) is in the mission's NED frame: from
    HOME_POSITION (the home geodetic and local, so origin = home - (x, y, z)). The built-in's is (0, 0, 0);
    real PX4's is its first GPS fix, the route start."""
    from sim.world.frames import GeodeticPoint, geodetic_to_ned, ned_to_geodetic

    h = c.latest.get("HOME_POSITION")
    if h is None:
        c.wait(lambda m: m.get_type() == "HOME_POSITION", 10, "HOME_POSITION")
        h = c.latest["HOME_POSITION"]
    home = GeodeticPoint(h.latitude * 1e-7, h.longitude * 1e-7, h.altitude * 1e-3)
    origin = ned_to_geodetic((-h.x, -h.y, -h.z), home)
    n, e, d = geodetic_to_ned(origin, mission.home.geodetic())
    return float(n), float(e), float(d)


def _crash_time(console: list[str]) -> float | None:
    """The simulated time of the first "Crash detected" line of the SITL's console (both autopilots print
    `[  66.544 s] CRITICAL Crash detected: ...`; the autopilot's clock is the simulation's)."""
    for line in console:
        found = _CRASH_LINE.search(line)
        if found:
            return float(found.group(1))
    return None


def geofence(c: _Client, mission: Any, fenced: bool, console: list[str] | None = None) -> dict[str, Any]:
    """OFFBOARD, then FENCE_SPEED_MPS east towards the container's wall at y = -width/2 until the autopilot
    leaves OFFBOARD (or the client gives up); then 6 s more. Distances: to the fence face at
    y = -width/2 + 1 m (the built-in's fence), in the mission frame, positive inside. `console` (the SITL's
    output, growing) tells a crash: the figures end there."""
    from sim.world.geofence import Geofence

    console = [] if console is None else console
    fence_y = Geofence.of_container(mission.container).y_min_m
    wall_m = fence_y + mission.container.width_m / 2  # fence to wall
    off_n, off_e, _ = _local_origin_in_mission(c, mission)

    def dist(y_local: float) -> float:
        return (-(y_local + off_e)) - fence_y  # mission y = -east

    seen = [len(console)]

    def crashed() -> bool:
        n = len(console)
        hit = any("Crash detected" in line for line in console[seen[0]:n])
        seen[0] = n
        return hit

    enter_offboard(c, settle_s=1.0)
    give_up_m = LATE_FENCE_STOP_M if fenced else NO_FENCE_STOP_M
    n_texts = len(c.texts)
    t0 = c.t
    out: dict[str, Any] = {"fence_known": fenced, "start_dist_m": _r(dist(c.latest["LOCAL_POSITION_NED"].y))}
    said: list[dict[str, Any]] = []
    samples: list[Sample] = []
    reaction: dict[str, Any] | None = None
    t_react = math.inf
    modes: list[tuple[float, str]] = [(0.0, c.mode_name())]
    nxt_sp = nxt_hb = 0.0
    deadline = time.monotonic() + 90
    while c.t < t_react + 6.0 and time.monotonic() < deadline and not crashed():
        if (reaction is None or reaction["by"] == "client") and c.t >= nxt_sp:
            c.velocity(0.0, 0.0 if reaction else FENCE_SPEED_MPS, 0.0)
            nxt_sp = c.t + SETPOINT_PERIOD_S
        if c.t >= nxt_hb:
            c.request_heartbeat()
            nxt_hb = c.t + 0.05
        m = c.poll()
        if m is None:
            continue
        kind = m.get_type()
        lp = c.latest["LOCAL_POSITION_NED"]
        if kind == "LOCAL_POSITION_NED":
            samples.append(_sample(m))
        elif kind == "STATUSTEXT" and reaction is None:
            said.append({"t_s": _r(c.t - t0), "dist_m": _r(dist(lp.y)), "text": m.text.strip()})
        elif kind == "HEARTBEAT" and c.mode_name() != modes[-1][1]:
            modes.append((_r(c.t - t0), c.mode_name()))
        if reaction is None:
            if kind == "HEARTBEAT" and not c.is_offboard():
                reaction = {"by": "autopilot", "mode": c.mode_name()}
            elif kind == "LOCAL_POSITION_NED" and dist(lp.y) <= give_up_m:
                reaction = {"by": "client"}
            if reaction is not None:
                t_react = c.t
                reaction.update(t_s=_r(c.t - t0), dist_m=_r(dist(lp.y)), speed_mps=_r(math.hypot(lp.vx, lp.vy)))
    crash_t = _crash_time(console)
    if crash_t is not None:
        samples = [s for s in samples if s[0] <= crash_t]
    dists = [dist(s[2]) for s in samples]
    least = min(dists, default=math.nan)
    stopped = next((s[0] for s in samples if s[0] > t_react and math.hypot(s[4], s[5]) < 0.1), None)
    out.update(reaction=reaction, texts_before=said, min_dist_m=_r(least), wall_clearance_m=_r(least + wall_m),
               end_dist_m=_r(dists[-1] if dists else None),
               stop_s=_r(None if stopped is None else stopped - t_react), modes=modes,
               crash_s=_r(None if crash_t is None else crash_t - t0),
               texts=[t for _, t in c.texts[n_texts:]], local_origin_ne_m=[_r(off_n), _r(off_e)])
    return out


def fly(port: int, sysid: int, mission: Any, *, fenced: bool, upload: bool = False,
        console: list[str] | None = None) -> dict[str, Any]:
    """The client script; the figures by measurement. `fenced`: the autopilot keeps a fence of its own (the
    built-in's container fence); `console`: the SITL's output as it grows (for crashes)."""
    c = _Client(port, sysid)
    out: dict[str, Any] = {}
    try:
        out["preflight"] = preflight(c)
        out["params"] = read_params(c)
        out["fence"] = fence_setup(c, mission, upload)
        fenced = fenced or out["fence"].get("upload") == "MAV_MISSION_ACCEPTED"
        out["takeoff"] = takeoff(c)
        enter_offboard(c)
        out["velocity_step"], out["velocity_stop"] = velocity_step(c)
        out["hover"] = hover(c)
        out["rates_hz"] = message_rates(c)
        out["offboard_loss"] = offboard_loss(c)
        out["geofence"] = geofence(c, mission, fenced, console)
        out["status_texts"] = [[round(t, 2), text] for t, text in c.texts]
        out["modes"] = [[round(t, 2), name] for t, name in c.mode_log]
    finally:
        c.close()
    return out


def main(argv: list[str] | None = None) -> int:
    from sim.px4.process import free_instance, px4_ports
    from sim.sitl.runner import SitlProcess
    from sim.world.mission import parse_mission

    p = argparse.ArgumentParser(prog="python -m sim.px4.fidelity", description=__doc__.split("\n\n")[0])
    p.add_argument("--autopilot", choices=("builtin", "px4"), default="builtin")
    p.add_argument("--px4", default=None, metavar="DIR")
    p.add_argument("--seed", type=int, default=3)
    p.add_argument("--speed", default="2")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="an autopilot parameter, passed on as `snakefly sitl --param` (repeatable)")
    p.add_argument("--upload-fence", action="store_true",
                   help="upload the built-in autopilot's fence (the container less 1 m per wall) as a polygon")
    args = p.parse_args(argv)
    mission_model = parse_mission(EMPTY_BOX)
    with tempfile.TemporaryDirectory(prefix="snakefly-fidelity-") as tmp:
        mission = Path(tmp) / "empty.yaml"
        mission.write_text(EMPTY_BOX, encoding="utf-8")
        common = ["--mission", str(mission), "--seed", str(args.seed), "--speed", args.speed]
        common += [a for kv in args.param for a in ("--param", kv)]
        if args.autopilot == "px4":
            instance = free_instance(1)
            port, sysid = px4_ports(instance)["offboard_remote"], instance + 1
            extra = ["--autopilot", "px4", "--px4-instance", str(instance)] + (["--px4", args.px4] if args.px4 else [])
        else:
            port, sysid = _free_udp_port(), 1
            extra = ["--offboard-port", str(_free_udp_port()), "--offboard-remote-port", str(port), "--no-gcs"]
        with SitlProcess(common + extra, startup_timeout_s=90) as sitl:
            result = fly(port, sysid, mission_model, fenced=args.autopilot == "builtin", upload=args.upload_fence,
                         console=sitl.output)
            sitl.stop()
        crashes = [line.strip() for line in sitl.output if "Crash detected" in line]
    result = {"autopilot": args.autopilot, "seed": args.seed, "speed": args.speed,
              "upload_fence": args.upload_fence, "params_set": args.param, **result, "crash": crashes or None}
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
