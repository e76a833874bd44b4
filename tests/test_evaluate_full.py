"""Full-pipeline evaluation: seeded trials, each a real SITL process + the bridge over UDP, in worker processes.

The actor is the hand-built forward actor of tests/bundles.py on an open corridor with start jitter, so
that every trial flies the whole checklist quickly and succeeds; a trial given one wall second cannot
finish and must come back as hung, with its seed, and count in the denominator.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
from bundles import write_constant_bundle, write_open_mission
from sitl_fixtures import WireClient, free_udp_port, write_empty_mission
from test_sitl_pymavlink import scripted_lockstep_trace

from lab.evaluate_full import CSV_NAME, JSON_NAME, MARKDOWN_NAME, FullEvalConfig, evaluate_full
from lab.replay import replay_log
from lab.sitl_fork import ForkedSitl, SitlForkServer
from sim.sitl.runner import SitlProcess
from sim.world.mission import load_mission
from sim.world.trials import trial_start


@pytest.fixture(scope="module")
def setup(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    work = tmp_path_factory.mktemp("evaluate_full")
    return work, write_open_mission(work), write_constant_bundle(work / "forward.snakefly", (0.75, 0.0))


def test_four_trials_on_two_workers(setup: tuple[Path, Path, Path]) -> None:
    work, mission_path, bundle = setup
    out = work / "four"
    evaluation = evaluate_full(bundle, [str(mission_path)], trials=4, seed=10, workers=2, out_dir=out,
                               progress=False)
    assert evaluation.workers == 2
    rows = list(csv.DictReader((out / CSV_NAME).open()))
    assert [int(r["seed"]) for r in rows] == [10, 11, 12, 13]
    assert [r["outcome"] for r in rows] == ["arrived"] * 4, [(r["outcome"], r["reason"]) for r in rows]
    mission = load_mission(mission_path)
    starts = np.array([[float(r[k]) for k in ("start_x_m", "start_y_m", "start_z_m")] for r in rows])
    assert len({tuple(s) for s in starts.round(6)}) == 4  # every seed its own start ...
    assert np.all(np.abs(starts - np.asarray(mission.route.start)) <= np.asarray(mission.trials.start_jitter_m))
    assert np.allclose(starts[1], trial_start(mission, 11))  # ... drawn from the trial's seed, as the env draws it
    report = json.loads((out / JSON_NAME).read_text())
    per = report["missions"][str(mission_path)]
    # The bridge stops on its EKF's arrival at the goal ball's edge; success is judged on the truth, so a
    # trial can arrive in the bridge's view and miss the ball by centimetres: the rate counts the truth.
    successes = [r["success"] == "True" for r in rows]
    assert sum(successes) >= 2
    assert per["trials"] == 4 and per["success_rate"] == sum(successes) / 4 and per["hung"] == 0 and per["failed"] == 0
    for key in ("success_ci95_low", "success_ci95_high", "collision_rate", "avg_acceleration_mps2",
                "avg_curvature_per_m", "cac_percent", "path_length_m", "min_clearance_m", "outcomes"):
        assert key in per
    assert per["avg_acceleration_mps2_n"] == sum(successes)
    # The setpoint metrics (of the bridge's policy log): a column per trial, a mean over all trials.
    for key in ("mean_setpoint_change_mps", "p95_setpoint_change_mps", "lateral_power_above_1hz"):
        assert all(r[key] != "" for r in rows), key
        assert per[f"{key}_n"] == 4 and report[key] == per[key]
    assert all(float(r["mean_setpoint_change_mps"]) < 0.05 for r in rows)  # a constant action
    assert "| trial | seed |" in (out / MARKDOWN_NAME).read_text()
    # Each trial's logs are a real flight's: its truth log measured it, and it replays exactly.
    log_dir = Path(rows[2]["log_dir"])
    assert list(log_dir.glob("*.csv")) and (log_dir / "flight.tlog").stat().st_size > 0
    replay = replay_log(log_dir)
    assert replay.reproduced and replay.recorded_steps > 20
    # Every SITL was forked from its worker's warm server, with the evaluation's lockstep timeout.
    trial_meta = replay.policy_log.meta["trial"]
    assert trial_meta["sitl_launch"] == "forked" and trial_meta["fork_server_error"] is None
    assert "--lockstep-timeout" in trial_meta["sitl_args"]
    assert "snakefly sitl: stopped at t =" in (log_dir / "sitl_output.txt").read_text()


def test_hung_trials_are_reported_and_counted(setup: tuple[Path, Path, Path]) -> None:
    work, mission_path, bundle = setup
    out = work / "hung"
    evaluation = evaluate_full(bundle, [str(mission_path)], trials=2, seed=5, workers=2, out_dir=out,
                               config=FullEvalConfig(trial_timeout_s=1.0, kill_grace_s=20.0), progress=False)
    rows = list(csv.DictReader((out / CSV_NAME).open()))
    assert [(int(r["seed"]), r["outcome"]) for r in rows] == [(5, "hung"), (6, "hung")]
    assert all("wall-clock limit" in r["reason"] and r["log_dir"] for r in rows)
    per = evaluation.per_mission[str(mission_path)]
    assert per["trials"] == 2 and per["hung"] == 2 and per["success_rate"] == 0.0
    assert per["success_ci95_high"] < 1.0  # the hung trials are in the denominator of the interval
    assert all(r["wall_s"] < 15.0 for r in evaluation.rows)


def test_bad_input_is_refused_before_any_trial(setup: tuple[Path, Path, Path]) -> None:
    from sim.errors import UserInputError

    work, mission_path, bundle = setup
    with pytest.raises(UserInputError, match="no_such_mission"):
        evaluate_full(bundle, ["no_such_mission"], trials=1, out_dir=work / "bad", progress=False)
    with pytest.raises(UserInputError, match="workers"):
        evaluate_full(bundle, [str(mission_path)], trials=1, workers=0, out_dir=work / "bad", progress=False)
    with pytest.raises(UserInputError, match=r"nothing\.snakefly"):
        evaluate_full(work / "nothing.snakefly", [str(mission_path)], trials=1, out_dir=work / "bad", progress=False)


@pytest.mark.parametrize("value", [0.0, -1.0, math.inf, math.nan, True, "5"])
def test_bad_wall_clock_limits_are_refused_naming_the_field(value: object) -> None:
    with pytest.raises(ValueError, match=r"FullEvalConfig\.kill_grace_s = .*: must be a positive finite number "
                                         r"of seconds"):
        FullEvalConfig(kill_grace_s=value)  # type: ignore[arg-type]


def _lockstep_flight(server: SitlForkServer | None, mission: Path, seed: int, log_dir: Path) \
        -> tuple[list[tuple[int, float, float, float]], bytes]:
    """A scripted lockstep flight (take-off, OFFBOARD, 2 s of velocity setpoints sent only at boundaries,
    so the simulation is deterministic) against a fresh SITL process or a forked one; (telemetry, truth log)."""
    remote = free_udp_port()
    args = ["--mission", str(mission), "--speed", "max", "--lockstep", "--lockstep-timeout", "5", "--seed", str(seed),
            "--log", str(log_dir), "--no-gcs", "--offboard-port", "0", "--offboard-remote-port", str(remote)]
    c = WireClient(remote)
    sitl = SitlProcess(args) if server is None else ForkedSitl(server, args)
    try:
        sitl.start()
        trace = scripted_lockstep_trace(c)
    finally:
        c.close()
        assert sitl.stop(10.0) == 0, "".join(sitl.output)
    (truth,) = log_dir.glob("*.csv")
    return trace, truth.read_bytes()


def test_forked_sitl_flies_exactly_as_a_fresh_process(tmp_path: Path) -> None:
    mission = write_empty_mission(tmp_path)
    fresh = _lockstep_flight(None, mission, 11, tmp_path / "fresh")
    server = SitlForkServer(str(mission))
    try:
        forked = _lockstep_flight(server, mission, 11, tmp_path / "forked")
        again = _lockstep_flight(server, mission, 11, tmp_path / "again")  # nothing carries over between children
        other = _lockstep_flight(server, mission, 12, tmp_path / "other")
    finally:
        server.close()
    assert len(fresh[0]) > 30 and len(fresh[1]) > 10_000
    assert forked == fresh  # telemetry and ground truth, bit for bit
    assert again == fresh
    assert other[0] != fresh[0]  # the seed reaches the forked SITL (sensor noise)
    assert server.proc.returncode == 0
