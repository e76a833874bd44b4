"""`snakefly sweep`: one training run per seed, in parallel, and the run chosen on validation scenes only.

    snakefly sweep --seeds 0-3 --out runs/sweep --mission train --variant w_smooth
    snakefly sweep --seeds 0,2,5 --out runs/sweep --config train.yaml --cluster 10.0.0.5:6379

Every seed S is the `snakefly train` run with train.seed = S and every other setting as given (the options and
--config file of `snakefly train`), in its own run folder OUT/seed_S/ (config.json, progress.csv, checkpoints,
actor.snakefly; its console in train.log). When it has trained, its actor (actor.snakefly: the run's best
checkpoint by its own periodic evaluations) is validated: `--validation-trials` seeded trials on held-out generated
scenes (sim/world/scenegen.py, scene i drawn from seed `--validation-seed` + i), flown as the run's periodic
evaluations fly (without noise, ended as stalled after train.eval_stall_s without progress). Validation never
flies train, ts1, ts2 or ts3, and its seeds must not overlap the run's own evaluation episodes (train.eval_seed +
i), so the choice is made on scenes that neither training nor checkpoint selection saw. The figures go to
OUT/seed_S/validation.json.

At the end OUT/sweep.md (also printed) and OUT/sweep.json hold every seed's figures and the chosen run, by the
rule `CHOICE_RULE` (written into both), and OUT/actor.snakefly is a copy of the chosen run's actor.

The runs go in parallel on `lab.cluster`'s executors: up to the usable cores (`--workers`) here, or the cluster's
CPUs with `--cluster ADDRESS` (or RAY_ADDRESS), one CPU each (DDPG's update_threads applies inside a run). On a
cluster the run folder travels to the worker (to resume) and back; progress.csv arrives with it at the end.
Resume: a seed whose validation.json has the sweep's settings is reused; a run folder with a checkpoint
continues (only --steps may grow, as `snakefly train --resume`); Ctrl-C stops every running training cleanly
(checkpoint and export, as `snakefly train` does) and the same command again continues.

The machinery is shared with `snakefly reproduce`, which trains its models the same way: `TrainRun` (one
training run in its own folder), `TrainRunJob` (it as a `lab.cluster` task; `SeedRunJob` adds the validation)
and `run_trainings` (the runs on an executor, with the progress lines and Ctrl-C handled).
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from lab.cluster import Executor, Interrupted, Job, LocalExecutor, add_cluster_argument, executor_for
from sim.errors import UserInputError

DEFAULT_VALIDATION_TRIALS = 20
DEFAULT_VALIDATION_SEED = 50_000
"""Validation scene i is drawn from this seed + i: far from train.eval_seed's default 10 000 + i."""
VALIDATION_MISSION = "generated"
RUN_PREFIX = "seed_"
VALIDATION_FILE = "validation.json"
LOG_FILE = "train.log"
SWEEP_MD = "sweep.md"
SWEEP_JSON = "sweep.json"
CHOSEN_BUNDLE = "actor.snakefly"
CHOICE_RULE = ("the highest validation success rate, then the highest mean CAC, then the lowest seed; validation = "
               "the held-out generated scenes only (never train, ts1, ts2, ts3)")


def parse_seeds(text: str) -> list[int]:
    """'0-3' -> [0, 1, 2, 3]; '0,2,5' and '1-3,7' likewise; UserInputError if not that."""
    seeds: list[int] = []
    try:
        for part in text.split(","):
            part = part.strip()
            low, sep, high = part.partition("-")
            values = range(int(low), int(high) + 1) if sep else [int(part)]
            if sep and int(high) < int(low):
                raise ValueError(part)
            seeds.extend(v for v in values if v not in seeds)
    except ValueError:
        raise UserInputError(f"--seeds {text!r}: give seeds as 0-3, 0,2,5 or 1-3,7 (whole numbers >= 0)") from None
    if not seeds or min(seeds) < 0:
        raise UserInputError(f"--seeds {text!r}: give seeds as 0-3, 0,2,5 or 1-3,7 (whole numbers >= 0)")
    return seeds


