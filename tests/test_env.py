"""The Gymnasium env over the SITL vehicle: API conformance, seeding, episode ends, observation encodings.

Everything here is real: JSBSim, the PX4-like controller, the numba renderer. Timing is not tested here
(benchmarks/env.py prints reset and step figures).
"""

from __future__ import annotations

import math
import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from policy.config import RewardConfig
from policy.env import EnvConfig, NavEnv
from policy.observation import ObservationSpec, encode_depth
from sim.world.frames import mission_to_ned
from sim.world.render import uint8_to_depth

FORWARD = np.array([1.0, 0.0], dtype=np.float32)
HOVER = np.array([0.0, 0.0], dtype=np.float32)

# Around the four training prisms on their +y side: every prism ends below y = 1.8 m, so y = 3.2 m
# leaves 1.4 m of surface clearance (more than the 0.34 m collision radius plus the tracking error).
TRAIN_DETOUR_WAYPOINTS_M = ((3.4, 3.2), (16.6, 3.2), (18.0, 0.0))


@pytest.fixture(scope="module")
def train_env() -> NavEnv:
    return NavEnv(mission="train")


def _rollout(env: NavEnv, seed: int, actions: np.ndarray) -> list[tuple]:
    obs, info = env.reset(seed=seed)
    out = [(obs, 0.0, info)]
    for a in actions:
        obs, reward, terminated, truncated, info = env.step(a)
        out.append((obs, reward, info))
        if terminated or truncated:
            break
    return out


def _same_rollouts(a: list[tuple], b: list[tuple]) -> bool:
    if len(a) != len(b):
        return False
    for (oa, ra, ia), (ob, rb, ib) in zip(a, b, strict=True):
        if ra != rb or set(oa) != set(ob) or set(ia) != set(ib):
            return False
        if not all(np.array_equal(oa[k], ob[k]) for k in oa):
            return False
        if not all(np.array_equal(ia[k], ib[k]) for k in ia):
            return False
    return True


def test_passes_gymnasium_env_checker_without_warnings() -> None:
    # Made through the registry, so the checker also tries the rgb_array render mode from the spec.
    env = gymnasium.make("policy.registration:snakefly/Nav-v0", mission="ts1")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    assert [str(w.message) for w in caught] == []


def test_registered_id_makes_the_env_with_options() -> None:
    env = gymnasium.make("policy.registration:snakefly/Nav-v0", mission="ts1", stack_size=2)
    assert env.unwrapped.mission.name == "ts1"
    obs, _ = env.reset(seed=0)
    assert obs["depth"].shape[0] == 2
    env.close()


def test_unknown_option_is_named() -> None:
    with pytest.raises(TypeError, match="stack_sise"):
        NavEnv(stack_sise=3)
    with pytest.raises(ValueError, match="policy_rate_hz"):
        NavEnv(policy_rate_hz=7.0)


def test_same_seed_gives_bit_identical_rollouts_whatever_flew_before(train_env: NavEnv) -> None:
    actions = np.random.default_rng(1).uniform(-1.0, 1.0, (30, 2)).astype(np.float32)
    # Fly something else first on the shared instance, then the seeded episode ...
    _rollout(train_env, 99, actions[::-1])
    first = _rollout(train_env, 7, actions)
    # ... and the same seeded episode on a fresh instance.
    second = _rollout(NavEnv(mission="train"), 7, actions)
    assert len(first) > 10
    assert _same_rollouts(first, second)
    # The sensor noise is part of the seeded state: another seed flies differently.
    third = _rollout(train_env, 8, actions)
    assert not _same_rollouts(first, third)


def test_different_seeds_jitter_the_start_within_the_mission_bounds(train_env: NavEnv) -> None:
    jitter = np.array(train_env.mission.trials.start_jitter_m)
    route_start = np.array(train_env.mission.route.start)
    starts = np.array([train_env.reset(seed=s)[1]["start_m"] for s in range(12)])
    assert len({tuple(s) for s in starts}) == len(starts)
    assert np.all(np.abs(starts - route_start) <= jitter + 1e-12)
    # The y jitter of +-1 m is used, not just a sliver of it.
    assert np.ptp(starts[:, 1]) > 1.0
    # The vehicle really starts there, airborne and at rest.
    _, info = train_env.reset(seed=3)
    assert np.allclose(info["true_position_m"], info["start_m"], atol=1e-6)
    assert np.allclose(info["true_velocity_mps"], 0.0, atol=1e-9)


