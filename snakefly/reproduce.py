"""`snakefly reproduce`: the paper's Tables I and II, from trained or shipped actors, with 95 % intervals.

    snakefly reproduce paper --out runs/paper                          # train the models, evaluate, write tables
    snakefly reproduce paper --out runs/paper --use-shipped            # policy/actors/NAME.snakefly instead
    snakefly reproduce table1 --out runs/t1 --use-shipped --pipeline env --trials 20

The models are `policy.config.PAPER_VARIANTS`: Table I compares `wo_smooth` and `w_smooth` on the test
scenes ts1, ts2, ts3 (average acceleration and curvature over the successful trials, success rate);
Table II compares `deep_dist`, `shallow_dist`, `deep_vec` and `shallow_vec` by success rate and CAC
pooled over the three scenes (the paper's 63.67 % is 191 of 300 trials).

`shallow_vec` has exactly the reward config of `wo_smooth` (shallow depth, unit vector, no R_smooth):
the paper's Table II "shallow + vec" model is its WO_smooth design. So it is trained once, as
`wo_smooth`, and that model's trials fill both its Table I rows and Table II's shallow + vec column.
With `--use-shipped`, a shipped `shallow_vec` actor is evaluated on its own when there is one;
otherwise the shipped `wo_smooth` stands for it, and the tables say so.

Each trial i of a scene uses seed `--seed` + i, for every model alike. `--pipeline full` flies every
trial through SITL + MAVLink + bridge (`lab.evaluate_full`); `--pipeline env` runs the bundle in the
Gymnasium env in process (`policy.evaluate`), a faster path. Rates get Wilson 95 % intervals and means
Student-t 95 % intervals (`sim.world.metrics`), all recomputed from the per-trial CSVs.

`--out DIR` holds everything:

    results.md                      both tables beside the paper's numbers (what is committed as docs/results.md)
    results.json                    the same numbers, the settings, machine, versions, and each model's facts
    eval/<model>/trials.csv         one row per trial (and, full pipeline, results.md/json and trials/<logs>)
    eval/<model>/reproduce.json     written last: marks the evaluation complete, with its settings
    runs/<model>/                   the `snakefly train` run of each model (without --use-shipped)

Ctrl-C keeps what is finished: a training stops cleanly at its next step (its checkpoint is kept), an
evaluation in flight is dropped, finished models stay, and the tables are written with what there is.
Running the same command again resumes: finished trainings and evaluations with the same settings are
reused, an interrupted training resumes from its checkpoint.
"""

from __future__ import annotations

import argparse
import csv
import datetime as dt
import hashlib
import json
import math
import os
import platform
import shlex
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from sim.errors import UserInputError
from sim.machine import describe_machine

TABLES: dict[str, tuple[str, ...]] = {"paper": ("table1", "table2"), "table1": ("table1",), "table2": ("table2",)}
"""What `snakefly reproduce TABLE` makes: both tables, or one."""
PIPELINES = ("full", "env")
SCENES: tuple[str, ...] = ("ts1", "ts2", "ts3")
"""The paper's three unseen test scenes (bundled missions)."""
TABLE1_MODELS: tuple[str, ...] = ("wo_smooth", "w_smooth")
"""Table I's models, in the paper's column order."""
TABLE2_MODELS: tuple[str, ...] = ("deep_dist", "shallow_dist", "deep_vec", "shallow_vec")
"""Table II's models, in the paper's column order."""
SAME_MODEL: dict[str, str] = {"shallow_vec": "wo_smooth"}
"""Table models whose reward config equals another's: trained (and by default evaluated) as that one."""
MODEL_TITLES: dict[str, str] = {"wo_smooth": "WO_smooth", "w_smooth": "W_smooth", "deep_dist": "deep + dist",
                                "shallow_dist": "shallow + dist", "deep_vec": "deep + vec",
                                "shallow_vec": "shallow + vec"}
SCENE_TITLES: dict[str, str] = {"ts1": "TS1", "ts2": "TS2", "ts3": "TS3"}

DEFAULT_TRIALS_PER_SCENE = 100
RESULTS_MD = "results.md"
RESULTS_JSON = "results.json"
EVAL_DIR = "eval"
RUNS_DIR = "runs"
TRIALS_CSV = "trials.csv"
EVAL_MARKER = "reproduce.json"
"""Written into eval/<model>/ after its last trial: the evaluation is complete, with these settings."""
TRAIN_MARKER = "reproduce_train.json"
"""Written into runs/<model>/ when its training reached its steps."""
RESULTS_FORMAT = "snakefly-reproduce"
RESULTS_FORMAT_VERSION = 1
PLACEHOLDER = "TO WRITE (lead)"
"""Marks the prose of results.md that a person writes; the command never invents it."""


@dataclass(frozen=True)
class PaperTable1Cell:
    """One scene and model of the paper's Table I (None: the paper's NA)."""

    avg_acceleration_mps2: float | None
    avg_curvature_per_m: float | None
    success_percent: float
    trials: int


@dataclass(frozen=True)
class PaperTable2Cell:
    """One model of the paper's Table II, pooled over TS1-TS3."""

    success_percent: float
    cac_percent: float
    trials: int


PAPER_TABLE1: dict[tuple[str, str], PaperTable1Cell] = {
    ("wo_smooth", "ts1"): PaperTable1Cell(0.07, 0.08, 99.0, 100),
    ("wo_smooth", "ts2"): PaperTable1Cell(0.04, 0.08, 45.0, 50),
    ("wo_smooth", "ts3"): PaperTable1Cell(None, None, 0.0, 100),
    ("w_smooth", "ts1"): PaperTable1Cell(0.03, 0.06, 90.0, 100),
    ("w_smooth", "ts2"): PaperTable1Cell(0.03, 0.05, 57.0, 50),
    ("w_smooth", "ts3"): PaperTable1Cell(0.04, 0.06, 100.0, 100),
}
"""Table I of the paper; trials per scene 100 / 50 / 100 as its text says."""
PAPER_TABLE2: dict[str, PaperTable2Cell] = {
    "deep_dist": PaperTable2Cell(3.0, 50.18, 300),
    "shallow_dist": PaperTable2Cell(18.33, 55.10, 300),
    "deep_vec": PaperTable2Cell(3.0, 57.25, 300),
    "shallow_vec": PaperTable2Cell(63.67, 87.33, 300),
}
"""Table II of the paper: 100 trials in each of TS1, TS2, TS3, pooled."""


