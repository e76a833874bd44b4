"""The settings of a `snakefly train` run: one section per concern, each the config class that owns it.

    run = RunConfig.build({"train.variant": "w_smooth", "camera.hfov_deg": 100.0, "env.stack_stride": 3})
    run.env_config()                                   # the training env: EnvConfig, composed from the sections

The sections, by the name used in config files and in "section.field" keys:

    train    TrainConfig (this module)    the run: mission, variant, steps, budgets, seeds, evaluation, logging
    env      policy.env.EnvConfig         the env's own settings: policy rate, stack size and stride, sensor noise,
                                          the experimental stall termination (training env only)
    camera   sim.world.render.CameraConfig   the depth camera (defaults: policy.env.TRAINING_CAMERA)
    action   policy.action.ActionConfig   the speed limit of a full-scale action and the action pipeline
    scenes   TrainingScenes (this module) the generated training scenes (train.mission = generated)
    rewards  policy.config.RewardConfig   the reward constants and switches, started from train.variant's
    ddpg     policy.ddpg.DDPGConfig       the agent

Each section's defaults are one default instance of its class (`Section.defaults`), so a default lives
once. env, camera, action and rewards are the parts of one `EnvConfig` (`RunConfig.env`); the agent's seed,
input sizes and scales are derived from the other sections (`derived_ddpg_fields`), never given.

Not settable, on purpose: EnvConfig's time_limit_s, start_jitter_m, velocity_bound_mps and distance_bound_m
(None: the mission's own and the contract's rules, which evaluation flies too) and ActionConfig's altitude
hold (bundles written before the contract was recorded whole carry only the speed limit, and evaluation and
the bridge fly those with the default altitude hold).

A run's config.json holds these sections (RUN_FORMAT_VERSION 2). Version 1 had one flat `train` section
with the env's settings and the stack size in `ddpg`; `MOVED_KEYS` says where each of its keys lives now,
so version-1 runs still resume and export, and a config file with an old key is refused naming the new one.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

import yaml

from policy.action import ActionConfig
from policy.config import PAPER_VARIANTS, RewardConfig, field_docs
from policy.ddpg import DDPGConfig
from policy.env import TRAINING_CAMERA, EnvConfig
from sim.errors import UserInputError
from sim.validation import is_finite_number, require_non_negative, require_whole_number
from sim.world.render import CameraConfig
from sim.world.scenegen import SceneGenConfig

GENERATED_MISSION = "generated"

RUN_FORMAT = "snakefly-train-run"
RUN_FORMAT_VERSION = 2
RUN_CONFIG_FILE = "config.json"
"""A run directory's record of its settings (and command, versions, machine), written by policy.train."""


@dataclass(frozen=True)
class TrainConfig:
    """The run: what to train on, for how long, and how it is evaluated, checkpointed and logged."""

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

    def __post_init__(self) -> None:
        owner = type(self).__name__
        for name in ("steps", "eval_every_steps", "eval_episodes", "checkpoint_every_steps", "log_every_steps",
                     "recent_episodes"):
            require_whole_number(owner, name, getattr(self, name), minimum=1)
        for name in ("seed", "eval_seed"):
            require_whole_number(owner, name, getattr(self, name), minimum=0)
        require_non_negative(owner, "wall_time_budget_s", self.wall_time_budget_s, unit="seconds",
                             zero_means="no budget")
        require_non_negative(owner, "eval_stall_s", self.eval_stall_s, unit="seconds", zero_means="off")
        if self.variant not in PAPER_VARIANTS:
            raise ValueError(f"{owner}.variant = {self.variant!r}: use one of {', '.join(PAPER_VARIANTS)}")
        for name in ("eval_every_steps", "checkpoint_every_steps"):
            if getattr(self, name) % self.log_every_steps:
                raise ValueError(f"{owner}.{name} = {getattr(self, name)} must be a multiple of "
                                 f"log_every_steps = {self.log_every_steps}")
        if not all(isinstance(m, str) and m for m in self.eval_missions):
            raise ValueError(f"{owner}.eval_missions = {self.eval_missions!r}: give mission names or paths")
        unknown = [m for m in self.select_missions if m not in self.eval_missions]
        if unknown:
            raise ValueError(f"{owner}.select_missions = {self.select_missions!r}: {', '.join(unknown)} not in "
                             f"eval_missions {self.eval_missions!r}; select on evaluated missions")
        if self.mission == GENERATED_MISSION and not self.eval_missions:
            raise ValueError(f"{owner}.mission = 'generated' needs eval_missions (e.g. --eval-missions "
                             f"train,ts1,ts2,ts3): the best actor is chosen on them")


_SCENE_GENERATOR = SceneGenConfig()


