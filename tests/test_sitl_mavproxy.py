"""MAVProxy, driven by a script, flies `python -m sim.sitl` over the SITL's ground-station link.

This proves that the ground station users script today (PyPI `MAVProxy`, `mavproxy.py`, headless: no
console, no map, no display) connects to the SITL's GCS link as to PX4 SITL's (`--master=udpin:...`),
recognises a PX4 quadrotor (its mode names come from the HEARTBEAT's PX4 custom mode), and that its
commands fly it: set the mode (Hold), `arm throttle`, `takeoff ALT`, land; and that the SITL's ground
truth (`--log DIR`, sim.world.truth_log) shows the vehicle climbed to the commanded altitude and came back
down disarmed, without a crash.

How MAVProxy is driven: through its standard input, one command at a time, each step waiting for what
MAVProxy prints (its COMMAND_ACK lines, "Mode ...", "ARMED", the autopilot's STATUSTEXT as "AP: ...").
`--cmd` cannot do it: it runs all its commands at once at start-up, before the vehicle has a position,
and MAVProxy has no command that waits. Closing its standard input ends MAVProxy.

Two things a MAVProxy user meets with PX4, encoded here:
- `mode LOITER` (and every `mode NAME`) fails for any PX4 autopilot in MAVProxy 1.8.75 with pymavlink
  2.4.50: "ERROR in command ['LOITER']: required argument is not a float" (pymavlink's PX4 mode map holds
  (base, main, sub) tuples and MAVProxy passes the tuple as param1). The script sets modes with
  `long DO_SET_MODE 1 MAIN SUB`: MAV_CMD_DO_SET_MODE with PX4's custom-mode numbers, what `mode` means.
- `takeoff ALT` puts ALT in NAV_TAKEOFF's param7, which PX4 reads as AMSL (ArduPilot: relative). The
  script takes off to home's AMSL altitude (from MAVProxy's HOME_POSITION) + TAKEOFF_ABOVE_HOME_M.
  (`takeoff 3` climbs to MIS_TAKEOFF_ALT instead, with "Using minimum takeoff altitude: 2.50 m", as PX4's
  navigator does and so this SITL: tests/test_autopilot.py.)

Real parts only: the SITL is a child process in real time, MAVProxy another, UDP on 127.0.0.1 with free
ports. Every wait is bounded and the whole flight has FLIGHT_TIMEOUT_S; MAVProxy is killed if it does
not exit.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from sitl_fixtures import free_udp_port, write_empty_mission

from sim.sitl.runner import SitlProcess
from sim.world.truth_log import read_truth_log

FLIGHT_TIMEOUT_S = 60.0
TAKEOFF_ABOVE_HOME_M = 3.0
PX4_MAIN_AUTO, PX4_SUB_LOITER = 4, 3  # PX4's custom mode numbers (docs/sitl.md): AUTO.LOITER is Hold
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1


def _mavproxy_command() -> list[str]:
    """`mavproxy.py` of the Python that runs the tests (it installs beside it as a script)."""
    script = Path(sys.executable).with_name("mavproxy.py")
    # A test requirement (pip install MAVProxy): missing, this test fails instead of skipping.
    assert script.exists(), f"mavproxy.py not found beside {sys.executable}: pip install MAVProxy"
    return [sys.executable, str(script)]


class MavProxyScript:
    """A `mavproxy.py` child process fed commands on stdin; its output is kept line by line."""

    def __init__(self, master_port: int, state_dir: Path, deadline: float) -> None:
        state_dir.mkdir(parents=True, exist_ok=True)
        env = {k: v for k, v in os.environ.items() if k != "DISPLAY"}  # prove it needs none
        env["HOME"] = str(state_dir)  # no user's ~/.mavinit.scr or ~/.mavproxy in the test
        self.deadline = deadline
        self.lines: list[str] = []
        self._changed = threading.Condition()
        self.proc = subprocess.Popen(
            [*_mavproxy_command(), f"--master=udpin:127.0.0.1:{master_port}", f"--state-basedir={state_dir}"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1,
            cwd=state_dir, env=env)
        self._reader = threading.Thread(target=self._read, name="mavproxy-output", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            with self._changed:
                self.lines.append(line.rstrip("\n"))
                self._changed.notify_all()

    def transcript(self) -> str:
        with self._changed:
            return "\n".join(self.lines)

    def send(self, command: str) -> int:
        """Type `command`; returns the output position from which to look for its effects."""
        with self._changed:
            mark = len(self.lines)
            self.lines.append(f">>> {command}")
        assert self.proc.stdin is not None
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()
        return mark + 1

    def expect(self, pattern: str, since: int, timeout_s: float, what: str) -> re.Match[str]:
        """The first output line from position `since` on that matches `pattern`, within `timeout_s`."""
        regex = re.compile(pattern)
        end = min(time.monotonic() + timeout_s, self.deadline)
        with self._changed:
            while True:
                for line in self.lines[since:]:
                    found = regex.search(line)
                    if found is not None:
                        return found
                since = len(self.lines)
                left = end - time.monotonic()
                if left <= 0 or self.proc.poll() is not None:
                    break
                self._changed.wait(min(left, 0.5))
        raise AssertionError(f"MAVProxy: no {what} (/{pattern}/) within {timeout_s} s or the deadline; transcript:\n"
                             + self.transcript())

    def command_until_accepted(self, command: str, ack_name: str, timeout_s: float) -> None:
        """Send `command` until MAVProxy prints its COMMAND_ACK ACCEPTED (the vehicle may not be ready yet)."""
        end = time.monotonic() + timeout_s
        while True:
            mark = self.send(command)
            ack = self.expect(rf"Got COMMAND_ACK: {ack_name}: (\w+)", mark, 5, f"COMMAND_ACK of {ack_name}")
            if ack.group(1) == "ACCEPTED":
                return
            if time.monotonic() > min(end, self.deadline):
                raise AssertionError(f"MAVProxy: {command!r} answered {ack.group(1)}; transcript:\n"
                                     + self.transcript())
            time.sleep(1.0)

    def close(self) -> int:
        """End MAVProxy by closing its stdin (EOF quits it); kill it if it does not exit."""
        if self.proc.poll() is None:
            try:
                assert self.proc.stdin is not None
                self.proc.stdin.close()
            except OSError:
                pass
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self._reader.join(5)
        return int(self.proc.returncode)


def _home_altitude_amsl_m(mavproxy: MavProxyScript) -> float:
    """Home's AMSL altitude as MAVProxy received it (HOME_POSITION.altitude in mm), polled until it came."""
    end = time.monotonic() + 30
    while True:
        mark = mavproxy.send("status HOME_POSITION")
        try:
            found = mavproxy.expect(r"HOME_POSITION \{.*\baltitude : (-?\d+)", mark, 1.0, "HOME_POSITION")
            return int(found.group(1)) / 1000.0
        except AssertionError:
            if time.monotonic() > min(end, mavproxy.deadline):
                raise