def test_airborne_reset_hovers_in_offboard_with_a_valid_estimate(train_env: NavEnv) -> None:
    _, info = train_env.reset(seed=5)
    start = info["start_m"]
    ap = train_env.autopilot
    assert ap.armed and ap.nav_state.name == "OFFBOARD" and ap.landed_state.name == "IN_AIR"
    assert ap.estimate.position_valid and not ap.crashed
    for _ in range(20):  # two seconds of zero velocity: no drop, no drift beyond the estimation error
        _, _, terminated, truncated, info = train_env.step(HOVER)
        assert not (terminated or truncated)
    assert np.linalg.norm(info["true_position_m"] - start) < 0.3
    assert np.linalg.norm(info["true_velocity_mps"]) < 0.3


def test_reset_airborne_refuses_a_start_inside_an_obstacle(train_env: NavEnv) -> None:
    prism = train_env.mission.obstacles[0].center
    with pytest.raises(ValueError, match="collision radius"):
        train_env.autopilot.reset_airborne(mission_to_ned((prism[0], prism[1], 5.0)), 0.0, seed=0)
    with pytest.raises(ValueError, match="geofence"):
        train_env.autopilot.reset_airborne(mission_to_ned((-1.0, 0.0, 5.0)), 0.0, seed=0)


def test_full_forward_collides_with_the_first_prism(train_env: NavEnv) -> None:
    train_env.reset(seed=0)
    for _ in range(100):
        _, reward, terminated, truncated, info = train_env.step(FORWARD)
        if terminated or truncated:
            break
    assert terminated and not truncated
    assert info["collided"] and not info["success"]
    assert info["reward_collision"] == train_env.config.rewards.r_collision
    assert info["reward_forward"] == 0.0 and info["reward_goal"] == 0.0
    assert reward == pytest.approx(info["reward_total"])
    first = train_env.mission.obstacles[0]
    # It hit the first prism (its centre is 2.55 / 2 m + the vehicle's 0.34 m radius away at most).
    assert np.hypot(*(info["true_position_m"][:2] - np.array(first.center))) < first.diameter_m / 2 + 0.4
    with pytest.raises(RuntimeError, match="reset"):
        train_env.step(FORWARD)


def test_a_geofence_hold_ends_the_episode_with_its_penalty(train_env: NavEnv) -> None:
    """Sideways at full speed: the predictive geofence holds the vehicle short of the wall, and the env ends the
    episode there as the bridge's flight would end (terminated, R_gf), not as a truncation to bootstrap through."""
    train_env.reset(seed=0)
    for _ in range(100):
        _, reward, terminated, truncated, info = train_env.step(np.array([0.0, 1.0], dtype=np.float32))
        if terminated or truncated:
            break
    assert terminated and not truncated
    assert info["geofence_hold"] and not info["collided"] and not info["success"]
    assert info["reward_geofence"] == train_env.config.rewards.r_geofence_hold < 0.0
    assert info["reward_forward"] == 0.0 and info["reward_collision"] == 0.0
    assert reward == pytest.approx(info["reward_total"])


def test_a_scripted_detour_reaches_the_goal(train_env: NavEnv) -> None:
    """A waypoint script on the true map flies around the four prisms at full speed and arrives."""
    _, info = train_env.reset(seed=2)
    route = train_env.route
    waypoint = 0
    clearances = []
    for _ in range(train_env._max_steps):
        p = info["true_position_m"]
        target = np.array(TRAIN_DETOUR_WAYPOINTS_M[waypoint])
        if np.hypot(*(target - p[:2])) < 0.5 and waypoint < len(TRAIN_DETOUR_WAYPOINTS_M) - 1:
            waypoint += 1
            target = np.array(TRAIN_DETOUR_WAYPOINTS_M[waypoint])
        direction = route.mission_to_route(np.append(target - p[:2], 0.0))[:2]
        action = (direction / np.linalg.norm(direction)).astype(np.float32)
        _, _, terminated, truncated, info = train_env.step(action)
        clearances.append(info["d_obs_m"])
        if terminated or truncated:
            break
    assert terminated and not truncated
    assert info["success"] and not info["collided"]
    assert info["reward_goal"] == train_env.config.rewards.r_goal
    assert info["distance_to_goal_m"] <= train_env.mission.route.goal_radius_m
    # Cruising at the default 2 m/s: about 20 m of path in well under the 90 s limit.
    assert info["time_s"] < 20.0
    # The detour kept out of the hard margin zone all the way.
    assert min(clearances) > train_env.config.rewards.d_hard_m


def test_time_limit_truncates() -> None:
    env = NavEnv(mission="train", time_limit_s=1.0)
    env.reset(seed=0)
    for step in range(1, 11):
        _, _, terminated, truncated, info = env.step(HOVER)
        assert not terminated
        assert truncated == (step == 10)
    assert info["time_limit"] and info["time_s"] == pytest.approx(1.0)