# ---------------------------------------------------------------------------------------------------
# Settings
# ---------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ReproduceConfig:
    """Everything `snakefly reproduce` is told; `check()` says what is wrong with it."""

    table: str
    """paper (both tables), table1 or table2."""
    out_dir: Path
    use_shipped: bool = False
    """Evaluate the shipped actors (actors_dir/NAME.snakefly) instead of training."""
    actors_dir: Path | None = None
    """Where the shipped actors are (default policy/actors)."""
    allow_missing: bool = False
    """With use_shipped: a missing actor becomes a 'missing' row instead of an error."""
    trials: int = DEFAULT_TRIALS_PER_SCENE
    """Trials per scene and model."""
    seed: int = 0
    """Trial i of every scene uses seed + i."""
    pipeline: str = "full"
    jobs: int | None = None
    """Worker processes for the trials (default: the usable cores)."""
    time_limit_s: float | None = None
    """Override of the scenes' trials.time_limit_s (not the paper's setting; recorded in the results)."""
    trial_timeout_s: float = 300.0
    """Full pipeline: wall seconds per trial before it counts as hung."""
    steps: int | None = None
    """Training: env steps per model (default TrainConfig.steps)."""
    train_seed: int | None = None
    """Training: seed of every model's run (default TrainConfig.seed)."""
    config_all: Path | None = None
    """Training: a `snakefly train` config file (sections train, rewards, ddpg) for every run."""
    config_per_model: tuple[tuple[str, Path], ...] = ()
    """Training: (model, config file) applied after config_all for that model's run."""

    @property
    def actors(self) -> Path:
        """The shipped actors' directory."""
        if self.actors_dir is not None:
            return self.actors_dir
        from policy.shipped import ACTORS_DIR

        return ACTORS_DIR

    @property
    def workers(self) -> int:
        """Worker processes for the trials."""
        if self.jobs is not None:
            return self.jobs
        return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)

    def check(self) -> None:
        """Raise UserInputError naming the first bad setting and its fix."""
        if self.table not in TABLES:
            raise UserInputError(f"table {self.table!r}: unknown; use {', '.join(TABLES)} (paper = both tables)")
        if self.pipeline not in PIPELINES:
            raise UserInputError(f"--pipeline {self.pipeline!r}: use full or env")
        for name, value, low in (("--trials", self.trials, 1), ("--seed", self.seed, 0), ("--jobs", self.jobs, 1),
                                 ("--steps", self.steps, 1), ("--train-seed", self.train_seed, 0)):
            if value is None and name in ("--jobs", "--steps", "--train-seed"):
                continue
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise UserInputError(f"{name} {value!r}: give a whole number >= {low}")
        for name, seconds in (("--time-limit-s", self.time_limit_s), ("--trial-timeout-s", self.trial_timeout_s)):
            if seconds is not None and (isinstance(seconds, bool) or not isinstance(seconds, int | float)
                                        or not (math.isfinite(seconds) and seconds > 0)):
                raise UserInputError(f"{name} {seconds!r}: give a positive number of seconds")
        if self.use_shipped:
            given = [name for name, value in (("--steps", self.steps), ("--train-seed", self.train_seed),
                                              ("--config", self.config_all or self.config_per_model or None))
                     if value is not None]
            if given:
                raise UserInputError(f"{', '.join(given)}: training settings, but --use-shipped trains nothing; drop "
                                     f"them, or drop --use-shipped to train")
            if not self.actors.is_dir():
                raise UserInputError(f"--actors-dir {self.actors}: no such directory")
        else:
            if self.actors_dir is not None or self.allow_missing:
                raise UserInputError("--actors-dir and --allow-missing go with --use-shipped; add it, or drop them")
        for path in ([self.config_all] if self.config_all is not None else []) + [p for _, p in self.config_per_model]:
            if not Path(path).is_file():
                raise UserInputError(f"--config {path}: no such file")
        seen: set[str] = set()
        for name, path in self.config_per_model:
            if name in SAME_MODEL:
                raise UserInputError(f"--config {name}={path}: {name} is trained as {SAME_MODEL[name]} (the same "
                                     f"reward config); give --config {SAME_MODEL[name]}={path}")
            if name not in trained_models(self.table):
                raise UserInputError(f"--config {name}={path}: {self.table} trains no model {name!r}; its models: "
                                     f"{', '.join(trained_models(self.table))}")
            if name in seen:
                raise UserInputError(f"--config {name}=...: given twice; give one file per model")
            seen.add(name)


def table_models(table: str) -> list[str]:
    """The models of a table choice, in table order (Table I's first)."""
    names: list[str] = []
    for t in TABLES[table]:
        for m in (TABLE1_MODELS if t == "table1" else TABLE2_MODELS):
            if m not in names:
                names.append(m)
    return names


def trained_models(table: str) -> list[str]:
    """The models that are trained (and evaluated) for a table choice: shallow_vec is wo_smooth."""
    names: list[str] = []
    for m in table_models(table):
        source = SAME_MODEL.get(m, m)
        if source not in names:
            names.append(source)
    return names


def canonical_command(config: ReproduceConfig) -> list[str]:
    """The command with every effective setting spelled out: what results.md prints to rerun it."""
    cmd = ["snakefly", "reproduce", config.table, "--out", str(config.out_dir), "--pipeline", config.pipeline,
           "--trials", str(config.trials), "--seed", str(config.seed), "--jobs", str(config.workers)]
    if config.time_limit_s is not None:
        cmd += ["--time-limit-s", f"{config.time_limit_s:g}"]
    if config.pipeline == "full":
        cmd += ["--trial-timeout-s", f"{config.trial_timeout_s:g}"]
    if config.use_shipped:
        cmd.append("--use-shipped")
        if config.actors_dir is not None:
            cmd += ["--actors-dir", str(config.actors_dir)]
        if config.allow_missing:
            cmd.append("--allow-missing")
    else:
        if config.steps is not None:
            cmd += ["--steps", str(config.steps)]
        if config.train_seed is not None:
            cmd += ["--train-seed", str(config.train_seed)]
        if config.config_all is not None:
            cmd += ["--config", str(config.config_all)]
        for name, path in config.config_per_model:
            cmd += ["--config", f"{name}={path}"]
    return cmd


# ---------------------------------------------------------------------------------------------------
# The models: which actors fill which table slots
# ---------------------------------------------------------------------------------------------------