def _fly(mavproxy: MavProxyScript) -> float:
    """The checklist. Returns the take-off altitude above home that was commanded."""
    # Connect: MAVProxy waits for the autopilot's HEARTBEAT and names the PX4 mode it boots in (Hold).
    mavproxy.expect(r"online system 1", 0, 20, "vehicle online")
    mavproxy.expect(r"Mode LOITER", 0, 10, "PX4 mode name from the HEARTBEAT")
    home_amsl_m = _home_altitude_amsl_m(mavproxy)

    # Set mode: Hold (AUTO.LOITER), as `mode LOITER` would if it worked for PX4.
    mark = mavproxy.send(f"long DO_SET_MODE {MAV_MODE_FLAG_CUSTOM_MODE_ENABLED} {PX4_MAIN_AUTO} {PX4_SUB_LOITER}")
    mavproxy.expect(r"Got COMMAND_ACK: DO_SET_MODE: ACCEPTED", mark, 5, "DO_SET_MODE accepted")

    # Arm (retried while the pre-arm checks still refuse, e.g. the estimator not yet converged).
    mark = len(mavproxy.lines)
    mavproxy.command_until_accepted("arm throttle", "COMPONENT_ARM_DISARM", 20)
    mavproxy.expect(r"\bARMED\b", mark, 5, "ARMED")

    # Take off: PX4 reads NAV_TAKEOFF's param7 as AMSL.
    mark = mavproxy.send(f"takeoff {home_amsl_m + TAKEOFF_ABOVE_HOME_M:.2f}")
    mavproxy.expect(r"Got COMMAND_ACK: NAV_TAKEOFF: ACCEPTED", mark, 5, "NAV_TAKEOFF accepted")
    mavproxy.expect(r"Mode TAKEOFF", mark, 5, "mode TAKEOFF")
    mavproxy.expect(r"AP: Takeoff complete", mark, 25, "take-off complete")
    mavproxy.expect(r"Mode LOITER", mark, 5, "Hold after take-off")
    time.sleep(3.0)  # the take-off is complete NAV_MC_ALT_RAD (0.8 m) below its altitude: Hold climbs the rest

    # Land here (NaN latitude/longitude/altitude: the current position, as PX4 reads NAV_LAND).
    mark = mavproxy.send("long NAV_LAND 0 0 0 nan nan nan nan")
    mavproxy.expect(r"Got COMMAND_ACK: NAV_LAND: ACCEPTED", mark, 5, "NAV_LAND accepted")
    mavproxy.expect(r"Mode LAND", mark, 5, "mode LAND")
    mavproxy.expect(r"AP: Landing detected", mark, 30, "touchdown")
    mavproxy.expect(r"\bDISARMED\b", mark, 15, "auto-disarm")
    return TAKEOFF_ABOVE_HOME_M


