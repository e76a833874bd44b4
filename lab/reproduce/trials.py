"""Evaluating one model on the test scenes: its trials, by either pipeline, as the rows of its trials.csv.

`--pipeline full` flies every trial through SITL + MAVLink + bridge (`lab.evaluate_full`, which writes the
CSV, its own results.md/json and the trials' logs); `--pipeline env` runs the bundle in the Gymnasium env
(`policy.evaluate`), in this process or on one of `lab.cluster`'s executors (worker processes here, or a Ray
cluster with --cluster), and writes the same columns where they apply plus the episode return. Trial i of
every scene uses seed `seed` + i and starts where `sim.world.trials.trial_start` puts it, in both pipelines;
the env's trials are identical for any number of workers, here or on a cluster.

An evaluation is complete when `eval/<model>/reproduce.json` is written, after its last trial, with the
settings its rows depend on (`eval_fingerprint`): the same settings again reuse it, a new actor with the
same settings evaluates again, other settings are refused. A partial evaluation is removed and redone.
"""

from __future__ import annotations

import csv
import json
import math
import shutil
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from lab.cluster import Executor, Job, LocalExecutor, cluster_address, executor_for
from lab.evaluate_full import CSV_FIELDS, METRIC_FIELDS, FullEvalConfig, evaluate_full, progress_bar, summarize_rows
from lab.reproduce.actors import file_sha256
from lab.reproduce.paper import SCENES
from lab.reproduce.plan import EVAL_MARKER, RESULTS_JSON, TRIALS_CSV, ModelEntry, ReproduceConfig
from sim.errors import UserInputError
from sim.world.trials import trial_seed, trial_start


def env_csv_fields() -> tuple[str, ...]:
    """trials.csv of the env pipeline: the full pipeline's columns where they apply, plus the episode return."""
    columns = [name for name in CSV_FIELDS if name != "log_dir"]  # the env flies no logs
    after_steps = columns.index("steps") + 1
    return (*columns[:after_steps], "episode_return", *columns[after_steps:])


@dataclass(frozen=True)
class EnvTrialSpec:
    """One env-pipeline trial (picklable, for worker processes)."""

    mission: str
    """The scene (a bundled mission name)."""
    index: int
    """The trial's number within its scene."""
    seed: int
    """The trial's seed (the run's seed + index)."""
    bundle_path: str
    """The actor bundle file, resolved."""
    time_limit_s: float | None
    """Override of the scene's trials.time_limit_s (None: the scene's own)."""


def scene_mission(name: str, time_limit_s: float | None) -> Any:
    """A scene's mission, with its trials.time_limit_s replaced when one is given."""
    from sim.world.mission import load_mission

    mission = load_mission(name)
    if time_limit_s is None:
        return mission
    return mission.model_copy(update={"trials": mission.trials.model_copy(update={"time_limit_s": time_limit_s})})


class EnvTrialRunner:
    """Runs env-pipeline trials, keeping the bundle and the envs of the current bundle between them."""

    def __init__(self) -> None:
        self._bundle_path: str | None = None
        self._bundle: Any = None
        self._envs: dict[str, Any] = {}
        self._missions: dict[str, Any] = {}

    def __call__(self, spec: EnvTrialSpec) -> dict[str, Any]:
        """Fly one trial; its CSV row."""
        from policy.bundle import ActorBundle
        from policy.evaluate import evaluation_env, run_trial

        if spec.bundle_path != self._bundle_path:  # one bundle's envs at a time: each holds a JSBSim model
            self._bundle_path, self._bundle, self._envs = spec.bundle_path, ActorBundle.load(spec.bundle_path), {}
        key = f"{spec.mission}@{spec.time_limit_s}"
        if key not in self._missions:
            self._missions[key] = scene_mission(spec.mission, spec.time_limit_s)
        mission = self._missions[key]
        if key not in self._envs:
            self._envs[key] = evaluation_env(self._bundle, mission)
        t0 = time.monotonic()
        result = run_trial(self._bundle, self._envs[key], spec.seed, spec.mission)
        start = trial_start(mission, spec.seed)
        return {"mission": spec.mission, "trial": spec.index, "seed": spec.seed, "start_x_m": start[0],
                "start_y_m": start[1], "start_z_m": start[2], "outcome": result.outcome, "reason": "",
                **result.metrics.as_dict(), "steps": result.steps, "episode_return": result.episode_return,
                "wall_s": time.monotonic() - t0}


