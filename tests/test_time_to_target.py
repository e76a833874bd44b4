"""benchmarks/time_to_target.py reads a run's progress.csv as `snakefly train` writes it."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from benchmarks.time_to_target import main, time_to_target
from policy.train import progress_columns


def _run(tmp_path: Path, successes: list[float | None]) -> Path:
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"machine": "test machine"}), encoding="utf-8")
    columns = progress_columns(["generated"])
    with (run / "progress.csv").open("w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=columns)
        writer.writeheader()
        for i, success in enumerate(successes):
            row = {"step": (i + 1) * 5000, "wall_time_s": (i + 1) * 300.0}
            if success is not None:  # an evaluation row
                row.update({"eval_generated_success_rate": success, "eval_generated_mean_setpoint_change_mps": 0.1,
                            "eval_generated_avg_acceleration_mps2": 0.5, "eval_generated_avg_curvature_per_m": 0.2})
            writer.writerow(row)
    return run


def test_the_first_evaluation_at_the_target_counts(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = _run(tmp_path, [None, 0.5, None, 0.93, None, 0.97])
    result = time_to_target(run, "generated", 0.9)
    assert result.reached and result.step == 20000 and result.wall_time_s == 1200.0
    assert result.success_rate == pytest.approx(0.93) and result.evaluations == 3 and result.best_step == 30000
    assert result.machine == "test machine" and result.mean_setpoint_change_mps == pytest.approx(0.1)
    missed = time_to_target(run, "generated", 0.99)
    assert not missed.reached and missed.step is None and missed.success_rate == pytest.approx(0.97)
    assert main([str(run), "--target", "0.9"]) == 0
    assert "reached at step 20000 after 20.0 min" in capsys.readouterr().out


def test_a_mission_the_run_never_evaluated_is_named(tmp_path: Path) -> None:
    run = _run(tmp_path, [0.5])
    with pytest.raises(SystemExit, match="does not evaluate 'ts9'; it evaluates generated"):
        time_to_target(run, "ts9", 0.9)
