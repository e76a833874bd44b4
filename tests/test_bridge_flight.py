"""The bridge flies the real SITL over UDP on 127.0.0.1: the whole checklist, its logs, and its failures.

Nothing is mocked: the SITL is `python -m sim.sitl` (JSBSim, the PX4-like autopilot, real sockets), the
bridge is `fly` (lab/cli.py) or `bridge` (bridge/cli.py) as its own process, and the actors are real ONNX
models run by onnxruntime. The actors here are tiny hand-built ONNX graphs (onnx.helper) with a real bundle manifest:
a constant action (fly forward), NaN, so that each path is exercised on purpose; the untrained actor of
`policy.export` is flown by `snakefly fly --policy untrained` in `test_fly_untrained_policy`.
"""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from bundles import write_constant_bundle

from bridge import cli
from bridge.mission_log import frame_source, read_policy_log, read_tlog
from harness.faultproxy import Direction, FaultProxy, FaultProxyConfig
from sim.mavlink.px4 import VELOCITY_YAW_TYPE_MASK
from sim.world.truth_log import read_truth_log

ROOT = Path(__file__).resolve().parent.parent

# An obstacle-free corridor: flying straight forward reaches the goal.
OPEN_MISSION_YAML = """\
name: bridge_test_open
description: Obstacle-free container for the bridge flight tests.
container: {length_m: 30.0, width_m: 12.0, height_m: 10.0}
route: {start: [2.0, 0.0, 3.0], goal: [12.0, 0.0, 3.0], goal_radius_m: 1.0}
obstacles: []
trials: {count: 1, time_limit_s: 30.0}
"""


def run_cli(*argv: str) -> tuple[int, str, str]:
    """`python -m lab.cli ARGV` (fly) or `python -m bridge.cli ARGV` (bridge) as a user runs it; (exit code, stdout,
    stderr)."""
    module = "bridge.cli" if argv[0] == "bridge" else "lab.cli"
    proc = subprocess.run([sys.executable, "-m", module, *argv], capture_output=True, text=True, cwd=ROOT,
                          timeout=180)
    return proc.returncode, proc.stdout, proc.stderr


def fly_json(*argv: str) -> tuple[int, dict, str]:
    code, out, err = run_cli("fly", "--json", *argv)
    lines = [ln for ln in out.splitlines() if ln.strip()]
    assert len(lines) == 1, f"--json must print exactly one line, got {out!r}; stderr: {err[-3000:]}"
    return code, json.loads(lines[0]), err


def tlog_messages(path: Path) -> list[tuple[int, tuple[int, int], object]]:
    """(unix µs, (sys, comp), decoded message) of every tlog record, decoded with pymavlink."""
    from pymavlink.dialects.v20 import common as mavlink2

    parser = mavlink2.MAVLink(None, 0, 0)
    parser.robust_parsing = True
    out = []
    for rec in read_tlog(path):
        for msg in parser.parse_buffer(rec.frame) or []:
            out.append((rec.unix_time_us, frame_source(rec.frame), msg))
    return out


