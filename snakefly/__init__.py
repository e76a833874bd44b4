"""The `snakefly` command line; each layer (sim, policy, bridge) adds its own sub-commands."""

__version__ = "0.1.0"
