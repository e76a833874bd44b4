"""`snakefly train`: the LSTM-DDPG training loop, CleanRL style, readable top to bottom.

    run = RunConfig.build({"train.variant": "w_smooth", "train.steps": 300_000})
    train(Path("runs/w_smooth"), run)                  # or resume_run(Path("runs/w_smooth"))

Hyperparameters are three frozen dataclasses, each a section of the run: `TrainConfig` (this module:
the run, its evaluation cadence and the env it trains in), `policy.config.RewardConfig` (the paper's
reward constants and ablation switches, started from a `PAPER_VARIANTS` entry) and
`policy.ddpg.DDPGConfig` (the agent). A config file and the command line override fields by
"section.field" key; `RunConfig.build` checks every key and value.

The run directory:

    config.json            everything the run used (sections, env config, command, versions, machine)
    progress.csv           one row per log interval: training stats, losses, timings, eval metrics
    tb/                    the same scalars as TensorBoard events (when the tensorboard package is there)
    checkpoints/latest.pt  agent checkpoint (networks, optimizers, counters, noise) + latest.json (run state)
    checkpoints/best.pt    the agent at the best evaluation + best.json (its evaluation)
    actor.snakefly         the best (else latest) actor exported as a bundle at the end
    curve.png              episode return and evaluation success against env steps

Best = the highest mean evaluation success over `select_missions` (if empty, every evaluated mission:
the training mission plus `eval_missions`), ties broken by mean CAC. Evaluation episodes that stall
(`eval_stall_s`) end early as failures.

Resume: networks, optimizers, counters, noise state, episode statistics and logs continue from
checkpoints/latest.*; rows and TensorBoard events after that step are dropped. The replay buffer is
not checkpointed (it reaches 0.6 GB); after a resume it is refilled by the restored policy (with its
exploration noise) for max(learning_starts, batch_size) env steps without updates, and the updates those
steps would have had are skipped (logged as `updates_skipped`), so the update-to-data ratio holds after.

SIGINT and SIGTERM stop the loop cleanly at the next env step: latest checkpoint, export and curve are
still written, so stopping loses nothing but the episode in flight.
"""

from __future__ import annotations

import csv
import json
import math
import os
import platform
import signal
import threading
import time
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from policy.action import ActionConfig
from policy.config import PAPER_VARIANTS, RewardConfig
from policy.ddpg import DDPGAgent, DDPGConfig
from policy.env import EnvConfig, NavEnv
from policy.evaluate import evaluate, summarize_trials
from policy.export import deployment_spec, export_actor
from policy.replay import ReplayBuffer
from sim.errors import UserInputError
from sim.machine import describe_machine
from sim.version import snakefly_version
from sim.world.mission import load_mission
from sim.world.render import CameraConfig
from sim.world.scenegen import SceneGenConfig

GENERATED_MISSION = "generated"

RUN_FORMAT = "snakefly-train-run"
RUN_FORMAT_VERSION = 1