@dataclass(frozen=True)
class TrainRun:
    """One `snakefly train` run in its own run folder (picklable, a `lab.cluster` task of `TrainRunJob`)."""

    name: str
    """How the run is named in messages (e.g. a model's name)."""
    run_dir: str
    """The run folder, absolute."""
    overrides: Mapping[str, Any]
    """The run's "section.field" settings; file paths absolute (`absolute_paths`)."""
    command: tuple[str, ...] = ()
    files: tuple[str, ...] = ()
    """Files the settings name (a mission YAML, an init_from checkpoint), absolute (`files_named`)."""


@dataclass(frozen=True)
class SeedRun:
    """One seed's training and validation (picklable, a `lab.cluster` task of `SeedRunJob`)."""

    seed: int
    run_dir: str
    """OUT/seed_S, absolute."""
    overrides: Mapping[str, Any]
    """The run's "section.field" settings, train.seed included."""
    validation_trials: int
    validation_seed: int
    command: tuple[str, ...] = ()
    files: tuple[str, ...] = ()
    """Files the settings name (a mission YAML, an init_from checkpoint), absolute."""


def _settings(run: Any, spec: SeedRun) -> dict[str, Any]:
    """What a finished seed's validation.json must match to be reused."""
    return {"sections": json.loads(json.dumps(run.as_dict(), default=list)),
            "validation_trials": spec.validation_trials, "validation_seed": spec.validation_seed,
            "validation_mission": VALIDATION_MISSION}


def _clean(value: Any) -> Any:
    return None if isinstance(value, float) and math.isnan(value) else value


def train_in_folder(run_dir: Path, overrides: Mapping[str, Any], command: Sequence[str],
                    source: str) -> tuple[Any, Any, dict[str, Any]]:
    """In a worker: train, or resume, the `snakefly train` run in `run_dir`, its console in run_dir/train.log.

    A folder with a checkpoint resumes (only the resumable settings may differ); one that holds a run stopped
    before its first checkpoint starts again. The run's config, its `TrainResult` and the row's training figures.
    """
    from rich.console import Console

    from policy import run_config as rc
    from policy import train as tr

    paths = tr.RunPaths(run_dir)
    note = ""
    resume = paths.config.is_file() and paths.checkpoint("latest").is_file() and paths.state("latest").is_file()
    if paths.config.is_file() and not resume:
        note = "restarted: its folder held a run stopped before its first checkpoint"
        for child in run_dir.iterdir():
            shutil.rmtree(child) if child.is_dir() else child.unlink()
    run = rc.resume_config(run_dir, dict(overrides)) if resume else rc.RunConfig.build(dict(overrides), source=source)
    run_dir.mkdir(parents=True, exist_ok=True)
    with (run_dir / LOG_FILE).open("a", encoding="utf-8") as log:
        console = Console(file=log, force_terminal=False, width=120)
        result = tr.train(run_dir, run, resume=resume, command=list(command), console=console)
    row = {"steps": result.steps, "episodes": result.episodes, "train_wall_s": round(result.wall_time_s, 1),
           "best_step": result.best_step, "best_score": result.best_score, "resumed": resume, "note": note}
    return run, result, row


class TrainRunner:
    """In a worker: train (or resume) one run; its row (status "trained", or "interrupted" by Ctrl-C)."""

    def __call__(self, spec: TrainRun) -> dict[str, Any]:
        t0 = time.monotonic()
        _run, result, figures = train_in_folder(Path(spec.run_dir), spec.overrides, spec.command,
                                                f"the settings of {spec.name}")
        return {"name": spec.name, "run_dir": spec.run_dir, **figures,
                "status": "interrupted" if result.stopped_early else "trained", "wall_s": time.monotonic() - t0}


class SeedRunner:
    """In a worker: train (or resume) one seed's run, then validate its actor."""

    def __call__(self, spec: SeedRun) -> dict[str, Any]:
        from policy.bundle import ActorBundle
        from policy.evaluate import evaluate, evaluation_env, summarize_trials

        run_dir = Path(spec.run_dir)
        t0 = time.monotonic()
        run, result, figures = train_in_folder(run_dir, spec.overrides, spec.command, f"sweep: seed {spec.seed}")
        row: dict[str, Any] = {"seed": spec.seed, "run_dir": spec.run_dir, **figures}
        if result.stopped_early:
            return {**row, "status": "interrupted", "wall_s": time.monotonic() - t0}
        bundle = ActorBundle.load(result.bundle)
        stall = run.train.eval_stall_s if run.train.eval_stall_s > 0 else None
        results = evaluate(bundle, VALIDATION_MISSION, spec.validation_trials, spec.validation_seed,
                           env=evaluation_env(bundle, VALIDATION_MISSION), stall_window_s=stall)
        report = summarize_trials(results)
        row.update({"status": "validated", "validation": {k: _clean(v) for k, v in report.items()},
                    "wall_s": time.monotonic() - t0})
        (run_dir / VALIDATION_FILE).write_text(json.dumps({**row, "settings": _settings(run, spec)}, indent=2,
                                                          default=str) + "\n", encoding="utf-8")
        return row