@dataclass(frozen=True)
class TrainingScenes:
    """The generated training scenes: the default scene generator with these changed.

    Held-out generated evaluation scenes always use the default generator, so that runs stay comparable.
    """

    door_probability: float = _SCENE_GENERATOR.shape_probabilities[-1]
    """Generated training scenes: chance that an obstacle drawn is a door (the other shapes share the rest in
    their default proportions; one door per scene at most); held-out generated evaluation scenes keep the default."""
    screened_door_probability: float = _SCENE_GENERATOR.screened_door_probability
    """Generated training scenes: chance that a scene starts with a door screened by a blocking solid just
    before it (the vehicle may have to cross behind the screen to the opening); evaluation scenes: never."""

    def __post_init__(self) -> None:
        owner = type(self).__name__
        p = self.door_probability
        if not (is_finite_number(p) and 0.0 <= p < 1.0):  # type: ignore[operator]
            raise ValueError(f"{owner}.door_probability = {p!r}: must be a probability in [0, 1)")
        p = self.screened_door_probability
        if not (is_finite_number(p) and 0.0 <= p <= 1.0):  # type: ignore[operator]
            raise ValueError(f"{owner}.screened_door_probability = {p!r}: must be a probability in [0, 1]")

    def generator(self) -> SceneGenConfig:
        """The scene generator of these scenes; the shapes other than the door keep their proportions."""
        others = _SCENE_GENERATOR.shape_probabilities[:-1]
        scale = (1.0 - self.door_probability) / sum(others)
        return replace(_SCENE_GENERATOR, shape_probabilities=(*(p * scale for p in others), self.door_probability),
                       screened_door_probability=self.screened_door_probability)


# ---- the sections -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Section:
    """One section of a run's settings: the config class that owns them and which of its fields a run sets."""

    cls: type
    """The config class whose fields the section sets."""
    defaults: Any
    """The instance whose values are the section's defaults (rewards: the default variant's)."""
    fields: tuple[str, ...]
    """The fields a config file or an option may set; the class's others belong to other sections or are derived."""


def derived_ddpg_fields(train: TrainConfig, env: EnvConfig) -> dict[str, Any]:
    """The DDPGConfig fields a run derives from its other sections: the seed, the input sizes and their scales."""
    target = DDPGConfig.for_rewards(env.rewards)  # unit vector or distance, by the variant
    velocity_dim = 2 * target.velocity_dim if env.action.stateful else target.velocity_dim  # + previous setpoint
    return {"seed": train.seed, "stack_k": env.stack_size, "depth_height_px": env.camera.height_px,
            "depth_width_px": env.camera.width_px, "velocity_dim": velocity_dim,
            "target_dim": target.target_dim, "target_scale": target.target_scale,
            "velocity_scale_mps": env.action.speed_limit_mps}


DERIVED_DDPG_FIELDS: tuple[str, ...] = tuple(derived_ddpg_fields(TrainConfig(), EnvConfig()))
"""DDPGConfig fields set from the other sections (seed, stack size, camera, variant, speed limit), never given."""

def _field_names(cls: type, skip: tuple[str, ...] = ()) -> tuple[str, ...]:
    return tuple(f.name for f in fields(cls) if f.name not in skip)


SECTIONS: dict[str, Section] = {
    "train": Section(TrainConfig, TrainConfig(), _field_names(TrainConfig)),
    "env": Section(EnvConfig, EnvConfig(), ("policy_rate_hz", "stack_size", "stack_stride", "sensor_noise",
                                            "stall_window_s")),
    "camera": Section(CameraConfig, TRAINING_CAMERA, _field_names(CameraConfig)),
    "action": Section(ActionConfig, ActionConfig(), ("speed_limit_mps", "pipeline", "max_setpoint_change_mps",
                                                      "setpoint_time_constant_s")),
    "scenes": Section(TrainingScenes, TrainingScenes(), _field_names(TrainingScenes)),
    "rewards": Section(RewardConfig, PAPER_VARIANTS[TrainConfig().variant], _field_names(RewardConfig)),
    "ddpg": Section(DDPGConfig, DDPGConfig(), _field_names(DDPGConfig, DERIVED_DDPG_FIELDS)),
}
"""The run's config sections, by the name used in config files and in "section.field" keys."""

MOVED_KEYS: dict[str, str] = {
    "train.policy_rate_hz": "env.policy_rate_hz",
    "train.stack_stride": "env.stack_stride",
    "train.sensor_noise": "env.sensor_noise",
    "train.speed_limit_mps": "action.speed_limit_mps",
    "train.camera_width_px": "camera.width_px",
    "train.camera_height_px": "camera.height_px",
    "train.camera_hfov_deg": "camera.hfov_deg",
    "train.scene_door_probability": "scenes.door_probability",
    "train.scene_screened_door_probability": "scenes.screened_door_probability",
    "ddpg.stack_k": "env.stack_size",
}
"""The keys of version 1 (config files, config.json) that moved, and the key of each setting now."""