def test_a_stall_ends_the_episode_with_its_penalty() -> None:
    """A zero action hovers at the start: with a 2 s stall window the env ends the episode there as a failure
    (terminated, R_stall), not as a time-out to bootstrap through; until then it flies as the default env."""
    env = NavEnv(mission="train", stall_window_s=2.0)
    rollout = _rollout(env, 0, [HOVER] * 100)
    _, reward, info = rollout[-1]
    steps = len(rollout) - 1
    assert 20 <= steps < 100, steps  # not before the window (20 steps at 10 Hz) has passed
    assert info["stalled"] and not info["success"] and not info["collided"] and not info["geofence_hold"]
    assert not info["time_limit"]
    assert info["reward_stall"] == env.config.rewards.r_stall < 0.0
    assert info["reward_forward"] == 0.0 and info["reward_collision"] == 0.0 and info["reward_geofence"] == 0.0
    assert reward == pytest.approx(info["reward_total"])
    positions = np.array([i["true_position_m"] for _, _, i in rollout[-21:]])
    assert np.max(np.linalg.norm(positions - positions[-1], axis=1)) < 0.5
    # The step it ended on says terminated, not truncated.
    env.reset(seed=0)
    ends = [env.step(HOVER)[2:4] for _ in range(steps)]
    assert ends[-1] == (True, False) and not any(any(end) for end in ends[:-1])
    # Every step before the stall is the default env's, bit for bit.
    default = _rollout(NavEnv(mission="train"), 0, [HOVER] * (steps - 1))
    assert _same_rollouts(rollout[:-1], default)
    # A penalty of its own choosing.
    env = NavEnv(mission="train", stall_window_s=2.0, rewards=RewardConfig(r_stall=-3.0))
    assert _rollout(env, 0, [HOVER] * 100)[-1][2]["reward_stall"] == -3.0


def test_without_a_stall_window_a_hover_never_stalls() -> None:
    env = NavEnv(mission="train", time_limit_s=5.0)
    assert env.config.stall_window_s == 0.0  # off by default
    _, info = env.reset(seed=0)
    assert not info["stalled"]
    for step in range(1, 51):
        _, _, terminated, truncated, info = env.step(HOVER)
        assert not terminated and not info["stalled"] and info["reward_stall"] == 0.0
        assert truncated == (step == 50)
    assert info["time_limit"]


def test_a_moving_vehicle_does_not_stall() -> None:
    env = NavEnv(mission="train", stall_window_s=2.0)
    rollout = _rollout(env, 0, [FORWARD] * 100)
    info = rollout[-1][2]
    assert info["collided"] and not info["stalled"] and info["reward_stall"] == 0.0


def test_observations_are_in_their_spaces_and_follow_the_estimate(train_env: NavEnv) -> None:
    obs, _ = train_env.reset(seed=4)
    space = train_env.observation_space
    assert space.contains(obs)
    assert obs["depth"].shape == (4, 12, 32) and obs["depth"].dtype == np.uint8
    # A fresh stack holds the first frame k times.
    assert all(np.array_equal(obs["depth"][0], obs["depth"][i]) for i in range(4))
    for _ in range(15):  # sideways into open space, slowly forward: 1.5 s without reaching the first prism
        obs, _, terminated, truncated, info = train_env.step(np.array([0.25, 0.6], dtype=np.float32))
        assert space.contains(obs)
        assert not (terminated or truncated)
    # The stack is shifted by one frame per step (oldest first), and the frames changed while flying.
    assert not np.array_equal(obs["depth"][0], obs["depth"][-1])
    # Velocity: the estimate's, in the route frame, m/s -- close to the true one, never equal to it.
    true_v = info["true_velocity_mps"][:2]
    assert np.linalg.norm(obs["velocity"] - true_v) < 0.3
    assert not np.allclose(obs["velocity"], true_v, atol=1e-6)
    assert obs["velocity"][0] == pytest.approx(0.5, abs=0.3)
    assert obs["velocity"][1] == pytest.approx(1.2, abs=0.3)
    # Target: a unit vector, pointing at the goal (ahead, roughly).
    assert np.linalg.norm(obs["target"]) == pytest.approx(1.0, abs=1e-6)
    to_goal = train_env.route.goal_m[:2] - info["true_position_m"][:2]
    assert np.dot(obs["target"], to_goal / np.linalg.norm(to_goal)) > 0.99


