"""`snakefly evaluate --view-trial N --record FILE.rrd`: one trial of the evaluation as a Rerun recording.

The env pipeline flies the trial again in the env (the shipped w_smooth on ts1, one trial) and records it per env
step (lab/env_recording.py); the full pipeline records the trial's log directory (lab/recording.py's
`record_flight`), here the constant forward actor of tests/bundles.py on the open corridor. Both are read back
with `rerun.chunk.RrdReader`. `--view-url` streams the env's trial to a viewer stand-in (tests/viewer_servers.py)
instead. A bad N, or --view without it, is refused in one line before anything flies.
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import pytest
from bundles import write_constant_bundle, write_open_mission
from rerun.chunk import RrdReader
from viewer_servers import SavingViewer

from bridge.mission_log import read_policy_log
from lab import recording as rec
from lab.env_recording import ENTITY_REWARD
from policy.bundle import ActorBundle
from policy.evaluate import evaluate, load_missions
from policy.shipped import resolve_actor
from snakefly.cli import main

REWARD_TERMS = ("margin", "towards", "smooth", "goal", "collision", "forward", "total")


def _rows(rrd: Path) -> dict[str, int]:
    """Rows logged per entity path (static entities count one per chunk)."""
    rows: dict[str, int] = defaultdict(int)
    for chunk in RrdReader(rrd).stream().to_chunks():
        rows[chunk.entity_path] += chunk.to_record_batch().num_rows
    return rows


def test_env_pipeline_records_the_trial_per_env_step(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rrd = tmp_path / "trial.rrd"
    code = main(["evaluate", "--policy", "w_smooth", "--mission", "ts1", "--trials", "1", "--seed", "3", "--json",
                 "--view-trial", "0", "--record", str(rrd)])
    out, err = capsys.readouterr()
    assert code == 0, err
    assert len(out.splitlines()) == 1 and json.loads(out)["trials"] == 1  # --json: stdout stays the one line
    assert f"recording: {rrd}" in err
    (expected,) = evaluate(ActorBundle.load(resolve_actor("w_smooth")), load_missions(["ts1"])["ts1"], 1, seed=3)
    rows = _rows(rrd)
    assert rows[f"/{rec.ENTITY_ACTION}"] == expected.steps > 20
    assert rows[f"/{rec.ENTITY_SETPOINT}"] == expected.steps
    for term in REWARD_TERMS:
        assert rows[f"/{ENTITY_REWARD}/{term}"] == expected.steps, term
    assert rows[f"/{rec.ENTITY_TRUTH_POSITION}"] == expected.steps + 1  # the reset's and every step's
    assert rows[f"/{rec.ENTITY_DEPTH}"] == expected.steps + 1
    assert rows[f"/{rec.ENTITY_DEPTH_STACK}"] == expected.steps + 1
    for path in (rec.ENTITY_CONTAINER, rec.ENTITY_ROUTE, rec.ENTITY_GOAL, rec.ENTITY_TRUTH_TRAIL):
        assert rows[f"/{path}"] >= 1, path
    assert rows[f"/{rec.ENTITY_TRUTH_PATH}"] == expected.steps  # the path so far, after every step
    assert rows[f"/{rec.ENTITY_METRICS_FLIGHT}/success"] == 1 and rows[f"/{rec.ENTITY_METRICS_SUMMARY}"] == 1
    assert len(RrdReader(rrd).blueprints()) == 1


def test_env_pipeline_streams_the_trial_to_a_viewer(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    viewer = SavingViewer(tmp_path / "live.rrd")
    try:
        code = main(["evaluate", "--policy", "w_smooth", "--mission", "ts1", "--trials", "1", "--seed", "3",
                     "--json", "--view-trial", "0", "--view-url", viewer.url])
    finally:
        live = viewer.stop()
    out, err = capsys.readouterr()
    assert code == 0, err
    assert len(out.splitlines()) == 1 and json.loads(out)["trials"] == 1
    assert f"viewer: streaming to {viewer.url}" in err and "viewer: streamed the trial (trial 0, seed 3" in err
    (expected,) = evaluate(ActorBundle.load(resolve_actor("w_smooth")), load_missions(["ts1"])["ts1"], 1, seed=3)
    rows = _rows(live)
    assert rows[f"/{rec.ENTITY_ACTION}"] == expected.steps
    assert rows[f"/{ENTITY_REWARD}/total"] == expected.steps
    assert rows[f"/{rec.ENTITY_METRICS_FLIGHT}/path_length_m"] == 1


def test_view_without_view_trial_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["evaluate", "--policy", "w_smooth", "--mission", "ts1", "--trials", "1", "--view"])
    _, err = capsys.readouterr()
    assert code == 2
    assert err.strip().splitlines() == ["snakefly: error: --view: say which trial to record with --view-trial N "
                                        "(0-based)"]


@pytest.mark.parametrize("pipeline", ["env", "full"])
def test_a_trial_out_of_range_is_refused_before_anything_flies(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                              pipeline: str) -> None:
    out_dir, rrd = tmp_path / "out", tmp_path / "trial.rrd"
    code = main(["evaluate", "--policy", "w_smooth", "--mission", "ts1", "--trials", "2", "--pipeline", pipeline,
                 "--out", str(out_dir), "--view-trial", "2", "--record", str(rrd)])
    out, err = capsys.readouterr()
    assert code == 2
    assert err.strip().splitlines() == ["snakefly: error: --view-trial 2: the first mission has 2 trial(s); give N "
                                        "from 0 to 1"]
    assert out == "" and not out_dir.exists() and not rrd.exists()


def test_full_pipeline_records_the_trials_log_directory(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    mission = write_open_mission(tmp_path)
    bundle = write_constant_bundle(tmp_path / "forward.snakefly", (0.75, 0.0))
    out_dir, rrd = tmp_path / "out", tmp_path / "trial.rrd"
    code = main(["evaluate", "--policy", str(bundle), "--mission", str(mission), "--pipeline", "full", "--trials", "1",
                 "--workers", "1", "--seed", "4", "--out", str(out_dir), "--json", "--view-trial", "0",
                 "--record", str(rrd)])
    out, err = capsys.readouterr()
    assert code == 0, err[-3000:]
    assert len(out.splitlines()) == 1 and json.loads(out)["trials"] == 1
    assert f"recording: {rrd}" in err
    (log_dir,) = (out_dir / "trials").iterdir()
    steps = len(read_policy_log(log_dir).steps)
    assert steps > 20
    rows = _rows(rrd)
    assert rows[f"/{rec.ENTITY_SETPOINT}"] == steps
    assert rows[f"/{rec.ENTITY_ACTION}"] == steps
