"""`snakefly replay`: real flights (SITL + bridge over UDP) replayed from their logs, and a tlog of pymavlink.

Nothing is mocked: the flights are `python -m lab.cli fly` as a user runs it (the forward actor of
tests/bundles.py down an open corridor; the untrained LSTM actor of `policy.export` in ts1), and the
foreign tlog is written by pymavlink's own `mavutil` logging (`setup_logfile`) while a plain pymavlink
script flies the SITL. The replay re-runs EKF, renderer and actor and must reproduce every setpoint.
"""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from bundles import write_constant_bundle, write_open_mission
from sitl_fixtures import HOLD_MODE

from bridge.mission_log import read_tlog
from lab.replay import SETPOINT_TOLERANCE_MPS, replay_log, replay_tlog
from lab.report import write_log_report
from policy.bundle import ActorBundle
from sim.world.mission import load_mission, resolve_mission_path

ROOT = Path(__file__).resolve().parent.parent
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def run_cli(*argv: str, timeout_s: float = 180.0) -> tuple[int, str, str]:
    """`python -m lab.cli ARGV`; (exit code, stdout, stderr)."""
    proc = subprocess.run([sys.executable, "-m", "lab.cli", *argv], capture_output=True, text=True, cwd=ROOT,
                          timeout=timeout_s)
    return proc.returncode, proc.stdout, proc.stderr


@pytest.fixture(scope="module")
def workdir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("replay")


@pytest.fixture(scope="module")
def forward_bundle(workdir: Path) -> Path:
    return write_constant_bundle(workdir / "forward.snakefly", (0.75, 0.0))


@pytest.fixture(scope="module")
def open_mission(workdir: Path) -> Path:
    return write_open_mission(workdir)


@pytest.fixture(scope="module")
def forward_flight(workdir: Path, forward_bundle: Path, open_mission: Path) -> Path:
    """The log directory of `snakefly fly` with the forward actor down the open corridor."""
    log_dir = workdir / "fly_forward"
    code, _out, err = run_cli("fly", "--json", "--mission", str(open_mission), "--policy", str(forward_bundle),
                              "--log-dir", str(log_dir))
    assert code == 0, err[-3000:]
    return log_dir


def test_replay_reproduces_every_setpoint_of_a_fly_flight(forward_flight: Path, workdir: Path) -> None:
    replay = replay_log(forward_flight)
    recorded = json.loads((forward_flight / "summary.json").read_text())["bridge"]["steps"]
    assert replay.recorded_steps == recorded > 20
    assert len(replay.steps) == recorded and not replay.problems
    assert replay.max_setpoint_diff_mps <= SETPOINT_TOLERANCE_MPS, replay.max_setpoint_diff_mps
    assert replay.reproduced
    assert all(s.recorded_kind == s.replayed_kind for s in replay.steps)
    assert all(s.depth_equal for s in replay.steps)  # the same renderer at the same EKF pose
    assert max(s.position_diff_m for s in replay.steps) <= 1e-9
    # The setpoints are not trivially equal: the actor flies its 1.5 m/s from the first step (unchanged by the
    # bridge, as in the env), then stops at the goal.
    speeds = [float(np.linalg.norm(s.replayed_velocity_ned_mps[:2])) for s in replay.steps]  # horizontal
    assert speeds[0] == pytest.approx(1.5, abs=1e-6) and max(speeds) == pytest.approx(1.5, abs=1e-6)
    assert speeds[-1] == 0.0
    report = write_log_report(replay, workdir / "report_forward")
    assert report.metrics is not None and report.metrics.success
    flown = json.loads((forward_flight / "summary.json").read_text())
    assert report.metrics.avg_acceleration_mps2 == pytest.approx(flown["avg_acceleration_mps2"], rel=1e-9)
    assert report.metrics_source.startswith("SITL ground truth")
    # The setpoint metrics: of the recorded setpoints over the same segment, so the replay's equal the flight's.
    for key in ("mean_setpoint_change_mps", "p95_setpoint_change_mps", "lateral_power_above_1hz"):
        assert flown[key] is not None, key
        assert getattr(report.metrics, key) == pytest.approx(flown[key], rel=1e-12, abs=1e-15), key


