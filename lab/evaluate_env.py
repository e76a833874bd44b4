"""`snakefly evaluate --pipeline env --cluster ADDRESS`: the env's seeded trials as tasks on a Ray cluster.

Without a cluster, `snakefly evaluate` flies its env trials in its own process (policy/cli.py). With
`--cluster ADDRESS` (or RAY_ADDRESS) the top level (snakefly/cli.py, through lab/cli.py) hands policy/cli.py
`cluster_env_trials`, and each mission's trials run as `lab.cluster` tasks instead: the same
`policy.evaluate.run_trial` on the same env, seed for seed, so the results (`TrialResult`, with its trajectory) and
therefore every printed figure equal the local run's.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from lab.cluster import Job, cluster_address, executor_for
from sim.world.trials import trial_seed


@dataclass(frozen=True)
class EnvEvalSpec:
    """One env trial of `snakefly evaluate` (picklable)."""

    bundle_path: str
    mission: Any
    """The mission as policy.evaluate takes it: a `Mission`, or "generated"."""
    label: str
    seed: int


class EnvEvalRunner:
    """A worker's runner: the bundle and an env per mission, kept between trials."""

    def __init__(self) -> None:
        self._bundles: dict[str, Any] = {}
        self._envs: dict[tuple[str, str], Any] = {}

    def __call__(self, spec: EnvEvalSpec) -> Any:
        from policy.bundle import ActorBundle
        from policy.evaluate import evaluation_env, run_trial

        if spec.bundle_path not in self._bundles:
            self._bundles = {spec.bundle_path: ActorBundle.load(spec.bundle_path)}
            self._envs = {}
        bundle = self._bundles[spec.bundle_path]
        key = (spec.label, repr(spec.mission))
        if key not in self._envs:
            self._envs[key] = evaluation_env(bundle, spec.mission)
        return run_trial(bundle, self._envs[key], spec.seed, spec.label)


@dataclass(frozen=True)
class EnvEvalJob(Job):
    """An env trial of `snakefly evaluate` as a task: it reads the bundle; its result is the `TrialResult`."""

    def runner(self) -> EnvEvalRunner:
        return EnvEvalRunner()

    def failed(self, spec: EnvEvalSpec, outcome: str, reason: str, wall_s: float) -> Any:
        """A trial without a result: outcome failed, not a success, no metrics (NaN); its trajectory is a
        placeholder (two samples at the origin: a Trajectory needs two)."""
        import numpy as np

        from lab.evaluate_full import row_metrics
        from policy.evaluate import TrialResult
        from sim.world.metrics import Trajectory

        return TrialResult(mission=spec.label, seed=spec.seed, outcome=outcome, episode_return=float("nan"), steps=0,
                           metrics=row_metrics({"success": False, "collided": False}),
                           trajectory=Trajectory(np.array([0.0, 1.0]), np.zeros((2, 3)), None))

    def inputs(self, spec: EnvEvalSpec) -> tuple[str]:
        return (spec.bundle_path,)

    def relocate(self, spec: EnvEvalSpec, files: Mapping[str, str], out_dir: str | None) -> EnvEvalSpec:
        return replace(spec, bundle_path=files[spec.bundle_path])

    def label(self, spec: EnvEvalSpec) -> str:
        return f"{spec.label} (seed {spec.seed})"


def cluster_env_trials(args: argparse.Namespace) -> Callable[..., list[Any]] | None:
    """With --cluster ADDRESS or RAY_ADDRESS: `run(bundle_path, mission, trials, seed)`, the trials of one mission
    as cluster tasks (a list of `policy.evaluate.TrialResult`, in trial order, labelled as `policy.evaluate.evaluate`
    labels them); else None."""
    if cluster_address(getattr(args, "cluster", None)) is None:
        return None
    executor = executor_for(getattr(args, "cluster", None), getattr(args, "workers", None))

    def run(bundle_path: Path, mission: Any, trials: int, seed: int) -> list[Any]:
        label = mission if isinstance(mission, str) else mission.name
        specs = [EnvEvalSpec(str(Path(bundle_path).resolve()), mission, label, trial_seed(seed, i))
                 for i in range(trials)]
        return executor.map(EnvEvalJob(), specs)

    return run
