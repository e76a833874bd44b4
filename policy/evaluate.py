"""Seeded evaluation trials of a policy in the env, measured with the world layer's metrics (sim.world.metrics).

    env = evaluation_env(bundle, "ts1")                  # the env a bundle was trained for
    results = evaluate(bundle, "ts1", trials=100, seed=0, env=env)
    report = summarize_trials(results)                    # success rate (Wilson 95 %), CAC, smoothness ...

A policy is anything with `act(observation) -> action in [-1, 1]^2`: an exported `ActorBundle` (run with
onnxruntime, the artefact the bridge flies) or a `DDPGAgent` during training. Actions are deterministic
(no exploration noise). Trial i resets the env with seed `seed + i`, so the same (policy, mission,
trials, seed) gives the same trials; the start jitter and the sensor noise of each trial follow from it.

Each trial's TRUE trajectory (the route-following segment: route start to arrival, collision or the
end of the episode, sampled at the policy rate) goes to `sim.world.metrics.compute_metrics`. Success is the
metrics' definition (goal ball reached without collision within the mission's time limit); the env's
own reason for ending the episode is kept beside it as `outcome`. A collision is dated at the end of
the policy step in which it happened (within 1 / policy_rate_hz s). The velocity setpoints the env
commanded, one per step (`info["setpoint_velocity_mps"]`, stamped at the step's start), give the setpoint
metrics (mean and p95 change per step, lateral power above 1 Hz) of the same segment.

Needs the env (JSBSim, numba) and numpy; not torch.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from policy.bundle import ActorBundle
from policy.config import RewardConfig
from policy.contract import camera_config
from policy.env import EnvConfig, NavEnv
from sim.world.metrics import FlightMetrics, MetricsSummary, Trajectory, compute_metrics, summarize
from sim.world.mission import Mission, load_mission
from sim.world.scenegen import GENERATED_MISSION_NAME
from sim.world.setpoint_metrics import SETPOINT_METRICS, SetpointSequence
from sim.world.trials import stalled, trial_seed


class Policy(Protocol):
    """What `evaluate` flies: one deterministic action per observation."""

    def act(self, observation: Mapping[str, np.ndarray]) -> np.ndarray: ...


@dataclass(frozen=True)
class TrialResult:
    """One evaluation episode: its seed, what ended it, its return and the metrics of its true trajectory."""

    mission: str
    seed: int
    outcome: str
    """Why the episode ended: the env's arrived, collided, geofence_hold, stalled (the env's training-time stall
    termination, `EnvConfig.stall_window_s`), time_limit or left_container, or "stalled" (ended by run_trial's
    stall window)."""
    episode_return: float
    steps: int
    metrics: FlightMetrics
    trajectory: Trajectory
    setpoints: SetpointSequence | None = None
    """The velocity setpoints the env commanded, one per step, stamped at the step's start (mission frame)."""

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready: the scalars and the metrics (NaN as None), without the trajectory and setpoints."""
        return {"mission": self.mission, "seed": self.seed, "outcome": self.outcome,
                "episode_return": self.episode_return, "steps": self.steps, **self.metrics.as_dict()}


def env_config_for_bundle(bundle: ActorBundle, mission: str | Mission) -> EnvConfig:
    """The env a bundle's contract describes (camera, stack, depth mode and truncation, target and its bound,
    action config and pipeline, rate).

    Reward constants other than the ablation switches are the defaults: they change the reported
    return, never the flight or its metrics.
    """
    contract = bundle.deployment
    rewards = RewardConfig(depth_mode=contract.depth_mode, target_encoding=contract.target_encoding,
                           shallow_truncate_m=contract.shallow_truncate_m)
    return EnvConfig(mission=mission, policy_rate_hz=contract.policy_rate_hz, action=contract.action,
                     stack_size=contract.stack_size, stack_stride=contract.stack_stride,
                     camera=camera_config(contract.camera), rewards=rewards,
                     velocity_bound_mps=contract.velocity_bound_mps, distance_bound_m=contract.distance_bound_m)


def evaluation_env(bundle: ActorBundle, mission: str | Mission) -> NavEnv:
    """An env for a bundle on a mission; raises BundleError if the env's camera does not fit the bundle."""
    env = NavEnv(env_config_for_bundle(bundle, mission))
    bundle.check_camera(env.config.camera)
    return env


def _outcome(info: Mapping[str, Any]) -> str:
    if info["collided"]:
        return "collided"
    if info["success"]:
        return "arrived"
    for reason in ("geofence_hold", "stalled", "time_limit", "left_container"):
        if info[reason]:
            return reason
    return "truncated"