def env_failed_row(spec: EnvTrialSpec, outcome: str, reason: str, wall_s: float) -> dict[str, Any]:
    """The row of an env trial without a result (its worker died twice, or it hung): not a success."""
    start = trial_start(scene_mission(spec.mission, spec.time_limit_s), spec.seed)
    return {"mission": spec.mission, "trial": spec.index, "seed": spec.seed, "start_x_m": start[0],
            "start_y_m": start[1], "start_z_m": start[2], "outcome": outcome, "reason": reason,
            **dict.fromkeys(METRIC_FIELDS), "success": False, "collided": False, "steps": None,
            "episode_return": None, "wall_s": wall_s}


@dataclass(frozen=True)
class EnvTrialJob(Job):
    """An env-pipeline trial as a `lab.cluster` task: it reads its bundle, writes nothing."""

    def runner(self) -> EnvTrialRunner:
        return EnvTrialRunner()

    def failed(self, spec: EnvTrialSpec, outcome: str, reason: str, wall_s: float) -> dict[str, Any]:
        return env_failed_row(spec, outcome, reason, wall_s)

    def inputs(self, spec: EnvTrialSpec) -> tuple[str]:
        return (spec.bundle_path,)

    def relocate(self, spec: EnvTrialSpec, files: Mapping[str, str], out_dir: str | None) -> EnvTrialSpec:
        return replace(spec, bundle_path=files[spec.bundle_path])

    def label(self, spec: EnvTrialSpec) -> str:
        return f"{spec.mission} trial {spec.index} (seed {spec.seed})"


def run_env_trials(specs: Sequence[EnvTrialSpec], jobs: int, on_row: Callable[[dict[str, Any]], None],
                   runner: EnvTrialRunner | None = None, executor: Executor | None = None) -> list[dict[str, Any]]:
    """Every spec's row, in spec order: on `executor` when one is given; else in this process with jobs = 1, or
    on `jobs` local worker processes."""
    if executor is None and (jobs <= 1 or len(specs) <= 1):
        runner = runner if runner is not None else EnvTrialRunner()
        rows = []
        for spec in specs:
            rows.append(runner(spec))
            on_row(rows[-1])
        return rows
    if executor is None:
        executor = LocalExecutor(min(jobs, len(specs)))
    return executor.map(EnvTrialJob(), specs, lambda i, row: on_row(row))


def write_trials_csv(path: Path, columns: Sequence[str], rows: Sequence[Mapping[str, Any]]) -> None:
    """The rows as a CSV with these columns; None is written as an empty field."""
    with path.open("w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=list(columns))
        writer.writeheader()
        for r in rows:
            writer.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in columns})


def read_trials_csv(path: Path) -> list[dict[str, Any]]:
    """The rows of a trials.csv (either pipeline): success and collided as bools, metrics as floats (NaN)."""
    rows = []
    with path.open(newline="", encoding="utf-8") as f:
        for raw in csv.DictReader(f):
            row: dict[str, Any] = dict(raw)
            row["trial"], row["seed"] = int(raw["trial"]), int(raw["seed"])
            for name in METRIC_FIELDS:
                if name in ("success", "collided"):
                    row[name] = raw[name] == "True"
                else:
                    # .get: a trials.csv written before a metric column was added reads as NaN there
                    value = raw.get(name)
                    row[name] = math.nan if value in (None, "") else float(value)
            rows.append(row)
    return rows