@dataclass(frozen=True)
class TrainRunJob(Job):
    """A training run as a task: it reads the files its settings name and writes (and may resume) its run folder.
    Ctrl-C reaches it as SIGINT: it checkpoints, exports and returns, as `snakefly train` does. No time limit."""

    stop_politely = True

    def runner(self) -> Any:
        return TrainRunner()

    def failed(self, spec: Any, outcome: str, reason: str, wall_s: float) -> dict[str, Any]:
        return {"name": spec.name, "run_dir": spec.run_dir, "status": outcome, "note": reason, "wall_s": wall_s}

    def inputs(self, spec: Any) -> tuple[str, ...]:
        return spec.files

    def output_dir(self, spec: Any) -> str:
        return spec.run_dir

    def relocate(self, spec: Any, files: Mapping[str, str], out_dir: str | None) -> Any:
        def moved(value: Any) -> Any:
            if isinstance(value, str):
                return files.get(value, value)
            if isinstance(value, tuple):
                return tuple(moved(v) for v in value)
            return value

        return replace(spec, run_dir=out_dir if out_dir is not None else spec.run_dir,
                       overrides={k: moved(v) for k, v in spec.overrides.items()})

    def restore(self, spec: Any, result: dict[str, Any]) -> dict[str, Any]:
        return {**result, "run_dir": spec.run_dir}

    def label(self, spec: Any) -> str:
        return str(spec.name)


@dataclass(frozen=True)
class SeedRunJob(TrainRunJob):
    """A seed's run as a task (`TrainRunJob`), then the validation of its actor."""

    def runner(self) -> SeedRunner:
        return SeedRunner()

    def failed(self, spec: SeedRun, outcome: str, reason: str, wall_s: float) -> dict[str, Any]:
        return {"seed": spec.seed, "run_dir": spec.run_dir, "status": outcome, "note": reason, "wall_s": wall_s}

    def label(self, spec: SeedRun) -> str:
        return f"seed {spec.seed}"


@dataclass
class SweepResult:
    """What `sweep` did: every seed's row (seed order), the chosen seed, where the tables are."""

    rows: list[dict[str, Any]]
    chosen: int | None
    out_dir: Path
    where: str
    retried: list[str] = field(default_factory=list)
    interrupted: bool = False

    @property
    def markdown_path(self) -> Path:
        return self.out_dir / SWEEP_MD


def files_named(overrides: Mapping[str, Any]) -> tuple[str, ...]:
    """The existing files a run's settings name (mission YAML paths, an init_from checkpoint), absolute."""
    found: list[str] = []
    for value in overrides.values():
        for item in value if isinstance(value, tuple) else (value,):
            if isinstance(item, str) and item and Path(item).is_file():
                found.append(str(Path(item).resolve()))
    return tuple(dict.fromkeys(found))


def absolute_paths(overrides: Mapping[str, Any]) -> dict[str, Any]:
    """The settings with every existing file path made absolute (a worker runs elsewhere)."""
    def fix(item: Any) -> Any:
        return str(Path(item).resolve()) if isinstance(item, str) and item and Path(item).is_file() else item

    return {k: tuple(fix(v) for v in value) if isinstance(value, tuple) else fix(value)
            for k, value in overrides.items()}


def choose(rows: Sequence[Mapping[str, Any]]) -> int | None:
    """The chosen seed by CHOICE_RULE among the validated rows (None: none validated)."""
    validated = [r for r in rows if r.get("status") == "validated"]
    if not validated:
        return None

    def key(r: Mapping[str, Any]) -> tuple[float, float, int]:
        v = r["validation"]
        cac = v.get("cac_percent")
        return (-float(v["success_rate"]), -(float(cac) if cac is not None else -math.inf), int(r["seed"]))

    return int(min(validated, key=key)["seed"])