def field_help(section: str, name: str) -> str:
    """The one-line docstring of a section's field, for --help."""
    cls = SECTIONS[section].cls
    return field_docs(cls).get(name, "")


def coerce_value(section: str, name: str, value: Any, source: str) -> Any:
    """A config value converted to the field's type (judged by its default), or UserInputError naming it."""
    default = getattr(SECTIONS[section].defaults, name)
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
                raise ValueError("expected a list (or comma-separated values)")
            if default and all(is_finite_number(d) for d in default):  # a fixed number of numbers, e.g. x, y, z
                if len(items) != len(default) or any(isinstance(v, bool) for v in items):
                    raise ValueError(f"expected {len(default)} numbers")
                return tuple(float(v) for v in items)
            return tuple(str(v).strip() for v in items if str(v).strip())
        if not isinstance(value, str):
            raise ValueError("expected a name")
        return value
    except (TypeError, ValueError) as exc:
        raise UserInputError(f"{source}: {key} = {value!r}: {exc}") from None


def _moved(key: str) -> str:
    """What to say about a version-1 key that moved."""
    section, _, name = MOVED_KEYS[key].partition(".")
    return f"{key} is now {MOVED_KEYS[key]} (write it as {name} in section {section})"


def read_config_file(path: Path) -> dict[str, Any]:
    """A YAML config file as "section.field" overrides: each section (SECTIONS) a mapping of field: value."""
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
        names = SECTIONS[section].fields
        for name, value in values.items():
            key = f"{section}.{name}"
            if key in MOVED_KEYS:
                raise UserInputError(f"config file {source}: {_moved(key)}")
            if name not in names:
                derived = " (derived from the other sections)" if section == "ddpg" and name in DERIVED_DDPG_FIELDS \
                    else ""
                raise UserInputError(f"config file {source}: unknown field {key}{derived}; fields of "
                                     f"{section}: {', '.join(sorted(names))}")
            overrides[key] = coerce_value(section, name, value, f"config file {source}")
    return overrides


