"""The `snakefly` command line; each layer (sim, policy, bridge) adds its own sub-commands."""

from sim.version import snakefly_version

__version__ = snakefly_version()