def test_mavproxy_script_flies_the_sitl_over_the_gcs_link(tmp_path: Path) -> None:
    mission = write_empty_mission(tmp_path)
    gcs_remote = free_udp_port()
    log_dir = tmp_path / "truth"
    args = ["--mission", str(mission), "--speed", "1", "--seed", "7", "--log", str(log_dir),
            "--offboard-port", str(free_udp_port()), "--offboard-remote-port", str(free_udp_port()),
            "--gcs-port", str(free_udp_port()), "--gcs-remote-port", str(gcs_remote)]
    with SitlProcess(args) as sitl:
        mavproxy = MavProxyScript(gcs_remote, tmp_path / "mavproxy", time.monotonic() + FLIGHT_TIMEOUT_S)
        try:
            takeoff_m = _fly(mavproxy)
        finally:
            mavproxy.close()
        code = sitl.stop()
    out = "".join(sitl.output)
    assert code == 0, out
    transcript = mavproxy.transcript()
    assert "Traceback" not in transcript, transcript
    # MAVProxy logged the flight as a .tlog (what `snakefly replay --tlog` reads).
    assert any(p.stat().st_size > 0 for p in (tmp_path / "mavproxy").rglob("*.tlog")), transcript
    # The SITL's ground truth: it climbed to the commanded altitude, came down, disarmed, never crashed.
    (log_path,) = log_dir.glob("*.csv")
    truth = read_truth_log(log_path)
    altitude_m = -truth.position_ned_m[:, 2]
    assert truth.armed.any() and not truth.armed[-1] and not truth.crashed.any()
    assert altitude_m.max() == pytest.approx(takeoff_m, abs=0.4), altitude_m.max()
    assert altitude_m[-1] < 0.3, altitude_m[-1]
    first_armed = int(truth.armed.argmax())
    assert altitude_m[first_armed] < 0.3  # it took off from the ground after arming
