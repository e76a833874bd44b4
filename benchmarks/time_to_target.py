"""Time to target of training runs: when each run's validation first reached the success target.

    python -m benchmarks.time_to_target runs/w_smooth_s0 runs/w_smooth_s1 --target 0.9
    python -m benchmarks.time_to_target runs/*/ --mission generated --target 0.95 --json

Reads each run's progress.csv (written by `snakefly train`: one evaluation row every eval_every_steps) and
config.json (the machine it ran on), and prints per run the first evaluation at which the validation
mission's success rate reached the target: env steps and the run's wall clock then, with its smoothness
figures at that evaluation. Validation is the run's `--select-missions` (default: "generated", the held-out
generated scenes); never a test scene. A run that never reached the target says so, with its best. This is a
benchmark over finished or running runs: it trains nothing itself, so its figures are those of the machine
each run trained on (printed beside them).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.machine import describe_machine


@dataclass(frozen=True)
class TimeToTarget:
    """One run's answer."""

    run: str
    mission: str
    target: float
    reached: bool
    step: int | None
    """Env steps at the first evaluation at or above the target (None: never)."""
    wall_time_s: float | None
    """The run's wall clock (across resumes) at that evaluation."""
    success_rate: float | None
    """At that evaluation, or the best one when the target was never reached."""
    best_step: int | None
    """The evaluation with the highest success rate."""
    mean_setpoint_change_mps: float | None
    avg_acceleration_mps2: float | None
    avg_curvature_per_m: float | None
    evaluations: int
    machine: str


def _number(text: str | None) -> float | None:
    try:
        value = float(text) if text not in (None, "") else None
    except ValueError:
        return None
    return value if value is not None and math.isfinite(value) else None


def time_to_target(run_dir: Path, mission: str, target: float) -> TimeToTarget:
    """The first evaluation of `mission` in a run's progress.csv with success rate >= `target`."""
    progress = run_dir / "progress.csv"
    if not progress.is_file():
        raise SystemExit(f"{run_dir}: no progress.csv; give the folder of a `snakefly train` run")
    with progress.open(newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    column = f"eval_{mission}_success_rate"
    if rows and column not in rows[0]:
        found = sorted({c[5:-13] for c in rows[0] if c.startswith("eval_") and c.endswith("_success_rate")})
        raise SystemExit(f"{run_dir}: the run does not evaluate {mission!r}; it evaluates {', '.join(found) or 'none'}")
    evaluated = [r for r in rows if _number(r.get(column)) is not None]
    machine = "unknown"
    config_path = run_dir / "config.json"
    if config_path.is_file():
        machine = str(json.loads(config_path.read_text(encoding="utf-8")).get("machine", "unknown"))
    reached = next((r for r in evaluated if _number(r[column]) >= target), None)  # type: ignore[operator]
    best = max(evaluated, key=lambda r: _number(r[column]), default=None)  # type: ignore[arg-type,return-value]
    shown = reached or best

    def figure(name: str) -> float | None:
        return None if shown is None else _number(shown.get(f"eval_{mission}_{name}"))

    return TimeToTarget(
        run=str(run_dir), mission=mission, target=target, reached=reached is not None,
        step=int(reached["step"]) if reached else None,
        wall_time_s=_number(reached["wall_time_s"]) if reached else None,
        success_rate=figure("success_rate"), best_step=int(best["step"]) if best else None,
        mean_setpoint_change_mps=figure("mean_setpoint_change_mps"),
        avg_acceleration_mps2=figure("avg_acceleration_mps2"), avg_curvature_per_m=figure("avg_curvature_per_m"),
        evaluations=len(evaluated), machine=machine)


def _fmt(value: float | None, digits: int = 3) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run folders of `snakefly train`")
    parser.add_argument("--mission", default="generated",
                        help="the validation mission label of progress.csv (default generated)")
    parser.add_argument("--target", type=float, default=0.95, help="success rate to reach, 0-1 (default 0.95)")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = parser.parse_args(argv)
    results = [time_to_target(run, args.mission, args.target) for run in args.runs]
    if args.json:
        print(json.dumps({"benchmark_machine": describe_machine(), "runs": [asdict(r) for r in results]}, indent=2))
        return 0
    print(f"time to {args.target:.0%} success on {args.mission} (this machine: {describe_machine()})")
    for r in results:
        if r.reached:
            print(f"  {r.run}: reached at step {r.step} after {_fmt((r.wall_time_s or 0) / 60, 1)} min "
                  f"(success {_fmt(r.success_rate, 2)}, setpoint change {_fmt(r.mean_setpoint_change_mps)} m/s, "
                  f"acceleration {_fmt(r.avg_acceleration_mps2)} m/s^2, curvature {_fmt(r.avg_curvature_per_m)} 1/m; "
                  f"{r.evaluations} evaluations; trained on {r.machine})")
        else:
            print(f"  {r.run}: not reached in {r.evaluations} evaluations; best {_fmt(r.success_rate, 2)} at step "
                  f"{r.best_step} (trained on {r.machine})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