def _pct(value: Any) -> str:
    return "NA" if value is None else f"{100 * float(value):.1f} %"


def _num(value: Any, digits: int = 3) -> str:
    return "NA" if value is None else f"{float(value):.{digits}f}"


def sweep_markdown(result: SweepResult, settings: Mapping[str, Any]) -> str:
    """sweep.md: the settings, one row per seed, the chosen run and the rule."""
    n, s0 = settings["validation_trials"], settings["validation_seed"]
    lines = ["# Seed sweep", "",
             f"{len(result.rows)} seeds on {result.where}. Validation: {n} trials on held-out generated scenes "
             f"(scene i drawn from seed {s0} + i: {s0}-{s0 + n - 1}), flown as the runs' own evaluations fly.", "",
             "| seed | status | env steps | best step | validation success (95 % CI) | CAC | collisions | "
             "avg accel (m/s²) | run |", "|---|---|---|---|---|---|---|---|---|"]
    for r in result.rows:
        v = r.get("validation") or {}
        success = f"{_pct(v['success_rate'])} ({_pct(v['success_ci95_low'])} - {_pct(v['success_ci95_high'])})" \
            if v else "NA"
        mark = " **chosen**" if r["seed"] == result.chosen else ""
        lines.append(f"| {r['seed']}{mark} | {r['status']}{' (' + r['note'] + ')' if r.get('note') else ''} | "
                     f"{r.get('steps', 'NA')} | {r.get('best_step') if r.get('best_step') is not None else 'NA'} | "
                     f"{success} | {_num(v.get('cac_percent'), 1)} | {_pct(v.get('collision_rate')) if v else 'NA'} | "
                     f"{_num(v.get('avg_acceleration_mps2'))} | {r['run_dir']} |")
    lines += ["", f"Choice rule: {CHOICE_RULE}.", ""]
    if result.chosen is not None:
        lines.append(f"Chosen: seed {result.chosen} ({result.out_dir / f'{RUN_PREFIX}{result.chosen}'}); its actor is "
                     f"copied to {result.out_dir / CHOSEN_BUNDLE}.")
    else:
        lines.append("Chosen: none (no seed was validated).")
    if result.retried:
        lines.append(f"Run again after their worker died: {', '.join(result.retried)}.")
    if result.interrupted:
        lines.append("Interrupted: the same command again continues the unfinished seeds.")
    return "\n".join(lines) + "\n"


class _Progress:
    """Every running run's last progress.csv step on stderr, every few seconds (runs on this machine only).

    runs: (label, run folder, total steps) of each; `done` holds the indices of the finished ones."""

    def __init__(self, runs: Sequence[tuple[str, Path, int]], enabled: bool) -> None:
        self.runs, self.enabled = runs, enabled
        self.done: set[int] = set()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="sweep-progress", daemon=True)

    def __enter__(self) -> _Progress:
        if self.enabled:
            self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(5.0)

    def _loop(self) -> None:
        while not self._stop.wait(10.0):
            parts = []
            for i, (label, run_dir, total) in enumerate(self.runs):
                if i in self.done:
                    continue
                step = _last_step(run_dir / "progress.csv")
                if step is not None:
                    parts.append(f"{label} {step}/{total}")
            if parts:
                print("  training: " + ", ".join(parts), file=sys.stderr, flush=True)


def _last_step(path: Path) -> int | None:
    try:
        lines = path.read_text(encoding="utf-8").strip().splitlines()
    except OSError:
        return None
    if len(lines) < 2:
        return None
    try:
        return int(lines[-1].split(",", 1)[0])
    except ValueError:
        return None


def run_trainings(executor: Executor, job: TrainRunJob, specs: Sequence[Any], totals: Sequence[int],
                  on_result: Callable[[int, dict[str, Any]], None] | None = None,
                  progress: bool = True) -> tuple[dict[int, dict[str, Any]], bool]:
    """Run every spec's training (a `TrainRun`, or a `SeedRun` with `SeedRunJob`) on `executor`, as many at once
    as it has slots, each in its own run folder; locally, every running run's step on stderr every 10 s (`totals`:
    each run's steps). `on_result(index, row)` as each finishes. (Each finished spec's row by index, whether Ctrl-C
    stopped them: then the running ones checkpointed and returned, and the rows of the unfinished ones are absent or
    "interrupted".)"""
    results: dict[int, dict[str, Any]] = {}
    runs = [(job.label(spec), Path(spec.run_dir), int(total)) for spec, total in zip(specs, totals, strict=True)]
    with _Progress(runs, progress and isinstance(executor, LocalExecutor)) as bar:
        def finished(i: int, row: dict[str, Any]) -> None:
            bar.done.add(i)
            if on_result is not None:
                on_result(i, row)

        try:
            results.update(enumerate(executor.map(job, specs, finished)))
        except Interrupted as stop:
            results.update(stop.results)
            return results, True
    return results, False