def test_replay_command_writes_the_report(forward_flight: Path, workdir: Path) -> None:
    out = workdir / "cli_report"
    code, stdout, err = run_cli("replay", str(forward_flight), "-o", str(out))
    assert code == 0, err[-3000:]
    assert "largest setpoint difference: 0 m/s" in stdout or "largest setpoint difference: " in stdout
    line = next(ln for ln in stdout.splitlines() if ln.startswith("largest setpoint difference"))
    assert float(line.split(":")[1].split()[0]) <= SETPOINT_TOLERANCE_MPS
    for name in ("top_view.png", "timeseries.png", "depth_strip.png", "setpoints.png"):
        assert (out / name).read_bytes()[:8] == PNG_MAGIC, name
    md = (out / "report.md").read_text()
    assert "REPRODUCED" in md and "avg_acceleration_mps2" in md and "cac_percent" in md
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["reproduced"] is True and metrics["metrics"]["success"] is True
    assert "mean_setpoint_change_mps" in md and metrics["metrics"]["mean_setpoint_change_mps"] is not None
    assert any(ln.startswith("setpoints (bridge's policy log): change per step mean") for ln in stdout.splitlines())


def test_replay_untrained_lstm_actor_in_ts1(workdir: Path) -> None:
    """The real LSTM actor (random weights) over ts1's obstacles, for 4 s of route following."""
    data = yaml.safe_load(resolve_mission_path("ts1").read_text())
    data["trials"]["time_limit_s"] = 4.0
    mission_path = workdir / "ts1_short.yaml"
    mission_path.write_text(yaml.safe_dump(data), encoding="utf-8")
    log_dir = workdir / "fly_ts1"
    code, _out, err = run_cli("fly", "--json", "--mission", str(mission_path), "--log-dir", str(log_dir))
    assert code in (0, 1), err[-3000:]
    replay = replay_log(log_dir)
    assert replay.recorded_steps >= 30 and replay.reproduced, replay.problems
    assert replay.max_setpoint_diff_mps <= SETPOINT_TOLERANCE_MPS
    actions = [s for s in replay.steps if s.action_diff is not None]
    assert len(actions) == replay.recorded_steps and max(s.action_diff for s in actions) <= 1e-6
    assert all(s.depth_equal for s in replay.steps)
    # The depth images see obstacles (not a blank wall of "far"): the replay renders real scenes.
    assert any(int(stack.min()) < 200 for stack in replay.replayed_stacks)


def test_truncated_and_garbage_tlogs_replay_up_to_their_end(forward_flight: Path, workdir: Path) -> None:
    cut = workdir / "cut"
    shutil.copytree(forward_flight, cut)
    tlog = (cut / "flight.tlog").read_bytes()
    # Cut 5 bytes into the frame of the record that holds the file's middle (mid-record, as a crash leaves
    # it); a cut at a fixed offset landed on a record boundary now and then, leaving a clean, shorter tlog.
    offset = 0
    for record in read_tlog(forward_flight / "flight.tlog"):
        if offset + 8 + len(record.frame) > len(tlog) // 2:
            break
        offset += 8 + len(record.frame)
    (cut / "flight.tlog").write_bytes(tlog[:offset + 8 + 5])
    replay = replay_log(cut)
    assert 0 < len(replay.steps) < replay.recorded_steps
    assert all(s.reproduced for s in replay.steps)
    assert any("cut short" in p for p in replay.problems), replay.problems
    assert any("point past the readable tlog" in p for p in replay.problems)
    code, stdout, err = run_cli("replay", str(cut))
    assert code == 1 and "Traceback" not in err, err
    assert "cut short" in stdout and (cut / "replay" / "report.md").is_file()

    garbage = workdir / "garbage"
    shutil.copytree(forward_flight, garbage)
    # Garbage from the middle record on (the route is flown in the tlog's second half: take-off and the way to
    # the start come first).
    (garbage / "flight.tlog").write_bytes(tlog[:offset] + b"\x00\x01 not a tlog record " * 50)
    replay = replay_log(garbage)
    assert 0 < len(replay.steps) < replay.recorded_steps and all(s.reproduced for s in replay.steps)
    assert any("stops being readable" in p for p in replay.problems), replay.problems

    noise = workdir / "noise.tlog"
    noise.write_bytes(bytes(np.random.default_rng(3).integers(0, 256, 4000, dtype=np.uint8)))
    code, stdout, err = run_cli("replay", "--tlog", str(noise), "--mission", "ts1")
    assert code == 1 and "Traceback" not in err, err
    assert "problem:" in stdout


