"""Mirror augmentation: the reflection policy/augment.py applies to a batch is the one the world makes.

The env test flies a scene and its mirror image (every y negated, yaws negated) side by side with
mirrored actions on the real JSBSim vehicle, controller and renderer, and checks that each observation and
reward of one is the mirror_rows image of the other's. That is the claim the augmentation rests on.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from policy.action import ActionConfig
from policy.augment import mirror_rows
from policy.env import EnvConfig, NavEnv
from policy.replay import Batch

MISSION_TEMPLATE = """\
name: {name}
description: An asymmetric scene for the mirror test.
container: {{length_m: 20.0, width_m: 15.0, height_m: 15.0}}
route: {{start: [2.0, 0.0, 5.0], goal: [18.0, 0.0, 5.0], goal_radius_m: 1.0}}
obstacles:
  - {{shape: box, center: [6.0, {box_y}, 5.0], size_m: [1.5, 1.5, 1.5], yaw_deg: {box_yaw}}}
  - {{shape: cylinder, center: [8.0, {cylinder_y}], radius_m: 0.8, height_m: 15.0}}
trials: {{count: 10, start_jitter_m: [0.0, 1.0, 0.3], time_limit_s: 30.0}}
"""


def _batch(rng: np.random.Generator, n: int, target_dim: int) -> Batch:
    def floats(*shape: int) -> np.ndarray:
        return rng.standard_normal(shape).astype(np.float32)

    def depth() -> np.ndarray:
        return rng.integers(0, 256, size=(n, 4, 3, 5), dtype=np.uint8)

    return Batch(depth=depth(), velocity=floats(n, 2), target=floats(n, target_dim), action=floats(n, 2),
                 reward=floats(n), next_depth=depth(), next_velocity=floats(n, 2),
                 next_target=floats(n, target_dim), terminated=(rng.random(n) < 0.5).astype(np.float32))


def test_mirror_rows_reflects_only_the_chosen_rows() -> None:
    batch = _batch(np.random.default_rng(0), 6, target_dim=2)
    rows = np.array([True, False, True, False, False, True])
    out = mirror_rows(batch, rows)
    for name in ("depth", "next_depth"):
        np.testing.assert_array_equal(getattr(out, name)[rows], getattr(batch, name)[rows][..., ::-1])
        np.testing.assert_array_equal(getattr(out, name)[~rows], getattr(batch, name)[~rows])
    for name in ("velocity", "target", "action", "next_velocity", "next_target"):
        before, after = getattr(batch, name), getattr(out, name)
        np.testing.assert_array_equal(after[:, 0], before[:, 0])
        np.testing.assert_array_equal(after[rows, 1], -before[rows, 1])
        np.testing.assert_array_equal(after[~rows, 1], before[~rows, 1])
    np.testing.assert_array_equal(out.reward, batch.reward)
    np.testing.assert_array_equal(out.terminated, batch.terminated)
    again = mirror_rows(out, rows)  # a reflection is its own inverse
    for name in Batch.__dataclass_fields__:
        np.testing.assert_array_equal(getattr(again, name), getattr(batch, name))


def test_mirror_rows_keeps_a_distance_target_and_leaves_its_input_alone() -> None:
    batch = _batch(np.random.default_rng(1), 4, target_dim=1)
    velocity_before = batch.velocity.copy()
    out = mirror_rows(batch, np.ones(4, dtype=bool))
    np.testing.assert_array_equal(out.target, batch.target)
    np.testing.assert_array_equal(out.next_target, batch.next_target)
    np.testing.assert_array_equal(batch.velocity, velocity_before)
    np.testing.assert_array_equal(out.velocity[:, 1], -velocity_before[:, 1])


def test_mirror_rows_rejects_a_mask_of_the_wrong_shape() -> None:
    batch = _batch(np.random.default_rng(2), 4, target_dim=2)
    with pytest.raises(ValueError, match=r"shape \(4,\)"):
        mirror_rows(batch, np.ones(3, dtype=bool))


@pytest.mark.parametrize("pipeline", ["direct", "rate_limited"])
def test_a_mirrored_scene_flown_with_mirrored_actions_gives_mirrored_observations(tmp_path: Path,
                                                                                  pipeline: str) -> None:
    """With a stateful action pipeline the velocity term carries the previous setpoint too, which mirrors alike."""
    scene = tmp_path / "scene.yaml"
    mirrored = tmp_path / "scene_mirrored.yaml"
    scene.write_text(MISSION_TEMPLATE.format(name="scene", box_y=0.9, box_yaw=20.0, cylinder_y=-2.0))
    mirrored.write_text(MISSION_TEMPLATE.format(name="scene_mirrored", box_y=-0.9, box_yaw=-20.0, cylinder_y=2.0))
    action_config = ActionConfig(pipeline=pipeline)
    env = NavEnv(EnvConfig(mission=str(scene), sensor_noise=False, action=action_config))
    env_mirrored = NavEnv(EnvConfig(mission=str(mirrored), sensor_noise=False, action=action_config))
    assert env.observation_space["velocity"].shape == ((4,) if pipeline != "direct" else (2,))
    obs, _ = env.reset(seed=0, options={"start_m": (2.0, 0.4, 5.0)})
    obs_m, _ = env_mirrored.reset(seed=0, options={"start_m": (2.0, -0.4, 5.0)})
    rng = np.random.default_rng(0)
    saw_obstacle = False
    for _ in range(40):
        action = np.array([rng.uniform(0.0, 0.6), rng.uniform(-1.0, 1.0)], dtype=np.float32)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        next_obs_m, reward_m, terminated_m, truncated_m, _ = env_mirrored.step(action * np.float32([1, -1]))
        one = Batch(depth=obs["depth"][None], velocity=obs["velocity"][None], target=obs["target"][None],
                    action=action[None], reward=np.float32([reward]), next_depth=next_obs["depth"][None],
                    next_velocity=next_obs["velocity"][None], next_target=next_obs["target"][None],
                    terminated=np.float32([terminated]))
        image = mirror_rows(one, np.array([True]))
        # Depth codes may differ by one where a ray grazes an edge; nothing else may differ beyond rounding.
        pairs = ((image.depth[0], obs_m["depth"]), (image.next_depth[0], next_obs_m["depth"]))
        for mirrored_depth, flown_depth in pairs:
            assert np.abs(mirrored_depth.astype(int) - flown_depth.astype(int)).max() <= 1
        np.testing.assert_allclose(image.next_velocity[0], next_obs_m["velocity"], atol=1e-4)
        np.testing.assert_allclose(image.next_target[0], next_obs_m["target"], atol=1e-5)
        np.testing.assert_allclose(image.action[0], action * np.float32([1, -1]))
        assert reward_m == pytest.approx(reward, abs=1e-4)
        assert (terminated_m, truncated_m) == (terminated, truncated)
        saw_obstacle |= bool((next_obs["depth"] != next_obs["depth"][..., ::-1]).any())
        obs, obs_m = next_obs, next_obs_m
        if terminated or truncated:
            break
    assert saw_obstacle, "the scene never showed an asymmetric depth image, so the test proved nothing"