def test_step_info_has_the_commanded_setpoint_in_the_mission_frame(train_env: NavEnv) -> None:
    _, info = train_env.reset(seed=5)
    assert "setpoint_velocity_mps" not in info  # nothing commanded yet
    action = np.array([0.25, 0.6], dtype=np.float32)
    _, _, _, _, info = train_env.step(action)
    commanded = info["setpoint_velocity_mps"]
    assert commanded.shape == (3,)
    speed_limit = train_env.config.action.speed_limit_mps
    expected = train_env.route.route_to_mission(np.array([*(speed_limit * action.astype(np.float64)), 0.0]))
    np.testing.assert_allclose(commanded[:2], expected[:2], atol=1e-6)  # the actor's horizontal velocity
    assert abs(commanded[2]) <= train_env.config.action.climb_rate_limit_mps  # the altitude hold's climb rate


def test_shallow_and_deep_depth_differ_as_expected() -> None:
    start = (2.0, 0.0, 5.0)
    envs = {mode: NavEnv(mission="train", sensor_noise=False, rewards=RewardConfig(depth_mode=mode))
            for mode in ("shallow", "deep")}
    frames = {mode: env.reset(seed=0, options={"start_m": start})[0]["depth"][-1] for mode, env in envs.items()}
    shallow_spec = envs["shallow"].observation_spec
    deep_spec = envs["deep"].observation_spec
    truncate = shallow_spec.depth_full_scale_m
    assert truncate == RewardConfig().shallow_truncate_m
    assert deep_spec.depth_full_scale_m == envs["deep"].config.camera.max_range_m
    # Both are encodings of the same rendered image at the same true pose.
    v = envs["deep"].autopilot.vehicle
    depth_m = envs["deep"].renderer.render((v.px_m, v.py_m, v.pz_m), v.quaternion_wxyz())
    shallow_m = uint8_to_depth(frames["shallow"], truncate)
    deep_m = uint8_to_depth(frames["deep"], deep_spec.depth_full_scale_m)
    assert np.allclose(shallow_m, np.minimum(depth_m, truncate), atol=truncate / 255)
    assert np.allclose(deep_m, np.minimum(depth_m, deep_spec.depth_full_scale_m), atol=20.0 / 255)
    near = depth_m < truncate
    far = depth_m > truncate + 0.5
    # From the route start the first prism is near (1.7 m ahead), the container's far walls are not.
    assert near.any() and far.any()
    assert np.all(frames["shallow"][far] == 255) and np.all(frames["deep"][far] < 255)
    # Near pixels keep their finer shallow resolution: 255 codes over 3 m instead of over 20 m.
    assert np.all(frames["shallow"][near] > frames["deep"][near])


def test_distance_encoding_gives_one_number_and_a_distance_reward() -> None:
    cfg = RewardConfig(target_encoding="distance")
    env = NavEnv(mission="train", rewards=cfg)
    assert env.observation_space["target"].shape == (1,)
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    assert obs["target"].shape == (1,)
    assert obs["target"][0] == pytest.approx(info["distance_to_goal_m"], abs=0.3)
    _, _, _, _, info = env.step(HOVER)
    horizontal = np.hypot(*(env.route.goal_m[:2] - info["true_position_m"][:2]))
    assert info["reward_towards"] == pytest.approx(-cfg.towards_distance_per_m * horizontal)


def test_smoothness_switch_removes_the_term() -> None:
    actions = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]] * 2, dtype=np.float32)
    with_smooth = _rollout(NavEnv(mission="train"), 3, actions)
    without = _rollout(NavEnv(mission="train", rewards=RewardConfig(use_smoothness=False)), 3, actions)
    assert all(info["reward_smooth"] < 0.0 for _, _, info in with_smooth[2:])
    assert all(info["reward_smooth"] == 0.0 for _, _, info in without[1:])


def test_encode_depth_checks_the_image_shape() -> None:
    spec = ObservationSpec(stack_size=2, height_px=4, width_px=6, depth_mode="shallow", depth_full_scale_m=3.0,
                           target_encoding="unit_vector", velocity_bound_mps=6.0, distance_bound_m=30.0)
    assert encode_depth(np.full((4, 6), 10.0), spec).tolist() == [[255] * 6] * 4
    assert encode_depth(np.full((4, 6), 1.5), spec)[0, 0] == round(1.5 * 255 / 3.0)
    with pytest.raises(ValueError, match="shape"):
        encode_depth(np.zeros((6, 4)), spec)


def test_env_config_rejects_bad_values_with_their_names() -> None:
    with pytest.raises(ValueError, match="stack_size"):
        EnvConfig(stack_size=0)
    with pytest.raises(ValueError, match="start_jitter_m"):
        EnvConfig(start_jitter_m=(0.0, -1.0, 0.0))
    with pytest.raises(ValueError, match="time_limit_s"):
        EnvConfig(time_limit_s=math.nan)
    with pytest.raises(ValueError, match="stall_window_s"):
        EnvConfig(stall_window_s=-1.0)