@dataclass(frozen=True)
class TrainConfig:
    """The run: what to train on, for how long, how it is evaluated and logged, and the env's settings."""

    mission: str = "train"
    """Training mission: a bundled name (train, ts1, ts2, ts3), a mission YAML path, or "generated" (a new
    procedurally generated scene every episode, for generalisation)."""
    variant: str = "w_smooth"
    """Paper model whose reward switches start the rewards section: w_smooth, wo_smooth, shallow_vec, ..."""
    steps: int = 300_000
    """Env steps to train for in total (counted across resumes; raise it with --resume to train longer)."""
    wall_time_budget_s: float = 7200.0
    """Training also ends (normally: checkpoint, export) once its wall clock, across resumes, reaches this; 0: none."""
    seed: int = 1
    """Seed of everything: network init and noise (DDPGConfig.seed), the env's episodes, the replay sampling."""
    eval_every_steps: int = 10_000
    """Env steps between evaluations (a multiple of log_every_steps)."""
    eval_episodes: int = 10
    """Seeded episodes without noise per mission at each evaluation."""
    eval_stall_s: float = 20.0
    """An evaluation episode ends as "stalled" (a failure) once the vehicle moved under 0.5 m in this many
    seconds, instead of hovering to the mission's time limit; 0: off (fly every episode to its end)."""
    eval_missions: tuple[str, ...] = ()
    """Missions evaluated besides the training mission (comma-separated on the command line, e.g. ts1,ts2,ts3;
    "generated": held-out generated scenes, episode i's scene drawn from seed eval_seed + i)."""
    select_missions: tuple[str, ...] = ()
    """Evaluation missions whose mean success (then CAC) picks the best checkpoint (e.g. generated, so that the
    test scenes stay unseen); empty: all evaluated missions."""
    init_from: str = ""
    """Checkpoint (.pt) whose networks start this run, to fine-tune them (fresh optimizers, counters and
    replay buffer; the network settings must match); empty: random initialisation."""
    eval_seed: int = 10_000
    """Evaluation episode i uses env seed eval_seed + i (the same episodes at every evaluation)."""
    checkpoint_every_steps: int = 5_000
    """Env steps between latest checkpoints (a multiple of log_every_steps)."""
    log_every_steps: int = 1_000
    """Env steps between rows of progress.csv (and TensorBoard scalars, and log lines)."""
    recent_episodes: int = 20
    """Training episodes in the moving window of the return and success shown and logged."""
    policy_rate_hz: float = 10.0
    """Env: actions per simulated second."""
    speed_limit_mps: float = 2.0
    """Env: horizontal speed of a full-scale action (the networks divide the velocity by it too)."""
    camera_width_px: int = 32
    """Env: depth camera width, pixels (the network's input width)."""
    camera_height_px: int = 12
    """Env: depth camera height, pixels (the network's input height; the scenes are flown at one altitude)."""
    stack_stride: int = 1
    """Env: policy steps between the k stacked depth frames (3: the stack reaches 0.9 s back at 10 Hz)."""
    camera_hfov_deg: float = 120.0
    """Env: depth camera horizontal field of view, degrees (wide, so an obstacle stays in view while passed)."""
    scene_door_probability: float = SceneGenConfig().shape_probabilities[-1]
    """Generated training scenes: chance that an obstacle drawn is a door (the other shapes share the rest in
    their default proportions; one door per scene at most); held-out generated evaluation scenes keep 0.10."""
    scene_screened_door_probability: float = 0.0
    """Generated training scenes: chance that a scene starts with a door screened by a blocking solid just
    before it (the vehicle may have to cross behind the screen to the opening); evaluation scenes: never."""
    sensor_noise: bool = True
    """Env: sensor noise (and so estimation error) on, as the SITL flies."""

    def __post_init__(self) -> None:
        for name in ("steps", "eval_every_steps", "eval_episodes", "checkpoint_every_steps", "log_every_steps",
                     "recent_episodes", "camera_width_px", "camera_height_px", "stack_stride"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"TrainConfig.{name} = {value!r}: must be a whole number >= 1")
        for name in ("seed", "eval_seed"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"TrainConfig.{name} = {value!r}: must be a whole number >= 0")
        if not (isinstance(self.wall_time_budget_s, int | float) and not isinstance(self.wall_time_budget_s, bool)
                and math.isfinite(self.wall_time_budget_s) and self.wall_time_budget_s >= 0):
            raise ValueError(f"TrainConfig.wall_time_budget_s = {self.wall_time_budget_s!r}: must be a finite number "
                             f"of seconds >= 0 (0: no budget)")
        for name in ("policy_rate_hz", "speed_limit_mps", "camera_hfov_deg"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float) or not (math.isfinite(value)
                                                                                    and value > 0):
                raise ValueError(f"TrainConfig.{name} = {value!r}: must be a finite number > 0")
        if isinstance(self.eval_stall_s, bool) or not isinstance(self.eval_stall_s, int | float) \
                or not (math.isfinite(self.eval_stall_s) and self.eval_stall_s >= 0):
            raise ValueError(f"TrainConfig.eval_stall_s = {self.eval_stall_s!r}: must be a number of seconds >= 0 "
                             f"(0: off)")
        p = self.scene_door_probability
        if isinstance(p, bool) or not isinstance(p, int | float) or not (0.0 <= p < 1.0):
            raise ValueError(f"TrainConfig.scene_door_probability = {p!r}: must be a probability in [0, 1)")
        p = self.scene_screened_door_probability
        if isinstance(p, bool) or not isinstance(p, int | float) or not (0.0 <= p <= 1.0):
            raise ValueError(f"TrainConfig.scene_screened_door_probability = {p!r}: must be a probability in [0, 1]")
        if self.variant not in PAPER_VARIANTS:
            raise ValueError(f"TrainConfig.variant = {self.variant!r}: use one of {', '.join(PAPER_VARIANTS)}")
        for name in ("eval_every_steps", "checkpoint_every_steps"):
            if getattr(self, name) % self.log_every_steps:
                raise ValueError(f"TrainConfig.{name} = {getattr(self, name)} must be a multiple of "
                                 f"log_every_steps = {self.log_every_steps}")
        if not all(isinstance(m, str) and m for m in self.eval_missions):
            raise ValueError(f"TrainConfig.eval_missions = {self.eval_missions!r}: give mission names or paths")
        unknown = [m for m in self.select_missions if m not in self.eval_missions]
        if unknown:
            raise ValueError(f"TrainConfig.select_missions = {self.select_missions!r}: {', '.join(unknown)} not in "
                             f"eval_missions {self.eval_missions!r}; select on evaluated missions")
        if self.mission == GENERATED_MISSION and not self.eval_missions:
            raise ValueError("TrainConfig.mission = 'generated' needs eval_missions (e.g. --eval-missions "
                             "train,ts1,ts2,ts3): the best actor is chosen on them")


SECTIONS: dict[str, type] = {"train": TrainConfig, "rewards": RewardConfig, "ddpg": DDPGConfig}
"""The run's config sections, by the name used in config files and in "section.field" keys."""

DERIVED_DDPG_FIELDS: tuple[str, ...] = ("seed", "depth_height_px", "depth_width_px", "velocity_dim", "target_dim",
                                        "target_scale", "velocity_scale_mps")
"""DDPGConfig fields set from the other sections (seed, camera, variant, speed limit), never given directly."""


