"""The SITL's console: `python -m sim.sitl` prints one line per event, with simulated time, as it happens.

Real parts only: the SITL runs as the command line in a child process (JSBSim, the Autopilot, UDP on
127.0.0.1) and a plain pymavlink client flies it in lockstep (so the flights do not depend on how busy
the machine is). The child's stdout is read through a pipe *without* PYTHONUNBUFFERED (unlike
`SitlProcess`), so a console line that is not flushed when it is printed would not arrive in time.
Every wait is bounded: a broken SITL fails the test within about a minute.
"""

from __future__ import annotations

import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from sitl_fixtures import (
    HOLD_MODE,
    OFFBOARD_MODE,
    POSCTL_MODE,
    WireClient,
    free_udp_port,
    mavlink2,
    write_empty_mission,
)

from sim.sitl.cli import console_line
from sim.sitl.runner import READY_LINE

M = mavlink2
ROOT = Path(__file__).resolve().parent.parent
CONSOLE_LINE = re.compile(r"^\[\s*(\d+\.\d{3}) s\] ([A-Z]+) +(\S.*)$")
PX4_OFFBOARD = OFFBOARD_MODE
PX4_HOLD = HOLD_MODE

# Two obstacles, the second one (obstacles[1], a cylinder) straight ahead of the take-off point, the first
# (a sphere) off to the side: the crash line must name the one that was hit, not the first nor the nearest
# to the start.
OBSTACLE_MISSION_YAML = """\
name: console_test_obstacles
description: A cylinder ahead of the take-off point, a sphere to one side.
container: {length_m: 20.0, width_m: 12.0, height_m: 8.0}
route: {start: [2.0, 0.0, 3.0], goal: [18.0, 0.0, 3.0], goal_radius_m: 1.0}
obstacles:
  - {shape: sphere, center: [4.0, 4.0, 3.0], radius_m: 1.0}
  - {shape: cylinder, center: [7.0, 0.0], radius_m: 1.0, height_m: 8.0}
"""