def sweep(seeds: Sequence[int], out_dir: Path, overrides: Mapping[str, Any], *, validation_trials: int =
          DEFAULT_VALIDATION_TRIALS, validation_seed: int = DEFAULT_VALIDATION_SEED, cluster: str | None = None,
          workers: int | None = None, executor: Executor | None = None, command: Sequence[str] = (),
          progress: bool = True) -> SweepResult:
    """Train and validate one run per seed (module docstring); write sweep.md and sweep.json; the result."""
    from policy import run_config as rc

    if "train.seed" in overrides:
        raise UserInputError("--seed: a sweep sets each run's seed from --seeds; drop --seed")
    if validation_trials < 1 or validation_seed < 0:
        raise UserInputError(f"--validation-trials {validation_trials} / --validation-seed {validation_seed}: give "
                             f"at least one trial and a seed >= 0")
    overrides = absolute_paths(overrides)
    out_dir = Path(out_dir).resolve()
    specs, reused = [], {}
    for seed in seeds:  # every run's config is built (and checked) before anything trains
        run = rc.RunConfig.build({**overrides, "train.seed": seed}, source=f"sweep settings (seed {seed})")
        t = run.train
        if VALIDATION_MISSION in t.eval_missions and not (validation_seed >= t.eval_seed + t.eval_episodes or
                                                          validation_seed + validation_trials <= t.eval_seed):
            raise UserInputError(f"--validation-seed {validation_seed}: its scenes ({validation_seed} + i) overlap the "
                                 f"runs' own evaluation episodes on generated scenes (train.eval_seed {t.eval_seed} + "
                                 f"i, {t.eval_episodes} of them), which pick the best checkpoint; choose another")
        spec = SeedRun(seed, str(out_dir / f"{RUN_PREFIX}{seed}"), {**overrides, "train.seed": seed},
                       validation_trials, validation_seed, tuple(command), files_named(overrides))
        marker = Path(spec.run_dir) / VALIDATION_FILE
        if marker.is_file():
            done = json.loads(marker.read_text(encoding="utf-8"))
            if done.get("settings") == _settings(run, spec):
                done.pop("settings")
                reused[seed] = {**done, "run_dir": spec.run_dir, "note": "reused: validated before"}
                continue
            marker.unlink()  # other settings (e.g. more steps): train on and validate again
        specs.append(spec)
    out_dir.mkdir(parents=True, exist_ok=True)
    if executor is None:
        executor = executor_for(cluster, workers if workers is not None else min(len(seeds), _cores()))
    settings = {"seeds": list(seeds), "validation_trials": validation_trials, "validation_seed": validation_seed,
                "validation_mission": VALIDATION_MISSION, "overrides": {k: v for k, v in overrides.items()},
                "choice_rule": CHOICE_RULE, "where": executor.description}
    print(f"sweep: {len(seeds)} seeds ({len(reused)} validated before), {len(specs)} to train on "
          f"{executor.description}; runs in {out_dir}/{RUN_PREFIX}S", file=sys.stderr, flush=True)
    total = int(rc.RunConfig.build({**overrides, "train.seed": seeds[0]}).train.steps)

    def finished(i: int, row: dict[str, Any]) -> None:
        v = row.get("validation") or {}
        figures = f": validation success {_pct(v.get('success_rate'))}, CAC {_num(v.get('cac_percent'), 1)}" \
            if v else ""
        print(f"  seed {row['seed']}: {row['status']}{figures}", file=sys.stderr, flush=True)

    done, interrupted = run_trainings(executor, SeedRunJob(), specs, [total] * len(specs), finished, progress)
    results = {specs[i].seed: row for i, row in done.items()}
    rows = []
    for seed in seeds:
        if seed in reused:
            rows.append(reused[seed])
        elif seed in results:
            rows.append(results[seed])
        else:
            rows.append({"seed": seed, "run_dir": str(out_dir / f"{RUN_PREFIX}{seed}"), "status": "interrupted",
                         "note": "not finished"})
    interrupted = interrupted or any(r["status"] == "interrupted" for r in rows)
    result = SweepResult(rows, choose(rows), out_dir, executor.description, list(executor.retried), interrupted)
    if result.chosen is not None:
        shutil.copyfile(out_dir / f"{RUN_PREFIX}{result.chosen}" / "actor.snakefly", out_dir / CHOSEN_BUNDLE)
    (out_dir / SWEEP_MD).write_text(sweep_markdown(result, settings), encoding="utf-8")
    (out_dir / SWEEP_JSON).write_text(json.dumps({**settings, "chosen": result.chosen, "rows": rows,
                                                  "retried": result.retried, "interrupted": interrupted},
                                                 indent=2, default=str) + "\n", encoding="utf-8")
    return result


