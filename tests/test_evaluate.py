"""Seeded evaluation trials (policy.evaluate) and shipped-actor names (policy.shipped).

All real: the env's JSBSim vehicle and controller, the renderer, the metrics, and an exported bundle
run through onnxruntime. The scripted policies are plain functions of the observation, so their
outcomes are known in advance: straight ahead in an empty container arrives, straight ahead on the
training scene hits the first prism.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from policy.bundle import ActorBundle
from policy.config import RewardConfig
from policy.env import EnvConfig, NavEnv
from policy.evaluate import env_config_for_bundle, evaluate, evaluation_env, load_missions, summarize_trials
from policy.export import make_untrained_bundle
from policy.shipped import resolve_actor, shipped_names
from sim.errors import UserInputError
from sim.world.mission import parse_mission

EMPTY_MISSION = """\
name: empty
description: The training container without obstacles.
container: {length_m: 20.0, width_m: 15.0, height_m: 15.0}
route: {start: [2.0, 0.0, 5.0], goal: [18.0, 0.0, 5.0], goal_radius_m: 1.0}
obstacles: []
trials: {count: 5, start_jitter_m: [0.0, 0.3, 0.2], time_limit_s: 30.0}
"""


class Straight:
    """Full speed along the route, whatever it sees."""

    def act(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        return np.array([1.0, 0.0], dtype=np.float32)


class Sideways:
    """Full speed across the route, into the side wall's geofence."""

    def act(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        return np.array([0.0, 1.0], dtype=np.float32)


def test_a_geofence_hold_is_its_own_outcome_not_an_arrival() -> None:
    mission = parse_mission(EMPTY_MISSION, "empty.yaml")
    results = evaluate(Sideways(), mission, trials=2, seed=3, env_config=EnvConfig())
    assert [r.outcome for r in results] == ["geofence_hold", "geofence_hold"]
    assert not any(r.metrics.success or r.metrics.collided for r in results)
    assert summarize_trials(results)["outcomes"] == {"geofence_hold": 2}


def test_straight_flight_in_an_empty_container_succeeds_with_a_smooth_path() -> None:
    mission = parse_mission(EMPTY_MISSION, "empty.yaml")
    results = evaluate(Straight(), mission, trials=2, seed=3, env_config=EnvConfig())
    assert [r.seed for r in results] == [3, 4]
    for r in results:
        assert r.outcome == "arrived"
        assert r.metrics.success and not r.metrics.collided
        assert r.metrics.cac_percent == 100.0
        start = r.trajectory.position_m[0]
        assert abs(start[0] - 2.0) < 0.05 and abs(start[1]) <= 0.3 + 0.05
        # The goal ball (radius 1 m) is 15-16 m ahead along a straight line: the path is that long, nearly straight.
        assert 14.5 < r.metrics.path_length_m < 17.5
        assert r.metrics.avg_curvature_per_m < 0.2
        assert 1.5 < r.metrics.min_clearance_m <= 2.0  # the nearest surface: the end wall, 2 m behind the start
    report = summarize_trials(results)
    assert report["trials"] == 2 and report["success_rate"] == 1.0
    assert report["success_ci95_low"] < 1.0 <= report["success_ci95_high"]
    assert report["avg_acceleration_mps2_n"] == 2 and report["avg_acceleration_mps2"] > 0.0
    assert report["outcomes"] == {"arrived": 2}
    # A constant action: the horizontal setpoint never changes, so the setpoint metrics are all zero.
    for r in results:
        assert r.setpoints is not None and r.setpoints.steps == r.steps
        np.testing.assert_allclose(r.setpoints.t_s, r.trajectory.t_s[:-1])  # each stamped at its step's start
        np.testing.assert_allclose(r.setpoints.velocity_mps, [[2.0, 0.0]] * r.steps, atol=1e-9)
        assert r.as_dict()["mean_setpoint_change_mps"] == pytest.approx(0.0, abs=1e-9)
    for key in ("mean_setpoint_change_mps", "p95_setpoint_change_mps", "lateral_power_above_1hz"):
        assert report[key] == pytest.approx(0.0, abs=1e-9) and report[f"{key}_n"] == 2  # every trial counts


def test_straight_flight_on_the_training_scene_collides_and_cac_counts_the_progress() -> None:
    results = evaluate(Straight(), "train", trials=1, seed=0, env_config=EnvConfig())
    r = results[0]
    assert r.outcome == "collided" and r.metrics.collided and not r.metrics.success
    # The first prism's face is near x = 3.9 m on a 16 m route that starts at x = 2 m.
    assert 5.0 < r.metrics.cac_percent < 20.0
    assert r.trajectory.collision_time_s == pytest.approx(r.trajectory.t_s[-1])
    report = summarize_trials(results)
    assert report["success_rate"] == 0.0 and report["collision_rate"] == 1.0
    assert report["avg_acceleration_mps2"] is None and report["avg_curvature_per_m"] is None  # NA: no success


class Hover:
    """Zero velocity setpoint: the actor that stalls in front of nothing."""

    def act(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        return np.zeros(2, dtype=np.float32)


def test_a_stall_window_ends_a_hovering_trial_early_and_never_a_moving_one() -> None:
    mission = parse_mission(EMPTY_MISSION, "empty.yaml")
    (hover,) = evaluate(Hover(), mission, trials=1, seed=0, env_config=EnvConfig(), stall_window_s=3.0)
    assert hover.outcome == "stalled" and not hover.metrics.success and not hover.metrics.collided
    assert hover.metrics.cac_percent == 100.0  # no collision: scored as a time-out would be
    # Ended once the window (3 s, 30 steps at 10 Hz) held under 0.5 m of motion: after the take-off transient.
    assert 30 <= hover.steps < 100, hover.steps
    # Without a window the same trial flies to the mission's 30 s time limit.
    (full,) = evaluate(Hover(), mission, trials=1, seed=0, env_config=EnvConfig())
    assert full.outcome == "time_limit" and full.steps == 300
    # A vehicle that keeps moving is never ended by the window.
    (straight,) = evaluate(Straight(), mission, trials=1, seed=0, env_config=EnvConfig(), stall_window_s=3.0)
    assert straight.outcome == "arrived"


def test_the_envs_stall_termination_is_the_outcome_stalled_and_no_success() -> None:
    mission = parse_mission(EMPTY_MISSION, "empty.yaml")
    (hover,) = evaluate(Hover(), mission, trials=1, seed=0, env_config=EnvConfig(stall_window_s=3.0))
    assert hover.outcome == "stalled" and not hover.metrics.success and not hover.metrics.collided
    assert 30 <= hover.steps < 100, hover.steps
    assert hover.episode_return < RewardConfig().r_stall / 2  # the penalty is in the return
    assert summarize_trials([hover])["outcomes"] == {"stalled": 1}
    assert summarize_trials([hover])["success_rate"] == 0.0


@pytest.fixture(scope="module")
def bundle(tmp_path_factory: pytest.TempPathFactory) -> ActorBundle:
    path = make_untrained_bundle(tmp_path_factory.mktemp("bundle") / "untrained.snakefly", seed=4)
    return ActorBundle.load(path)


def test_bundle_trials_are_repeatable_under_a_seed_and_differ_across_seeds(bundle: ActorBundle) -> None:
    env = evaluation_env(bundle, "train")
    first = evaluate(bundle, "train", trials=2, seed=11, env=env)
    again = evaluate(bundle, "train", trials=2, seed=11, env=env)
    other = evaluate(bundle, "train", trials=1, seed=12, env=env)
    # Equal to 1e-6 m, not bit for bit: the env's reset is repeatable only to about 1e-11 m after a different
    # previous episode (found here, reported to the env's owner).
    for a, b in zip(first, again, strict=True):
        assert a.outcome == b.outcome and a.steps == b.steps
        assert np.allclose(a.trajectory.position_m, b.trajectory.position_m, rtol=0.0, atol=1e-6)
        assert a.metrics.success == b.metrics.success
    assert np.allclose(first[1].trajectory.position_m, other[0].trajectory.position_m, rtol=0.0, atol=1e-6)
    assert not np.allclose(first[0].trajectory.position_m[:5], first[1].trajectory.position_m[:5], atol=1e-3)


def test_generated_trials_fly_one_unseen_scene_per_seed(bundle: ActorBundle) -> None:
    missions = load_missions(["generated", "ts1"])
    assert missions["generated"] == "generated" and missions["ts1"].name == "ts1"
    # 5 s trials: the untrained actor would hover to each scene's 90-160 s time limit.
    env = NavEnv(replace(env_config_for_bundle(bundle, "generated"), time_limit_s=5.0))
    first = evaluate(bundle, "generated", trials=2, seed=5, env=env)
    scene_of_seed_6 = env.mission.model_dump()
    again = evaluate(bundle, "generated", trials=1, seed=6, env=env)
    assert env.mission.model_dump() == scene_of_seed_6  # the same seed draws the same scene
    assert np.allclose(first[1].trajectory.position_m, again[0].trajectory.position_m, rtol=0.0, atol=1e-6)
    evaluate(bundle, "generated", trials=1, seed=5, env=env)
    assert env.mission.model_dump() != scene_of_seed_6  # another seed, another scene


def test_env_config_for_bundle_follows_its_manifest(bundle: ActorBundle) -> None:
    cfg = env_config_for_bundle(bundle, "ts1")
    assert (cfg.camera.width_px, cfg.camera.height_px) == (bundle.camera.width_px, bundle.camera.height_px)
    assert cfg.stack_size == bundle.depth_shape[0]
    assert cfg.rewards.depth_mode == bundle.depth_mode
    assert cfg.rewards.target_encoding == bundle.target_encoding
    assert cfg.action.speed_limit_mps == bundle.speed_limit_mps
    assert cfg.policy_rate_hz == bundle.policy_rate_hz


def test_evaluate_refuses_nonsense_trials_and_a_torch_policy_without_an_env() -> None:
    with pytest.raises(ValueError, match="trials"):
        evaluate(Straight(), "train", trials=0, env_config=EnvConfig())
    with pytest.raises(ValueError, match="env or env_config"):
        evaluate(Straight(), "train", trials=1)


def test_resolve_actor_paths_names_and_errors(tmp_path: Path) -> None:
    path = tmp_path / "a.snakefly"
    path.write_bytes(b"x")
    assert resolve_actor(str(path)) == path
    with pytest.raises(UserInputError, match="no such bundle file"):
        resolve_actor(str(tmp_path / "missing.snakefly"))
    with pytest.raises(UserInputError, match="no_such_actor") as err:
        resolve_actor("no_such_actor")
    names = shipped_names()
    if names:
        assert all(n in str(err.value) for n in names)
        assert resolve_actor(names[0]).is_file()
    else:
        assert "no actors are shipped yet" in str(err.value)
