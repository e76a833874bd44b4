"""`snakefly`: one command line for the whole project.

Each layer registers its own sub-commands (`sim.world.cli`, `sim.mavlink.cli`, `sim.sitl.cli`, `policy.cli`,
`bridge.cli`, `harness.cli` and the workstation's `lab.cli`), so the companion-computer path never imports
the training stack. A user's mistake (`UserInputError`) is printed without a traceback and exits with
code 2, and so is a command run without the optional extra it needs (`pip install .` leaves out `[sim]` and
`[train]`): one line names the command, the missing package, the extra and the install command. Any other
missing module is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys
from collections.abc import Sequence

from sim.errors import EXIT_USER_ERROR, run_command_line

# The optional extras of pyproject.toml, by the top-level packages they bring (mavsdk, pytest and the rest of
# `[test]` are needed by the tests only).
EXTRA_OF_PACKAGE = {"jsbsim": "sim", "gymnasium": "sim", "torch": "train", "onnx": "train", "tensorboard": "train",
                    "rerun": "view", "ray": "cluster"}
_EXTRA_TITLES = {"sim": "the simulator extra", "train": "the training extra", "view": "the viewer extra",
                 "cluster": "the cluster extra (--cluster, RAY_ADDRESS)"}
# Commands whose parser imports the extra's code while it parses: `train` takes its options from config
# classes that live beside torch. They are imported before parsing, where `main` sees what is missing.
_IMPORTED_BEFORE_PARSING = {"train": "policy.train", "sweep": "policy.train"}


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser with every layer's sub-commands."""
    from bridge import cli as bridge_cli
    from harness import cli as harness_cli
    from lab import cli as lab_cli
    from lab import sweep as sweep_cli
    from lab.reproduce import cli as reproduce_cli
    from policy import cli as policy_cli
    from sim.mavlink import cli as mavlink_cli
    from sim.sitl import cli as sitl_cli
    from sim.world import cli as scene_cli

    parser = argparse.ArgumentParser(
        prog="snakefly",
        description="Smooth learned collision avoidance for multirotors: scenes, SITL, training, bridge.",
    )
    parser.add_argument("--version", action="version", version=f"snakefly {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    scene_cli.register(sub)
    mavlink_cli.register(sub)
    harness_cli.register(sub)
    sitl_cli.register(sub)
    policy_cli.register(sub)
    # The lab's `fly` and `replay` around the companion computer's `bridge`: the order `snakefly --help` lists.
    lab_cli.register_fly(sub)
    bridge_cli.register(sub)
    lab_cli.register_bridge_viewing(sub.choices["bridge"])  # --record / --view: the lab's, around the bridge
    lab_cli.register_replay(sub)
    lab_cli.register_view(sub)
    # `evaluate` spans two layers: --pipeline env runs in the policy's env, --pipeline full through SITL,
    # MAVLink and the bridge (the lab). Only this top level knows both.
    evaluate = sub.choices["evaluate"]
    lab_cli.register_evaluate_full_options(evaluate)
    env_evaluate = evaluate.get_default("func")
    evaluate.set_defaults(func=lambda args: lab_cli.evaluate_full_command(args)
                          if args.pipeline == "full" else env_evaluate(args))
    # `reproduce` trains (policy) and evaluates through the bridge: the lab's, registered last; `sweep` trains runs
    # in parallel (here or on a Ray cluster).
    reproduce_cli.register(sub)
    sweep_cli.register(sub)
    return parser


def _version() -> str:
    from snakefly import __version__

    return __version__


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the process exit code."""
    argv = sys.argv[1:] if argv is None else list(argv)
    command = next((a for a in argv if not a.startswith("-")), None)  # the top level's options take no value

    def parse_and_run() -> int | None:
        if command in _IMPORTED_BEFORE_PARSING:
            importlib.import_module(_IMPORTED_BEFORE_PARSING[command])
        args = build_parser().parse_args(argv)
        for package in _needed_by_child_processes(args):
            if not _installed(package):
                raise ModuleNotFoundError(f"No module named {package!r}", name=package)
        return args.func(args)

    try:
        return run_command_line(parse_and_run)
    except ModuleNotFoundError as exc:
        package = (exc.name or "").partition(".")[0]
        extra = EXTRA_OF_PACKAGE.get(package)
        if extra is None or _installed(package):  # not an extra, or an extra that is there but broken: a bug
            raise
        print(missing_extra_message(command or "", package, extra), file=sys.stderr, flush=True)
        return EXIT_USER_ERROR


def missing_extra_message(command: str, package: str, extra: str) -> str:
    """The one line for a command run without the extra that brings `package`."""
    return (f"snakefly: error: `snakefly {command}` needs {_EXTRA_TITLES[extra]} ({package} is not installed): "
            f"pip install 'snakefly[{extra}]' (from a clone: pip install '.[{extra}]')")


def _needed_by_child_processes(args: argparse.Namespace) -> tuple[str, ...]:
    """Packages of an extra that a command needs only in the processes it starts, where `main` cannot see them
    missing: every SITL (`python -m sim.sitl`) imports JSBSim, and `fly` and the full pipeline of `evaluate` and
    `reproduce` start SITLs (without JSBSim each would fail, and the trials with it)."""
    command = getattr(args, "command", None)
    full_pipeline = command in ("evaluate", "reproduce") and getattr(args, "pipeline", None) == "full"
    starts_sitl = command == "fly" or full_pipeline
    return ("jsbsim",) if starts_sitl else ()


def _installed(package: str) -> bool:
    """Whether a top-level package can be imported here (found on the path, not imported)."""
    try:
        return importlib.util.find_spec(package) is not None
    except ImportError:  # an import hook that refuses it
        return False


if __name__ == "__main__":
    sys.exit(main())
