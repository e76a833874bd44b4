"""Registers the env with Gymnasium as `snakefly/Nav-v0`, lazily: importing this module loads no simulator.

Gymnasium 1.x no longer loads plugin entry points (the `gymnasium.envs` entry-point group of gym 0.2x is
gone), so an id is known only after this module ran. Either of these works:

    gymnasium.make("policy.registration:snakefly/Nav-v0", mission="ts1")   # make imports the module first
    import policy.registration; gymnasium.make("snakefly/Nav-v0", mission="ts1")

Keyword arguments are `policy.env.EnvConfig` fields (or `config=EnvConfig(...)`). The env enforces its own
time limit (the mission's trials.time_limit_s), so no TimeLimit wrapper is registered.
"""

from __future__ import annotations

import gymnasium

ENV_ID = "snakefly/Nav-v0"
ENTRY_POINT = "policy.env:NavEnv"


def register_envs() -> None:
    """Register `snakefly/Nav-v0` once (calling again is a no-op)."""
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point=ENTRY_POINT)


register_envs()
