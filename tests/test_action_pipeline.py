"""The action pipeline and the deployment contract: the same setpoints in the env, the runtime and a replay.

The pipeline's math (`policy.action.SetpointShaper`) is checked on its own; then the contract travels:
env -> exported bundle (format 2, the contract whole) -> evaluation env and companion runtime, which must
build the same observation and command the same setpoint for the same action; format-1 bundles (the shipped
actors) keep loading as the direct pipeline. Last, a real `fly` flight (SITL + bridge over UDP) of a
rate-limited actor: no setpoint step exceeds the limit, and `replay` reproduces every setpoint.
"""

from __future__ import annotations

import itertools
import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from gymnasium.utils.env_checker import check_env
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge.runtime import PolicyRuntime, bundle_camera
from lab.replay import SETPOINT_TOLERANCE_MPS, replay_log
from policy.action import ActionConfig, SetpointShaper, wanted_velocity
from policy.bundle import ActorBundle
from policy.config import RewardConfig
from policy.contract import ContractError, DeploymentSpec
from policy.ddpg import DDPGAgent, DDPGConfig
from policy.env import TRAINING_CAMERA, EnvConfig, NavEnv, env_deployment
from policy.evaluate import env_config_for_bundle, evaluation_env
from policy.export import export_actor, make_untrained_bundle
from policy.observation import route_velocity
from policy.shipped import resolve_actor
from sim.world.frames import ned_to_mission
from sim.world.mission import load_mission, resolve_mission_path

ROOT = Path(__file__).resolve().parent.parent
RATE_LIMITED = ActionConfig(pipeline="rate_limited", max_setpoint_change_mps=0.2)
actions = st.lists(st.tuples(st.floats(-1, 1), st.floats(-1, 1)), min_size=1, max_size=40)


@settings(max_examples=60, deadline=None)
@given(actions)
def test_rate_limited_setpoint_never_steps_more_than_the_limit(sequence: list[tuple[float, float]]) -> None:
    shaper = SetpointShaper(RATE_LIMITED, 0.1)
    previous = np.zeros(2)
    for action in sequence:
        u = shaper.shape(action)
        assert np.linalg.norm(u - previous) <= RATE_LIMITED.max_setpoint_change_mps + 1e-12
        assert np.linalg.norm(u) <= RATE_LIMITED.speed_limit_mps + 1e-12
        np.testing.assert_array_equal(shaper.previous_mps, u)
        previous = u


def test_each_pipeline_reaches_what_the_action_asks_for() -> None:
    action = (1.0, -0.5)
    want = wanted_velocity(action, ActionConfig())
    direct = SetpointShaper(ActionConfig(), 0.1)
    np.testing.assert_array_equal(direct.shape(action), want)  # the paper's: no lag at all
    limited = SetpointShaper(RATE_LIMITED, 0.1)
    steps = [limited.shape(action) for _ in range(20)]
    np.testing.assert_allclose(np.linalg.norm(steps[0]), 0.2)  # the first step from hover is one limit long
    np.testing.assert_allclose(steps[-1], want)  # |want| = 2 m/s: ten 0.2 m/s steps, then it holds
    lag = SetpointShaper(ActionConfig(pipeline="low_pass", setpoint_time_constant_s=0.3), 0.1)
    u1 = lag.shape(action)
    np.testing.assert_allclose(u1, 0.25 * want)  # alpha = dt / (tau + dt) = 0.1 / 0.4
    np.testing.assert_allclose(lag.shape(action), u1 + 0.25 * (want - u1))
    lag.sent((0.3, 0.0))  # what was really sent is the next step's start
    np.testing.assert_allclose(lag.shape(action), np.array([0.3, 0.0]) + 0.25 * (want - np.array([0.3, 0.0])))
    with pytest.raises(ValueError, match="not two finite numbers"):
        limited.shape((np.nan, 0.0))
    with pytest.raises(ValueError, match="pipeline = 'jerk'"):
        ActionConfig(pipeline="jerk")