@dataclass
class ModelEntry:
    """One actor that is evaluated, and the table models its trials fill."""

    name: str
    """The model evaluated (a PAPER_VARIANTS name): the eval/<name> directory."""
    fills: list[str]
    """Table models it stands for, e.g. [wo_smooth, shallow_vec]."""
    bundle: Path | None = None
    status: str = "pending"
    """pending, missing (no shipped actor), evaluated, interrupted, not_run."""
    note: str = ""
    facts: dict[str, Any] = field(default_factory=dict)
    """Where the actor comes from: the shipped file's training facts, or the training run's."""
    rows: list[dict[str, Any]] | None = None

    def eval_dir(self, out_dir: Path) -> Path:
        """eval/<name> under the output directory."""
        return out_dir / EVAL_DIR / self.name

    def run_dir(self, out_dir: Path) -> Path:
        """runs/<name> under the output directory (training)."""
        return out_dir / RUNS_DIR / self.name


def plan_models(config: ReproduceConfig) -> list[ModelEntry]:
    """The actors to evaluate for the chosen tables, each with the table models it fills."""
    entries: dict[str, ModelEntry] = {}
    for model in table_models(config.table):
        source = SAME_MODEL.get(model, model)
        if config.use_shipped and model in SAME_MODEL and shipped_path(config, model).is_file():
            source = model  # a shipped actor of its own: evaluated on its own
        entries.setdefault(source, ModelEntry(source, [])).fills.append(model)
    return list(entries.values())


def shipped_path(config: ReproduceConfig, name: str) -> Path:
    """actors_dir/NAME.snakefly."""
    from policy.shipped import BUNDLE_SUFFIX

    return config.actors / f"{name}{BUNDLE_SUFFIX}"


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def bundle_facts(path: Path, name: str) -> dict[str, Any]:
    """A bundle's facts for the tables (file, sha256, its training); UserInputError if it is not model `name`."""
    from policy.bundle import ActorBundle
    from policy.config import PAPER_VARIANTS

    bundle = ActorBundle.load(path)
    want = PAPER_VARIANTS[name]
    training = bundle.manifest.get("training", {}) or {}
    variant = training.get("variant")
    problems = []
    if bundle.depth_mode != want.depth_mode:
        problems.append(f"depth mode {bundle.depth_mode!r} (model {name} uses {want.depth_mode!r})")
    if bundle.target_encoding != want.target_encoding:
        problems.append(f"target encoding {bundle.target_encoding!r} (model {name} uses {want.target_encoding!r})")
    if variant is not None and PAPER_VARIANTS.get(variant) != want:
        problems.append(f"training variant {variant!r} (not {name}'s reward config)")
    if problems:
        raise UserInputError(f"actor {path}: not a {name} model: {'; '.join(problems)}; put the {name} actor there "
                             f"(`snakefly train --variant {name} ...`)")
    reports = (training.get("evaluation") or {}).get("reports") or {}
    return {"bundle": str(path), "sha256": _sha256(path), "untrained": bool(training.get("untrained", False)),
            "variant": variant, "mission": training.get("mission"), "checkpoint": training.get("checkpoint"),
            "env_steps": training.get("env_steps"), "seed": training.get("seed"),
            # Older bundles lack selected_on: they were chosen on every mission they evaluated.
            "selected_on": (list(training.get("selected_on") or sorted(reports))
                            if training.get("checkpoint") == "best" else []),
            "command": training.get("command")}


def resolve_shipped(config: ReproduceConfig, entries: Sequence[ModelEntry]) -> None:
    """Fill each entry's bundle from the shipped actors; missing ones: an error, or 'missing' rows."""
    missing = [e for e in entries if not shipped_path(config, e.name).is_file()]
    if missing and not config.allow_missing:
        how = "; ".join(f"{e.name}: `snakefly train --variant {e.name} --mission train --out runs/{e.name}` then "
                        f"copy runs/{e.name}/actor.snakefly to {shipped_path(config, e.name)}" for e in missing)
        names = ", ".join(e.name + (f" (standing for {', '.join(f for f in e.fills if f != e.name)})"
                                    if e.fills != [e.name] else "") for e in missing)
        raise UserInputError(f"--use-shipped: no shipped actor {names} in "
                             f"{config.actors}. Train it ({how}), or run without --use-shipped to train every model "
                             f"here, or add --allow-missing to report it as a missing row")
    for e in entries:
        path = shipped_path(config, e.name)
        if path.is_file():
            e.bundle = path
            e.facts = {"source": "shipped", **bundle_facts(path, e.name)}
        else:
            e.status, e.note = "missing", f"no shipped actor {_display_path(str(path))}"
            e.facts = {"source": "shipped", "bundle": str(path)}


# ---------------------------------------------------------------------------------------------------
# Training
# ---------------------------------------------------------------------------------------------------


def run_configs(config: ReproduceConfig, entries: Sequence[ModelEntry]) -> dict[str, tuple[Any, dict[str, Any]]]:
    """Each model's `policy.train.RunConfig` and its overrides, all checked before any training starts."""
    try:
        from policy import train as tr
    except ImportError as exc:
        raise UserInputError(f"training needs the training extra ({exc}); install it with pip install "
                             f"'snakefly[train]', or evaluate the shipped actors with --use-shipped") from None
    shared = tr.read_config_file(config.config_all) if config.config_all is not None else {}
    per_model = {name: path for name, path in config.config_per_model}
    out: dict[str, tuple[Any, dict[str, Any]]] = {}
    for e in entries:
        overrides = dict(shared)
        files = [(config.config_all, shared)] if config.config_all is not None else []
        if e.name in per_model:
            own = tr.read_config_file(per_model[e.name])
            overrides.update(own)
            files.append((per_model[e.name], own))
        for path, values in files:
            if "train.variant" in values and values["train.variant"] != e.name:
                raise UserInputError(f"config file {path}: train.variant = {values['train.variant']!r}, but this run "
                                     f"trains {e.name}; drop train.variant (reproduce sets it for each model)")
        overrides["train.variant"] = e.name
        if config.steps is not None:
            overrides["train.steps"] = config.steps
        if config.train_seed is not None:
            overrides["train.seed"] = config.train_seed
        out[e.name] = (tr.RunConfig.build(overrides, source=f"reproduce: the settings of {e.name}"), overrides)
    return out