def _log_with_a_local_clock_trip(forward_flight: Path, directory: Path, step: int, edit: str) -> Path:
    """A copy of the flight whose policy log ends at `step`, where the bridge's own clock stopped it:
    `edit` = "stale" (the logged state age over the limit, no actor) or "slow" (a logged inference of 0.2 s)."""
    shutil.copytree(forward_flight, directory)
    lines = (directory / "policy.jsonl").read_text().splitlines()
    out = []
    for line in lines:
        record = json.loads(line)
        if record.get("kind") == "step" and record["step"] > step:
            continue
        if record.get("kind") == "step" and record["step"] == step:
            if edit == "stale":
                record["watchdog"]["state_age_s"] = 0.5
                record["actor"] = None
            else:
                record["actor"]["inference_s"] = 0.2
            record["setpoint"].update(kind="zero", velocity_ned_mps=[0.0, 0.0, 0.0])
        out.append(json.dumps(record))
    (directory / "policy.jsonl").write_text("\n".join(out) + "\n")
    return directory


@pytest.mark.parametrize(("edit", "reason"), [("stale", "state stale: newest fused measurement arrived 0.500 s ago"),
                                              ("slow", "actor inference took 200.0 ms")])
def test_local_clock_decisions_replay_from_the_logged_clock(forward_flight: Path, workdir: Path, edit: str,
                                                            reason: str) -> None:
    # The state age and the inference time are the only inputs a replay cannot measure: it feeds the logged
    # ones to the flight's own watchdog checks, which must stop the same step, with the flight's wording.
    log_dir = _log_with_a_local_clock_trip(forward_flight, workdir / f"clock_{edit}", 12, edit)
    replay = replay_log(log_dir)
    assert replay.recorded_steps == 13 and replay.reproduced, [(s.step, s.recorded_kind, s.replayed_kind)
                                                               for s in replay.steps if not s.reproduced]
    last = replay.steps[-1]
    assert last.replayed_kind == "zero" and last.from_log is not None and last.from_log.startswith(reason)
    assert all(s.from_log is None and s.replayed_kind == "actor" for s in replay.steps[:-1])
    assert (last.depth_equal is None) == (edit == "stale")  # a stale state stops before the actor runs


def test_bad_replay_input_exits_2(workdir: Path) -> None:
    code, _out, err = run_cli("replay", str(workdir / "no_such_flight"))
    assert code == 2 and "no_such_flight" in err
    code, _out, err = run_cli("replay", "--tlog", str(workdir / "x.tlog"))
    assert code == 2 and "--mission" in err
    code, _out, err = run_cli("replay")
    assert code == 2 and "LOG_DIR" in err