class ConsoleSitl:
    """`python -m sim.sitl ARGS` (lockstep, offboard link only) with its output collected line by line."""

    def __init__(self, mission: Path, remote_port: int, *extra: str) -> None:
        env = dict(os.environ)
        env.pop("PYTHONUNBUFFERED", None)  # the console must flush by itself
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH", "")) if p)
        args = ["--mission", str(mission), "--speed", "max", "--lockstep", "--seed", "3", "--no-gcs",
                "--offboard-port", "0", "--offboard-remote-port", str(remote_port), *extra]
        self.proc = subprocess.Popen([sys.executable, "-m", "sim.sitl", *args], stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, cwd=ROOT, env=env)
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))

    def wait_line(self, text: str, timeout_s: float = 30.0) -> str:
        """The first output line containing `text`, waiting for it while the SITL runs."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for line in list(self.lines):
                if text in line:
                    return line
            if self.proc.poll() is not None and not self._reader.is_alive():
                break
            time.sleep(0.02)
        raise AssertionError(f"no line with {text!r} within {timeout_s} s; output:\n" + "\n".join(self.lines))

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self._reader.join(5)

    def events(self) -> list[tuple[float, str, str]]:
        """(simulated time s, severity, text) of every console line so far."""
        out = []
        for line in self.lines:
            m = CONSOLE_LINE.match(line)
            if m:
                out.append((float(m.group(1)), m.group(2), m.group(3)))
        return out


def _event(events: list[tuple[float, str, str]], text: str) -> tuple[float, str, str]:
    found = [e for e in events if e[2] == text]
    assert found, f"no console line {text!r}; console: {events}"
    return found[0]


def _boot_and_take_off(sitl: ConsoleSitl, c: WireClient) -> float:
    """As a lockstep client: boot, arm, take off to the hold; returns the simulated time of the arm command."""
    sitl.wait_line(READY_LINE, 60)
    c.lockstep_advance(0.0)
    assert c.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HEARTBEAT, 50_000) == M.MAV_RESULT_ACCEPTED
    c.lockstep_advance(3.0)  # GPS fix and estimator
    armed_at = c.boundary_ns / 1e9
    assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    # Flushed at once: the line is there while the SITL still holds at this lockstep boundary.
    sitl.wait_line("Armed by external command", 10)
    assert c.command(M.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 7)) == M.MAV_RESULT_ACCEPTED
    c.lockstep_advance(c.sim_time_s + 10.0)  # spool-up, ramp and climb as PX4's take-off: about 8.5 s
    assert c.position_ned()[2] < -2.2 and c.px4_mode() == PX4_HOLD
    return armed_at


def _enter_offboard(c: WireClient, velocity_ned: tuple[float, float, float]) -> None:
    def stream(t_s: float) -> None:
        c.send_velocity_ned(*velocity_ned, time_boot_ms=round(t_s * 1000))

    c.lockstep_advance(c.sim_time_s + 0.2, stream)
    assert c.command(M.MAV_CMD_DO_SET_MODE, 1, 6) == M.MAV_RESULT_ACCEPTED
    c.lockstep_advance(c.sim_time_s + 0.2, stream)
    assert c.px4_mode() == PX4_OFFBOARD


def _fly_until_disarmed(c: WireClient, velocity_ned: tuple[float, float, float] | None, within_s: float) -> None:
    def stream(t_s: float) -> None:
        if velocity_ned is not None:
            c.send_velocity_ned(*velocity_ned, time_boot_ms=round(t_s * 1000))

    end = c.sim_time_s + within_s
    while c.armed():
        assert c.sim_time_s < end, f"still armed {within_s} s later; texts {c.status_texts}"
        c.lockstep_advance(c.sim_time_s + 0.2, stream)


def test_console_tells_arming_modes_take_off_failsafe_landing_and_disarming(tmp_path: Path) -> None:
    remote = free_udp_port()
    sitl = ConsoleSitl(write_empty_mission(tmp_path), remote)
    c = WireClient(remote)
    try:
        armed_at = _boot_and_take_off(sitl, c)
        _enter_offboard(c, (0.0, 0.0, 0.0))
        c.lockstep_advance(c.sim_time_s + 2.0)  # no setpoints: the offboard-loss failsafe's Position mode holds
        assert c.px4_mode() == POSCTL_MODE
        land_at = c.boundary_ns / 1e9
        assert c.command(M.MAV_CMD_NAV_LAND) == M.MAV_RESULT_ACCEPTED
        _fly_until_disarmed(c, None, 20.0)
        disarmed_seen_s = c.sim_time_s
    finally:
        c.close()
        sitl.stop()
    events = sitl.events()
    texts = [e[2] for e in events]
    expected = ["Armed by external command", "Mode: AUTO_TAKEOFF", "Takeoff complete", "Mode: AUTO_LOITER",
                "Mode: OFFBOARD", "Failsafe activated: no offboard signal", "Mode: POSCTL", "Mode: AUTO_LAND",
                "Landing detected", "Disarmed by landing"]
    it = iter(texts)
    assert all(t in it for t in expected), f"not in this order: {expected}; console: {events}"
    times = [e[0] for e in events]
    assert times == sorted(times), events
    # Simulated times, not wall times: each line at the moment of its event.
    armed = _event(events, "Armed by external command")
    assert armed[1] == "INFO" and abs(armed[0] - armed_at) < 0.05, (armed, armed_at)
    assert abs(_event(events, "Mode: AUTO_LAND")[0] - land_at) < 0.05
    failsafe = _event(events, "Failsafe activated: no offboard signal")
    assert failsafe[1] == "CRITICAL"
    landed, disarmed = _event(events, "Landing detected"), _event(events, "Disarmed by landing")
    assert abs(disarmed[0] - landed[0] - 2.0) < 0.05  # COM_DISARM_LAND
    assert disarmed[0] <= disarmed_seen_s + 0.05
    # The console line is the status text's, formatted by the SITL.
    assert f"{console_line(*_raw(disarmed))}" in sitl.lines


def _raw(event: tuple[float, str, str]) -> tuple[float, int, str]:
    return event[0], {"INFO": 6, "CRITICAL": 2, "WARNING": 4}[event[1]], event[2]


def test_console_names_the_obstacle_a_crash_hit(tmp_path: Path) -> None:
    mission = tmp_path / "console_test_obstacles.yaml"
    mission.write_text(OBSTACLE_MISSION_YAML, encoding="utf-8")
    remote = free_udp_port()
    sitl = ConsoleSitl(mission, remote)
    c = WireClient(remote)
    try:
        _boot_and_take_off(sitl, c)
        _enter_offboard(c, (1.5, 0.0, 0.0))
        _fly_until_disarmed(c, (1.5, 0.0, 0.0), 15.0)  # north = mission x: into the cylinder
        line = sitl.wait_line("Crash detected", 10)
        for _ in range(10):  # the STATUSTEXT that went out with the crash
            c.poll(0.05)
    finally:
        c.close()
        sitl.stop()
    assert line.endswith("] CRITICAL Crash detected: collision with obstacles[1] (cylinder)"), line
    crash = _event(sitl.events(), "Crash detected: collision with obstacles[1] (cylinder)")
    disarm = _event(sitl.events(), "Disarmed by crash")
    assert disarm[0] == crash[0] and disarm[1] == "CRITICAL"
    # On the wire the text stays PX4's short one; the detail is the console's.
    assert "Crash detected" in c.status_texts, c.status_texts


def test_console_tells_a_geofence_breach_and_a_crash_into_the_wall(tmp_path: Path) -> None:
    remote = free_udp_port()
    # GF_ACTION 1: warn only, so the vehicle flies on into the wall.
    sitl = ConsoleSitl(write_empty_mission(tmp_path), remote, "--param", "GF_ACTION=1")
    c = WireClient(remote)
    try:
        _boot_and_take_off(sitl, c)
        _enter_offboard(c, (0.0, 2.0, 0.0))  # east = mission -y: the wall 10 m away
        _fly_until_disarmed(c, (0.0, 2.0, 0.0), 20.0)
        sitl.wait_line("Crash detected", 10)
    finally:
        c.close()
        sitl.stop()
    events = sitl.events()
    fence = _event(events, "Geofence violated")
    crash = _event(events, "Crash detected: collision with wall")
    assert fence[1] == crash[1] == "CRITICAL" and fence[0] < crash[0]