def test_env_observes_and_commands_through_the_pipeline() -> None:
    env = NavEnv(EnvConfig(mission="ts1", action=RATE_LIMITED, sensor_noise=False))
    assert env.observation_space["velocity"].shape == (4,)
    assert env.deployment.action == RATE_LIMITED and env.deployment.velocity_dim == 4
    obs, _ = env.reset(seed=3)
    np.testing.assert_array_equal(obs["velocity"][2:], [0.0, 0.0])  # from hover
    previous = np.zeros(2)
    for i in range(15):
        obs, _, terminated, truncated, info = env.step(np.array([1.0, (-1.0) ** i], np.float32))
        u = env.route.mission_to_route(info["setpoint_velocity_mps"])[:2]
        assert np.linalg.norm(u - previous) <= 0.2 + 1e-9
        np.testing.assert_allclose(obs["velocity"][2:], u, atol=1e-6)  # the actor sees what was commanded
        previous = u
        assert not (terminated or truncated)
    check_env(NavEnv(EnvConfig(mission="ts1", action=RATE_LIMITED)), skip_render_check=True)


@pytest.fixture(scope="module")
def rate_limited_bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An untrained actor under the rate-limited pipeline, its last layer spread so that it commands full-size,
    state-dependent actions (a fresh actor's sit near 0 and would never meet the limit)."""
    path = make_untrained_bundle(tmp_path_factory.mktemp("pipeline") / "small.snakefly", seed=4,
                                 camera=TRAINING_CAMERA, action=RATE_LIMITED)
    contract = ActorBundle.load(path).deployment
    cfg = DDPGConfig.for_rewards(RewardConfig(), seed=4, stack_k=contract.stack_size, velocity_dim=4,
                                 depth_height_px=TRAINING_CAMERA.height_px, depth_width_px=TRAINING_CAMERA.width_px)
    agent = DDPGAgent(cfg)
    generator = torch.Generator().manual_seed(4)
    last = agent.actor.head.mlp[-1]
    with torch.no_grad():
        last.weight.copy_(torch.randn(last.weight.shape, generator=generator) * 2.0)
        last.bias.copy_(torch.tensor([1.0, 0.0]))  # forward, mostly
    return export_actor(agent, path.with_name("rate_limited.snakefly"), contract, training={"untrained": True})


def test_bundle_records_the_contract_and_env_and_runtime_agree(rate_limited_bundle: Path) -> None:
    bundle = ActorBundle.load(rate_limited_bundle)
    contract = bundle.deployment
    assert bundle.manifest["format_version"] == 2
    assert DeploymentSpec.from_mapping(json.loads(json.dumps(bundle.manifest["contract"]))) == contract
    assert contract.action == RATE_LIMITED and bundle.manifest["inputs"]["velocity"]["shape"] == [4]
    config = env_config_for_bundle(bundle, "ts1")
    assert config.action == RATE_LIMITED
    # The evaluation env's contract is the bundle's, field for field; an untrained bundle records no distance
    # bound ("the container flown"), which the env then states.
    assert replace(env_deployment(config), distance_bound_m=None) == contract

    # The same steps in the env and in the companion runtime: equal observations, actions and setpoints.
    env = evaluation_env(bundle, "ts1")
    runtime = PolicyRuntime(bundle, load_mission("ts1"), bundle_camera(bundle))
    assert runtime.spec == env.observation_spec
    obs, _ = env.reset(seed=11)
    runtime.reset()
    setpoint_changes = []
    previous = np.zeros(3)
    for _ in range(25):
        est = env.autopilot.estimator
        v = env.autopilot.vehicle
        depth = env.renderer.render((v.px_m, v.py_m, v.pz_m), v.quaternion_wxyz())
        runtime_obs = runtime.observe(depth, est.pos, est.vel)
        for key in ("velocity", "target"):
            np.testing.assert_allclose(runtime_obs[key], obs[key], atol=1e-6)
        np.testing.assert_array_equal(runtime_obs["depth"][-1], obs["depth"][-1])
        action = bundle.act(obs)
        setpoint = runtime.setpoint(action, est.pos)
        runtime.sent(setpoint.velocity_ned_mps)
        obs, _, terminated, truncated, info = env.step(action)
        np.testing.assert_allclose(ned_to_mission(setpoint.velocity_ned_mps), info["setpoint_velocity_mps"],
                                   atol=1e-9)
        setpoint_changes.append(float(np.linalg.norm(info["setpoint_velocity_mps"][:2] - previous[:2])))
        previous = info["setpoint_velocity_mps"]
        if terminated or truncated:
            break
    assert max(setpoint_changes) <= 0.2 + 1e-9


def test_format_1_bundles_load_as_the_direct_pipeline() -> None:
    bundle = ActorBundle.load(resolve_actor("w_smooth_s7"))
    assert bundle.manifest["format_version"] == 1  # the older shipped actors predate the whole contract
    contract = bundle.deployment
    assert contract.action == ActionConfig(speed_limit_mps=contract.speed_limit_mps)
    assert contract.distance_bound_m is None and contract.velocity_bound_mps is None
    assert contract.stack_size == bundle.depth_shape[0] and contract.velocity_dim == 2
    env = evaluation_env(bundle, "ts2")
    assert env.observation_space["velocity"].shape == (2,)
    assert env.observation_spec.velocity_bound_mps == 3.0 * contract.speed_limit_mps


def test_contract_refuses_what_it_cannot_mean() -> None:
    good = env_deployment(EnvConfig(mission="ts1")).as_dict()
    assert DeploymentSpec.from_mapping(good) == env_deployment(EnvConfig(mission="ts1"))
    for edit, message in ((lambda d: d.update(stack_size=0), r"contract\.stack_size = 0"),
                          (lambda d: d["camera"].update(width_px="32"), r"camera\.width_px = '32' must be"),
                          (lambda d: d["action"].update(max_setpoint_change_mps=-1),
                           r"contract\.action\.max_setpoint_change_mps"),
                          (lambda d: d.update(warp=True), "unknown field"),
                          (lambda d: d.pop("policy_rate_hz"), "policy_rate_hz is missing"),
                          (lambda d: d.update(depth_mode="sonar"), "depth_mode = 'sonar'")):
        data = json.loads(json.dumps(good))
        edit(data)
        with pytest.raises(ContractError, match=message):
            DeploymentSpec.from_mapping(data)


def test_rate_limited_flight_in_the_full_pipeline_replays_exactly(rate_limited_bundle: Path,
                                                                  tmp_path: Path) -> None:
    """SITL + MAVLink + bridge: the bridge flies the bundle's pipeline, and replay recomputes it."""
    data = yaml.safe_load(resolve_mission_path("ts1").read_text())
    data["trials"]["time_limit_s"] = 4.0
    mission_path = tmp_path / "ts1_short.yaml"
    mission_path.write_text(yaml.safe_dump(data), encoding="utf-8")
    log_dir = tmp_path / "fly"
    proc = subprocess.run([sys.executable, "-m", "lab.cli", "fly", "--json", "--mission", str(mission_path),
                           "--policy", str(rate_limited_bundle), "--log-dir", str(log_dir)],
                          capture_output=True, text=True, cwd=ROOT, timeout=240)
    assert proc.returncode in (0, 1), proc.stderr[-3000:]
    replay = replay_log(log_dir)
    assert replay.recorded_steps >= 30 and replay.reproduced, replay.problems
    assert replay.max_setpoint_diff_mps <= SETPOINT_TOLERANCE_MPS
    actor_steps = [s for s in replay.steps if s.recorded_kind == "actor"]
    assert len(actor_steps) >= 30
    route = PolicyRuntime(ActorBundle.load(rate_limited_bundle), load_mission(mission_path),
                          bundle_camera(ActorBundle.load(rate_limited_bundle))).route
    horizontal = [route_velocity(s.replayed_velocity_ned_mps, route) for s in actor_steps]
    steps = [float(np.linalg.norm(b - a)) for a, b in itertools.pairwise(horizontal)]
    assert max(steps) <= RATE_LIMITED.max_setpoint_change_mps + 1e-6
    assert max(np.linalg.norm(h) for h in horizontal) > 0.5  # it flew, not hovered: the limit was exercised


def test_unknown_pipeline_option_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match=r"ActionConfig\.pipeline"):
        replace(RATE_LIMITED, pipeline="instant")