def run_trial(policy: Policy, env: NavEnv, seed: int, mission_label: str,
              stall_window_s: float | None = None) -> TrialResult:
    """Fly one seeded episode without noise and measure its true trajectory.

    stall_window_s: end the trial early, as outcome "stalled", once the vehicle has moved less than
    `sim.world.trials.STALL_DISTANCE_M` in this many seconds (`sim.world.trials.stalled`; None: fly to the env's
    own end). Training's periodic evaluations use it: an actor hovering in front of a wall would otherwise fly
    to the mission's 90-150 s time limit, a failure either way. Stalled and timed-out trials score the same (no
    success; the CAC of a trial without collision is 100 %), unless an actor would have moved on after the window.
    An env whose own stall termination is on (`EnvConfig.stall_window_s`) ends a trial as "stalled" too.
    """
    obs, info = env.reset(seed=seed)
    times = [info["time_s"]]
    positions = [np.array(info["true_position_m"], dtype=np.float64)]
    setpoint_t: list[float] = []  # when each step's setpoint was commanded: the step's start
    setpoint_v: list[np.ndarray] = []
    episode_return = 0.0
    steps = 0
    window_start = 0  # index of the oldest sample inside the stall window
    window_stalled = False
    while True:
        action = np.asarray(policy.act(obs), dtype=np.float32)
        setpoint_t.append(times[-1])
        obs, reward, terminated, truncated, info = env.step(np.clip(action, -1.0, 1.0))
        setpoint_v.append(np.array(info["setpoint_velocity_mps"], dtype=np.float64))
        episode_return += reward
        steps += 1
        times.append(info["time_s"])
        positions.append(np.array(info["true_position_m"], dtype=np.float64))
        if terminated or truncated:
            break
        if stall_window_s is not None and times[-1] - times[0] >= stall_window_s:
            while times[-1] - times[window_start + 1] >= stall_window_s:
                window_start += 1
            if stalled(positions[window_start:]):
                window_stalled = True
                break
    collision_time_s = times[-1] if info["collided"] else None
    trajectory = Trajectory(np.asarray(times), np.asarray(positions), collision_time_s)
    setpoints = SetpointSequence(np.asarray(setpoint_t), np.asarray(setpoint_v).reshape(-1, 3))
    metrics = compute_metrics(trajectory, env.mission, distance_fn=env.scene.distance, setpoints=setpoints)
    return TrialResult(mission=mission_label, seed=seed, outcome="stalled" if window_stalled else _outcome(info),
                       episode_return=float(episode_return), steps=steps, metrics=metrics, trajectory=trajectory,
                       setpoints=setpoints)


def evaluate(policy: Policy, mission: str | Mission, trials: int, seed: int = 0, env: NavEnv | None = None,
             env_config: EnvConfig | None = None, stall_window_s: float | None = None) -> list[TrialResult]:
    """`trials` seeded episodes (seeds seed, seed + 1, ...) of `policy` on `mission`, one result per trial.

    The env is, in this order: `env` as given (reused, e.g. across periodic evaluations; its mission is
    flown), one built from `env_config` with this mission, or, for an `ActorBundle`, the one its manifest
    describes (`evaluation_env`). A `DDPGAgent` needs `env` or `env_config`. stall_window_s: see `run_trial`.
    """
    if isinstance(trials, bool) or not isinstance(trials, int) or trials < 1:
        raise ValueError(f"evaluate: trials = {trials!r} must be a whole number >= 1")
    if env is None:
        if env_config is not None:
            env = NavEnv(env_config, mission=mission)
        elif isinstance(policy, ActorBundle):
            env = evaluation_env(policy, mission)
        else:
            raise ValueError("evaluate: give env or env_config for a policy that is not an ActorBundle")
    label = mission if isinstance(mission, str) else mission.name
    return [run_trial(policy, env, trial_seed(seed, i), label, stall_window_s) for i in range(trials)]


def _clean(value: float) -> float | None:
    return None if isinstance(value, float) and math.isnan(value) else value


def summarize_trials(results: Sequence[TrialResult]) -> dict[str, Any]:
    """The aggregate report of some trials (one mission, or several pooled), JSON-ready (NaN as None).

    Keys: trials, success_rate with success_ci95_low/high (Wilson), collision_rate, avg_acceleration_mps2,
    avg_curvature_per_m, path_length_m (means over the successful trials, None if none succeeded, as the
    paper's NA), cac_percent and min_clearance_m (means over all trials), the setpoint metrics
    mean_setpoint_change_mps, p95_setpoint_change_mps and lateral_power_above_1hz (means over all trials,
    snakefly's additions), mean_return, and `outcomes` (count per env outcome). The `_n` keys say how many
    trials each mean used.
    """
    if not results:
        raise ValueError("summarize_trials needs at least one trial")
    summary: MetricsSummary = summarize([r.metrics for r in results])
    means = summary.means
    outcomes: dict[str, int] = {}
    for r in results:
        outcomes[r.outcome] = outcomes.get(r.outcome, 0) + 1
    report: dict[str, Any] = {
        "trials": summary.n_trials,
        "success_rate": summary.success.rate,
        "success_ci95_low": summary.success.ci_low,
        "success_ci95_high": summary.success.ci_high,
        "collision_rate": summary.collision.rate,
    }
    for name in ("avg_acceleration_mps2", "avg_curvature_per_m", "cac_percent", "path_length_m", "min_clearance_m",
                 *SETPOINT_METRICS):
        report[name] = _clean(means[name].mean)
        report[f"{name}_n"] = means[name].n
    report["mean_return"] = float(np.mean([r.episode_return for r in results]))
    report["outcomes"] = dict(sorted(outcomes.items()))
    return report


GENERATED_TRIALS_DEFAULT = 100
"""Trials on `generated` scenes when --trials is not given (a generated scene has no trials section of its own)."""


def load_missions(names: Sequence[str]) -> dict[str, Mission | str]:
    """Missions by bundled name or path, keyed as given; raises MissionError (a UserInputError) on a bad one.

    The name "generated" stays a name: the env then draws a new scene (sim.world.scenegen) from each trial's seed,
    so trial i of seed S flies the same unseen scene every time, none of them a training episode's.
    """
    return {name: name if name == GENERATED_MISSION_NAME else load_mission(name) for name in names}