def train_model(entry: ModelEntry, run: Any, overrides: Mapping[str, Any], out_dir: Path, command: Sequence[str],
                console: Any) -> bool:
    """Train (or reuse, or resume) the model's run in runs/<name>; False if the training was stopped."""
    from policy import train as tr

    run_dir = entry.run_dir(out_dir)
    paths = tr.RunPaths(run_dir)
    marker = run_dir / TRAIN_MARKER
    settings = json.loads(json.dumps(run.as_dict(), default=list))
    if marker.is_file() and json.loads(marker.read_text(encoding="utf-8")).get("sections") == settings \
            and paths.bundle.is_file():
        console.print(f"  {entry.name}: training finished before ({run_dir}), reusing {paths.bundle}")
    else:
        resume = paths.config.is_file()
        if resume:
            if not paths.checkpoint("latest").is_file():
                raise UserInputError(f"{run_dir}: a training run that stopped before its first checkpoint; delete "
                                     f"that directory to start {entry.name}'s training again")
            try:
                run = tr.resume_config(run_dir, overrides)
            except UserInputError as exc:
                raise UserInputError(f"{run_dir} holds {entry.name}'s training with other settings ({exc}); give "
                                     f"the settings it was started with (only --steps may grow), choose another "
                                     f"--out, or delete {run_dir} to train it again") from None
            console.print(f"  {entry.name}: resuming the training in {run_dir}")
        else:
            run_dir.parent.mkdir(parents=True, exist_ok=True)
            console.print(f"  {entry.name}: training {run.train.steps} env steps on {run.train.mission} in {run_dir}")
        result = tr.train(run_dir, run, resume=resume, command=list(command), console=console)
        if result.stopped_early:
            entry.status, entry.note = "interrupted", f"training stopped at step {result.steps}"
            return False
        marker.write_text(json.dumps({"sections": settings, "steps": result.steps, "bundle": str(result.bundle)},
                                     indent=2) + "\n", encoding="utf-8")
    entry.bundle = paths.bundle
    record = json.loads(paths.config.read_text(encoding="utf-8"))
    t = record["sections"]["train"]
    entry.facts = {"source": "trained", "run_dir": str(run_dir), **bundle_facts(paths.bundle, entry.name),
                   "train_mission": t["mission"], "train_steps": t["steps"], "train_seed": t["seed"],
                   "eval_missions": list(t.get("eval_missions", [])),
                   "select_missions": list(t.get("select_missions", []))}
    return True


# ---------------------------------------------------------------------------------------------------
# Evaluation: per-trial rows (CSV), from either pipeline
# ---------------------------------------------------------------------------------------------------


def _metric_fields() -> tuple[str, ...]:
    from lab.evaluate_full import METRIC_FIELDS

    return METRIC_FIELDS


def env_csv_fields() -> tuple[str, ...]:
    """trials.csv of the env pipeline: the full pipeline's columns where they apply, plus the episode return."""
    return ("mission", "trial", "seed", "start_x_m", "start_y_m", "start_z_m", "outcome", "reason",
            *_metric_fields(), "steps", "episode_return", "wall_s")


@dataclass(frozen=True)
class EnvTrialSpec:
    """One env-pipeline trial (picklable, for worker processes)."""

    mission: str
    index: int
    seed: int
    bundle_path: str
    time_limit_s: float | None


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
        from lab.evaluate_full import jittered_start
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
        start = jittered_start(mission, spec.seed)
        return {"mission": spec.mission, "trial": spec.index, "seed": spec.seed, "start_x_m": start[0],
                "start_y_m": start[1], "start_z_m": start[2], "outcome": result.outcome, "reason": "",
                **result.metrics.as_dict(), "steps": result.steps, "episode_return": result.episode_return,
                "wall_s": time.monotonic() - t0}


_WORKER_RUNNER: EnvTrialRunner | None = None


def _worker_init() -> None:
    """A pool worker: Ctrl-C is the parent's to handle (it terminates the pool)."""
    global _WORKER_RUNNER
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _WORKER_RUNNER = EnvTrialRunner()


def _worker_trial(spec: EnvTrialSpec) -> dict[str, Any]:
    assert _WORKER_RUNNER is not None
    return _WORKER_RUNNER(spec)


def run_env_trials(specs: Sequence[EnvTrialSpec], jobs: int, on_row: Callable[[dict[str, Any]], None],
                   runner: EnvTrialRunner | None = None) -> list[dict[str, Any]]:
    """Every spec's row, in spec order; in this process with jobs = 1, else in a pool of `jobs` processes."""
    rows: dict[tuple[str, int], dict[str, Any]] = {}
    if jobs <= 1 or len(specs) <= 1:
        runner = runner if runner is not None else EnvTrialRunner()
        for spec in specs:
            row = runner(spec)
            rows[(row["mission"], row["trial"])] = row
            on_row(row)
    else:
        from multiprocessing import get_context

        pool = get_context("spawn").Pool(min(jobs, len(specs)), initializer=_worker_init)
        try:
            for row in pool.imap_unordered(_worker_trial, specs):
                rows[(row["mission"], row["trial"])] = row
                on_row(row)
            pool.close()
        except BaseException:
            pool.terminate()  # Ctrl-C or a failed trial: no worker goes on flying
            raise
        finally:
            pool.join()
    return [rows[(s.mission, s.index)] for s in specs]


def _write_csv(path: Path, columns: Sequence[str], rows: Sequence[Mapping[str, Any]]) -> None:
    with path.open("w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=list(columns))
        writer.writeheader()
        for r in rows:
            writer.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in columns})


def eval_fingerprint(config: ReproduceConfig, bundle: Path) -> dict[str, Any]:
    """The settings an evaluation's rows depend on: equal fingerprints, equal trials."""
    return {"pipeline": config.pipeline, "scenes": list(SCENES), "trials_per_scene": config.trials,
            "seed": config.seed, "time_limit_s": config.time_limit_s, "bundle_sha256": _sha256(bundle),
            "trial_timeout_s": config.trial_timeout_s if config.pipeline == "full" else None}


def evaluate_model(entry: ModelEntry, config: ReproduceConfig, console: Any, progress: bool = True,
                   runner: EnvTrialRunner | None = None) -> None:
    """Evaluate the entry's bundle on the scenes (or reuse a complete evaluation with the same settings)."""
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
    console.print(f"  {entry.name}: evaluating {entry.bundle} on {', '.join(SCENES)}: {total} trials, "
                  f"{config.pipeline} pipeline, {min(config.workers, total)} worker(s)")
    if config.pipeline == "full":
        from lab.evaluate_full import FullEvalConfig, evaluate_full

        evaluate_full(entry.bundle, list(SCENES), config.trials, config.seed, workers=config.workers,
                      out_dir=eval_dir, config=FullEvalConfig(trial_timeout_s=config.trial_timeout_s),
                      time_limit_s=config.time_limit_s, progress=progress)
    else:
        from lab.evaluate_full import summarize_rows

        specs = [EnvTrialSpec(scene, i, config.seed + i, str(entry.bundle.resolve()), config.time_limit_s)
                 for scene in SCENES for i in range(config.trials)]
        with _progress_bar(progress, total, entry.name) as advance:
            rows = run_env_trials(specs, config.workers, advance, runner)
        _write_csv(eval_dir / TRIALS_CSV, env_csv_fields(), rows)
        report = {"policy": entry.name, "bundle": str(entry.bundle), "pipeline": "env", "seed": config.seed,
                  **summarize_rows(rows), "missions": {s: summarize_rows([r for r in rows if r["mission"] == s])
                                                       for s in SCENES}}
        (eval_dir / RESULTS_JSON).write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    marker.write_text(json.dumps({"model": entry.name, "bundle": str(entry.bundle), "fingerprint": fingerprint},
                                 indent=2) + "\n", encoding="utf-8")
    entry.rows, entry.status = read_trials_csv(eval_dir / TRIALS_CSV), "evaluated"


