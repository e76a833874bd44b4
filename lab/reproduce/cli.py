"""The `snakefly reproduce` command line: its options, the `ReproduceConfig` they make, and the command.

`register(sub)` adds the sub-command to `snakefly`'s parser; `config_from_args` turns the parsed options
into a `lab.reproduce.plan.ReproduceConfig` (the typed, checked settings of the run); `run_command` runs it
(`lab.reproduce.run.reproduce`) and prints where the results are. Only the plan is imported to build the
parser: the training and flight stacks load when the command runs.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from lab.cluster import add_cluster_argument
from lab.reproduce.plan import DEFAULT_TRIALS_PER_SCENE, ReproduceConfig
from sim.errors import UserInputError

DESCRIPTION = """\
Reproduce the paper's Table I (W_smooth vs WO_smooth on TS1-TS3: acceleration, curvature, success) and
Table II (deep/shallow depth x distance/unit vector: success rate and CAC pooled over TS1-TS3) with 95 %
intervals, through the full pipeline (SITL + MAVLink + bridge) by default. Without --use-shipped every
model is trained first (`snakefly train`, runs in OUT/runs/, in parallel; on the cluster with --cluster);
shallow_vec is trained once, as wo_smooth (the same reward config). Writes OUT/results.md,
OUT/results.json and OUT/eval/<model>/trials.csv. Ctrl-C keeps what is finished; the same command again
continues. See docs/reproduce.md.

  snakefly reproduce paper --out runs/paper --use-shipped
  snakefly reproduce table2 --out runs/t2 --steps 200000 --config train.yaml --config deep_dist=deep.yaml
"""


def _config_option(value: str) -> tuple[str | None, Path]:
    """A --config value: (model, file) for MODEL=FILE with a known model, else (None, the file for every run)."""
    from policy.config import PAPER_VARIANTS

    name, sep, path = value.partition("=")
    if sep and name in PAPER_VARIANTS:
        return name, Path(path)
    return None, Path(value)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `reproduce` to the `snakefly` command line."""
    p = subparsers.add_parser("reproduce", help="reproduce the paper's Tables I and II (train or shipped actors)",
                              description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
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
                   help="worker processes for the trials and the trainings (default: the usable cores; with "
                        "--cluster, the most tasks at once, default the cluster's CPUs)")
    add_cluster_argument(p, "the trials and the trainings")
    p.add_argument("--time-limit-s", type=float, default=None, metavar="S",
                   help="simulated seconds per trial instead of the scenes' own (not the paper's setting)")
    p.add_argument("--trial-timeout-s", type=float, default=ReproduceConfig.trial_timeout_s, metavar="S",
                   help=f"full pipeline: wall seconds per trial before it counts as hung (default "
                        f"{ReproduceConfig.trial_timeout_s:g})")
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
                           seed=args.seed, pipeline=args.pipeline, jobs=args.jobs, cluster=args.cluster,
                           time_limit_s=args.time_limit_s,
                           trial_timeout_s=args.trial_timeout_s, steps=args.steps, train_seed=args.train_seed,
                           config_all=shared, config_per_model=tuple(per_model))


def run_command(args: argparse.Namespace) -> int:
    """`snakefly reproduce`: 0 when done (missing actors allowed), 130 when interrupted, 1 when a training failed
    (its worker died twice); errors exit 2."""
    from lab.reproduce.run import reproduce

    result = reproduce(config_from_args(args), raw_argv=sys.argv)
    print(f"results: {result.markdown_path}\n         {result.json_path}")
    return 130 if result.interrupted else 1 if result.results["status"] == "failed" else 0
