"""The policy runtime on the companion computer: bundle, depth stack, observation, action, setpoint.

`PolicyRuntime` wraps an `ActorBundle` (onnxruntime only) for one mission and one depth camera:

* before anything is armed it checks the bundle's manifest against the camera the depth frames come
  from (`ActorBundle.check_camera`: the error names the field and both values) and that the actor is
  stateless (the manifest's `recurrent_state`; the LSTM runs over the k-frame stack at every step, as
  in the paper, so the depth stack is the only state to keep);
* it builds every observation with the env's own code (`policy.observation`: `encode_depth`,
  `DepthStack`, `velocity_observation`, `target_observation`) and the env's `ObservationSpec` rules,
  so the actor sees in flight what it saw in training;
* it times the inference and turns the action into the velocity setpoint with `policy.action`'s
  `SetpointShaper` and `route_setpoint` under the bundle's action config, the env's pipeline, and keeps the
  pipeline's state to what was actually sent (`sent`).

Neither torch nor jsbsim is imported here (tests/test_bridge_noimport.py).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from policy.action import SetpointShaper, VelocitySetpoint, route_setpoint
from policy.bundle import ActorBundle, BundleError
from policy.contract import camera_config, observation_spec
from policy.observation import (
    DEPTH_KEY,
    TARGET_KEY,
    VELOCITY_KEY,
    DepthStack,
    encode_depth,
    route_velocity,
    target_observation,
    velocity_observation,
)
from sim.world.frames import mission_to_ned, yaw_mission_to_ned
from sim.world.mission import Mission
from sim.world.render import CameraConfig
from sim.world.route import RouteFrame


def load_policy(name_or_path: str | Path) -> ActorBundle:
    """Open an actor bundle: a shipped actor's name (`w_smooth`) or the path of a bundle file."""
    from policy.shipped import resolve_actor  # standard library only

    return ActorBundle.load(resolve_actor(name_or_path))


def bundle_camera(bundle: ActorBundle) -> CameraConfig:
    """The camera the bundle was trained with, as a `CameraConfig` the renderer takes."""
    return camera_config(bundle.camera)


@dataclass(frozen=True)
class ActorOutput:
    """One inference: the action (None when the actor gave nothing usable), its time and the error."""

    action: NDArray[np.float32] | None
    inference_s: float
    error: str | None = None


class PolicyRuntime:
    """The actor for one mission and camera; see the module docstring.

    Per policy step: `observe(depth_m, position, velocity)` (the first call after `reset()` fills the
    stack with its frame, as the env's reset does), `act(obs)`, `setpoint(action, position)`, and
    `sent(velocity)` with what went to the vehicle.
    """

    def __init__(self, bundle: ActorBundle, mission: Mission, camera: CameraConfig) -> None:
        bundle.check_camera(camera)
        state = str(bundle.manifest.get("recurrent_state", "none"))
        if not state.startswith("none"):
            raise BundleError(f"{bundle.source}: manifest field 'recurrent_state' = {state!r}; this runtime runs "
                              f"stateless actors only (recurrent_state 'none'): re-export the actor")
        self.bundle = bundle
        self.mission = mission
        self.camera = camera
        self.route = RouteFrame.from_route(mission.route)
        _, height, width = bundle.depth_shape
        c = mission.container
        self.deployment = bundle.deployment
        self.spec = observation_spec(self.deployment, math.hypot(c.length_m, c.width_m, c.height_m))
        self.action_config = self.deployment.action
        self.shaper = SetpointShaper(self.action_config, 1.0 / self.deployment.policy_rate_hz)
        self._stack = DepthStack(self.spec)
        self._started = False
        # One inference now, before anything is armed: onnxruntime builds its kernels on the first run, which
        # must not happen in the first policy step of a flight.
        start_ned = mission_to_ned(self.route.start_m)
        self.act(self.observe(np.full((height, width), camera.max_range_m), start_ned, np.zeros(3)))
        self.reset()

    @property
    def policy_rate_hz(self) -> float:
        """The rate the actor was trained at (manifest)."""
        return self.bundle.policy_rate_hz

    @property
    def untrained(self) -> bool:
        """Whether the manifest says the actor was never trained."""
        return bool(self.bundle.manifest.get("training", {}).get("untrained", False))

    def reset(self) -> None:
        """Forget the depth history and the action pipeline's state: the next `observe` starts a new stack, from
        hover (as the env's reset)."""
        self._started = False
        self.shaper.reset()

    def observe(self, depth_m: ArrayLike, position_ned_m: ArrayLike, velocity_ned_mps: ArrayLike) \
            -> dict[str, NDArray[np.generic]]:
        """The observation for a depth image (metres) and the estimated position and velocity (NED)."""
        frame = encode_depth(depth_m, self.spec)
        if self._started:
            self._stack.push(frame)
        else:
            self._stack.reset(frame)
            self._started = True
        return {DEPTH_KEY: self._stack.array(),
                VELOCITY_KEY: velocity_observation(velocity_ned_mps, self.route, self.spec, self.shaper.previous_mps),
                TARGET_KEY: target_observation(position_ned_m, self.route, self.spec)}

    def act(self, observation: dict[str, NDArray[np.generic]]) -> ActorOutput:
        """Run the actor; a non-finite or malformed output comes back as an error, never as an action."""
        t0 = time.perf_counter()
        try:
            action = self.bundle.act(observation)
        except ValueError as exc:  # ActorBundle.act: the actor returned NaN / wrong shape, or a bad input
            return ActorOutput(None, time.perf_counter() - t0, str(exc))
        return ActorOutput(action, time.perf_counter() - t0)

    def setpoint(self, action: ArrayLike, position_ned_m: ArrayLike) -> VelocitySetpoint:
        """The env's velocity setpoint for an action at the estimated position: the contract's action pipeline
        (which keeps it as its state), altitude hold, yaw along the route. ValueError on a bad action."""
        return route_setpoint(self.shaper.shape(action), position_ned_m, self.route, self.action_config)

    def hold_setpoint(self, position_ned_m: ArrayLike) -> VelocitySetpoint:
        """Zero horizontal velocity with the altitude hold and yaw of an actor's setpoint; the pipeline's state
        is left alone (`sent` records what was sent)."""
        return route_setpoint(np.zeros(2), position_ned_m, self.route, self.action_config)

    def sent(self, velocity_ned_mps: ArrayLike) -> None:
        """The velocity setpoint actually sent this step (after guards and limiter): the action pipeline's next
        previous setpoint, so that the actor always sees, and starts from, the vehicle's last command."""
        self.shaper.sent(route_velocity(velocity_ned_mps, self.route))

    @property
    def route_yaw_ned_rad(self) -> float:
        """Yaw along the route, NED (what every setpoint of this runtime carries)."""
        return yaw_mission_to_ned(self.route.heading_rad)
