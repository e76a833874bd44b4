"""The installed snakefly's version, from the package metadata (pyproject.toml's `version`): one source.

In the lowest layer so that every layer can record it (bundle manifests, training runs, reports) without
importing the command line above them.
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

UNKNOWN_VERSION = "0+unknown"
"""What a checkout run without installing it (no package metadata) reports."""


def snakefly_version() -> str:
    """The version of the installed snakefly distribution, or UNKNOWN_VERSION when it is not installed."""
    try:
        return version("snakefly")
    except PackageNotFoundError:
        return UNKNOWN_VERSION