@pytest.fixture(scope="module")
def open_mission(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("missions") / "bridge_test_open.yaml"
    path.write_text(OPEN_MISSION_YAML, encoding="utf-8")
    return path


@pytest.fixture(scope="module")
def forward_bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_constant_bundle(tmp_path_factory.mktemp("bundles") / "forward.snakefly", (0.75, 0.0))


@pytest.fixture(scope="module")
def success_flight(tmp_path_factory: pytest.TempPathFactory, open_mission: Path, forward_bundle: Path) \
        -> tuple[int, dict, Path]:
    """One `fly --json` of the forward actor down the open corridor: the success path, shared by tests."""
    log_dir = tmp_path_factory.mktemp("fly_open")
    code, summary, _err = fly_json("--mission", str(open_mission), "--policy", str(forward_bundle),
                                  "--log-dir", str(log_dir))
    return code, summary, log_dir


# ---------------------------------------------------------------------------------------------------
# The whole checklist
# ---------------------------------------------------------------------------------------------------


def test_fly_forward_actor_reaches_the_goal(success_flight: tuple[int, dict, Path]) -> None:
    code, summary, log_dir = success_flight
    for key in cli.REQUIRED_JSON_KEYS:
        assert key in summary, f"--json lacks {key}"
    assert summary["bridge"]["outcome"] == "arrived", summary["bridge"]
    assert summary["success"] is True and summary["collided"] is False
    assert code == 0
    assert summary["metrics_source"] == "SITL ground truth"
    # A straight line at constant speed: no curvature to speak of, all progress collinear. (The bridge hands over
    # at rest at the start, as the env's episodes begin, not while Hold still finishes the take-off's climb.)
    assert summary["avg_curvature_per_m"] is not None and summary["avg_curvature_per_m"] < 0.1, \
        summary["avg_curvature_per_m"]
    assert summary["cac_percent"] > 90.0
    assert summary["bridge"]["landed"] and summary["bridge"]["disarmed"]
    assert Path(summary["log_dir"]) == log_dir
    for key in ("tlog", "policy_log", "truth_log", "plot"):
        assert Path(summary[key]).is_file() and Path(summary[key]).stat().st_size > 0, key
    assert Path(summary["plot"]).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_checklist_order_and_modes(success_flight: tuple[int, dict, Path]) -> None:
    _, summary, log_dir = success_flight
    events = [e["event"] for e in read_policy_log(log_dir).events]
    order = ["connected", "healthy", "armed", "took_off", "offboard", "at_start", "route_start", "route_end",
             "hold_commanded", "land", "disarmed", "end"]
    positions = [events.index(name) for name in order if name != "hold_commanded"]
    assert positions == sorted(positions), events
    modes = [m for _, m in summary["bridge"]["mode_changes"]]
    for expected in ("AUTO.TAKEOFF", "OFFBOARD", "AUTO.LOITER", "AUTO.LAND"):
        assert expected in modes, modes
    assert modes.index("AUTO.TAKEOFF") < modes.index("OFFBOARD") < modes.index("AUTO.LAND")


def test_policy_log_has_every_step(success_flight: tuple[int, dict, Path]) -> None:
    _, summary, log_dir = success_flight
    plog = read_policy_log(log_dir)
    steps = plog.steps
    assert len(steps) == summary["bridge"]["steps"] > 20
    rate = plog.meta["policy_rate_hz"]
    dt = np.diff([s["t_vehicle_s"] for s in steps])
    assert np.all(dt > 0) and abs(float(np.median(dt)) - 1.0 / rate) < 0.03
    first = steps[0]
    for key in ("ekf", "actor", "setpoint", "watchdog", "depth_index", "quaternion_wxyz", "latency_us"):
        assert key in first
    assert len(first["ekf"]["covariance_diagonal"]) == 9 and first["ekf"]["test_ratios"]
    assert first["actor"]["action"] == pytest.approx([0.75, 0.0])
    stack = plog.depth_of(first)
    assert stack is not None and stack.shape == (4, 24, 32) and stack.dtype == np.uint8
    # The actor's setpoints are the env's mapping at the logged EKF position (policy.action), rate-limited.
    from policy.action import ActionConfig, action_to_setpoint
    from sim.world.mission import Route
    from sim.world.route import RouteFrame

    route = RouteFrame.from_route(Route(**plog.meta["mission"]["route"]))
    steady = [s for s in steps[20:] if s["setpoint"]["kind"] == "actor" and not s["setpoint"]["clamped"]]
    assert steady, "no unclamped actor setpoints in the steady part of the flight"
    for s in steady[:10]:
        expected = action_to_setpoint(s["actor"]["action"], s["ekf"]["position_ned_m"], route,
                                      ActionConfig(speed_limit_mps=2.0))
        assert s["setpoint"]["velocity_ned_mps"] == pytest.approx(expected.velocity_ned_mps.tolist(), abs=1e-9)


def test_capture_steps_head_straight_at_the_goal(success_flight: tuple[int, dict, Path]) -> None:
    """Inside the goal ball but outside the acceptance radius the setpoint goes straight at the goal, slowly."""
    from bridge.config import FlightConfig
    from sim.world.frames import mission_to_ned

    _, _, log_dir = success_flight
    plog = read_policy_log(log_dir)
    route = plog.meta["mission"]["route"]
    goal_ned = mission_to_ned(route["goal"])
    flight = FlightConfig()
    capture = [s for s in plog.steps if s["setpoint"]["kind"] == "capture"]
    for s in capture:
        rel = goal_ned - np.asarray(s["ekf"]["position_ned_m"])
        distance = float(np.linalg.norm(rel))
        assert route["goal_radius_m"] - flight.arrival_margin_m < distance <= route["goal_radius_m"]
        v = np.asarray(s["setpoint"]["velocity_ned_mps"][:2])
        assert float(np.linalg.norm(v)) <= flight.capture_speed_mps + 1e-9
        assert float(v @ rel[:2]) / (float(np.linalg.norm(v)) * float(np.linalg.norm(rel[:2]))) > 0.999
    # The route ends on arrival, never on a capture step.
    assert plog.steps[-1]["arrival"] is not None and plog.steps[-1]["setpoint"]["kind"] == "zero"


def test_fly_json_has_the_setpoint_metrics_of_the_logged_setpoints(success_flight: tuple[int, dict, Path]) -> None:
    """The three setpoint metrics of --json: of the setpoints the policy log recorded, over the truth's segment."""
    from bridge.flight_result import FlightResult
    from lab.truth import truth_segment
    from sim.world.mission import Route
    from sim.world.setpoint_metrics import SETPOINT_METRICS, setpoint_metrics

    _, summary, log_dir = success_flight
    plog = read_policy_log(log_dir)
    route = Route(**plog.meta["mission"]["route"])
    b = summary["bridge"]
    segment, _ = truth_segment(Path(summary["truth_log"]), FlightResult(
        route_start_vehicle_s=b["route_start_vehicle_s"], route_end_vehicle_s=b["route_end_vehicle_s"]), route)
    setpoints = cli.flight_setpoints(log_dir, segment)
    assert 20 < setpoints.steps < len(plog.steps)  # the arrival step's zero setpoint is not the actor's
    assert setpoints.t_s[-1] <= segment.t_s[-1] + 1e-9
    expected = setpoint_metrics(setpoints, route)
    for key in SETPOINT_METRICS:
        assert summary[key] == pytest.approx(expected[key], abs=1e-12), key
    # A constant action: the horizontal setpoint holds still but for the few capture steps at the goal.
    assert summary["mean_setpoint_change_mps"] < 0.05 and summary["p95_setpoint_change_mps"] < 0.05
    assert 0.0 <= summary["lateral_power_above_1hz"] <= 1.0


def test_tlog_reads_with_mavlogdump(success_flight: tuple[int, dict, Path]) -> None:
    _, summary, _ = success_flight
    tlog = summary["tlog"]
    modes = subprocess.run([sys.executable, _mavlogdump(), "--types", "HEARTBEAT", "--source-component", "1",
                            "--format", "json", tlog], capture_output=True, text=True, timeout=60)
    assert modes.returncode == 0, modes.stderr
    custom_modes = [json.loads(line)["data"]["custom_mode"] for line in modes.stdout.splitlines()]
    assert custom_modes, "mavlogdump found no autopilot HEARTBEAT in the tlog"
    main_modes = [(m >> 16) & 0xFF for m in custom_modes]
    changes = [m for i, m in enumerate(main_modes) if i == 0 or m != main_modes[i - 1]]
    assert 6 in changes and 4 in changes, changes  # OFFBOARD and AUTO (takeoff, loiter, land)
    setpoints = subprocess.run([sys.executable, _mavlogdump(), "--types", "SET_POSITION_TARGET_LOCAL_NED", tlog],
                               capture_output=True, text=True, timeout=60)
    assert setpoints.returncode == 0, setpoints.stderr
    lines = [ln for ln in setpoints.stdout.splitlines() if "SET_POSITION_TARGET_LOCAL_NED" in ln]
    assert len(lines) >= summary["bridge"]["steps"]
    assert any(f"type_mask : {VELOCITY_YAW_TYPE_MASK}" in ln for ln in lines)  # as MAVSDK sends them


def _mavlogdump() -> str:
    import shutil

    found = shutil.which("mavlogdump.py")
    assert found is not None, "mavlogdump.py (installed with pymavlink) is not on PATH"
    return found


def test_fly_untrained_actor_into_obstacles(tmp_path: Path) -> None:
    """ts1 with the actor that flies straight: it meets the first prism; the pipeline reports the collision."""
    bundle = write_constant_bundle(tmp_path / "forward.snakefly", (0.5, 0.0))
    code, summary, err = fly_json("--mission", "ts1", "--policy", str(bundle), "--log-dir", str(tmp_path / "log"))
    assert code == 1, err[-2000:]
    assert summary["collided"] is True and summary["success"] is False
    assert summary["bridge"]["outcome"] == "collision", summary["bridge"]
    truth = read_truth_log(summary["truth_log"])
    assert truth.collision_time_s is not None
    assert Path(summary["plot"]).is_file()
    assert summary["avg_acceleration_mps2"] is not None


def test_fly_default_is_the_shipped_actor(tmp_path: Path, open_mission: Path) -> None:
    """Without --policy, `fly` flies the shipped w_smooth and says so."""
    code, summary, err = fly_json("--mission", str(open_mission), "--log-dir", str(tmp_path))
    assert code in (0, 1), err[-3000:]
    assert summary["untrained_policy"] is False and summary["policy"] == "w_smooth (shipped)"
    assert summary["bridge"]["steps"] > 0 and summary["bridge"]["disarmed"]


def test_fly_untrained_policy(tmp_path: Path, open_mission: Path) -> None:
    """`--policy untrained` makes an untrained actor, says so, and flies it through the whole pipeline."""
    code, out, err = run_cli("fly", "--mission", str(open_mission), "--policy", "untrained", "--log-dir",
                             str(tmp_path))
    assert code in (0, 1), err[-3000:]
    assert "UNTRAINED" in out
    summary = json.loads((tmp_path / cli.SUMMARY_NAME).read_text())
    assert summary["untrained_policy"] is True and "UNTRAINED" in summary["policy"]
    assert (tmp_path / cli.UNTRAINED_BUNDLE_NAME).is_file()
    assert summary["bridge"]["steps"] > 0 and summary["bridge"]["disarmed"]


# ---------------------------------------------------------------------------------------------------
# Bad input: clear error, exit 2, nothing armed
# ---------------------------------------------------------------------------------------------------


def test_camera_mismatch_is_refused_before_arming(tmp_path: Path, forward_bundle: Path) -> None:
    code, _out, err = run_cli("fly", "--mission", "ts1", "--policy", str(forward_bundle), "--camera",
                             "width_px=64,height_px=48", "--log-dir", str(tmp_path))
    assert code == 2
    assert "width_px" in err and "32" in err and "64" in err, err
    assert not (tmp_path / "flight.tlog").exists()  # nothing connected, so nothing armed


@pytest.mark.parametrize("argv, needle", [
    (("fly", "--mission", "no_such_mission"), "no_such_mission"),
    (("bridge", "--connect", "udpin:0.0.0.0:99999", "--mission", "ts1", "--policy", "x.snakefly"), "99999"),
    (("bridge", "--connect", "udpin:127.0.0.1:14999", "--mission", "ts1", "--policy", "missing.snakefly"),
     "missing.snakefly"),
])
def test_bad_input_exits_2(argv: tuple[str, ...], needle: str, tmp_path: Path) -> None:
    code, out, err = run_cli(*argv, "--log-dir", str(tmp_path))
    assert code == 2, (out, err)
    assert needle in err


def test_bad_bundle_exits_2(tmp_path: Path) -> None:
    bad = tmp_path / "bad.snakefly"
    bad.write_bytes(b"not a zip")
    code, _out, err = run_cli("fly", "--mission", "ts1", "--policy", str(bad), "--log-dir", str(tmp_path))
    assert code == 2 and "bad.snakefly" in err


# ---------------------------------------------------------------------------------------------------
# Failures in flight
# ---------------------------------------------------------------------------------------------------


def test_nan_actor_holds_and_logs(tmp_path: Path, open_mission: Path) -> None:
    bundle = write_constant_bundle(tmp_path / "nan.snakefly", (math.nan, math.nan))
    code, summary, _err = fly_json("--mission", str(open_mission), "--policy", str(bundle), "--log-dir",
                                  str(tmp_path / "log"))
    assert code == 1
    b = summary["bridge"]
    assert b["outcome"] == "stopped" and "bad actions in a row" in b["reason"], b
    assert b["rejected_actions"] == 3 and b["hold_commanded_unix_us"] is not None
    steps = read_policy_log(tmp_path / "log").steps
    assert [s["setpoint"]["kind"] for s in steps] == ["zero"] * 3
    assert all("not finite" in s["rejected_action"] or "finite" in s["actor"]["error"] for s in steps)
    assert steps[-1]["watchdog"]["trip_reason"] is not None
    modes = [m for _, m in b["mode_changes"]]
    assert modes[modes.index("OFFBOARD") + 1] == "AUTO.LOITER"  # HOLD right after the actor failed
    assert b["landed"]


def _sitl(args: list[str]) -> object:
    from sim.sitl.runner import SitlProcess

    return SitlProcess(args).start()


def _free_port() -> int:
    from sitl_fixtures import free_udp_port

    return free_udp_port()


def test_bridge_killed_midflight_vehicle_fails_safe(tmp_path: Path, open_mission: Path, forward_bundle: Path) -> None:
    """SIGKILL the bridge in OFFBOARD: the SITL leaves OFFBOARD within COM_OF_LOSS_T for Position mode
    (COM_OBL_RC_ACT 0, PX4's default), which holds."""
    from sitl_fixtures import WireClient

    bridge_port, gcs_port = _free_port(), _free_port()
    sitl = _sitl(["--mission", str(open_mission), "--speed", "1", "--offboard-port", "0",
                  "--offboard-remote-port", str(bridge_port), "--gcs-port", "0", "--gcs-remote-port", str(gcs_port)])
    gcs = WireClient(gcs_port)
    proc = subprocess.Popen([sys.executable, "-m", "bridge.cli", "bridge", "--json", "--connect",
                             f"udpin:127.0.0.1:{bridge_port}", "--mission", str(open_mission), "--policy",
                             str(forward_bundle), "--log-dir", str(tmp_path)], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        gcs.mav.heartbeat_send(6, 8, 0, 0, 0)  # the GCS link answers once a client speaks
        deadline = time.monotonic() + 45.0
        actor_steps = 0
        while actor_steps < 10:  # the actor has flown a second
            if proc.poll() is not None or time.monotonic() > deadline:
                stderr = proc.stderr.read().decode(errors="replace") if proc.poll() is not None else ""
                summary = tmp_path / cli.SUMMARY_NAME
                pytest.fail(f"the bridge never reached the actor phase (exit {proc.poll()}); stderr: {stderr[-3000:]}; "
                            f"summary: {summary.read_text()[-2000:] if summary.exists() else None}")
            gcs.poll(0.05)
            log_file = tmp_path / "policy.jsonl"
            actor_steps = log_file.read_text().count('"kind":"step"') if log_file.exists() else 0
        assert gcs.px4_mode()[0] == 6
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        killed_at = gcs.sim_time_s
        hb = gcs.wait_for(lambda m: m.get_type() == "HEARTBEAT" and ((m.custom_mode >> 16) & 0xFF) != 6, 10.0,
                          "the vehicle leaving OFFBOARD")
        left_after_s = gcs.sim_time_s - killed_at
        assert (hb.custom_mode >> 16) & 0xFF == 3 and (hb.custom_mode >> 24) & 0xFF == 0  # POSCTL, as real PX4
        # COM_OF_LOSS_T = 1 s from the last setpoint (sent before the kill); one HEARTBEAT period (1 s) to see it.
        assert left_after_s <= 1.0 + 1.0 + 0.1, left_after_s
        assert gcs.armed()
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(10)
        gcs.close()
        sitl.stop()


def test_telemetry_blackout_commands_hold_within_half_a_second(tmp_path: Path, open_mission: Path,
                                                                forward_bundle: Path) -> None:
    """Telemetry stops reaching the bridge (a fault proxy drops vehicle -> bridge): HOLD within 0.5 s."""
    sitl_port = _free_port()
    sitl = _sitl(["--mission", str(open_mission), "--speed", "1", "--offboard-port", str(sitl_port),
                  "--offboard-remote-port", str(_free_port()), "--no-gcs"])
    proxy = FaultProxy(FaultProxyConfig(target=("127.0.0.1", sitl_port))).start()
    host, port = proxy.listen_address
    proc = subprocess.Popen([sys.executable, "-m", "bridge.cli", "bridge", "--json", "--connect",
                             f"udpout:{host}:{port}", "--mission", str(open_mission), "--policy",
                             str(forward_bundle), "--log-dir", str(tmp_path)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 45.0
        log_file = tmp_path / "policy.jsonl"
        while not (log_file.exists() and log_file.read_text().count('"kind":"step"') >= 10):
            assert time.monotonic() < deadline and proc.poll() is None, "the bridge never reached the actor phase"
            time.sleep(0.05)
        proxy.blackout(2.0, Direction.TO_CLIENT)
        out, _err = proc.communicate(timeout=90)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        proxy.stop()
        sitl.stop()
    summary = json.loads(out.strip().splitlines()[-1])
    b = summary["bridge"]
    assert b["outcome"] == "stopped" and "state stale" in b["reason"], b
    # From the tlog: the last message received before the HOLD command, and the HOLD command itself.
    records = tlog_messages(Path(summary["tlog"]))
    hold_index = next(i for i, (_, src, m) in enumerate(records)
                      if src == (1, 191) and m.get_type() == "COMMAND_LONG" and m.command == 176
                      and int(m.param2) == 4 and int(m.param3) == 3 and i > 0
                      and any(s[1] == (1, 191) and s[2].get_type() == "SET_POSITION_TARGET_LOCAL_NED"
                              and s[2].type_mask == VELOCITY_YAW_TYPE_MASK for s in records[:i]))
    last_rx_us = max(t for t, src, _ in records[:hold_index] if src != (1, 191))
    hold_us = records[hold_index][0]
    assert 0.0 < (hold_us - last_rx_us) / 1e6 <= 0.5, (hold_us - last_rx_us) / 1e6
    # Just before the HOLD: one zero-velocity setpoint.
    before = [m for _, src, m in records[:hold_index] if src == (1, 191)
              and m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    assert (before[-1].vx, before[-1].vy, before[-1].vz) == (0.0, 0.0, 0.0)
    assert b["landed"], "once telemetry came back the bridge should have landed the vehicle"


def test_ctrl_c_holds_then_lands(tmp_path: Path, open_mission: Path, forward_bundle: Path) -> None:
    """SIGINT (Ctrl-C) to `fly` in the actor phase: HOLD, then land; the SITL (own session) flies on meanwhile."""
    proc = subprocess.Popen([sys.executable, "-m", "lab.cli", "fly", "--json", "--speed", "2", "--mission",
                             str(open_mission), "--policy", str(forward_bundle), "--log-dir", str(tmp_path)],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 45.0
        log_file = tmp_path / "policy.jsonl"
        while not (log_file.exists() and log_file.read_text().count('"kind":"step"') >= 5):
            assert time.monotonic() < deadline and proc.poll() is None, "the bridge never reached the actor phase"
            time.sleep(0.02)
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    summary = json.loads(out.strip().splitlines()[-1])
    b = summary["bridge"]
    assert b["outcome"] == "interrupted" and not summary["success"]
    assert b["landed"] and b["disarmed"]
    modes = [m for _, m in b["mode_changes"]]
    assert modes[modes.index("OFFBOARD") + 1:][:2] == ["AUTO.LOITER", "AUTO.LAND"]
    assert proc.returncode == 1
