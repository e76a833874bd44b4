"""The Gymnasium env: the SITL's vehicle and flight controller, the depth camera and the paper's rewards.

dm_control style, the env only orchestrates; each concern lives elsewhere:

    physics      sim.autopilot.stack.Autopilot    JSBSim quadrotor, PX4-like controller, sensors, estimate, commander
    camera       sim.world.render.DepthRenderer   depth at the TRUE pose (what a camera sees)
    geometry     sim.world.geometry.Scene         exact d_obs for the margin reward
    action       policy.action              action (vx, vy) in [-1, 1]^2 -> action pipeline -> NED velocity setpoint
                                            (as the bridge; the deployment contract, policy.contract, holds both)
    observation  policy.observation         depth stack, route-frame velocity and target, the spaces
    task         policy.rewards             the paper's reward terms (policy.config.RewardConfig)

One step: action -> the action pipeline (`SetpointShaper`) -> `route_setpoint` at the ESTIMATED position -> a
trajectory setpoint (velocity + yaw, what the SITL decodes a SET_POSITION_TARGET_LOCAL_NED into) -> the autopilot
runs 1 / policy_rate_hz seconds in lockstep (stopping at a crash) -> depth rendered at the true pose -> observation
(velocity and target from the estimate) -> reward terms from the TRUE trajectory. Each episode starts airborne,
hovering at the jittered route start in OFFBOARD (`Autopilot.reset_airborne`): no take-off per episode.

Generated scenes (`EnvConfig.scene_generator`, or `mission="generated"`): every `reset()` draws a new
mission from `sim.world.scenegen.generate_mission(self.np_random, ...)` and rebuilds what depends on it (route
frame, Scene, renderer, Autopilot); the observation space is fixed by the generator's largest container.

Ends: terminated on a collision (`Autopilot.crashed`: obstacle, wall, floor), on arrival (true position
within the route's goal_radius_m of the goal; a crash in the same step wins: `sim.world.trials.step_outcome`,
the rule the full pipeline judges by too) or when the geofence switched the vehicle out of OFFBOARD (GF_ACTION
hold, rewarded R_gf: the bridge's flight would end there too); truncated at the time limit or on leaving the
container. Experimental, off by default: with `EnvConfig.stall_window_s` set, also terminated (rewarded R_stall,
`RewardConfig.r_stall`) once the vehicle has moved less than `sim.world.trials.STALL_DISTANCE_M` (0.5 m) over
that many seconds (`sim.world.trials.stalled`, the rule of the evaluation's stall window too). A hover costs
almost nothing per step, and the time limit is a truncation the critic bootstraps through, so without it the
critic can value hovering in front of an obstacle above a risky passage; with it a hover ends as the failure it
is in evaluation. A training rule only: the deployment contract and what the actor observes do not change.

Reward vectors: R_towards uses the horizontal (route-plane) way to the goal v_d and the horizontal true
velocity v_vel -- the policy steers only horizontally, altitude is the controller's; R_smooth and R_f use
the 3-D true positions p_{t-1}, p_t, p_{t+1} in the mission frame. d_obs is the exact distance from the
true centre of gravity to the nearest obstacle or wall surface.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field, fields, replace
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from policy.action import ActionConfig, SetpointShaper, route_setpoint
from policy.config import RewardConfig
from policy.contract import DeploymentSpec, deployment_spec, observation_spec
from policy.observation import (
    DEPTH_KEY,
    TARGET_KEY,
    VELOCITY_KEY,
    DepthStack,
    encode_depth,
    target_observation,
    velocity_observation,
)
from policy.rewards import step_reward
from sim.autopilot.setpoints import TrajectorySetpoint
from sim.autopilot.stack import Autopilot, NavState
from sim.validation import require_non_negative, require_positive, require_whole_number
from sim.vehicle.sensors import SensorNoise
from sim.world.frames import mission_to_ned, ned_to_mission, yaw_mission_to_ned
from sim.world.geometry import Scene
from sim.world.mission import Mission, load_mission
from sim.world.render import CameraConfig, DepthRenderer
from sim.world.route import RouteFrame
from sim.world.scenegen import GENERATED_MISSION_NAME, SceneGenConfig, generate_mission
from sim.world.trials import ARRIVED, draw_start, stalled, step_outcome

TRAINING_CAMERA = CameraConfig(width_px=32, height_px=12, hfov_deg=120.0)
"""The env's (and so a training run's) depth camera. 120 deg: at 90 deg the actors collided with obstacles
beside or behind the vehicle, which had left the view; at 120 deg a passed obstacle stays in view to 60 deg
off axis. 32x12 px: the scenes are flown at one altitude, so rows matter less than columns, and the update's
cost follows the pixels the LSTM reads (policy.ddpg.DDPGConfig's measurements)."""


@dataclass(frozen=True)
class EnvConfig:
    """Everything that defines an env instance; `NavEnv(**fields)` or `gymnasium.make(ID, **fields)` set them."""

    mission: str | Mission = "train"
    """Mission name (bundled: train, ts1, ts2, ts3), path to a mission YAML file, or a loaded Mission;
    "generated": a new generated scene every reset (`scene_generator`, default SceneGenConfig())."""
    policy_rate_hz: float = 10.0
    """Actions per simulated second; each step runs the 250 Hz autopilot for 1 / policy_rate_hz s."""
    action: ActionConfig = field(default_factory=ActionConfig)
    """Action scaling (speed limit), altitude hold and climb limit: policy.action, shared with the bridge."""
    stack_size: int = 4
    """k, the number of depth frames stacked in the observation (the paper's depth history)."""
    stack_stride: int = 1
    """Policy steps between the stacked frames (policy.observation.DepthStack); 1: consecutive frames."""
    camera: CameraConfig = TRAINING_CAMERA
    """The depth camera: TRAINING_CAMERA (32x12, 120 deg hfov, 20 m range) by default."""
    rewards: RewardConfig = field(default_factory=RewardConfig)
    """Reward constants and the paper's ablation switches (smoothness, depth mode, target encoding)."""
    sensor_noise: bool = True
    """Sensor noise (and so estimation error) on; seeded per episode from the env's seed. Off: perfect sensors."""
    time_limit_s: float | None = None
    """Episode length in simulated seconds before truncation; None: the mission's trials.time_limit_s."""
    stall_window_s: float = 0.0
    """Experimental training rule: end the episode as terminated, with R_stall, once the vehicle moved under 0.5 m
    (sim.world.trials.STALL_DISTANCE_M) in this many seconds; 0: off (a hover flies on to the time limit). A
    training run's evaluation envs never use it (they end by train.eval_stall_s)."""
    start_jitter_m: tuple[float, float, float] | None = None
    """Uniform start jitter, +- metres per mission axis (x, y, z); None: the mission's trials.start_jitter_m."""
    velocity_bound_mps: float | None = None
    """Bound of the velocity observation's Box (clipped to it); None: the contract's rule (policy.contract)."""
    distance_bound_m: float | None = None
    """Bound of the 'distance' target (clipped to it); None: the largest container diagonal the env flies."""
    scene_generator: SceneGenConfig | None = None
    """Draw a new scene (sim.world.scenegen) at every reset instead of flying `mission` ("train" or "generated")."""

    def __post_init__(self) -> None:
        if not isinstance(self.mission, str | Mission):
            raise ValueError(f"EnvConfig.mission = {self.mission!r}: give a mission name, a YAML path or a Mission")
        require_positive("EnvConfig", "policy_rate_hz", self.policy_rate_hz, unit="Hz")
        require_whole_number("EnvConfig", "stack_size", self.stack_size, minimum=1, unit="frames")
        require_whole_number("EnvConfig", "stack_stride", self.stack_stride, minimum=1, unit="steps")
        for name, cls in (("action", ActionConfig), ("camera", CameraConfig), ("rewards", RewardConfig)):
            if not isinstance(getattr(self, name), cls):
                raise ValueError(f"EnvConfig.{name} = {getattr(self, name)!r}: must be a {cls.__name__}")
        require_positive("EnvConfig", "time_limit_s", self.time_limit_s, unit="seconds", allow_none=True,
                         none_means="the mission's")
        require_non_negative("EnvConfig", "stall_window_s", self.stall_window_s, unit="seconds", zero_means="off")
        if self.start_jitter_m is not None:
            jitter = tuple(self.start_jitter_m)
            if len(jitter) != 3 or not all(_number(j) and j >= 0 for j in jitter):
                raise ValueError(f"EnvConfig.start_jitter_m = {self.start_jitter_m!r}: give three numbers >= 0 "
                                 f"(metres, mission x, y, z), or None for the mission's")
        require_positive("EnvConfig", "velocity_bound_mps", self.velocity_bound_mps, unit="m/s", allow_none=True,
                         none_means="the contract's rule")
        require_positive("EnvConfig", "distance_bound_m", self.distance_bound_m, unit="m", allow_none=True,
                         none_means="the largest container diagonal flown")
        if self.scene_generator is not None:
            if not isinstance(self.scene_generator, SceneGenConfig):
                raise ValueError(f"EnvConfig.scene_generator = {self.scene_generator!r}: must be a SceneGenConfig "
                                 f"or None")
            if self.mission not in ("train", GENERATED_MISSION_NAME):
                raise ValueError(f"EnvConfig.mission = {self.mission!r} with a scene_generator: generated scenes "
                                 f"replace the mission; leave mission at its default or drop scene_generator")

    @property
    def generator(self) -> SceneGenConfig | None:
        """The scene generator in effect: `scene_generator`, or the default one for mission="generated"."""
        if self.scene_generator is not None:
            return self.scene_generator
        return SceneGenConfig() if self.mission == GENERATED_MISSION_NAME else None


def _largest_diagonal_m(config: EnvConfig, mission: Mission | None) -> float:
    """The largest container diagonal the env flies: generated containers vary, the observation space must not."""
    generator = config.generator
    if generator is not None:
        return generator.max_diagonal_m
    assert mission is not None, "a mission env needs its mission"
    c = mission.container
    return math.hypot(c.length_m, c.width_m, c.height_m)


def env_deployment(config: EnvConfig, mission: Mission | None = None) -> DeploymentSpec:
    """The deployment contract of an env's settings, which `NavEnv(config).deployment` is and a bundle of an
    actor trained in it records (`mission`: the loaded `config.mission`, if at hand)."""
    if mission is None and config.generator is None:
        mission = config.mission if isinstance(config.mission, Mission) else load_mission(config.mission)
    diagonal_m = _largest_diagonal_m(config, mission)  # type: ignore[arg-type]
    return deployment_spec(config.rewards, config.camera, config.action, config.policy_rate_hz,
                           config.stack_stride, stack_size=config.stack_size,
                           velocity_bound_mps=config.velocity_bound_mps,
                           distance_bound_m=config.distance_bound_m if config.distance_bound_m is not None
                           else diagonal_m)


def _number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


class NavEnv(gym.Env[dict[str, NDArray[Any]], NDArray[np.float32]]):
    """Fly from the route start to the goal around the mission's obstacles (see the module docstring).

    Observation: Dict(depth uint8 (k, H, W), velocity float32 (2,) m/s (4,: with the previous setpoint, for a
    stateful action pipeline), target float32 (2,) or (1,)), see policy.observation. Action: float32 (2,) in [-1, 1],
    route-frame (vx, vy) as a fraction of the speed limit. `info`: every reward term (`reward_margin`,
    `reward_towards`, `reward_smooth`, `reward_goal`, `reward_collision`, `reward_geofence`, `reward_stall`,
    `reward_forward`, `reward_total`),
    `d_obs_m`, `progress_m`, `deviation_m`, `success`, `collided`, `geofence_hold`, `stalled` (always False unless
    `stall_window_s` is set), `left_container`, `time_limit`,
    `true_position_m` (mission frame), `true_velocity_mps`, `time_s` (since the episode's start); after a step also
    `setpoint_velocity_mps`, the velocity setpoint that step commanded (mission frame, m/s, (3,): the actor's
    horizontal velocity and the altitude hold's climb rate).
    reset(options={"start_m": (x, y, z)}) starts at a given mission-frame point instead of the jittered start.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, config: EnvConfig | None = None, render_mode: str | None = None, **overrides: Any) -> None:
        """Build the vehicle, camera and scene once; `overrides` replace EnvConfig fields by name."""
        config = config if config is not None else EnvConfig()
        if overrides:
            known = {f.name for f in fields(EnvConfig)}
            unknown = sorted(set(overrides) - known)
            if unknown:
                raise TypeError(f"NavEnv: unknown option(s) {', '.join(unknown)}; EnvConfig fields are "
                                f"{', '.join(sorted(known))}")
            config = replace(config, **overrides)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"NavEnv: render_mode = {render_mode!r}: use one of {self.metadata['render_modes']} "
                             f"or None")
        self.config = config
        self.render_mode = render_mode
        self._generator = config.generator
        if self._generator is not None:
            # A fixed first scene until the first reset draws one from np_random (seeded by reset(seed=...)).
            mission = generate_mission(np.random.default_rng(0), self._generator)
        else:
            mission = config.mission if isinstance(config.mission, Mission) else load_mission(config.mission)
        self.metadata = {**self.metadata, "render_fps": config.policy_rate_hz}
        self._noise = SensorNoise() if config.sensor_noise else SensorNoise.none()
        self._use_mission(mission)

        dt_s = self.autopilot.dt_s
        substeps = 1.0 / (config.policy_rate_hz * dt_s)
        if abs(substeps - round(substeps)) > 1e-6 or round(substeps) < 1:
            raise ValueError(f"EnvConfig.policy_rate_hz = {config.policy_rate_hz!r}: the {1.0 / dt_s:.0f} Hz "
                             f"autopilot needs a whole number of steps per action; use a divisor such as 10, "
                             f"25 or 50 Hz")
        self._substeps = round(substeps)
        # The stall window in policy steps (0: off) and the true positions of its last steps, oldest first.
        self._stall_steps = (max(1, math.ceil(config.stall_window_s * config.policy_rate_hz - 1e-9))
                             if config.stall_window_s > 0 else 0)
        self._recent_m: deque[NDArray[np.float64]] = deque(maxlen=self._stall_steps + 1)
        loss_s = self.autopilot.params.get("COM_OF_LOSS_T")
        if 1.0 / config.policy_rate_hz >= loss_s:
            raise ValueError(f"EnvConfig.policy_rate_hz = {config.policy_rate_hz!r}: setpoints would arrive "
                             f"less often than COM_OF_LOSS_T = {loss_s} s and trigger the offboard failsafe")

        # The deployment contract this env trains and evaluates under: the bundle records it, the bridge obeys it.
        self.deployment = env_deployment(config, mission)
        self.observation_spec = observation_spec(self.deployment, _largest_diagonal_m(config, mission))
        self._shaper = SetpointShaper(config.action, 1.0 / config.policy_rate_hz)
        self.observation_space = self.observation_spec.space()
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)

        self._stack = DepthStack(self.observation_spec)
        self._depth_m = np.empty(self.renderer.shape, dtype=np.float32)
        self._steps = 0
        self._done = True
        self._p_prev = self._p_now = np.zeros(3)

    def _use_mission(self, mission: Mission) -> None:
        """Fly `mission` from the next episode on: route frame, Scene, renderer, Autopilot, limits, jitter."""
        config = self.config
        self.mission = mission
        self.route = RouteFrame.from_route(mission.route)
        self.scene = Scene.from_mission(mission)
        self.renderer = DepthRenderer(self.scene, config.camera)
        # A new Autopilot (about 4 ms): its scene, geofence and home are fixed at construction.
        self.autopilot = Autopilot(mission, seed=0, noise=self._noise)
        time_limit_s = config.time_limit_s if config.time_limit_s is not None else mission.trials.time_limit_s
        self.time_limit_s = float(time_limit_s)
        self._max_steps = max(1, math.ceil(self.time_limit_s * config.policy_rate_hz - 1e-9))
        jitter = config.start_jitter_m if config.start_jitter_m is not None else mission.trials.start_jitter_m
        self.start_jitter_m = np.asarray(jitter, dtype=np.float64)
        self._yaw_ned_rad = yaw_mission_to_ned(self.route.heading_rad)
        self._container_lo = self.scene.container_box[0].copy()
        self._container_hi = self.scene.container_box[1].copy()
        self._goal_m = self.route.goal_m.copy()

    # ------------------------------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) \
            -> tuple[dict[str, NDArray[Any]], dict[str, Any]]:
        """Hover at the jittered route start (or options["start_m"]), yaw along the route, in OFFBOARD.

        The start is `sim.world.trials.draw_start` from `np_random`, so reset(seed=s) starts where
        `sim.world.trials.trial_start(mission, s)` says (and the full pipeline's trial seeded s).
        With a scene generator, a new mission is drawn from `np_random` first (`self.mission` is it).
        """
        super().reset(seed=seed)
        options = options or {}
        unknown = sorted(set(options) - {"start_m"})
        if unknown:
            raise ValueError(f"NavEnv.reset: unknown option(s) {', '.join(unknown)}; the only option is 'start_m'")
        if self._generator is not None:
            self._use_mission(generate_mission(self.np_random, self._generator))
        if "start_m" in options:
            start_m = np.asarray(options["start_m"], dtype=np.float64)
            if start_m.shape != (3,) or not np.all(np.isfinite(start_m)):
                raise ValueError(f"NavEnv.reset: options['start_m'] = {options['start_m']!r}: give three finite "
                                 f"numbers (mission x, y, z, metres)")
        else:
            start_m = draw_start(self.route.start_m, self.start_jitter_m, self.np_random)
        sensor_seed = int(self.np_random.integers(0, 2**63 - 1))
        self.autopilot.reset_airborne(mission_to_ned(start_m), self._yaw_ned_rad, sensor_seed)
        self._t0_s = self.autopilot.time_s
        self._steps = 0
        self._done = False
        p = self._true_position_m()
        self._p_prev, self._p_now = p, p
        self._recent_m.clear()
        if self._stall_steps:
            self._recent_m.append(p)
        self._stack.reset(self._render_frame())
        self._shaper.reset()
        info = self._base_info(p, self._true_velocity_m())
        info.update(success=False, collided=False, geofence_hold=False, stalled=False, left_container=False,
                    time_limit=False, start_m=start_m)
        return self._observation(), info

    def step(self, action: NDArray[np.float32]) \
            -> tuple[dict[str, NDArray[Any]], float, bool, bool, dict[str, Any]]:
        """Fly one action for 1 / policy_rate_hz seconds; see the module docstring for the reward and the ends."""
        if self._done:
            raise RuntimeError("NavEnv.step: the episode has ended (or never started); call reset() first")
        ap = self.autopilot
        est = ap.estimator
        setpoint = route_setpoint(self._shaper.shape(action), est.pos, self.route, self.config.action)
        vn, ve, vd = (float(v) for v in setpoint.velocity_ned_mps)
        if not ap.set_trajectory_setpoint(TrajectorySetpoint(velocity_ned_mps=(vn, ve, vd),
                                                             yaw_rad=float(setpoint.yaw_ned_rad))):
            raise RuntimeError(f"NavEnv.step: the autopilot refused the setpoint {setpoint}: "
                               f"{ap.pop_status_texts()}")
        for _ in range(self._substeps):
            ap.step()
            if ap.crashed:
                break  # p_{t+1} is where the vehicle hit; nothing after a crash is the policy's doing
        self._steps += 1

        p_next = self._true_position_m()
        v_next = self._true_velocity_m()
        collided = ap.crashed
        outcome = step_outcome(p_next, self._goal_m, self.mission.route.goal_radius_m, collided)
        arrived = outcome == ARRIVED
        # The geofence's hold ends the mission as the bridge flies it (a failure), so it is an end with its own
        # penalty, not a truncation the critic would bootstrap through as if the flight went on.
        geofence_hold = not collided and not arrived and ap.nav_state != NavState.OFFBOARD
        # The stall termination (off unless stall_window_s is set) likewise: a hover to the time limit would be a
        # truncation, valued by the critic as if the flight went on, and in evaluation it is a failure.
        stall = False
        if self._stall_steps:
            self._recent_m.append(p_next)
            stall = (not (collided or arrived or geofence_hold) and len(self._recent_m) == self._recent_m.maxlen
                     and stalled(self._recent_m))
        reward_outcome = "geofence_hold" if geofence_hold else "stalled" if stall else outcome
        d_obs_m = self.scene.distance(p_next)
        to_goal_route = self.route.mission_to_route(self._goal_m - p_next)[:2]
        velocity_route = self.route.mission_to_route(v_next)[:2]
        terms = step_reward(self.config.rewards, reward_outcome, d_obs_m,
                            to_goal_route, velocity_route,
                            self._p_prev, self._p_now, p_next, self.route.start_m, self.route.goal_m)
        left_container = bool(np.any(p_next < self._container_lo) or np.any(p_next > self._container_hi))
        time_limit = self._steps >= self._max_steps
        terminated = collided or arrived or geofence_hold or stall
        truncated = not terminated and (time_limit or left_container)
        self._done = terminated or truncated

        self._p_prev, self._p_now = self._p_now, p_next
        self._stack.push(self._render_frame())
        info = self._base_info(p_next, v_next, d_obs_m)
        info.update(terms.as_info())
        info.update(success=arrived, collided=collided, geofence_hold=geofence_hold, stalled=stall,
                    left_container=left_container, time_limit=time_limit and not terminated)
        # What was commanded, not flown: the setpoint metrics (sim.world.metrics) measure the actor's chatter
        # from it, which the velocity loop filters out of true_velocity_mps.
        info["setpoint_velocity_mps"] = ned_to_mission(np.array([vn, ve, vd]))
        return self._observation(), float(terms.total), terminated, truncated, info

    def render(self) -> NDArray[np.uint8] | None:
        """rgb_array: the newest depth frame as a grey (H, W, 3) image, near = dark; None without render_mode."""
        if self.render_mode != "rgb_array":
            return None
        frame = self._stack.array()[-1]
        return np.repeat(frame[:, :, None], 3, axis=2)

    # ------------------------------------------------------------------------------------------------------
    def _true_position_m(self) -> NDArray[np.float64]:
        v = self.autopilot.vehicle
        return np.array([v.px_m, -v.py_m, -v.pz_m])

    def _true_velocity_m(self) -> NDArray[np.float64]:
        v = self.autopilot.vehicle
        return np.array([v.vx_mps, -v.vy_mps, -v.vz_mps])

    def _render_frame(self) -> NDArray[np.uint8]:
        v = self.autopilot.vehicle
        self.renderer.render((v.px_m, v.py_m, v.pz_m), v.quaternion_wxyz(), out=self._depth_m)
        return encode_depth(self._depth_m, self.observation_spec)

    def _observation(self) -> dict[str, NDArray[Any]]:
        est = self.autopilot.estimator
        return {DEPTH_KEY: self._stack.array(),
                VELOCITY_KEY: velocity_observation(est.vel, self.route, self.observation_spec,
                                                   self._shaper.previous_mps),
                TARGET_KEY: target_observation(est.pos, self.route, self.observation_spec)}

    def _base_info(self, p_m: NDArray[np.float64], v_m: NDArray[np.float64], d_obs_m: float | None = None) \
            -> dict[str, Any]:
        return {"d_obs_m": self.scene.distance(p_m) if d_obs_m is None else d_obs_m,
                "progress_m": self.route.progress_m(p_m),
                "deviation_m": self.route.deviation_m(p_m),
                "distance_to_goal_m": float(np.linalg.norm(self._goal_m - p_m)),
                "true_position_m": p_m, "true_velocity_mps": v_m,
                "time_s": self._steps / self.config.policy_rate_hz}
