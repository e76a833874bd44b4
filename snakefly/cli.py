"""`snakefly`: one command line for the whole project.

Each layer registers its own sub-commands (`sim.cli`, later `policy.cli` and `bridge.cli`), so the
companion-computer path never imports the training stack. A user's mistake (`UserInputError`) is
printed without a traceback and exits with code 2.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from sim.errors import UserInputError


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser with every layer's sub-commands."""
    from bridge import cli as bridge_cli
    from policy import cli as policy_cli
    from sim import cli as sim_cli
    from sim import sitl
    from snakefly import reproduce

    parser = argparse.ArgumentParser(
        prog="snakefly",
        description="Smooth learned collision avoidance for multirotors: scenes, SITL, training, bridge.",
    )
    parser.add_argument("--version", action="version", version=f"snakefly {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    sim_cli.register(sub)
    sitl.register(sub)
    policy_cli.register(sub)
    bridge_cli.register(sub)
    # `evaluate` spans two layers: --pipeline env runs in the policy's env, --pipeline full through SITL,
    # MAVLink and the bridge. Only this top level knows both.
    evaluate = sub.choices["evaluate"]
    bridge_cli.register_evaluate_full_options(evaluate)
    env_evaluate = evaluate.get_default("func")
    evaluate.set_defaults(func=lambda args: bridge_cli.evaluate_full_command(args)
                          if args.pipeline == "full" else env_evaluate(args))
    # `reproduce` trains (policy) and evaluates through the bridge: it lives at this top level too.
    reproduce.register(sub)
    return parser


def _version() -> str:
    from snakefly import __version__

    return __version__


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except UserInputError as exc:
        print(f"snakefly: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("snakefly: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
