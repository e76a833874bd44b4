"""The project's error for a user's mistake, and the one way every command line turns it into exit code 2."""

from __future__ import annotations

import sys
from collections.abc import Callable

EXIT_USER_ERROR = 2
"""A user's mistake (bad file, option, bundle), found before anything was armed or written."""
EXIT_INTERRUPTED = 130
"""Ctrl-C (128 + SIGINT), as shells report it."""


class UserInputError(Exception):
    """Bad input from a user (file, option, bundle); the message names what, the value, and the fix."""


def run_command_line(command: Callable[[], int | None], prog: str = "snakefly") -> int:
    """Run a command; its exit code, or, for a user's mistake, one line `PROG: error: ...` on stderr and
    EXIT_USER_ERROR; for Ctrl-C, `PROG: interrupted` and EXIT_INTERRUPTED. Anything else is a bug and keeps its
    traceback."""
    try:
        return int(command() or 0)
    except UserInputError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_USER_ERROR
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
