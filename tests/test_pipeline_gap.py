"""The bridge sends the actor's setpoints as the env does, and benchmarks/pipeline_gap.py measures a real trial.

The shipped actors reverse their 2 m/s command within one policy step; the env sends every setpoint
unchanged, so the bridge's default `VelocityLimiter` must too (a 6 m/s^2 rate limit cost 20 points of
ts1 success, docs/results.md). The last test flies one full-pipeline trial (SITL process, MAVLink over
UDP, the bridge's EKF) and checks the diagnostic's figures on it.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from bridge.config import DEFAULT_SAFETY_CONFIG, SafetyConfig
from bridge.safety import VelocityLimiter
from lab.evaluate_full import FullEvalConfig, run_trial, trial_specs
from policy.action import ActionConfig, action_to_setpoint
from policy.bundle import ActorBundle
from policy.shipped import resolve_actor
from sim.world.frames import mission_to_ned
from sim.world.mission import load_mission
from sim.world.route import RouteFrame

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
import pipeline_gap  # benchmarks/ is not on the test path


def _reversing_setpoints(route: RouteFrame, config: ActionConfig, steps: int = 400) -> list[np.ndarray]:
    """Setpoints of the largest step-to-step changes an actor can command: full reversals, climb flips, noise."""
    rng = np.random.default_rng(7)
    corners = np.array([[1.0, 1.0], [-1.0, -1.0], [1.0, -1.0], [-1.0, 1.0], [1.0, 0.0], [-1.0, 0.0]])
    out = []
    for i in range(steps):
        action = corners[i % len(corners)] if i < steps // 2 else rng.uniform(-1.0, 1.0, 2)
        # Alternate 3 m above and below the route so the altitude hold flips between its climb limits too.
        z = route.start_m[2] + (3.0 if i % 2 else -3.0)
        position = mission_to_ned((route.start_m[0] + 0.01 * i, 0.0, z))
        out.append(action_to_setpoint(action, position, route, config).velocity_ned_mps)
    return out


def test_default_limiter_passes_every_actor_setpoint_unchanged() -> None:
    bundle = ActorBundle.load(resolve_actor("w_smooth"))
    route = RouteFrame.from_route(load_mission("ts1").route)
    config = ActionConfig(speed_limit_mps=bundle.speed_limit_mps)
    setpoints = _reversing_setpoints(route, config)
    for rate_hz in (bundle.policy_rate_hz, 20.0):
        limiter = VelocityLimiter(DEFAULT_SAFETY_CONFIG)
        limiter.reset(np.zeros(3))
        for v in setpoints:
            limited, clamped = limiter.limit(v, 1.0 / rate_hz)
            assert not clamped and np.array_equal(limited, v), (rate_hz, v, limited)
    # The old default (6 m/s^2) changes most of these setpoints: the test tells the two apart.
    old = VelocityLimiter(SafetyConfig(max_acceleration_mps2=6.0))
    old.reset(np.zeros(3))
    changed = sum(old.limit(v, 1.0 / bundle.policy_rate_hz)[1] for v in setpoints)
    assert changed > len(setpoints) // 2


def test_acceleration_limit_is_none_or_positive() -> None:
    assert SafetyConfig().max_acceleration_mps2 is None
    assert SafetyConfig(max_acceleration_mps2=8.0).max_acceleration_mps2 == 8.0
    for bad in (0.0, -1.0, float("inf"), True):
        with pytest.raises(ValueError, match=r"max_acceleration_mps2 .* or None"):
            SafetyConfig(max_acceleration_mps2=bad)


def test_gap_figures_of_a_full_pipeline_trial(tmp_path: Path) -> None:
    bundle_path = resolve_actor("w_smooth")
    spec = trial_specs({"ts1": "ts1"}, 1, 3, bundle_path, tmp_path, FullEvalConfig(), time_limit_s=25.0)[0]
    row = run_trial(spec)
    assert row["outcome"] not in ("failed", "hung"), row["reason"]
    gap = pipeline_gap.trial_gap(spec.log_dir, ActorBundle.load(bundle_path))
    assert gap.seed == 3 and gap.steps >= 10
    # The log is read right: the newest frame re-rendered at the logged EKF pose is the logged frame, and
    # every stack is the newest frames of the earlier steps, oldest first.
    assert gap.depth_replay_max_code == 0
    assert gap.stack_consistent
    # Nothing between the actor and the link changes its setpoints (the env sends them unchanged).
    # (A stateful pipeline is rebuilt from the float32 previous setpoint the actor observed: rounding only.)
    assert gap.clamped_fraction == 0.0 and gap.limiter_change_mean_mps < pipeline_gap.LIMITER_TOLERANCE_MPS
    # The state the actor sees is the truth to within the estimate's error (env: 0.06 m, 0.03 m/s).
    assert gap.ekf_position_error_mean_m < 0.3 and gap.ekf_velocity_error_mean_mps < 0.15
    assert gap.velocity_input_error_mean_mps < 0.15 and gap.target_input_error_mean_deg < 5.0
    assert gap.depth_vs_truth_pixels < 0.2
    # Steps every policy period of vehicle time; each setpoint acts from the next lockstep boundary.
    assert gap.step_period_mean_s == pytest.approx(0.1, abs=0.01)
    assert 0.0 <= gap.setpoint_delay_mean_s < pipeline_gap.SITL_LOCKSTEP_PERIOD_S
    assert gap.start_offset_m < 0.6 and gap.start_speed_mps < 0.5