def _parse_value(value: str) -> float:
    return math.nan if value == "" else float(value)


def read_trials_csv(path: Path) -> list[dict[str, Any]]:
    """The rows of a trials.csv (either pipeline): success and collided as bools, metrics as floats (NaN)."""
    rows = []
    with path.open(newline="", encoding="utf-8") as f:
        for raw in csv.DictReader(f):
            row: dict[str, Any] = dict(raw)
            row["trial"], row["seed"] = int(raw["trial"]), int(raw["seed"])
            for name in _metric_fields():
                if name in ("success", "collided"):
                    row[name] = raw[name] == "True"
                else:
                    row[name] = _parse_value(raw[name])
            rows.append(row)
    return rows


def _progress_bar(enabled: bool, total: int, label: str) -> Any:
    """A rich progress bar on stderr for env-pipeline trials; the context yields the per-row callback."""
    import contextlib

    @contextlib.contextmanager
    def bar() -> Iterator[Callable[[dict[str, Any]], None]]:
        if not enabled:
            yield lambda row: None
            return
        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        with Progress(TextColumn(f"{label} trials"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                      TextColumn("{task.description}"), console=Console(stderr=True)) as progress:
            task = progress.add_task("", total=total)

            def advance(row: dict[str, Any]) -> None:
                progress.update(task, advance=1,
                                description=f"last: {row['mission']} #{row['trial']} {row['outcome']}")

            yield advance

    return bar()


# ---------------------------------------------------------------------------------------------------
# Statistics and the tables
# ---------------------------------------------------------------------------------------------------


def _clean(x: float) -> float | None:
    return None if math.isnan(x) else float(x)


def cell_stats(rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Success rate (Wilson 95 %), means of acceleration and curvature (successful trials) and CAC (all
    trials, Student-t 95 %), and the outcome counts of some trial rows (one scene, or pooled scenes)."""
    from sim.world.metrics import FlightMetrics, summarize

    names = [n for n in _metric_fields() if n not in ("success", "collided")]
    metrics = [FlightMetrics(success=bool(r["success"]), collided=bool(r["collided"]),
                             **{n: (math.nan if r.get(n) is None else float(r[n])) for n in names}) for r in rows]
    s = summarize(metrics)
    out: dict[str, Any] = {
        "trials": s.n_trials,
        "success_rate": {"value": s.success.rate, "ci95_low": s.success.ci_low, "ci95_high": s.success.ci_high,
                         "count": s.success.count, "n": s.success.n, "interval": "Wilson"},
    }
    for name in ("avg_acceleration_mps2", "avg_curvature_per_m", "cac_percent"):
        m = s.means[name]
        out[name] = {"value": _clean(m.mean), "ci95_low": _clean(m.ci_low), "ci95_high": _clean(m.ci_high),
                     "n": m.n, "trials_used": m.trials, "interval": "Student t"}
    outcomes: dict[str, int] = {}
    for r in rows:
        outcomes[str(r["outcome"])] = outcomes.get(str(r["outcome"]), 0) + 1
    out["outcomes"] = dict(sorted(outcomes.items()))
    return out


def _entry_for(entries: Sequence[ModelEntry], model: str) -> ModelEntry:
    return next(e for e in entries if model in e.fills)


def build_tables(config: ReproduceConfig, entries: Sequence[ModelEntry]) -> dict[str, Any]:
    """results.json's table1 and table2 (those chosen): our cells, each beside the paper's."""
    tables: dict[str, Any] = {}
    if "table1" in TABLES[config.table]:
        rows = []
        for scene in SCENES:
            for model in TABLE1_MODELS:
                e = _entry_for(entries, model)
                paper = PAPER_TABLE1[(model, scene)]
                ours = cell_stats([r for r in e.rows if r["mission"] == scene]) if e.rows is not None else None
                rows.append({"scene": scene, "model": model, "evaluated_as": e.name, "status": e.status,
                             "ours": ours, "paper": asdict(paper)})
        tables["table1"] = {"scenes": list(SCENES), "models": list(TABLE1_MODELS), "rows": rows}
    if "table2" in TABLES[config.table]:
        rows = []
        for model in TABLE2_MODELS:
            e = _entry_for(entries, model)
            pooled = cell_stats(e.rows) if e.rows is not None else None
            per_scene = {s: cell_stats([r for r in e.rows if r["mission"] == s]) for s in SCENES} \
                if e.rows is not None else None
            rows.append({"model": model, "evaluated_as": e.name, "status": e.status, "ours": pooled,
                         "per_scene": per_scene, "paper": asdict(PAPER_TABLE2[model])})
        tables["table2"] = {"scenes_pooled": list(SCENES), "models": list(TABLE2_MODELS), "rows": rows}
    return tables


# ---- formatting -------------------------------------------------------------------------------------

def fmt_rate(stat: Mapping[str, Any]) -> str:
    """'93.0 % [86.3, 96.6]': a rate in percent with its Wilson 95 % interval."""
    return f"{100 * stat['value']:.1f} % [{100 * stat['ci95_low']:.1f}, {100 * stat['ci95_high']:.1f}]"


def fmt_mean(stat: Mapping[str, Any], digits: int = 3, unit: str = "") -> str:
    """'0.543 [0.501, 0.585]': a mean with its t 95 % interval; 'NA' with no trial, no interval with one."""
    if stat["value"] is None:
        return "NA"
    value = f"{stat['value']:.{digits}f}{unit}"
    if stat["ci95_low"] is None:
        return f"{value} [n = 1]"
    return f"{value} [{stat['ci95_low']:.{digits}f}, {stat['ci95_high']:.{digits}f}]"


def _paper(value: float | None, unit: str = "") -> str:
    return "NA" if value is None else f"{value:g}{unit}"


def _status_cell(row: Mapping[str, Any]) -> str:
    return {"missing": "missing actor", "interrupted": "interrupted", "not_run": "not run",
            "pending": "not run"}.get(row["status"], row["status"])


def _table1_markdown(table: Mapping[str, Any]) -> list[str]:
    lines = ["| scene | model | avg. acceleration (m/s²) | paper | avg. curvature (1/m) | paper | success | paper | "
             "trials (paper) |", "|---|---|---|---|---|---|---|---|---|"]
    for row in table["rows"]:
        paper = row["paper"]
        head = f"| {SCENE_TITLES[row['scene']]} | {MODEL_TITLES[row['model']]} |"
        p_acc, p_cur = _paper(paper["avg_acceleration_mps2"]), _paper(paper["avg_curvature_per_m"])
        p_succ = _paper(paper["success_percent"], " %")
        ours = row["ours"]
        if ours is None:
            status = _status_cell(row)
            lines.append(f"{head} {status} | {p_acc} | {status} | {p_cur} | {status} | {p_succ} | — "
                         f"({paper['trials']}) |")
            continue
        lines.append(f"{head} {fmt_mean(ours['avg_acceleration_mps2'])} | {p_acc} | "
                     f"{fmt_mean(ours['avg_curvature_per_m'])} | {p_cur} | {fmt_rate(ours['success_rate'])} | "
                     f"{p_succ} | {ours['trials']} ({paper['trials']}) |")
    return lines


def _table2_markdown(table: Mapping[str, Any]) -> list[str]:
    lines = ["| model | success rate | paper | CAC | paper | trials (paper) |", "|---|---|---|---|---|---|"]
    for row in table["rows"]:
        paper, ours = row["paper"], row["ours"]
        head = f"| {MODEL_TITLES[row['model']]} |"
        p_sr, p_cac = _paper(paper["success_percent"], " %"), _paper(paper["cac_percent"], " %")
        if ours is None:
            status = _status_cell(row)
            lines.append(f"{head} {status} | {p_sr} | {status} | {p_cac} | — ({paper['trials']}) |")
            continue
        lines.append(f"{head} {fmt_rate(ours['success_rate'])} | {p_sr} | "
                     f"{fmt_mean(ours['cac_percent'], 1, ' %')} | {p_cac} | {ours['trials']} ({paper['trials']}) |")
    return lines


def _table2_per_scene_markdown(table: Mapping[str, Any]) -> list[str]:
    head = " | ".join(f"{SCENE_TITLES[s]} success | {SCENE_TITLES[s]} CAC" for s in SCENES)
    lines = [f"| model | {head} |", "|---|" + "---|" * (2 * len(SCENES))]
    for row in table["rows"]:
        if row["per_scene"] is None:
            cells = " | ".join([_status_cell(row)] * (2 * len(SCENES)))
        else:
            cells = " | ".join(f"{fmt_rate(row['per_scene'][s]['success_rate'])} | "
                               f"{fmt_mean(row['per_scene'][s]['cac_percent'], 1, ' %')}" for s in SCENES)
        lines.append(f"| {MODEL_TITLES[row['model']]} | {cells} |")
    return lines


def _display_path(path: str) -> str:
    """A path relative to the working directory when it lies below it (results.md is committed from there)."""
    try:
        return str(Path(path).resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return path


def _models_markdown(results: Mapping[str, Any]) -> list[str]:
    lines = ["| model | fills | actor | sha256 | trained on | env steps | checkpoint | status |",
             "|---|---|---|---|---|---|---|---|"]
    for name, m in results["models"].items():
        facts = m["facts"]
        fills = ", ".join(MODEL_TITLES[f] for f in m["fills"])
        sha = f"`{facts['sha256'][:12]}`" if facts.get("sha256") else "—"
        if facts.get("untrained"):
            trained = "untrained (random weights)"
        else:
            trained = facts.get("train_mission") or facts.get("mission") or "—"
        steps = facts.get("env_steps") if facts.get("env_steps") is not None else facts.get("train_steps", "—")
        checkpoint = facts.get("checkpoint") or "—"
        if facts.get("selected_on"):
            checkpoint += f" (chosen on {', '.join(facts['selected_on'])})"
        status = m["status"] + (f": {m['note']}" if m["note"] else "")
        bundle = _display_path(facts.get("bundle", "—"))
        lines.append(f"| {name} | {fills} | `{bundle}` | {sha} | {trained} | {steps} | {checkpoint} | {status} |")
    return lines


def results_markdown(results: Mapping[str, Any]) -> str:
    """results.md: header, Table I, Table II, the models, how it was measured, and the lead's placeholders."""
    s = results["settings"]
    seeds = f"{s['seed']}-{s['seed'] + s['trials_per_scene'] - 1}" if s["trials_per_scene"] > 1 else str(s["seed"])
    lines = [
        "# snakefly against the paper's Tables I and II", "",
        "The paper: *Smooth Trajectory Collision Avoidance through Deep Reinforcement Learning* (Tables I and II). "
        f"Generated by `snakefly reproduce` on {results['date']}; every number below is recomputed from the "
        "per-trial CSVs listed at the end, beside the paper's own.", "",
        f"- **Command:** `{shlex.join(results['command'])}`",
        f"- **Pipeline:** {s['pipeline']} ("
        + ("SITL + MAVLink + bridge + EKF, as `snakefly fly` flies" if s["pipeline"] == "full"
           else "the Gymnasium env in process, not the full pipeline") + ")",
        f"- **Trials:** {s['trials_per_scene']} per scene and model; trial i of every scene uses seed "
        f"{s['seed']} + i (seeds {seeds}), the same for every model",
        "- **Actors:** " + (f"shipped ({_display_path(s['actors_dir'])})" if s["use_shipped"]
                            else "trained by this command (runs/ in the output directory)"),
    ]
    if s["time_limit_s"] is not None:
        lines.append(f"- **Time limit:** {s['time_limit_s']:g} s per trial instead of the scenes' own (not the "
                     "paper's setting)")
    lines += [f"- **Machine:** {results['machine']}",
              "- **Versions:** " + ", ".join(f"{k} {v}" for k, v in results["versions"].items()),
              f"- **Wall time:** {results['wall_s']:.0f} s"]
    if results["status"] != "complete":
        incomplete = [f"{n} ({_status_cell(m)}{': ' + m['note'] if m['note'] else ''})"
                      for n, m in results["models"].items() if m["status"] != "evaluated"]
        lines += ["", f"**Incomplete ({results['status']}):** not evaluated: {', '.join(incomplete)}."]
    tables = results["tables"]
    if "table1" in tables:
        lines += ["", "## Table I: with and without R_smooth", "",
                  "Average acceleration and curvature are means over the successful trials of the scene (NA: none "
                  "succeeded), with Student-t 95 % intervals; success is over all trials, with Wilson 95 % intervals. "
                  "The paper ran 100 / 50 / 100 trials in TS1 / TS2 / TS3.", "", *_table1_markdown(tables["table1"])]
    if "table2" in tables:
        lines += ["", "## Table II: generalization (no R_smooth), pooled over TS1-TS3", "",
                  "Success rate (Wilson 95 %) and CAC (mean over all trials, Student-t 95 %) over the three scenes "
                  "together, as the paper pools them (its 63.67 % is 191 of 300).", "",
                  *_table2_markdown(tables["table2"]), "", "Per scene:", "",
                  *_table2_per_scene_markdown(tables["table2"])]
    same = [f"{MODEL_TITLES[m]} is evaluated as {MODEL_TITLES[src]}" for m, src in SAME_MODEL.items()
            if m in results["models"].get(src, {}).get("fills", [])]
    lines += ["", "## Models", "", *_models_markdown(results)]
    if same:
        lines.append("")
        lines.append(f"{'; '.join(same)}: it has exactly that model's reward config (shallow depth, unit vector, "
                     "no R_smooth; the paper's Table II leaves the smoothness term out), so one model's trials fill "
                     "both tables.")
    leaky = [n for n, m in results["models"].items()
             if set(m["facts"].get("selected_on") or []) & set(SCENES)
             or set(m["facts"].get("select_missions") or m["facts"].get("eval_missions") or []) & set(SCENES)]
    if leaky:
        lines.append("")
        lines.append(f"The checkpoint of {', '.join(leaky)} was chosen by evaluations that included test scenes, so "
                     "for it those scenes are not entirely unseen.")
    lines += ["", "## How it was measured", "",
              "- Metrics: `sim.world.metrics` (docs/metrics.md) on the true trajectory of the route-following segment; "
              "success = goal ball reached without collision within the time limit; CAC = share of the route flown "
              "before the first collision (100 % without one).",
              "- Intervals: Wilson score 95 % for rates; Student-t 95 % for means (mean ± t s/√n; the lower bound "
              "of a nonnegative quantity can fall below 0 with few trials). n = 1 gives no interval.",
              "- Hung or failed trials (full pipeline) count as unsuccessful; they have no metrics, so the means "
              "leave them out (their counts are in results.json, `outcomes`).",
              "", "## How snakefly differs from the paper", "",
              f"*[{PLACEHOLDER}: the simulator and vehicle (JSBSim quad, PX4-like SITL over MAVLink) against AirSim "
              "+ UE4.]*", "",
              f"*[{PLACEHOLDER}: training (budget, scenes, seeds, algorithm details) against the paper's.]*", "",
              f"*[{PLACEHOLDER}: measurement (sampling and smoothing of acceleration and curvature, trial counts).]*",
              "", f"*[{PLACEHOLDER}: where the numbers above differ from the paper's, and why.]*", "",
              "## Files", "", "Per-trial rows (one CSV per model, relative to the output directory):", ""]
    for name, m in results["models"].items():
        if m.get("trials_csv"):
            lines.append(f"- {name}: `{m['trials_csv']}`")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------------------
# The run
# ---------------------------------------------------------------------------------------------------


def versions() -> dict[str, str]:
    """Versions of snakefly, Python and the packages the numbers depend on (installed ones; nothing imported)."""
    from importlib import metadata

    from snakefly import __version__

    out = {"snakefly": __version__, "python": platform.python_version()}
    for package in ("numpy", "scipy", "numba", "jsbsim", "pymavlink", "onnxruntime", "gymnasium", "torch"):
        try:
            out[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            continue
    commit = _git_commit()
    if commit:
        out["git"] = commit
    return out


def _git_commit() -> str | None:
    root = Path(__file__).resolve().parent.parent
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "--short=12", "HEAD"], capture_output=True,
                              text=True, timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None  # not a git checkout (an installed package): the snakefly version says it
    return head + (" (modified)" if dirty else "") if head else None


@dataclass
class ReproduceResult:
    """What `reproduce` did: the results' files, each model's state, and whether it ran to the end."""

    out_dir: Path
    results: dict[str, Any]
    entries: list[ModelEntry]
    interrupted: bool

    @property
    def markdown_path(self) -> Path:
        """results.md."""
        return self.out_dir / RESULTS_MD

    @property
    def json_path(self) -> Path:
        """results.json."""
        return self.out_dir / RESULTS_JSON


def collect_results(config: ReproduceConfig, entries: Sequence[ModelEntry], command: Sequence[str],
                    raw_argv: Sequence[str], started: float, date: str, machine: str) -> dict[str, Any]:
    """results.json's object."""
    statuses = {e.status for e in entries}
    status = "complete" if statuses <= {"evaluated"} else \
        "interrupted" if statuses & {"interrupted", "not_run", "pending"} else "missing actors"
    return {
        "format": RESULTS_FORMAT, "version": RESULTS_FORMAT_VERSION, "status": status, "date": date,
        "command": list(command), "argv": list(raw_argv), "machine": machine, "versions": versions(),
        "wall_s": time.monotonic() - started,
        "settings": {"table": config.table, "pipeline": config.pipeline, "trials_per_scene": config.trials,
                     "seed": config.seed, "trial_seeds": "seed + i for trial i of each scene",
                     "scenes": list(SCENES), "time_limit_s": config.time_limit_s,
                     "trial_timeout_s": config.trial_timeout_s if config.pipeline == "full" else None,
                     "jobs": config.workers, "use_shipped": config.use_shipped,
                     "actors_dir": str(config.actors) if config.use_shipped else None,
                     "steps": config.steps, "train_seed": config.train_seed,
                     "config_all": str(config.config_all) if config.config_all else None,
                     "config_per_model": {n: str(p) for n, p in config.config_per_model}},
        "models": {e.name: {"fills": list(e.fills), "status": e.status, "note": e.note, "facts": e.facts,
                            "trials_csv": (str(Path(EVAL_DIR) / e.name / TRIALS_CSV) if e.rows is not None else None)}
                   for e in entries},
        "tables": build_tables(config, entries),
    }


def write_results(out_dir: Path, results: Mapping[str, Any]) -> None:
    """results.json and results.md, each replaced whole (a crash mid-write keeps the previous one)."""
    for name, text in ((RESULTS_JSON, json.dumps(results, indent=2) + "\n"), (RESULTS_MD, results_markdown(results))):
        tmp = out_dir / f"{name}.tmp"
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, out_dir / name)


def reproduce(config: ReproduceConfig, raw_argv: Sequence[str] = (), console: Any = None, progress: bool = True,
              runner: EnvTrialRunner | None = None) -> ReproduceResult:
    """Obtain (train or take shipped) and evaluate every model of the chosen tables; write the results.

    Every setting is checked, every shipped actor resolved and every training config built before the
    first trial or training step. A KeyboardInterrupt (Ctrl-C) ends the run with what is finished.
    """
    from rich.console import Console

    console = console if console is not None else Console(stderr=True)
    config.check()
    entries = plan_models(config)
    if config.use_shipped:
        resolve_shipped(config, entries)
        runs: dict[str, tuple[Any, dict[str, Any]]] = {}
    else:
        runs = run_configs(config, entries)
    config.out_dir.mkdir(parents=True, exist_ok=True)
    command = canonical_command(config)
    started, date, machine = time.monotonic(), dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC"), \
        describe_machine()

    def save() -> dict[str, Any]:
        results = collect_results(config, entries, command, raw_argv, started, date, machine)
        write_results(config.out_dir, results)
        return results

    interrupted = False
    todo = [e for e in entries if e.status == "pending"]
    for i, e in enumerate(todo, 1):
        console.print(f"[bold][{i}/{len(todo)}] {e.name}[/bold] ({', '.join(MODEL_TITLES[f] for f in e.fills)})")
        try:
            if not config.use_shipped:
                run, overrides = runs[e.name]
                if not train_model(e, run, overrides, config.out_dir, command, console):
                    interrupted = True
                    break
            evaluate_model(e, config, console, progress, runner)
        except KeyboardInterrupt:
            e.status, e.note = "interrupted", e.note or "stopped by Ctrl-C"
            interrupted = True
            break
        save()
    for e in entries:
        if e.status == "pending":
            e.status = "not_run"
    results = save()
    if interrupted:
        console.print(f"[yellow]interrupted[/yellow]: the tables in {config.out_dir / RESULTS_MD} hold the models "
                      f"finished so far; run the same command again to continue")
    return ReproduceResult(config.out_dir, results, entries, interrupted)


# ---------------------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------------------

_DESCRIPTION = """\
Reproduce the paper's Table I (W_smooth vs WO_smooth on TS1-TS3: acceleration, curvature, success) and
Table II (deep/shallow depth x distance/unit vector: success rate and CAC pooled over TS1-TS3) with 95 %
intervals, through the full pipeline (SITL + MAVLink + bridge) by default. Without --use-shipped every
model is trained first (`snakefly train`, runs in OUT/runs/); shallow_vec is trained once, as wo_smooth
(the same reward config). Writes OUT/results.md, OUT/results.json and OUT/eval/<model>/trials.csv.
Ctrl-C keeps what is finished; the same command again continues. See docs/reproduce.md.

  snakefly reproduce paper --out runs/paper --use-shipped
  snakefly reproduce table2 --out runs/t2 --steps 200000 --config train.yaml --config deep_dist=deep.yaml
"""


def _config_option(value: str) -> tuple[str | None, Path]:
    from policy.config import PAPER_VARIANTS

    name, sep, path = value.partition("=")
    if sep and name in PAPER_VARIANTS:
        return name, Path(path)
    return None, Path(value)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `reproduce` to the `snakefly` command line."""
    p = subparsers.add_parser("reproduce", help="reproduce the paper's Tables I and II (train or shipped actors)",
                              description=_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("table", metavar="TABLE", help="paper (both tables), table1 or table2")
    p.add_argument("--out", required=True, type=Path, metavar="DIR", help="output directory (results, runs, logs)")
    p.add_argument("--use-shipped", action="store_true",
                   help="evaluate the shipped actors (policy/actors/NAME.snakefly) instead of training")
    p.add_argument("--actors-dir", type=Path, default=None, metavar="DIR",
                   help="with --use-shipped: where the actors are (default policy/actors)")
    p.add_argument("--allow-missing", action="store_true",
                   help="with --use-shipped: report a missing actor as a missing row instead of stopping")
    p.add_argument("--trials", type=int, default=DEFAULT_TRIALS_PER_SCENE, metavar="N",
                   help=f"trials per scene and model (default {DEFAULT_TRIALS_PER_SCENE})")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="trial i of each scene uses seed S + i (default 0)")
    p.add_argument("--pipeline", default="full", metavar="full|env",
                   help="full: SITL + MAVLink + bridge (default); env: the Gymnasium env in process (fast)")
    p.add_argument("--jobs", type=int, default=None, metavar="J",
                   help="worker processes for the trials (default: the usable cores)")
    p.add_argument("--time-limit-s", type=float, default=None, metavar="S",
                   help="simulated seconds per trial instead of the scenes' own (not the paper's setting)")
    p.add_argument("--trial-timeout-s", type=float, default=300.0, metavar="S",
                   help="full pipeline: wall seconds per trial before it counts as hung (default 300)")
    group = p.add_argument_group("training (without --use-shipped)")
    group.add_argument("--steps", type=int, default=None, metavar="N",
                       help="env steps per model (default: TrainConfig's, 300000)")
    group.add_argument("--train-seed", type=int, default=None, metavar="S", help="seed of every training run")
    group.add_argument("--config", action="append", default=[], metavar="[MODEL=]FILE.yaml",
                       help="a `snakefly train` config file (sections train, rewards, ddpg): FILE for every run, "
                            "MODEL=FILE for one (after the shared one); repeatable")
    p.set_defaults(func=run_command)


def config_from_args(args: argparse.Namespace) -> ReproduceConfig:
    """The ReproduceConfig of parsed `snakefly reproduce` arguments."""
    shared: Path | None = None
    per_model: list[tuple[str, Path]] = []
    for value in args.config:
        name, path = _config_option(value)
        if name is None:
            if shared is not None:
                raise UserInputError(f"--config {value}: a second file for every run (the first: {shared}); give "
                                     f"one shared file, and MODEL=FILE for a single model")
            shared = path
        else:
            per_model.append((name, path))
    return ReproduceConfig(table=args.table, out_dir=args.out, use_shipped=args.use_shipped,
                           actors_dir=args.actors_dir, allow_missing=args.allow_missing, trials=args.trials,
                           seed=args.seed, pipeline=args.pipeline, jobs=args.jobs, time_limit_s=args.time_limit_s,
                           trial_timeout_s=args.trial_timeout_s, steps=args.steps, train_seed=args.train_seed,
                           config_all=shared, config_per_model=tuple(per_model))


def run_command(args: argparse.Namespace) -> int:
    """`snakefly reproduce`: 0 when done (missing actors allowed), 130 when interrupted; errors exit 2."""
    result = reproduce(config_from_args(args), raw_argv=sys.argv)
    print(f"results: {result.markdown_path}\n         {result.json_path}")
    return 130 if result.interrupted else 0