def settable_fields(section: str) -> list[Any]:
    """The dataclass fields of a section that a config file or an option may set."""
    skip = DERIVED_DDPG_FIELDS if section == "ddpg" else ()
    return [f for f in fields(SECTIONS[section]) if f.name not in skip]


def coerce_value(section: str, name: str, value: Any, source: str) -> Any:
    """A config value converted to the field's type (judged by its default), or UserInputError naming it."""
    cls = SECTIONS[section]
    default = cls.__dataclass_fields__[name].default
    key = f"{section}.{name}"
    try:
        if isinstance(default, bool):
            if isinstance(value, str) and value.lower() in ("true", "false", "yes", "no", "1", "0", "on", "off"):
                return value.lower() in ("true", "yes", "1", "on")
            if not isinstance(value, bool):
                raise ValueError("expected true or false")
            return value
        if isinstance(default, int):
            if isinstance(value, bool) or (isinstance(value, float) and not value.is_integer()):
                raise ValueError("expected a whole number")
            return int(value)
        if isinstance(default, float):
            if isinstance(value, bool):
                raise ValueError("expected a number")
            return float(value)
        if isinstance(default, tuple):
            items = value.split(",") if isinstance(value, str) else value
            if not isinstance(items, list | tuple):
                raise ValueError("expected a list (or comma-separated names)")
            return tuple(str(v).strip() for v in items if str(v).strip())
        if not isinstance(value, str):
            raise ValueError("expected a name")
        return value
    except (TypeError, ValueError) as exc:
        raise UserInputError(f"{source}: {key} = {value!r}: {exc}") from None


def read_config_file(path: Path) -> dict[str, Any]:
    """A YAML config file as "section.field" overrides: sections train, rewards, ddpg, each a mapping."""
    source = str(path)
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise UserInputError(f"config file {source}: cannot read it ({exc.strerror or exc})") from None
    except yaml.YAMLError as exc:
        raise UserInputError(f"config file {source}: not valid YAML ({exc})") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise UserInputError(f"config file {source}: must hold a mapping with sections {', '.join(SECTIONS)}, got "
                             f"{type(data).__name__}")
    overrides: dict[str, Any] = {}
    for section, values in data.items():
        if section not in SECTIONS:
            raise UserInputError(f"config file {source}: unknown section {section!r}; use {', '.join(SECTIONS)}")
        if not isinstance(values, dict):
            raise UserInputError(f"config file {source}: section {section!r} must be a mapping of field: value")
        names = {f.name for f in settable_fields(section)}
        for name, value in values.items():
            if name not in names:
                derived = " (derived from the other sections)" if name in DERIVED_DDPG_FIELDS else ""
                raise UserInputError(f"config file {source}: unknown field {section}.{name}{derived}; fields of "
                                     f"{section}: {', '.join(sorted(names))}")
            overrides[f"{section}.{name}"] = coerce_value(section, name, value, f"config file {source}")
    return overrides