def eval_fingerprint(config: ReproduceConfig, bundle: Path) -> dict[str, Any]:
    """The settings an evaluation's rows depend on: equal fingerprints, equal trials."""
    return {"pipeline": config.pipeline, "scenes": list(SCENES), "trials_per_scene": config.trials,
            "seed": config.seed, "time_limit_s": config.time_limit_s, "bundle_sha256": file_sha256(bundle),
            "trial_timeout_s": config.trial_timeout_s if config.pipeline == "full" else None}


def evaluate_model(entry: ModelEntry, config: ReproduceConfig, console: Any, progress: bool = True,
                   runner: EnvTrialRunner | None = None, executor: Executor | None = None) -> None:
    """Evaluate the entry's bundle on the scenes (or reuse a complete evaluation with the same settings).

    executor: where the trials run (default: `config.cluster`'s Ray cluster, else worker processes here).
    """
    assert entry.bundle is not None
    eval_dir = entry.eval_dir(config.out_dir)
    marker = eval_dir / EVAL_MARKER
    fingerprint = eval_fingerprint(config, entry.bundle)
    if marker.is_file():
        previous = json.loads(marker.read_text(encoding="utf-8"))
        if previous.get("fingerprint") == fingerprint:
            console.print(f"  {entry.name}: evaluated before with the same settings, reusing {eval_dir / TRIALS_CSV}")
            entry.rows, entry.status = read_trials_csv(eval_dir / TRIALS_CSV), "evaluated"
            return
        before = previous.get("fingerprint", {})
        changed_keys = [k for k, v in fingerprint.items() if before.get(k) != v]
        changed = ", ".join(f"{k} {before.get(k)!r} -> {fingerprint[k]!r}" for k in changed_keys)
        if changed_keys == ["bundle_sha256"]:
            # Same settings, another actor (trained further, or a new shipped file): the old trials are stale.
            console.print(f"  {entry.name}: the actor changed since {eval_dir} was evaluated; evaluating again")
        else:
            raise UserInputError(f"{eval_dir}: holds an evaluation of {entry.name} with other settings ({changed}); "
                                 f"choose another --out, or delete {eval_dir} to evaluate again")
    if eval_dir.exists():  # interrupted, or of an older actor: its partial logs and rows are not results
        shutil.rmtree(eval_dir)
    eval_dir.mkdir(parents=True)
    total = len(SCENES) * config.trials
    if executor is None and (config.pipeline == "full" or cluster_address(config.cluster) is not None):
        executor = executor_for(config.cluster, config.jobs if cluster_address(config.cluster) else config.workers)
    where = executor.description if executor is not None \
        else "in this process" if config.workers <= 1 else f"in {config.workers} worker processes here"
    console.print(f"  {entry.name}: evaluating {entry.bundle} on {', '.join(SCENES)}: {total} trials, "
                  f"{config.pipeline} pipeline, {where}")
    if config.pipeline == "full":
        evaluate_full(entry.bundle, list(SCENES), config.trials, config.seed, out_dir=eval_dir,
                      config=FullEvalConfig(trial_timeout_s=config.trial_timeout_s),
                      time_limit_s=config.time_limit_s, progress=progress, executor=executor)
    else:
        specs = [EnvTrialSpec(scene, i, trial_seed(config.seed, i), str(entry.bundle.resolve()), config.time_limit_s)
                 for scene in SCENES for i in range(config.trials)]
        with progress_bar(progress, total, entry.name) as advance:
            rows = run_env_trials(specs, config.workers, advance, runner, executor)
        write_trials_csv(eval_dir / TRIALS_CSV, env_csv_fields(), rows)
        report = {"policy": entry.name, "bundle": str(entry.bundle), "pipeline": "env", "seed": config.seed,
                  **summarize_rows(rows), "missions": {s: summarize_rows([r for r in rows if r["mission"] == s])
                                                       for s in SCENES}}
        (eval_dir / RESULTS_JSON).write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    marker.write_text(json.dumps({"model": entry.name, "bundle": str(entry.bundle), "fingerprint": fingerprint},
                                 indent=2) + "\n", encoding="utf-8")
    entry.rows, entry.status = read_trials_csv(eval_dir / TRIALS_CSV), "evaluated"
