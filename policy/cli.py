"""`snakefly train`, `snakefly evaluate` and `snakefly export`: the policy layer's sub-commands.

`register(subparsers)` adds them without importing torch or the simulator: `train`'s many options
(one per field of the run's config dataclasses, their docs as the help) are added the first time
`train` is parsed, since `DDPGConfig` lives beside torch; the other two commands import their
machinery only when they run. So `snakefly --help` and the companion computer's commands stay light.

Every mistake of the user (unknown mission, variant, field, a bad config file, a missing run) exits
with code 2 and one line naming the thing, the value and the fix.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from sim.errors import UserInputError, run_command_line

PIPELINES = ("env", "full")
# Option names stay what users know: the stack size is --stack-k (the paper's k); camera and scene options are
# prefixed, since their fields' names alone (width_px, door_probability) would not say what they set.
_OPTION_ALIASES = {"train.steps": "--steps", "env.stack_size": "--stack-k", "action.pipeline": "--action-pipeline"}
_OPTION_PREFIXES = {"camera": "camera-", "scenes": "scene-"}


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `train`, `evaluate` and `export` to the `snakefly` command line."""
    placeholder = subparsers.add_parser("train", help="train an LSTM-DDPG policy in the env (runs/NAME)")
    train_parser = _LazyParser(_add_train_arguments, prog=placeholder.prog, description=_TRAIN_DESCRIPTION,
                               formatter_class=argparse.RawDescriptionHelpFormatter)
    subparsers.choices["train"] = train_parser  # options are added when `train` is parsed (see module docstring)
    train_parser.set_defaults(func=_guarded(_cmd_train))

    p = subparsers.add_parser("evaluate", help="fly seeded trials of an actor bundle and print the paper's metrics",
                              description=_EVALUATE_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", required=True, metavar="P",
                   help="a shipped actor's name (e.g. w_smooth) or a bundle file (e.g. runs/NAME/actor.snakefly)")
    p.add_argument("--mission", required=True, nargs="+", metavar="M",
                   help="one or more missions: bundled names (train, ts1, ts2, ts3), YAML paths, or 'generated' "
                        "(a new unseen scene per trial seed, sim/world/scenegen.py)")
    p.add_argument("--trials", type=int, default=None, metavar="N",
                   help="trials per mission (default: the mission's trials.count)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="trial i uses env seed S + i (default 0)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    p.add_argument("--pipeline", choices=PIPELINES, default="env",
                   help="env: the Gymnasium env in process (default); full: the SITL and the bridge over MAVLink "
                        "(docs/replay.md)")
    # Both pipelines act on these (each records its own way: lab/env_recording.py, lab/evaluate_full.py); they are
    # registered here, once, so that both see them. Recording needs the [view] extra (Rerun).
    p.add_argument("--view-trial", type=int, default=None, metavar="N",
                   help="with --record: record trial N (0-based, of the first mission given) as a Rerun recording "
                        "(docs/viewer.md); env: the trial flown again in the env, full: the trial's log directory")
    p.add_argument("--record", default=None, metavar="FILE.rrd",
                   help="with --view-trial: the Rerun recording to write after the evaluation (needs the [view] "
                        "extra)")
    p.add_argument("--view", action="store_true",
                   help="with --view-trial: stream the trial to a Rerun viewer (native where there is a display, "
                        "else the web viewer served here) after the evaluation, besides or instead of --record")
    p.add_argument("--view-url", default=None, metavar="URL",
                   help="with --view-trial: stream to the viewer listening at URL (rerun+http://HOST:PORT/proxy); "
                        "implies --view")
    p.set_defaults(func=_guarded(_cmd_evaluate))

    p = subparsers.add_parser("export", help="export a training run's actor to a bundle file",
                              description="Write the actor of a `snakefly train` run directory as one bundle (ONNX "
                                          "+ manifest), checked against the torch actor to 1e-5.")
    p.add_argument("run", type=Path, metavar="RUN", help="run directory (the --out of `snakefly train`)")
    p.add_argument("-o", "--out", type=Path, required=True, metavar="FILE", help="bundle file to write (.snakefly)")
    p.add_argument("--checkpoint", choices=("auto", "best", "latest"), default="auto",
                   help="which checkpoint: best evaluation, latest, or auto = best if the run has evaluated "
                        "(default)")
    p.set_defaults(func=_guarded(_cmd_export))


class _LazyParser(argparse.ArgumentParser):
    """An argument parser whose arguments are added by `populate` on first use (parsing or help)."""

    def __init__(self, populate: Callable[[argparse.ArgumentParser], None], **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self._populate: Callable[[argparse.ArgumentParser], None] | None = populate

    def _ensure_populated(self) -> None:
        if self._populate is not None:
            populate, self._populate = self._populate, None
            try:
                populate(self)
            except ImportError as exc:
                self.error(f"this command needs the training extra ({exc}); install it with "
                           f"pip install 'snakefly[train]'")

    def parse_known_args(self, args: Sequence[str] | None = None, namespace: argparse.Namespace | None = None) \
            -> tuple[argparse.Namespace, list[str]]:
        self._ensure_populated()
        return super().parse_known_args(args, namespace)

    def format_help(self) -> str:
        self._ensure_populated()
        return super().format_help()


def _guarded(command: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
    """Run a command; a UserInputError becomes one line on stderr and exit code 2."""

    def run(args: argparse.Namespace) -> int:
        return run_command_line(lambda: command(args))

    run.__doc__ = command.__doc__
    return run


# ---- train --------------------------------------------------------------------------------------

_TRAIN_DESCRIPTION = """\
Train an LSTM-DDPG policy (the paper's model) in the Gymnasium env and write runs/NAME: config.json,
progress.csv, TensorBoard events (tb/), checkpoints (latest + best by evaluation success), curve.png and,
at the end, the best actor as actor.snakefly.

Settings come from, in increasing priority: the defaults, --variant (the paper model's reward switches),
--config FILE.yaml (sections train, env, camera, action, scenes, rewards, ddpg, each a mapping of
field: value) and the options below.
Ctrl-C or SIGTERM stops cleanly (checkpoint, export and curve are written); --resume continues.

  snakefly train --mission train --variant w_smooth --out runs/w_smooth --seed 1 --eval-missions ts1,ts2,ts3
"""

_SECTION_TITLES = {
    "train": "run (train: TrainConfig)",
    "env": "env (env: EnvConfig)",
    "camera": "depth camera (camera: CameraConfig; the network's input)",
    "action": "action (action: ActionConfig)",
    "scenes": "generated training scenes (scenes: TrainingScenes; with --mission generated)",
    "rewards": "rewards (rewards: RewardConfig; defaults shown are w_smooth's, --variant sets the switches first)",
    "ddpg": "agent (ddpg: DDPGConfig; seed, input sizes and scales follow --seed, --stack-k, the camera, the "
            "variant and the speed limit)",
}


def option_name(key: str) -> str:
    """The command-line option of a "section.field" key: --field-name, prefixed for some sections (--camera-...)."""
    section, _, name = key.partition(".")
    return _OPTION_ALIASES.get(key, "--" + _OPTION_PREFIXES.get(section, "") + name.replace("_", "-"))


def _add_train_arguments(parser: argparse.ArgumentParser) -> None:
    """--out, --resume, and `add_run_options`."""
    parser.add_argument("--out", type=Path, required=True, metavar="RUN_DIR",
                        help="run directory to create (or to continue with --resume), e.g. runs/w_smooth")
    parser.add_argument("--resume", action="store_true",
                        help="continue the run in --out from its latest checkpoint, with its config.json (only "
                             "--steps may change)")
    add_run_options(parser)


LazyParser = _LazyParser
"""An argument parser whose arguments are added on first use (for other commands' training options too)."""


def add_run_options(parser: argparse.ArgumentParser) -> None:
    """--config FILE.yaml and every settable field of the run's sections as an option (dest "section.field", absent
    unless given): `snakefly train`'s settings, for it and for commands that start training runs (`snakefly
    sweep`); `run_overrides` reads them."""
    from policy import run_config as rc

    parser.add_argument("--config", type=Path, metavar="FILE.yaml",
                        help=f"YAML file of settings: sections {', '.join(rc.SECTIONS)} (options given here win)")
    seen: set[str] = set()
    for section, spec in rc.SECTIONS.items():
        group = parser.add_argument_group(_SECTION_TITLES[section])
        for field_name in spec.fields:
            key = f"{section}.{field_name}"
            name = option_name(key)
            if name in seen:
                raise RuntimeError(f"option {name} would be defined twice; rename a field or add an alias")
            seen.add(name)
            default = getattr(spec.defaults, field_name)
            shown = ",".join(str(v) for v in default) if isinstance(default, tuple) else default
            help_text = (f"{rc.field_help(section, field_name)} (default: {shown if shown != '' else 'none'})"
                         .replace("%", "%%"))
            if isinstance(default, bool):
                group.add_argument(name, dest=key, action=argparse.BooleanOptionalAction, default=argparse.SUPPRESS,
                                   help=help_text)
            else:
                if not isinstance(default, tuple):
                    metavar = type(default).__name__.upper()
                elif default and not isinstance(default[0], str):  # a fixed number of numbers: X,Y,Z
                    metavar = ",".join("XYZW"[:len(default)])
                else:
                    metavar = "A,B,..."
                group.add_argument(name, dest=key, default=argparse.SUPPRESS, metavar=metavar, help=help_text)


def run_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The "section.field" settings of parsed `add_run_options` options: the --config file's, then the options'."""
    from policy import run_config as rc

    given = {key: value for key, value in vars(args).items() if "." in key}
    overrides: dict[str, Any] = {}
    if args.config is not None:
        overrides.update(rc.read_config_file(args.config))
    for key, value in given.items():
        section, _, name = key.partition(".")
        overrides[key] = rc.coerce_value(section, name, value, f"option {option_name(key)}")
    return overrides


def _cmd_train(args: argparse.Namespace) -> int:
    """`snakefly train`."""
    from policy import run_config as rc
    from policy import train as tr

    if args.config is not None and args.resume:
        raise UserInputError(f"--config {args.config}: a resumed run keeps its own config.json; drop --config")
    overrides = run_overrides(args)
    if args.resume:
        run = rc.resume_config(args.out, overrides)
    else:
        run = rc.RunConfig.build(overrides, source="train settings")
    result = tr.train(args.out, run, resume=args.resume, command=list(sys.argv))
    return 0 if not result.stopped_early else 130


# ---- evaluate -----------------------------------------------------------------------------------

_EVALUATE_DESCRIPTION = """\
Fly seeded trials of an exported actor (the bundle, through onnxruntime: the artefact the bridge flies)
in the env, and print success rate (Wilson 95 % CI), average acceleration and curvature (successful
trials), CAC, path length and minimum clearance, and the commanded setpoints' roughness (all trials; mean and
p95 change per step, share of the lateral setpoint's power above 1 Hz: docs/metrics.md).

--json prints one object: the pooled figures over all trials of all missions at the top level (trials,
success_rate, success_ci95_low/high, collision_rate, avg_acceleration_mps2, avg_curvature_per_m,
cac_percent, path_length_m, min_clearance_m, mean_setpoint_change_mps, p95_setpoint_change_mps,
lateral_power_above_1hz, mean_return, outcomes, each mean with its _n), the same
figures per mission under "missions" (keyed as given on the command line), and policy, bundle, pipeline,
seed. With one mission the top level equals its entry.
"""

_TABLE_ROWS = (("success rate", "success_rate"), ("collisions", "collision_rate"),
               ("avg acceleration", "avg_acceleration_mps2"), ("avg curvature", "avg_curvature_per_m"),
               ("CAC", "cac_percent"), ("path length", "path_length_m"), ("min clearance", "min_clearance_m"),
               # snakefly's additions: the commanded setpoints' roughness (docs/metrics.md), over all trials
               ("setpoint change", "mean_setpoint_change_mps"), ("setpoint chg p95", "p95_setpoint_change_mps"),
               ("lateral > 1 Hz", "lateral_power_above_1hz"))


def _format_value(key: str, report: dict[str, Any]) -> str:
    value = report[key]
    if key == "success_rate":
        return (f"{100 * value:5.1f} %   (95 % CI {100 * report['success_ci95_low']:.1f} - "
                f"{100 * report['success_ci95_high']:.1f} %)")
    if key == "collision_rate":
        return f"{100 * value:5.1f} %"
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "NA      (no successful trial)" if key in ("avg_acceleration_mps2", "avg_curvature_per_m",
                                                          "path_length_m") else "NA"
    if key == "lateral_power_above_1hz":
        return f"{100 * value:5.1f} %   of the lateral setpoint's power"
    unit = {"avg_acceleration_mps2": "m/s^2", "avg_curvature_per_m": "1/m", "cac_percent": "%",
            "path_length_m": "m", "min_clearance_m": "m", "mean_setpoint_change_mps": "m/s per step",
            "p95_setpoint_change_mps": "m/s per step"}[key]
    return f"{value:7.3f} {unit}"


def _print_report(title: str, report: dict[str, Any]) -> None:
    print(f"{title}: {report['trials']} trials")
    for label, key in _TABLE_ROWS:
        print(f"  {label:17} {_format_value(key, report)}")
    print("  outcomes          " + ", ".join(f"{k} {v}" for k, v in report["outcomes"].items()))


def check_view_trial(args: argparse.Namespace, first_mission_trials: int) -> int | None:
    """--view-trial N / --record FILE.rrd / --view of `snakefly evaluate`: N, or None when none is given.

    Raises UserInputError when --view-trial comes without --record or --view (or they without it), or N is not a
    trial of the first mission (0 <= N < its trials).
    """
    view_trial, record = getattr(args, "view_trial", None), getattr(args, "record", None)
    view = bool(getattr(args, "view", False)) or getattr(args, "view_url", None) is not None
    if view_trial is None and record is None and not view:
        return None
    if view_trial is None:
        what = f"--record {record}" if record is not None else "--view"
        raise UserInputError(f"{what}: say which trial to record with --view-trial N (0-based)")
    if record is None and not view:
        raise UserInputError(f"--view-trial {view_trial}: give the recording to write with --record FILE.rrd, or "
                             f"--view to stream it to a viewer")
    if not 0 <= view_trial < first_mission_trials:
        raise UserInputError(f"--view-trial {view_trial}: the first mission has {first_mission_trials} trial(s); "
                             f"give N from 0 to {first_mission_trials - 1}")
    return int(view_trial)


def _cmd_evaluate(args: argparse.Namespace) -> int:
    """`snakefly evaluate`."""
    if args.pipeline == "full":
        # The full pipeline belongs to the bridge, a layer above this one; `snakefly evaluate` (snakefly/cli.py)
        # routes it there. Reached only when this parser is used on its own.
        raise UserInputError("--pipeline full needs the bridge: run it as `snakefly evaluate --pipeline full`")
    if args.trials is not None and args.trials < 1:
        raise UserInputError(f"--trials {args.trials}: give a whole number of trials >= 1")
    from policy.bundle import ActorBundle
    from policy.evaluate import GENERATED_TRIALS_DEFAULT, evaluate, evaluation_env, load_missions, summarize_trials
    from policy.shipped import resolve_actor

    path = resolve_actor(args.policy)
    bundle = ActorBundle.load(path)
    missions = load_missions(args.mission)
    first = next(iter(missions.values()))
    first_trials = args.trials if args.trials is not None else \
        GENERATED_TRIALS_DEFAULT if isinstance(first, str) else first.trials.count
    view_trial = check_view_trial(args, first_trials)
    recorder = None
    if view_trial is not None:
        # The recorder is the lab's (lab/env_recording.py), a layer above this one: `snakefly evaluate`
        # (snakefly/cli.py) hands it in as the default `env_trial_recorder`, a callable that imports it (and Rerun:
        # without the [view] extra, ModuleNotFoundError before any trial flies) and returns its record function.
        load_recorder = getattr(args, "env_trial_recorder", None)
        if load_recorder is None:
            raise UserInputError("--view-trial/--record need the lab's recorder: run them as `snakefly evaluate`")
        recorder = load_recorder(args)
    # With --cluster (or RAY_ADDRESS) the trials run on a Ray cluster, the lab's (lab/evaluate_env.py): `snakefly
    # evaluate` (snakefly/cli.py) hands in `env_trials_elsewhere`, which returns the function that runs them there.
    elsewhere = getattr(args, "env_trials_elsewhere", None)
    run_elsewhere = elsewhere(args) if elsewhere is not None else None
    all_results = []
    per_mission: dict[str, dict[str, Any]] = {}
    for name, mission in missions.items():
        default_trials = GENERATED_TRIALS_DEFAULT if isinstance(mission, str) else mission.trials.count
        trials = args.trials if args.trials is not None else default_trials
        if run_elsewhere is not None:
            results = run_elsewhere(path, mission, trials, args.seed)
        else:
            results = evaluate(bundle, mission, trials, args.seed, env=evaluation_env(bundle, mission))
        all_results.extend(results)
        per_mission[name] = summarize_trials(results)
    pooled = summarize_trials(all_results)
    if args.json:
        print(json.dumps({"policy": args.policy, "bundle": str(path), "pipeline": args.pipeline, "seed": args.seed,
                          **pooled, "missions": per_mission}, sort_keys=False))
    else:
        print(f"policy {args.policy} ({path}), pipeline {args.pipeline}, seed {args.seed}")
        for name, report in per_mission.items():
            _print_report(f"mission {name}", report)
        if len(per_mission) > 1:
            _print_report("all missions pooled", pooled)
    if recorder is not None:
        sys.stdout.flush()
        line = recorder(bundle, first, args.seed, view_trial, None if args.record is None else Path(args.record))
        print(line, file=sys.stderr if args.json else sys.stdout)  # --json: stdout stays the one JSON line
    return 0


# ---- export -------------------------------------------------------------------------------------


def _cmd_export(args: argparse.Namespace) -> int:
    """`snakefly export`."""
    from policy.train import export_run

    path = export_run(args.run, args.out, args.checkpoint, command=list(sys.argv))
    print(f"exported {args.run} ({args.checkpoint} checkpoint) to {path}")
    return 0
