"""Seeded evaluation trials through the full pipeline: SITL + MAVLink + bridge, spread over worker processes.

    evaluation = evaluate_full("runs/w_smooth/actor.snakefly", ["ts1"], trials=100, seed=0, workers=2)
    evaluation.per_mission["ts1"]["success_rate"]

Each trial is what `snakefly fly` does (`lab.local_flight.LocalSitlFlight`), in a worker process: the
SITL as its own child process (`python -m sim.sitl --speed max --lockstep --seed S`, truth log on) and
the bridge (`MissionFlight`) in the worker, talking MAVLink over UDP on 127.0.0.1. Trial i of a mission
uses seed `seed + i` (`sim.world.trials.trial_seed`):

* start jitter: `sim.world.trials.trial_start(mission, seed + i)`, the route start plus a uniform draw in
  the mission's `trials.start_jitter_m` box: the point the bridge flies to (and holds at) before the actor
  starts. The route itself (target, corridor, goal) stays the mission's, as in the env
  (`policy.env.NavEnv.reset` draws its start with the same function, generator and seed, so trial i starts
  at the same point in both pipelines);
* sensor noise: the SITL's `--seed seed + i`.

Metrics are `sim.world.metrics.compute_metrics` on the SITL's ground truth over the route-following segment
(as `snakefly fly` measures), and the setpoint metrics on the setpoints the bridge sent over it (its policy
log); arrival on the truth is `sim.world.trials`' rule, as in the env. One trial in
a worker is `lab.full_trial`; this module is the parent's side: the trials' specs, the aggregation and the
outputs. The trials run on `lab.cluster`'s executors: worker processes on this machine, or, with `--cluster
ADDRESS` (or RAY_ADDRESS), a Ray cluster, with the same rows (docs/cluster.md). A trial that fails (an exception,
the vehicle never ready, its worker dying twice) or hangs (its wall-clock limit passes: a timer in the worker, and
a harder one in the parent that kills the worker and its SITL) is a row with outcome `failed` / `hung`, its seed
and its log directory, and counts in every rate's denominator as a trial that did not succeed. Ctrl-C keeps the
finished trials: trials.csv holds their rows (and nothing else is written).

Outputs in `out_dir`: `trials.csv` (one row per trial), `results.md` (a table per mission and one row
per trial), `results.json` (per mission, the keys of `snakefly evaluate --json`), and `trials/<mission>_
<i>_seed<S>/` with each trial's logs (replayable with `snakefly replay`).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import math
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from lab.cluster import Executor, Interrupted, add_cluster_argument, executor_for
from lab.full_trial import METRIC_FIELDS, FullTrialJob, TrialSpec, run_trial
from sim.errors import UserInputError, run_command_line
from sim.validation import require_fields_positive
from sim.world.metrics import FlightMetrics, summarize
from sim.world.mission import load_mission, resolve_mission_path
from sim.world.setpoint_metrics import SETPOINT_METRICS
from sim.world.trials import trial_seed, trial_start

# Callers that build or fly single trials import them from here.
__all__ = ["CSV_FIELDS", "CSV_NAME", "JSON_NAME", "MARKDOWN_NAME", "METRIC_FIELDS", "FullEvalConfig", "FullEvaluation",
           "TrialSpec", "add_full_pipeline_arguments", "evaluate_full", "main", "markdown_tables", "outcome_counts",
           "progress_bar", "row_metrics", "run_command", "run_trial", "summarize_rows", "trial_specs"]

CSV_NAME = "trials.csv"
MARKDOWN_NAME = "results.md"
JSON_NAME = "results.json"
TRIALS_DIR_NAME = "trials"
DEFAULT_OUT_ROOT = Path("runs") / "evaluate"
CSV_FIELDS = ("mission", "trial", "seed", "start_x_m", "start_y_m", "start_z_m", "outcome", "reason",
              *METRIC_FIELDS, "steps", "wall_s", "log_dir")


@dataclass(frozen=True)
class FullEvalConfig:
    """Wall-clock limits and sizes of a full-pipeline evaluation."""

    trial_timeout_s: float = 300.0
    """Wall seconds a trial may take (SITL start to landing) before it is stopped and reported as hung."""
    kill_grace_s: float = 30.0
    """Extra wall seconds after the trial's limit before the parent kills the worker and its SITL."""
    sitl_startup_timeout_s: float = 60.0
    fork_sitl: bool = True
    """Fork each trial's SITL from a warm server per worker (lab/sitl_fork.py: the same SITL program in
    a process of its own, without ~1.2 s of interpreter start, imports and kernel loading per trial);
    False starts a fresh `python -m sim.sitl` per trial."""
    lockstep_timeout_s: float = 5.0
    """The SITL's lockstep timeout (wall seconds; its own default is 0.5 s). A bridge that the loaded machine
    leaves without a core for longer than that is dropped by the SITL, which then flies on without it: the
    trial would measure the machine's load. The evaluation holds the simulation for up to this long."""
    local_clock_limit_s: float = 2.0
    """In these lockstep trials, the watchdog's two limits on the companion computer's clock (state age,
    inference time) are raised to this (wall seconds). The simulated vehicle does not move while the bridge
    or the SITL waits for a core, so a stall on a loaded machine is not a stale state of the flight; with
    the flight's limits (0.35 s, 0.1 s) such stalls ended trials as 'stopped'. Every other guard is the
    flight's. The trial's policy log records the safety configuration it flew with."""

    autopilot: str = "builtin"
    """`--autopilot`: the trials' autopilot, "builtin" or "px4" (real PX4 SITL in real time, docs/px4.md)."""
    px4_dir: str | None = None
    """`--px4 DIR`: with px4, the PX4 SITL build (None: $SNAKEFLY_PX4_DIR)."""

    def __post_init__(self) -> None:
        require_fields_positive(self, ("trial_timeout_s", "kill_grace_s", "sitl_startup_timeout_s",
                                       "lockstep_timeout_s", "local_clock_limit_s"), unit="seconds")


