"""What `snakefly reproduce` runs: its settings, the models of the chosen tables, and where their files go.

`shallow_vec` has exactly the reward config of `wo_smooth` (shallow depth, unit vector, no R_smooth):
the paper's Table II "shallow + vec" model is its WO_smooth design. So it is trained once, as
`wo_smooth`, and that model's trials fill both its Table I rows and Table II's shallow + vec column
(`SAME_MODEL`). With `--use-shipped`, a shipped `shallow_vec` actor is evaluated on its own when there
is one; otherwise the shipped `wo_smooth` stands for it, and the tables say so.

Each trial i of a scene uses seed `seed` + i, for every model alike. Nothing here trains or flies.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lab.reproduce.paper import TABLE1_MODELS, TABLE2_MODELS, TABLES
from sim.errors import UserInputError
from sim.machine import usable_cores

PIPELINES = ("full", "env")
"""full: SITL + MAVLink + bridge (`lab.evaluate_full`); env: the Gymnasium env in process (`policy.evaluate`)."""
SAME_MODEL: dict[str, str] = {"shallow_vec": "wo_smooth"}
"""Table models whose reward config equals another's: trained (and by default evaluated) as that one."""
DEFAULT_TRIALS_PER_SCENE = 100
"""Trials per scene and model when --trials is not given (the paper's count for most scenes)."""

RESULTS_MD = "results.md"
RESULTS_JSON = "results.json"
EVAL_DIR = "eval"
RUNS_DIR = "runs"
TRIALS_CSV = "trials.csv"
EVAL_MARKER = "reproduce.json"
"""Written into eval/<model>/ after its last trial: the evaluation is complete, with these settings."""
TRAIN_MARKER = "reproduce_train.json"
"""Written into runs/<model>/ when its training reached its steps."""


@dataclass(frozen=True)
class ReproduceConfig:
    """Everything `snakefly reproduce` is told; `check()` says what is wrong with it."""

    table: str
    """paper (both tables), table1 or table2."""
    out_dir: Path
    """Where the results, the evaluations and the training runs go."""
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
    """How each trial is flown: one of PIPELINES."""
    jobs: int | None = None
    """Worker processes for the trials and the trainings (default: the usable cores; with a cluster, the most
    tasks at once)."""
    cluster: str | None = None
    """A Ray cluster's address for the trials and the trainings (default RAY_ADDRESS; neither: this machine). Not a
    setting of the results: a cluster's trials equal the local ones."""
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
        return usable_cores()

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


@dataclass
class ModelEntry:
    """One actor that is evaluated, and the table models its trials fill."""

    name: str
    """The model evaluated (a PAPER_VARIANTS name): the eval/<name> directory."""
    fills: list[str]
    """Table models it stands for, e.g. [wo_smooth, shallow_vec]."""
    bundle: Path | None = None
    """The actor bundle file, once it is known (shipped, or trained)."""
    status: str = "pending"
    """pending, missing (no shipped actor), evaluated, interrupted, not_run, failed (its training's worker died
    twice)."""
    note: str = ""
    """Why the status is what it is, for the tables (e.g. where a training stopped)."""
    facts: dict[str, Any] = field(default_factory=dict)
    """Where the actor comes from: the shipped file's training facts, or the training run's."""
    rows: list[dict[str, Any]] | None = None
    """Its trials' rows (trials.csv) once it is evaluated."""

    def eval_dir(self, out_dir: Path) -> Path:
        """eval/<name> under the output directory."""
        return out_dir / EVAL_DIR / self.name

    def run_dir(self, out_dir: Path) -> Path:
        """runs/<name> under the output directory (training)."""
        return out_dir / RUNS_DIR / self.name


def shipped_path(config: ReproduceConfig, name: str) -> Path:
    """actors_dir/NAME.snakefly."""
    from policy.shipped import BUNDLE_SUFFIX

    return config.actors / f"{name}{BUNDLE_SUFFIX}"


def plan_models(config: ReproduceConfig) -> list[ModelEntry]:
    """The actors to evaluate for the chosen tables, each with the table models it fills."""
    entries: dict[str, ModelEntry] = {}
    for model in table_models(config.table):
        source = SAME_MODEL.get(model, model)
        if config.use_shipped and model in SAME_MODEL and shipped_path(config, model).is_file():
            source = model  # a shipped actor of its own: evaluated on its own
        entries.setdefault(source, ModelEntry(source, [])).fills.append(model)
    return list(entries.values())


def display_path(path: str) -> str:
    """A path relative to the working directory when it lies below it (results.md is committed from there)."""
    try:
        return str(Path(path).resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return path