def _fly_with_pymavlink_logging(mission: Path, tlog: Path) -> None:
    """A plain pymavlink script (no snakefly client code) flies the SITL; pymavlink writes the tlog.

    The log is a pymavlink `mavlogfile` opened for writing (`mavlink_connection(path, write=True)`),
    fed each received message as pymavlink's mavlogdump.py writes its --output tlogs: an 8-byte time
    stamp (`msg._timestamp`, set by mavutil) and `msg.get_msgbuf()`. (`mavfile.setup_logfile` would be
    the one-liner, but pymavlink 2.4.50's UDP `recv_msg` never writes to it: it logs serial links only.)
    """
    import struct

    from pymavlink import mavutil
    from pymavlink.dialects.v20 import common as mavlink2
    from sitl_fixtures import WireClient, free_udp_port

    from sim.sitl.runner import SitlProcess

    class LoggingClient(WireClient):
        def __init__(self, port: int, out: object) -> None:
            super().__init__(port)
            self.out = out

        def poll(self, timeout_s: float = 0.05) -> object:
            msg = super().poll(timeout_s)
            if msg is not None:
                self.out.write(struct.pack(">Q", int(msg._timestamp * 1.0e6)) + msg.get_msgbuf())
            return msg

    m = mavlink2
    port = free_udp_port()
    tlog.write_bytes(b"")  # mavutil opens an existing path as a log file (else it takes it for a serial port)
    log = mavutil.mavlink_connection(str(tlog), write=True)
    c = LoggingClient(port, log)
    sitl = SitlProcess(["--mission", str(mission), "--speed", "4", "--seed", "2", "--offboard-port", "0",
                        "--offboard-remote-port", str(port), "--no-gcs"])
    try:
        sitl.start()
        c.wait_for(lambda msg: msg.get_type() == "SYS_STATUS"
                   and msg.onboard_control_sensors_health & m.MAV_SYS_STATUS_PREARM_CHECK, 20, "health")
        assert c.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1) == m.MAV_RESULT_ACCEPTED
        nan = math.nan
        assert c.command(m.MAV_CMD_NAV_TAKEOFF, nan, nan, nan, nan, nan, nan, nan) == m.MAV_RESULT_ACCEPTED
        c.wait_for(lambda msg: msg.get_type() == "HEARTBEAT" and c.px4_mode() == HOLD_MODE
                   and -c.position_ned()[2] > 2.2, 30, "take-off done, holding")
        c.send_velocity_ned(0.0, 0.0, 0.0)
        assert c.command(m.MAV_CMD_DO_SET_MODE, 1, 6) == m.MAV_RESULT_ACCEPTED
        c.wait_for(lambda msg: msg.get_type() == "HEARTBEAT" and c.px4_mode()[0] == 6, 5, "OFFBOARD")
        t0 = c.sim_time_s
        next_send = 0.0
        while c.sim_time_s < t0 + 3.0:  # 1 m/s north (along the route) for 3 simulated seconds
            if time.monotonic() >= next_send:
                c.send_velocity_ned(1.0, 0.0, 0.0)
                next_send = time.monotonic() + 0.02
            c.poll(0.005)
        assert c.command(m.MAV_CMD_DO_SET_MODE, 1, 4, 3) == m.MAV_RESULT_ACCEPTED
        c.wait_for(lambda msg: msg.get_type() == "HEARTBEAT" and c.px4_mode() == HOLD_MODE, 5, "HOLD")
        c.wait_for(lambda msg: msg.get_type() == "LOCAL_POSITION_NED" and c.sim_time_s > t0 + 5.0, 10, "hold a while")
    finally:
        log.close()
        c.close()
        sitl.stop()


def test_tlog_written_by_pymavlink_replays_with_tlog(workdir: Path, open_mission: Path, forward_bundle: Path) -> None:
    tlog = workdir / "pymavlink.tlog"
    _fly_with_pymavlink_logging(open_mission, tlog)
    replay = replay_tlog(tlog, load_mission(open_mission), ActorBundle.load(forward_bundle))
    assert replay.autopilot == (1, 1) and replay.position_source == "LOCAL_POSITION_NED"
    assert replay.segment_kind == "OFFBOARD" and replay.segment_s is not None
    # 3 s of OFFBOARD flight plus the mode commands, seen through 1 Hz HEARTBEATs: each end +-1 s.
    duration_s = replay.segment_s[1] - replay.segment_s[0]
    assert 2.0 < duration_s < 6.0, duration_s
    # 10 Hz over the OFFBOARD segment; the forward actor would have asked for 1.5 m/s along the route
    # (north) from its first step on (the bridge sends the actor's setpoints unchanged, as the env does);
    # the script flew 1 m/s north.
    assert abs(len(replay.would_be) - 10 * duration_s) <= 2
    commands = np.array([s.command_ned_mps for s in replay.would_be])
    assert commands[:, 0] == pytest.approx(np.full(len(commands), 1.5), abs=1e-6)
    out = workdir / "pymavlink_replay"
    code, stdout, err = run_cli("replay", "--tlog", str(tlog), "--mission", str(open_mission), "--policy",
                                str(forward_bundle), "-o", str(out))
    assert code == 0 and "Traceback" not in err, err[-3000:]
    assert "would-be commands" in stdout
    for name in ("top_view.png", "timeseries.png", "setpoints.png", "depth_strip.png"):
        assert (out / name).read_bytes()[:8] == PNG_MAGIC, name
    metrics = json.loads((out / "metrics.json").read_text())
    # 3 s at about 1 m/s north, measured from the vehicle's own LOCAL_POSITION_NED.
    assert 2.0 < metrics["metrics"]["path_length_m"] < 4.5, metrics
    assert metrics["would_be_commands"] == len(replay.would_be)