def trial_specs(missions: Mapping[str, str], trials: int | None, seed: int, bundle_path: str | Path, out_dir: Path,
                config: FullEvalConfig, time_limit_s: float | None = None) -> list[TrialSpec]:
    """The seeded trials of every mission (`trials` each, default the mission's trials.count)."""
    specs = []
    for label, name in missions.items():
        mission = load_mission(name)
        path = str(resolve_mission_path(name).resolve())
        count = trials if trials is not None else mission.trials.count
        for i in range(count):
            s = trial_seed(seed, i)
            safe = "".join(c if c.isalnum() or c in "-_" else "_" for c in Path(label).stem)
            log_dir = out_dir / TRIALS_DIR_NAME / f"{safe}_{i:03d}_seed{s}"
            specs.append(TrialSpec(label, path, i, s, trial_start(mission, s), str(Path(bundle_path).resolve()),
                                   str(log_dir.resolve()), config.trial_timeout_s, time_limit_s,
                                   config.sitl_startup_timeout_s, config.fork_sitl, config.lockstep_timeout_s,
                                   config.local_clock_limit_s, autopilot=config.autopilot, px4_dir=config.px4_dir))
    return specs



# ---------------------------------------------------------------------------------------------------
# The parent: outputs
# ---------------------------------------------------------------------------------------------------


def row_metrics(row: Mapping[str, Any]) -> FlightMetrics:
    """A trial row's metrics; a missing value (a hung or failed trial's) is NaN."""
    def num(name: str) -> float:
        value = row.get(name)
        return math.nan if value is None else float(value)

    return FlightMetrics(success=bool(row["success"]), collided=bool(row["collided"]),
                         **{name: num(name) for name in METRIC_FIELDS if name not in ("success", "collided")})