@dataclass(frozen=True)
class RunConfig:
    """The three sections of one run; `env_config` and `deployment` follow from them."""

    train: TrainConfig
    rewards: RewardConfig
    ddpg: DDPGConfig

    @classmethod
    def build(cls, overrides: Mapping[str, Any], source: str = "options") -> RunConfig:
        """Defaults, then the variant's rewards, then the "section.field" overrides; UserInputError if bad."""
        by_section: dict[str, dict[str, Any]] = {s: {} for s in SECTIONS}
        for key, value in overrides.items():
            section, _, name = key.partition(".")
            if section not in SECTIONS or name not in {f.name for f in settable_fields(section)}:
                raise UserInputError(f"{source}: unknown setting {key!r}")
            by_section[section][name] = value
        try:
            train = TrainConfig(**by_section["train"])
            rewards = replace(PAPER_VARIANTS[train.variant], **by_section["rewards"])
            ddpg = DDPGConfig.for_rewards(rewards, seed=train.seed, depth_height_px=train.camera_height_px,
                                          depth_width_px=train.camera_width_px,
                                          velocity_scale_mps=train.speed_limit_mps, **by_section["ddpg"])
        except ValueError as exc:
            raise UserInputError(f"{source}: {exc}") from None
        return cls(train, rewards, ddpg)

    @classmethod
    def from_dict(cls, sections: Mapping[str, Mapping[str, Any]], source: str) -> RunConfig:
        """The inverse of `as_dict` (config.json's "sections")."""
        try:
            train = dict(sections["train"])
            train["eval_missions"] = tuple(train.get("eval_missions", ()))
            return cls(TrainConfig(**train), RewardConfig(**sections["rewards"]), DDPGConfig(**sections["ddpg"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise UserInputError(f"{source}: the run's config does not load ({exc}); it was written by another "
                                 f"snakefly version or edited") from None

    def as_dict(self) -> dict[str, dict[str, Any]]:
        """The sections as plain dicts."""
        return {"train": asdict(self.train), "rewards": asdict(self.rewards), "ddpg": asdict(self.ddpg)}

    def env_config(self, mission: str | None = None) -> EnvConfig:
        """The env of this run (on its training mission, or on another for evaluation)."""
        t = self.train
        generator = None
        if mission is None and t.mission == GENERATED_MISSION:  # the training scenes; evaluation's keep the defaults
            generator = replace(scene_generator_with_doors(t.scene_door_probability),
                                screened_door_probability=t.scene_screened_door_probability)
        return EnvConfig(mission=mission if mission is not None else t.mission, policy_rate_hz=t.policy_rate_hz,
                         action=ActionConfig(speed_limit_mps=t.speed_limit_mps), stack_size=self.ddpg.stack_k,
                         stack_stride=t.stack_stride,
                         camera=CameraConfig(width_px=t.camera_width_px, height_px=t.camera_height_px,
                                             hfov_deg=t.camera_hfov_deg),
                         rewards=self.rewards, sensor_noise=t.sensor_noise, scene_generator=generator)


def scene_generator_with_doors(door_probability: float) -> SceneGenConfig:
    """The default scene generator with another door probability; the other shapes keep their proportions."""
    base = SceneGenConfig()
    others = base.shape_probabilities[:-1]
    scale = (1.0 - door_probability) / sum(others)
    return replace(base, shape_probabilities=(*(p * scale for p in others), door_probability))


# ---- the run directory ------------------------------------------------------------------------------


@dataclass(frozen=True)
class RunPaths:
    """Where a run keeps its files."""

    root: Path

    @property
    def config(self) -> Path:
        return self.root / "config.json"

    @property
    def progress(self) -> Path:
        return self.root / "progress.csv"

    @property
    def tensorboard(self) -> Path:
        return self.root / "tb"

    @property
    def checkpoints(self) -> Path:
        return self.root / "checkpoints"

    def checkpoint(self, which: str) -> Path:
        """checkpoints/latest.pt or checkpoints/best.pt."""
        return self.checkpoints / f"{which}.pt"

    def state(self, which: str) -> Path:
        """The run state (latest) or evaluation (best) beside a checkpoint."""
        return self.checkpoints / f"{which}.json"

    @property
    def bundle(self) -> Path:
        return self.root / "actor.snakefly"

    @property
    def curve(self) -> Path:
        return self.root / "curve.png"


def _write_json(path: Path, data: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True, default=_json_default) + "\n", encoding="utf-8")
    os.replace(tmp, path)  # a crash mid-write keeps the previous file


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, tuple):
        return list(value)
    raise TypeError(f"not JSON-serialisable: {type(value).__name__}")


def load_run_config(run_dir: Path) -> RunConfig:
    """The RunConfig of an existing run directory; UserInputError if it is not one."""
    paths = RunPaths(run_dir)
    if not run_dir.is_dir():
        raise UserInputError(f"run directory {run_dir}: no such directory; give the --out of a `snakefly train` run")
    if not paths.config.is_file():
        raise UserInputError(f"run directory {run_dir}: has no config.json, so it is not a `snakefly train` run "
                             f"directory")
    source = str(paths.config)
    try:
        data = json.loads(paths.config.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise UserInputError(f"{source}: cannot be read as JSON ({exc})") from None
    if not isinstance(data, dict) or data.get("format") != RUN_FORMAT:
        raise UserInputError(f"{source}: not a snakefly training run's config (format {data.get('format')!r})"
                             if isinstance(data, dict) else f"{source}: not a snakefly training run's config")
    return RunConfig.from_dict(data.get("sections", {}), source)


def _versions() -> dict[str, str]:
    import torch

    return {"snakefly": snakefly_version(), "python": platform.python_version(), "torch": torch.__version__,
            "numpy": np.__version__}


# ---- logging ----------------------------------------------------------------------------------------

TRAIN_COLUMNS: tuple[str, ...] = (
    "step", "episodes", "updates", "updates_skipped", "wall_time_s", "steps_per_s", "eval_s", "env_ms_per_step",
    "act_ms_per_step", "update_ms", "return_recent", "success_recent", "collision_recent", "episode_steps_recent",
    "critic_loss", "actor_loss", "q_mean", "noise_sigma", "eval_score",
)
EVAL_FIELDS: tuple[str, ...] = ("success_rate", "cac_percent", "mean_return", "avg_acceleration_mps2",
                                "avg_curvature_per_m")


def progress_columns(eval_labels: Sequence[str]) -> list[str]:
    """progress.csv's header: the training columns, then eval_<mission>_<metric> for each evaluated mission."""
    return [*TRAIN_COLUMNS, *(f"eval_{m}_{k}" for m in eval_labels for k in EVAL_FIELDS)]


class ProgressLog:
    """progress.csv and TensorBoard scalars of one run (TensorBoard only if its package is installed)."""

    def __init__(self, paths: RunPaths, columns: list[str], resume_step: int | None) -> None:
        self.paths = paths
        self.columns = columns
        self.rows: list[dict[str, Any]] = []
        if resume_step is not None and paths.progress.is_file():
            with paths.progress.open(newline="", encoding="utf-8") as f:
                self.rows = [row for row in csv.DictReader(f) if int(row["step"]) <= resume_step]
        with paths.progress.open("w", newline="", encoding="utf-8") as f:
            writer = csv.DictWriter(f, fieldnames=columns)
            writer.writeheader()
            writer.writerows(self.rows)
        self.tensorboard_note = ""
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            self.writer = None
            self.tensorboard_note = "TensorBoard scalars off: the tensorboard package is not installed"
        else:
            purge = None if resume_step is None else resume_step + 1
            self.writer = SummaryWriter(str(paths.tensorboard), purge_step=purge)

    def append(self, row: Mapping[str, Any]) -> None:
        """Write one row (missing columns blank) and its numbers as TensorBoard scalars."""
        clean = {k: ("" if v is None or (isinstance(v, float) and math.isnan(v)) else v) for k, v in row.items()}
        self.rows.append(clean)
        with self.paths.progress.open("a", newline="", encoding="utf-8") as f:
            csv.DictWriter(f, fieldnames=self.columns).writerow(clean)
        if self.writer is not None:
            step = int(row["step"])
            for key, value in row.items():
                if key != "step" and isinstance(value, int | float) and not isinstance(value, bool) \
                        and math.isfinite(value):
                    self.writer.add_scalar(key.replace("eval_", "eval/", 1) if key.startswith("eval_") else
                                           f"train/{key}", value, step)
            self.writer.flush()

    def close(self) -> None:
        """Flush and close the TensorBoard writer."""
        if self.writer is not None:
            self.writer.close()


def plot_curve(rows: Sequence[Mapping[str, Any]], eval_labels: Sequence[str], path: Path, title: str) -> None:
    """curve.png: recent episode return (top) and evaluation success per mission (bottom) against env steps."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    def series(key: str) -> tuple[list[float], list[float]]:
        xs, ys = [], []
        for row in rows:
            value = row.get(key, "")
            if value not in ("", None):
                xs.append(float(row["step"]))
                ys.append(float(value))
        return xs, ys

    fig = Figure(figsize=(8, 6), dpi=100)
    FigureCanvasAgg(fig)
    top, bottom = fig.subplots(2, 1, sharex=True)
    top.plot(*series("return_recent"), color="tab:blue")
    top.set_ylabel("episode return\n(recent training episodes)")
    top.grid(alpha=0.3)
    top.set_title(title)
    for label in eval_labels:
        xs, ys = series(f"eval_{label}_success_rate")
        bottom.plot(xs, [100.0 * y for y in ys], marker="o", label=label)
    bottom.set_ylabel("evaluation success, %")
    bottom.set_xlabel("env steps")
    bottom.set_ylim(-5, 105)
    bottom.grid(alpha=0.3)
    if eval_labels:
        bottom.legend(loc="upper left")
    fig.tight_layout()
    fig.savefig(path)


# ---- the loop ---------------------------------------------------------------------------------------


@dataclass
class RunState:
    """What the loop carries besides the agent: saved beside each latest checkpoint as latest.json."""

    episodes: int = 0
    wall_time_s: float = 0.0
    best_score: list[float] | None = None
    """(mean success, mean CAC) of the best evaluation so far, None before the first."""
    best_step: int | None = None
    recent: list[list[float]] = field(default_factory=list)
    """Recent training episodes as [return, success, collided, steps]."""


@dataclass(frozen=True)
class TrainResult:
    """What `train` reports at the end."""

    run_dir: Path
    steps: int
    episodes: int
    wall_time_s: float
    best_step: int | None
    best_score: list[float] | None
    bundle: Path
    stopped_early: bool


class _StopFlag:
    """Set by SIGINT / SIGTERM; the loop stops at the next env step and saves everything."""

    def __init__(self) -> None:
        self.requested = False
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> _StopFlag:
        if threading.current_thread() is threading.main_thread():  # signal handlers live in the main thread
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._on_signal)
        return self

    def _on_signal(self, signum: int, frame: object) -> None:
        self.requested = True

    def __exit__(self, *exc: object) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


def _mean(values: Sequence[float]) -> float:
    return float(np.mean(values)) if len(values) else math.nan


def run_evaluation(agent: DDPGAgent, envs: Mapping[str, NavEnv], cfg: TrainConfig) -> dict[str, dict[str, Any]]:
    """Seeded noise-free episodes of the agent's actor on every evaluation mission, summarised per mission."""
    stall_window_s = cfg.eval_stall_s if cfg.eval_stall_s > 0 else None
    return {label: summarize_trials(evaluate(agent, env.mission, cfg.eval_episodes, cfg.eval_seed, env=env,
                                             stall_window_s=stall_window_s))
            for label, env in envs.items()}


def eval_score(reports: Mapping[str, Mapping[str, Any]]) -> list[float]:
    """(mean success rate, mean CAC %) over the evaluated missions: what `best` maximises, in this order."""
    return [_mean([r["success_rate"] for r in reports.values()]), _mean([r["cac_percent"] for r in reports.values()])]


def train(run_dir: Path, run: RunConfig, resume: bool = False, command: Sequence[str] = (),
          console: Any = None) -> TrainResult:
    """Train (or resume) the run in `run_dir`; see the module docstring for what it writes."""
    from rich.console import Console

    console = console if console is not None else Console()
    paths = RunPaths(run_dir)
    cfg, ddpg = run.train, run.ddpg

    # -- the run directory and its config ---------------------------------------------------------
    eval_missions = _eval_missions(cfg)  # before anything is written: a bad name leaves no directory
    select_labels = _select_labels(cfg, eval_missions)
    fine_tuned: DDPGAgent | None = None
    if cfg.init_from and not resume:  # before anything is written: a checkpoint that does not fit leaves no directory
        if not Path(cfg.init_from).is_file():
            raise UserInputError(f"train.init_from = {cfg.init_from!r}: no such checkpoint file; give a run's "
                                 f"checkpoints/best.pt or latest.pt")
        fine_tuned = DDPGAgent(ddpg)
        try:
            fine_tuned.load_weights(cfg.init_from)
        except ValueError as exc:
            raise UserInputError(f"train.init_from: {exc}") from None
    if resume:
        if not paths.checkpoint("latest").is_file() or not paths.state("latest").is_file():
            raise UserInputError(f"run directory {run_dir}: no checkpoints/latest.pt and latest.json to resume from; "
                                 f"start the run without --resume")
    else:
        if paths.checkpoint("latest").exists() or paths.config.exists():
            raise UserInputError(f"run directory {run_dir} already holds a run; continue it with --resume, or "
                                 f"choose another --out")
        paths.checkpoints.mkdir(parents=True, exist_ok=True)
    config_record = {
        "format": RUN_FORMAT, "version": RUN_FORMAT_VERSION, "sections": run.as_dict(),
        "env": asdict(run.env_config()), "eval_missions": eval_missions, "command": list(command),
        "resumes": [], "versions": _versions(), "machine": describe_machine()}
    if resume:  # keep the command that started the run; record each resume (and a raised --steps) after it
        previous = json.loads(paths.config.read_text(encoding="utf-8"))
        config_record["command"] = previous.get("command", [])
        config_record["resumes"] = [*previous.get("resumes", []), {"command": list(command), "steps": cfg.steps}]
    _write_json(paths.config, config_record)

    # -- env, agent, replay buffer -----------------------------------------------------------------
    env = NavEnv(run.env_config())
    eval_envs = {label: NavEnv(run.env_config(mission)) for label, mission in eval_missions.items()}
    if resume:
        agent = DDPGAgent.load(paths.checkpoint("latest"))
        if agent.cfg != ddpg:
            raise UserInputError(f"{paths.checkpoint('latest')}: its agent config differs from {paths.config}; "
                                 f"the run directory was edited")
        state = RunState(**json.loads(paths.state("latest").read_text(encoding="utf-8")))
    else:
        agent = fine_tuned if fine_tuned is not None else DDPGAgent(ddpg)
        state = RunState()
    start_step = agent.env_steps
    buffer = ReplayBuffer(ddpg.buffer_size, ddpg.depth_shape, ddpg.velocity_dim, ddpg.target_dim,
                          seed=cfg.seed + start_step)
    refill_until = start_step + max(ddpg.learning_starts, ddpg.batch_size) if resume else 0
    updates_skipped = 0
    log = ProgressLog(paths, progress_columns(list(eval_envs)), start_step if resume else None)
    if log.tensorboard_note:
        console.print(f"[yellow]{log.tensorboard_note}[/yellow] (progress.csv has the same figures)")
    recent: deque[list[float]] = deque(state.recent, maxlen=cfg.recent_episodes)

    def save_latest() -> None:
        agent.save(paths.checkpoint("latest"))
        state.recent = list(recent)
        _write_json(paths.state("latest"), asdict(state))

    # -- the loop ------------------------------------------------------------------------------------
    obs, _ = env.reset(seed=cfg.seed + start_step)  # a resumed run does not replay the first episodes
    agent.reset_noise()
    episode_return, episode_steps = 0.0, 0
    losses: dict[str, list[float]] = {}
    timers = {"env": 0.0, "act": 0.0, "update": 0.0}
    interval_updates = 0
    interval_start_wall = time.perf_counter()
    interval_start_step = start_step
    session_start_wall = time.perf_counter()
    wall_at_start = state.wall_time_s

    def run_wall_time_s() -> float:
        """The run's wall clock so far, across resumes."""
        return wall_at_start + (time.perf_counter() - session_start_wall)
    stopped_early = False
    budget_spent = False

    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    progress = Progress(TextColumn("[bold]train[/bold]"), BarColumn(), MofNCompleteColumn(),
                        TextColumn("{task.fields[stats]}"), TimeElapsedColumn(), console=console, transient=False)
    with _StopFlag() as stop, progress:
        task = progress.add_task("train", total=cfg.steps, completed=start_step, stats="")
        while agent.env_steps < cfg.steps:
            if stop.requested:
                stopped_early = True
                break
            if (cfg.wall_time_budget_s and agent.env_steps % 20 == 0
                    and run_wall_time_s() >= cfg.wall_time_budget_s):
                budget_spent = True
                break
            t0 = time.perf_counter()
            action = agent.explore(obs)
            t1 = time.perf_counter()
            next_obs, reward, terminated, truncated, info = env.step(action)
            t2 = time.perf_counter()
            timers["act"] += t1 - t0
            timers["env"] += t2 - t1
            buffer.add(obs, action, reward, next_obs, terminated, truncated)
            episode_return += reward
            episode_steps += 1
            if terminated or truncated:
                recent.append([episode_return, float(info["success"]), float(info["collided"]), episode_steps])
                state.episodes += 1
                episode_return, episode_steps = 0.0, 0
                obs, _ = env.reset()
                agent.reset_noise()
            else:
                obs = next_obs

            # Updates keep pace with the env steps (update_to_data); none while a resume refills the buffer.
            if agent.env_steps <= refill_until:
                updates_skipped = agent.updates_due()
            else:
                t3 = time.perf_counter()
                for _ in range(agent.updates_due() - updates_skipped):
                    for key, value in agent.update(buffer.sample(ddpg.batch_size)).items():
                        losses.setdefault(key, []).append(value)
                    interval_updates += 1
                timers["update"] += time.perf_counter() - t3

            step = agent.env_steps
            if step % 20 == 0 or step == cfg.steps:
                rec = list(recent)
                stats = (f"{(step - interval_start_step) / max(time.perf_counter() - interval_start_wall, 1e-9):5.1f} "
                         f"steps/s  return {_mean([r[0] for r in rec]):7.1f}  "
                         f"success {100 * _mean([r[1] for r in rec]):3.0f} %  ep {state.episodes}")
                progress.update(task, completed=step, stats=stats)

            if step % cfg.log_every_steps == 0:
                row: dict[str, Any] = {}
                eval_s = 0.0
                if step % cfg.eval_every_steps == 0:
                    eval_start = time.perf_counter()
                    reports = run_evaluation(agent, eval_envs, cfg)
                    eval_s = time.perf_counter() - eval_start
                    score = eval_score({m: reports[m] for m in select_labels} if select_labels else reports)
                    row["eval_score"] = score[0]
                    for label, report in reports.items():
                        for key in EVAL_FIELDS:
                            row[f"eval_{label}_{key}"] = report[key]
                    improved = state.best_score is None or score > state.best_score
                    if improved:
                        state.best_score, state.best_step = score, step
                        agent.save(paths.checkpoint("best"))
                        # The checkpoint's own episode count and wall clock, for its bundle's manifest.
                        _write_json(paths.state("best"), {"step": step, "score": score, "reports": reports,
                                                          "episodes": state.episodes,
                                                          "wall_time_s": round(run_wall_time_s(), 1)})
                    summary = ", ".join(f"{m} {100 * r['success_rate']:.0f} % (CAC {r['cac_percent']:.0f})"
                                        for m, r in reports.items())
                    progress.console.print(f"eval @ {step}: {summary}" + ("  [green]best[/green]" if improved else ""))
                now = time.perf_counter()
                interval_steps = step - interval_start_step
                rec = list(recent)
                state.wall_time_s = wall_at_start + (now - session_start_wall)
                row.update({
                    "step": step, "episodes": state.episodes, "updates": agent.update_steps,
                    "updates_skipped": updates_skipped, "wall_time_s": round(state.wall_time_s, 2),
                    "steps_per_s": interval_steps / max(now - interval_start_wall - eval_s, 1e-9), "eval_s": eval_s,
                    "env_ms_per_step": 1e3 * timers["env"] / max(interval_steps, 1),
                    "act_ms_per_step": 1e3 * timers["act"] / max(interval_steps, 1),
                    "update_ms": 1e3 * timers["update"] / interval_updates if interval_updates else math.nan,
                    "return_recent": _mean([r[0] for r in rec]), "success_recent": _mean([r[1] for r in rec]),
                    "collision_recent": _mean([r[2] for r in rec]), "episode_steps_recent": _mean([r[3] for r in rec]),
                    "critic_loss": _mean(losses.get("critic_loss", [])),
                    "actor_loss": _mean(losses.get("actor_loss", [])), "q_mean": _mean(losses.get("q_mean", [])),
                    "noise_sigma": agent.noise.sigma(step),
                })
                log.append(row)
                progress.console.print(
                    f"step {step}: {row['steps_per_s']:.1f} steps/s (env {row['env_ms_per_step']:.1f} ms, "
                    f"act {row['act_ms_per_step']:.1f} ms, update {row['update_ms']:.1f} ms), return "
                    f"{row['return_recent']:.1f}, success {100 * row['success_recent']:.0f} %, collision "
                    f"{100 * row['collision_recent']:.0f} %, critic {row['critic_loss']:.3g}, "
                    f"episodes {state.episodes}")
                losses.clear()
                timers = dict.fromkeys(timers, 0.0)
                interval_updates = 0
                interval_start_wall, interval_start_step = time.perf_counter(), step
                if step % cfg.checkpoint_every_steps == 0:
                    save_latest()
                if step % cfg.eval_every_steps == 0:
                    plot_curve(log.rows, list(eval_envs), paths.curve, f"{cfg.variant} on {cfg.mission}")

    # -- the end: checkpoint, export, curve ----------------------------------------------------------
    state.wall_time_s = run_wall_time_s()
    save_latest()
    log.close()
    plot_curve(log.rows, list(eval_envs), paths.curve, f"{cfg.variant} on {cfg.mission}")
    which = "best" if paths.checkpoint("best").is_file() else "latest"
    bundle = export_run(run_dir, paths.bundle, which, run=run, command=command, state=state)
    ending = "stopped early" if stopped_early else ("wall-time budget spent" if budget_spent else "done")
    console.print(f"{ending} at step {agent.env_steps} after "
                  f"{state.wall_time_s:.0f} s of training; exported the {which} actor"
                  f"{f' (step {state.best_step})' if which == 'best' else ''} to {bundle}")
    return TrainResult(run_dir=run_dir, steps=agent.env_steps, episodes=state.episodes, wall_time_s=state.wall_time_s,
                       best_step=state.best_step, best_score=state.best_score, bundle=bundle,
                       stopped_early=stopped_early)


RESUMABLE_FIELDS: tuple[str, ...] = ("train.steps", "train.wall_time_budget_s")
"""Settings a resume may change: how long to train (both raise the run's end)."""


def resume_config(run_dir: Path, overrides: Mapping[str, Any]) -> RunConfig:
    """The config of a run to resume; settings given again must equal the run's, except RESUMABLE_FIELDS."""
    run = load_run_config(run_dir)
    current = run.as_dict()
    changed = []
    for key, value in overrides.items():
        section, _, name = key.partition(".")
        have = current.get(section, {}).get(name)
        if key not in RESUMABLE_FIELDS and (tuple(have) if isinstance(have, list) else have) != value:
            changed.append(f"{key} = {value!r} (the run has {have!r})")
    if changed:
        raise UserInputError(f"--resume continues {run_dir} with its own config.json; these settings cannot change "
                             f"on resume: {'; '.join(changed)}; only --steps and --wall-time-budget-s can: start a "
                             f"new run to change them")
    longer = {key.partition(".")[2]: overrides[key] for key in RESUMABLE_FIELDS if key in overrides}
    if longer:
        try:
            run = replace(run, train=replace(run.train, **longer))
        except ValueError as exc:
            raise UserInputError(f"options: {exc}") from None
    return run


def _eval_missions(cfg: TrainConfig) -> dict[str, str]:
    """The missions a run evaluates, {report label: mission as given}: the training mission, then eval_missions.

    Labels are the missions' own names; held-out generated scenes are labelled by that word. A run on
    generated scenes has nothing fixed to evaluate on but its named evaluation missions.
    """
    missions: dict[str, str] = {}
    if cfg.mission != GENERATED_MISSION:
        missions[load_mission(cfg.mission).name] = cfg.mission
    for name in cfg.eval_missions:
        missions.setdefault(name if name == GENERATED_MISSION else load_mission(name).name, name)
    return missions


def _select_labels(cfg: TrainConfig, eval_missions: Mapping[str, str]) -> list[str]:
    """The report labels of `select_missions` among the evaluated missions (empty: none are set)."""
    return [label for label, name in eval_missions.items() if name in cfg.select_missions]


def export_run(run_dir: Path, out: Path, which: str = "auto", run: RunConfig | None = None,
               command: Sequence[str] = (), state: RunState | None = None) -> Path:
    """Export a run's best (or latest) checkpoint to a bundle at `out`; which: best, latest or auto (best if any)."""
    paths = RunPaths(run_dir)
    run = run if run is not None else load_run_config(run_dir)
    if which == "auto":
        which = "best" if paths.checkpoint("best").is_file() else "latest"
    checkpoint = paths.checkpoint(which)
    if which not in ("best", "latest"):
        raise UserInputError(f"checkpoint {which!r}: use best, latest or auto")
    if not checkpoint.is_file():
        raise UserInputError(f"run directory {run_dir}: has no checkpoints/{which}.pt (the run has not "
                             f"{'evaluated' if which == 'best' else 'checkpointed'} yet)")
    t = run.train
    spec = deployment_spec(run.rewards, run.env_config().camera, t.speed_limit_mps, t.policy_rate_hz, t.stack_stride)
    training: dict[str, Any] = {"run_dir": str(run_dir), "checkpoint": which, "mission": t.mission,
                                "variant": t.variant, "command": list(command) or None}
    if paths.state(which).is_file():
        info = json.loads(paths.state(which).read_text(encoding="utf-8"))
        training["evaluation" if which == "best" else "run_state"] = {
            k: v for k, v in info.items() if k in ("step", "score", "reports", "episodes", "wall_time_s")}
        if which == "best":
            # What picked this checkpoint: the select missions, or every evaluated one when none are set.
            reports = info.get("reports") or {}
            training["selected_on"] = _select_labels(t, _eval_missions(t)) or sorted(reports)
        # The checkpoint's own figures (best.json of older runs lacks them; latest.json always had them).
        for key in ("episodes", "wall_time_s"):
            if key in info:
                training[key] = info[key]
    if state is not None:  # the whole run's, which can be longer than the best checkpoint's
        training["run_wall_time_s"] = round(state.wall_time_s, 1)
        training["run_episodes"] = state.episodes
    out.parent.mkdir(parents=True, exist_ok=True)
    return export_actor(checkpoint, out, spec, training=json.loads(json.dumps(training, default=_json_default)))