def _cores() -> int:
    from sim.machine import usable_cores

    return usable_cores()


# ---------------------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------------------

DESCRIPTION = """\
Train one `snakefly train` run per seed, in parallel (up to the usable cores, or the cluster's CPUs with
--cluster), each in its own run folder OUT/seed_S (progress, checkpoints, resume), validate every run's actor on
held-out generated scenes only (never train, ts1, ts2, ts3), and print a table of every seed's validation
figures and the chosen run, by the rule written under it (OUT/sweep.md, OUT/sweep.json; the chosen actor is
copied to OUT/actor.snakefly). Every `snakefly train` option applies to each run, but --seed. Ctrl-C stops the
trainings cleanly; the same command again continues. See docs/training.md and docs/cluster.md.

  snakefly sweep --seeds 0-3 --out runs/sweep --mission train --variant w_smooth
"""


def _add_sweep_arguments(parser: argparse.ArgumentParser) -> None:
    from policy.cli import add_run_options

    parser.add_argument("--seeds", required=True, metavar="SEEDS", help="the runs' seeds: 0-3, 0,2,5 or 1-3,7")
    parser.add_argument("--out", required=True, type=Path, metavar="DIR",
                        help="the sweep's folder: a run folder per seed (seed_S), sweep.md, sweep.json")
    parser.add_argument("--validation-trials", type=int, default=DEFAULT_VALIDATION_TRIALS, metavar="N",
                        help=f"validation trials per run, on held-out generated scenes (default "
                             f"{DEFAULT_VALIDATION_TRIALS})")
    parser.add_argument("--validation-seed", type=int, default=DEFAULT_VALIDATION_SEED, metavar="S",
                        help=f"validation scene i is drawn from seed S + i (default {DEFAULT_VALIDATION_SEED})")
    parser.add_argument("--workers", type=int, default=None, metavar="N",
                        help="runs at once (default: one per seed, up to the usable cores; with --cluster, up to "
                             "the cluster's CPUs)")
    add_cluster_argument(parser, "the training runs")
    add_run_options(parser)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `sweep` to the `snakefly` command line (its training options are added when it is parsed)."""
    from policy.cli import LazyParser

    placeholder = subparsers.add_parser("sweep", help="train one run per seed in parallel, choose on validation scenes")
    parser = LazyParser(_add_sweep_arguments, prog=placeholder.prog, description=DESCRIPTION,
                        formatter_class=argparse.RawDescriptionHelpFormatter)
    subparsers.choices["sweep"] = parser
    parser.set_defaults(func=run_command)


def run_command(args: argparse.Namespace) -> int:
    """`snakefly sweep`: 0 when every seed is validated, 130 when interrupted, 1 when a seed failed."""
    from policy.cli import run_overrides

    result = sweep(parse_seeds(args.seeds), args.out, run_overrides(args), validation_trials=args.validation_trials,
                   validation_seed=args.validation_seed, cluster=args.cluster, workers=args.workers,
                   command=list(sys.argv))
    print(result.markdown_path.read_text(encoding="utf-8").rstrip())
    print(f"\nsweep: {result.markdown_path}\n       {result.out_dir / SWEEP_JSON}")
    if result.interrupted:
        return 130
    return 0 if all(r["status"] == "validated" for r in result.rows) else 1