def summarize_rows(rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """The keys of `snakefly evaluate --json` for some trial rows; hung and failed trials count as unsuccessful.

    mean_return is None: the full pipeline has no reward. `outcomes` counts every outcome, hung and failed
    included; `hung` and `failed` repeat those two counts.
    """
    if not rows:
        raise ValueError("summarize_rows needs at least one trial row")
    s = summarize([row_metrics(r) for r in rows])
    report: dict[str, Any] = {"trials": s.n_trials, "success_rate": s.success.rate,
                              "success_ci95_low": s.success.ci_low, "success_ci95_high": s.success.ci_high,
                              "collision_rate": s.collision.rate}
    for name in ("avg_acceleration_mps2", "avg_curvature_per_m", "cac_percent", "path_length_m", "min_clearance_m",
                 *SETPOINT_METRICS):
        m = s.means[name]
        report[name] = None if math.isnan(m.mean) else m.mean
        report[f"{name}_n"] = m.n
    report["mean_return"] = None
    outcomes = outcome_counts(rows)
    report["outcomes"] = outcomes
    report["hung"] = outcomes.get("hung", 0)
    report["failed"] = outcomes.get("failed", 0)
    return report


def outcome_counts(rows: Sequence[Mapping[str, Any]]) -> dict[str, int]:
    """How many trials ended with each outcome, by outcome name (sorted)."""
    outcomes: dict[str, int] = {}
    for r in rows:
        outcomes[str(r["outcome"])] = outcomes.get(str(r["outcome"]), 0) + 1
    return dict(sorted(outcomes.items()))


@dataclass
class FullEvaluation:
    """The result of `evaluate_full`."""

    rows: list[dict[str, Any]]
    per_mission: dict[str, dict[str, Any]]
    pooled: dict[str, Any]
    out_dir: Path
    wall_s: float
    workers: int
    """How many trials ran at once."""
    where: str = ""
    """Where they ran (`lab.cluster.Executor.description`)."""
    retried: tuple[str, ...] = ()
    """Trials run once more because their worker died."""

    @property
    def csv_path(self) -> Path:
        """trials.csv."""
        return self.out_dir / CSV_NAME

    @property
    def markdown_path(self) -> Path:
        """results.md."""
        return self.out_dir / MARKDOWN_NAME


def _fmt(value: Any, digits: int = 3) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "NA"
    if isinstance(value, float):
        return f"{value:.{digits}g}" if abs(value) < 1e-3 or abs(value) >= 1e4 else f"{value:.{digits}f}"
    return str(value)


def markdown_tables(evaluation: FullEvaluation, title: str) -> str:
    """The per-mission table and the per-trial table, as Markdown."""
    where = f" ({evaluation.where})" if evaluation.where else ""
    retried = f" Run again after their worker died: {', '.join(evaluation.retried)}." if evaluation.retried else ""
    lines = [f"# {title}", "", f"{len(evaluation.rows)} trials, {evaluation.workers} workers{where}, "
             f"{evaluation.wall_s:.1f} s wall. Hung and failed trials count as unsuccessful.{retried}", "",
             "| mission | trials | success (95 % CI) | collisions | hung | failed | avg accel (m/s²) | "
             "avg curvature (1/m) | CAC (%) | path length (m) | setpoint change (m/s) | p95 (m/s) | "
             "lateral > 1 Hz |", "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    table = dict(evaluation.per_mission)
    if len(table) > 1:
        table["all (pooled)"] = evaluation.pooled
    for name, r in table.items():
        lines.append(f"| {name} | {r['trials']} | {100 * r['success_rate']:.1f} % ({100 * r['success_ci95_low']:.1f}"
                     f"-{100 * r['success_ci95_high']:.1f}) | {100 * r['collision_rate']:.1f} % | {r['hung']} | "
                     f"{r['failed']} | {_fmt(r['avg_acceleration_mps2'])} | {_fmt(r['avg_curvature_per_m'])} | "
                     f"{_fmt(r['cac_percent'])} | {_fmt(r['path_length_m'])} | {_fmt(r['mean_setpoint_change_mps'])} | "
                     f"{_fmt(r['p95_setpoint_change_mps'])} | {_fmt(r['lateral_power_above_1hz'])} |")
    lines += ["", "The last three columns are snakefly's additions (docs/metrics.md): the setpoints the bridge sent, "
              "their mean and 95th-percentile change per step and the share of the lateral setpoint's power above "
              "1 Hz, means over all trials.", "",
              "## Trials", "", "| mission | trial | seed | outcome | success | avg accel | avg curvature | CAC | "
              "wall (s) | log |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in evaluation.rows:
        lines.append(f"| {r['mission']} | {r['trial']} | {r['seed']} | {r['outcome']} | {r['success']} | "
                     f"{_fmt(r['avg_acceleration_mps2'])} | {_fmt(r['avg_curvature_per_m'])} | "
                     f"{_fmt(r['cac_percent'])} | {_fmt(r['wall_s'], 1)} | {r['log_dir']} |")
    return "\n".join(lines) + "\n"


def evaluate_full(policy: str | Path, missions: Sequence[str], trials: int | None = None, seed: int = 0,
                  workers: int | None = None, out_dir: str | Path | None = None,
                  config: FullEvalConfig = FullEvalConfig(), time_limit_s: float | None = None,
                  progress: bool = True, cluster: str | None = None, executor: Executor | None = None) \
        -> FullEvaluation:
    """Run the seeded trials of `policy` (a bundle file) on `missions` through SITL + MAVLink + bridge.

    workers: worker processes (default: the usable cores; on a cluster, the most trials in flight, default its
    CPUs). cluster: a Ray cluster's address (default RAY_ADDRESS; None and unset: this machine); or give the
    `executor` itself. out_dir: default runs/evaluate/<policy>_<time>. time_limit_s: overrides every mission's
    trials.time_limit_s (route timeout and success limit). Writes trials.csv, results.md and results.json into
    out_dir (module docstring).
    """
    from policy.bundle import ActorBundle

    if trials is not None and (isinstance(trials, bool) or not isinstance(trials, int) or trials < 1):
        raise UserInputError(f"--trials {trials!r}: give a whole number of trials >= 1")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise UserInputError(f"--workers {workers!r}: give a whole number of worker processes >= 1")
    if time_limit_s is not None and not (time_limit_s > 0 and math.isfinite(time_limit_s)):
        raise UserInputError(f"--time-limit-s {time_limit_s!r}: give a positive number of seconds")
    bundle_path = Path(policy)
    ActorBundle.load(bundle_path)  # a bad bundle is the user's error, found before any worker starts
    named = {name: name for name in missions}
    for name in named:
        load_mission(name)
    if executor is None:  # a cluster is connected to (or refused) before anything is written
        executor = executor_for(cluster, workers, kill_grace_s=config.kill_grace_s)
    out = Path(out_dir) if out_dir is not None else \
        DEFAULT_OUT_ROOT / f"{bundle_path.stem}_{time.strftime('%Y%m%d-%H%M%S')}"
    out.mkdir(parents=True, exist_ok=True)
    specs = trial_specs(named, trials, seed, bundle_path, out, config, time_limit_s)
    t0, retried_before = time.monotonic(), len(executor.retried)
    with progress_bar(progress, len(specs)) as advance:
        try:
            rows = executor.map(FullTrialJob(), specs, lambda i, row: advance(row))
        except Interrupted as stop:  # Ctrl-C: the finished trials' rows are kept
            done = [stop.results[i] for i in sorted(stop.results)]
            _write_csv(out / CSV_NAME, done)
            print(f"interrupted: {len(done)} of {len(specs)} trials finished; their rows are in {out / CSV_NAME}",
                  file=sys.stderr, flush=True)
            raise
    per_mission = {name: summarize_rows([r for r in rows if r["mission"] == name]) for name in named}
    evaluation = FullEvaluation(rows, per_mission, summarize_rows(rows), out, time.monotonic() - t0,
                                min(executor.slots, len(specs)), executor.description,
                                tuple(executor.retried[retried_before:]))
    _write_csv(out / CSV_NAME, rows)
    (out / MARKDOWN_NAME).write_text(markdown_tables(evaluation, f"Full-pipeline evaluation of {bundle_path.name}"),
                                     encoding="utf-8")
    (out / JSON_NAME).write_text(json.dumps({"policy": str(policy), "bundle": str(bundle_path), "pipeline": "full",
                                             "seed": seed, **evaluation.pooled, "missions": per_mission,
                                             "wall_s": evaluation.wall_s, "workers": evaluation.workers,
                                             "where": evaluation.where, "retried": list(evaluation.retried),
                                             "config": asdict(config), "time_limit_s": time_limit_s}, indent=2),
                                 encoding="utf-8")
    return evaluation


def _write_csv(path: Path, rows: Sequence[Mapping[str, Any]]) -> None:
    with path.open("w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=CSV_FIELDS)
        writer.writeheader()
        for r in rows:
            writer.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in CSV_FIELDS})


@contextlib.contextmanager
def progress_bar(enabled: bool, total: int, label: str = "") -> Any:
    """A rich progress bar of trials on stderr ("LABEL trials"); yields the callback that advances it by one."""
    if not enabled:
        yield lambda row: None
        return
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    title = f"{label} trials" if label else "trials"
    with Progress(TextColumn(title), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  TextColumn("{task.description}"), console=Console(stderr=True)) as bar:
        task = bar.add_task("", total=total)

        def advance(row: Mapping[str, Any]) -> None:
            bar.update(task, advance=1, description=f"last: {row['mission']} #{row['trial']} {row['outcome']}")

        yield advance


# ---------------------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------------------


def add_full_pipeline_arguments(parser: argparse.ArgumentParser) -> None:
    """--workers, --out, --trial-timeout-s, --fresh-sitl, --time-limit-s (used by `--pipeline full` only) and
    --cluster (both pipelines)."""
    parser.add_argument("--workers", type=int, default=None, metavar="N",
                        help="full pipeline: worker processes, each running one SITL + bridge trial at a time "
                             "(default: the usable cores; with --cluster, the most trials at once, default the "
                             "cluster's CPUs)")
    add_cluster_argument(parser)
    parser.add_argument("--out", default=None, metavar="DIR",
                        help="full pipeline: where trials.csv, results.md, results.json and the trial logs go "
                             "(default runs/evaluate/<policy>_<time>)")
    parser.add_argument("--trial-timeout-s", type=float, default=FullEvalConfig.trial_timeout_s, metavar="S",
                        help=f"full pipeline: wall seconds per trial before it is reported as hung (default "
                             f"{FullEvalConfig.trial_timeout_s:g})")
    parser.add_argument("--fresh-sitl", action="store_true",
                        help="full pipeline: start every trial's SITL as a fresh `python -m sim.sitl` process "
                             "instead of forking it from a warm SITL server per worker (slower by ~1.5 s a trial)")
    parser.add_argument("--time-limit-s", type=float, default=None, metavar="S",
                        help="full pipeline: simulated seconds of route following per trial (default: the mission's "
                             "trials.time_limit_s)")
    parser.add_argument("--autopilot", choices=("builtin", "px4"), default="builtin",
                        help="full pipeline: builtin (default) or px4: real PX4 SITL flies each trial, in real time "
                             "(--px4 DIR or SNAKEFLY_PX4_DIR; docs/px4.md)")
    parser.add_argument("--px4", default=None, metavar="DIR", help="full pipeline with --autopilot px4: the PX4 build")


def run_command(args: argparse.Namespace) -> int:
    """`snakefly evaluate --pipeline full` (and `python -m lab.evaluate_full`): run, print the table or JSON."""
    try:
        from policy.shipped import resolve_actor

        bundle = resolve_actor(args.policy)
    except ImportError:
        bundle = Path(args.policy)
    view_trial = _view_trial(args)
    timeout = getattr(args, "trial_timeout_s", FullEvalConfig.trial_timeout_s)
    try:
        config = FullEvalConfig(trial_timeout_s=timeout, fork_sitl=not getattr(args, "fresh_sitl", False),
                                autopilot=getattr(args, "autopilot", "builtin"), px4_dir=getattr(args, "px4", None))
    except ValueError as exc:
        raise UserInputError(f"--trial-timeout-s {timeout!r}: {exc}") from None
    evaluation = evaluate_full(bundle, list(args.mission), args.trials, args.seed, getattr(args, "workers", None),
                               getattr(args, "out", None), config, getattr(args, "time_limit_s", None),
                               progress=not args.json, cluster=getattr(args, "cluster", None))
    if args.json:
        print(json.dumps({"policy": args.policy, "bundle": str(bundle), "pipeline": "full", "seed": args.seed,
                          **evaluation.pooled, "missions": evaluation.per_mission, "csv": str(evaluation.csv_path),
                          "markdown": str(evaluation.markdown_path), "out_dir": str(evaluation.out_dir),
                          "wall_s": evaluation.wall_s, "workers": evaluation.workers, "where": evaluation.where}))
    else:
        print(evaluation.markdown_path.read_text(encoding="utf-8").split("\n## Trials")[0].rstrip())
        print(f"\ntrials: {evaluation.csv_path}\ntables: {evaluation.markdown_path}")
    if view_trial is not None:
        stream = sys.stderr if args.json else sys.stdout  # --json: stdout stays the one JSON line
        _record_trial(evaluation, args.mission[0], view_trial, args, stream)
    return 0


def _view_trial(args: argparse.Namespace) -> int | None:
    """--view-trial N / --record FILE.rrd / --view (policy/cli.py's options), checked before any trial flies: N or
    None.

    Imports the recorder now, so that without the [view] extra Rerun's ModuleNotFoundError comes first, and checks
    a --view-url (lab.viewer).
    """
    if getattr(args, "view_trial", None) is None and getattr(args, "record", None) is None \
            and not getattr(args, "view", False) and getattr(args, "view_url", None) is None:
        return None
    from policy.cli import check_view_trial

    first = args.mission[0]
    count = args.trials if args.trials is not None else load_mission(first).trials.count
    view_trial = check_view_trial(args, count)
    import lab.recording  # noqa: F401  (rerun)
    from lab.viewer import view_target

    view_target(args)  # a --view-url that nothing answers: told now
    return view_trial


def _record_trial(evaluation: FullEvaluation, mission: str, trial: int, args: argparse.Namespace,
                  stream: Any) -> None:
    """Record trial `trial` of `mission` from its log directory (lab.recording.record_flight) to --record and/or
    stream it to --view, and say where (a web viewer served for --view stays up until Ctrl-C)."""
    from lab.recording import record_flight
    from lab.viewer import view_target

    view = view_target(args, stream)
    row = next(r for r in evaluation.rows if r["mission"] == mission and int(r["trial"]) == trial)
    done = record_flight(Path(row["log_dir"]), None if args.record is None else Path(args.record), view)
    print(done.line(f"trial {trial}, seed {row['seed']}, {row['outcome']}, "), file=stream, flush=True)
    if view is not None:
        view.hold()
        view.close()


def main(argv: Sequence[str] | None = None) -> int:
    """`python -m lab.evaluate_full --policy P --mission M [M ...] [--trials N] ...`."""
    parser = argparse.ArgumentParser(prog="python -m lab.evaluate_full", description=__doc__.splitlines()[0])
    parser.add_argument("--policy", required=True, metavar="P", help="bundle file or shipped actor name")
    parser.add_argument("--mission", required=True, nargs="+", metavar="M", help="missions (names or YAML paths)")
    parser.add_argument("--trials", type=int, default=None, metavar="N", help="trials per mission")
    parser.add_argument("--seed", type=int, default=0, metavar="S", help="trial i uses seed S + i (default 0)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    add_full_pipeline_arguments(parser)
    args = parser.parse_args(argv)
    return run_command_line(lambda: run_command(args))


if __name__ == "__main__":
    sys.exit(main())