def translate_v1_sections(sections: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """The sections of a version-1 config.json as the current sections, key by key through MOVED_KEYS."""
    out = {name: dict(values) for name, values in sections.items()}
    for old, new in MOVED_KEYS.items():
        old_section, _, old_name = old.partition(".")
        new_section, _, new_name = new.partition(".")
        if old_name in out.get(old_section, {}):
            # The agent's record keeps every field, the derived ones too (its checkpoint holds them): copy.
            value = out[old_section][old_name] if old_section == "ddpg" else out[old_section].pop(old_name)
            out.setdefault(new_section, {})[new_name] = value
    return out


# ---- the run ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RunConfig:
    """The sections of one run; make one with `build` (settings) or `from_record` (a run's config.json).

    `env` is the training env, composed of the env, camera, action and rewards sections (and the training
    mission and scenes); `ddpg` is the agent, its derived fields set from the others.
    """

    train: TrainConfig
    env: EnvConfig
    scenes: TrainingScenes
    ddpg: DDPGConfig

    @property
    def camera(self) -> CameraConfig:
        """The camera section."""
        return self.env.camera

    @property
    def action(self) -> ActionConfig:
        """The action section."""
        return self.env.action

    @property
    def rewards(self) -> RewardConfig:
        """The rewards section."""
        return self.env.rewards

    def section(self, name: str) -> Any:
        """The config object of a section (for env: the whole EnvConfig)."""
        return {"train": self.train, "env": self.env, "camera": self.camera, "action": self.action,
                "scenes": self.scenes, "rewards": self.rewards, "ddpg": self.ddpg}[name]

    @classmethod
    def compose(cls, values: Mapping[str, Mapping[str, Any]]) -> RunConfig:
        """A run from each section's field values (defaults for the rest); ValueError if a class refuses one."""
        train = replace(SECTIONS["train"].defaults, **values.get("train", {}))
        rewards = replace(PAPER_VARIANTS[train.variant], **values.get("rewards", {}))
        camera = replace(SECTIONS["camera"].defaults, **values.get("camera", {}))
        action = replace(SECTIONS["action"].defaults, **values.get("action", {}))
        scenes = replace(SECTIONS["scenes"].defaults, **values.get("scenes", {}))
        generator = scenes.generator() if train.mission == GENERATED_MISSION else None
        env = replace(SECTIONS["env"].defaults, **values.get("env", {}), mission=train.mission, action=action,
                      camera=camera, rewards=rewards, scene_generator=generator)
        ddpg = replace(SECTIONS["ddpg"].defaults, **values.get("ddpg", {}), **derived_ddpg_fields(train, env))
        return cls(train, env, scenes, ddpg)

    @classmethod
    def build(cls, overrides: Mapping[str, Any], source: str = "options") -> RunConfig:
        """Defaults, then the variant's rewards, then the "section.field" overrides; UserInputError if bad."""
        by_section: dict[str, dict[str, Any]] = {s: {} for s in SECTIONS}
        for key, value in overrides.items():
            section, _, name = key.partition(".")
            if key in MOVED_KEYS:
                raise UserInputError(f"{source}: {_moved(key)}")
            if section not in SECTIONS or name not in SECTIONS[section].fields:
                raise UserInputError(f"{source}: unknown setting {key!r}")
            by_section[section][name] = value
        try:
            return cls.compose(by_section)
        except ValueError as exc:
            raise UserInputError(f"{source}: {exc}") from None

    def as_dict(self) -> dict[str, dict[str, Any]]:
        """The sections as plain dicts: their settable fields, and the agent's every field."""
        out = {name: {f: getattr(self.section(name), f) for f in s.fields} for name, s in SECTIONS.items()}
        out["ddpg"] = asdict(self.ddpg)
        return out

    @classmethod
    def from_dict(cls, sections: Mapping[str, Mapping[str, Any]], source: str) -> RunConfig:
        """The inverse of `as_dict` (config.json's "sections"); UserInputError if they do not make this run."""
        try:
            unknown = sorted(set(sections) - set(SECTIONS))
            if unknown:
                raise ValueError(f"unknown sections {', '.join(unknown)}")
            values = {name: {key: tuple(v) if isinstance(v, list) else v for key, v in sections[name].items()}
                      for name in sections}
            recorded = {key: values.get("ddpg", {}).pop(key) for key in DERIVED_DDPG_FIELDS
                        if key in values.get("ddpg", {})}
            for name, given in values.items():
                extra = sorted(set(given) - set(SECTIONS[name].fields))
                if extra:
                    raise ValueError(f"section {name} has no field {', '.join(extra)}")
            run = cls.compose(values)
            differ = [f"ddpg.{k} = {v!r} (derived: {getattr(run.ddpg, k)!r})" for k, v in recorded.items()
                      if getattr(run.ddpg, k) != v]
            if differ:
                raise ValueError(f"the agent's derived fields differ from the other sections: {'; '.join(differ)}")
            return run
        except (AttributeError, TypeError, ValueError) as exc:
            raise UserInputError(f"{source}: the run's config does not load ({exc}); it was written by another "
                                 f"snakefly version or edited") from None

    @classmethod
    def from_record(cls, record: Any, source: str) -> RunConfig:
        """The run of a config.json's contents, of this version or version 1; UserInputError if not one."""
        if not isinstance(record, dict) or record.get("format") != RUN_FORMAT:
            found = f" (format {record.get('format')!r})" if isinstance(record, dict) else ""
            raise UserInputError(f"{source}: not a snakefly training run's config{found}")
        version = record.get("version")
        sections = record.get("sections", {})
        if version == 1:
            sections = translate_v1_sections(sections)
        elif version != RUN_FORMAT_VERSION:
            raise UserInputError(f"{source}: run format version {version!r}; this snakefly reads versions 1 to "
                                 f"{RUN_FORMAT_VERSION} (a newer snakefly wrote it: use that one)")
        return cls.from_dict(sections, source)

    def env_config(self, mission: str | None = None) -> EnvConfig:
        """The env of this run: on its training mission (and scenes), or on a mission for evaluation.

        An evaluation env flies the standard scenes and never the training-time stall termination
        (`EnvConfig.stall_window_s`): its episodes end by `train.eval_stall_s` alone, as in runs without it.
        """
        if mission is None:
            return self.env
        return replace(self.env, mission=mission, scene_generator=None, stall_window_s=0.0)


# ---- a run directory's config ----------------------------------------------------------------------


def load_run_config(run_dir: Path) -> RunConfig:
    """The RunConfig of an existing run directory; UserInputError if it is not one."""
    path = run_dir / RUN_CONFIG_FILE
    if not run_dir.is_dir():
        raise UserInputError(f"run directory {run_dir}: no such directory; give the --out of a `snakefly train` run")
    if not path.is_file():
        raise UserInputError(f"run directory {run_dir}: has no config.json, so it is not a `snakefly train` run "
                             f"directory")
    source = str(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise UserInputError(f"{source}: cannot be read as JSON ({exc})") from None
    return RunConfig.from_record(data, source)  # a version-1 run's flat sections are translated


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
