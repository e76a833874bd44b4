"""The policy's observation (the paper's state s_t): depth stack, velocity and target, and their spaces.

    depth     uint8 (k, H, W), oldest frame first: shallow depth (truncated at shallow_truncate_m, codes
              over [0, truncate]) or deep depth (codes over [0, camera max range]); code 255 means the
              full scale (`RewardConfig.depth_full_scale_m`) or further
    velocity  float32 (2,), m/s: the horizontal velocity of the vehicle's ESTIMATE in the route frame
              (x along the route, y to its left); float32 (4,) when the action pipeline keeps a state
              (`policy.action`): then the previous horizontal setpoint u_{t-1} (route frame, m/s) follows;
              the networks divide by their velocity scale
    target    float32 (2,): the route-frame horizontal unit vector to the destination, or
              float32 (1,): the horizontal distance to the destination in metres (the "dist" ablation)

Velocity and target come from the estimate (what the vehicle knows; the bridge has nothing else); the
depth image is rendered at the true pose (what a camera sees). Everything here except
`ObservationSpec.space` is plain numpy, so the companion-computer bridge can build the very same
observation without Gymnasium.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from policy.config import DEPTH_MODES, TARGET_ENCODINGS, DepthMode, TargetEncoding
from sim.validation import require_fields_positive, require_whole_number
from sim.world.frames import ned_to_mission
from sim.world.render import depth_to_uint8, shallow_depth
from sim.world.route import RouteFrame

if TYPE_CHECKING:
    from gymnasium import spaces

DEPTH_KEY, VELOCITY_KEY, TARGET_KEY = "depth", "velocity", "target"
VELOCITY_DIM = 2


@dataclass(frozen=True)
class ObservationSpec:
    """Shapes, encodings and bounds of the observation (one per env; the bundle manifest records the same)."""

    stack_size: int
    """k, the number of depth frames in the stack."""
    height_px: int
    """Depth image rows."""
    width_px: int
    """Depth image columns."""
    depth_mode: DepthMode
    """'shallow' or 'deep' (see the module docstring)."""
    depth_full_scale_m: float
    """The depth that uint8 code 255 means: the truncation for shallow depth, the camera range for deep."""
    target_encoding: TargetEncoding
    """'unit_vector' (2,) or 'distance' (1,)."""
    velocity_bound_mps: float
    """Box bound of each velocity component; the observation is clipped to it (never reached in flight)."""
    distance_bound_m: float
    """Box upper bound of the 'distance' encoding (the container's diagonal); clipped to it."""
    stack_stride: int = 1
    """Policy steps between consecutive frames of the stack: the k frames span (k - 1) * stride steps."""
    previous_setpoint: bool = False
    """Whether the velocity term carries the previous horizontal setpoint after the estimate's velocity."""

    def __post_init__(self) -> None:
        for name in ("stack_size", "height_px", "width_px", "stack_stride"):
            require_whole_number("ObservationSpec", name, getattr(self, name), minimum=1)
        if self.depth_mode not in DEPTH_MODES:
            raise ValueError(f"ObservationSpec.depth_mode = {self.depth_mode!r}: use one of {', '.join(DEPTH_MODES)}")
        if self.target_encoding not in TARGET_ENCODINGS:
            raise ValueError(f"ObservationSpec.target_encoding = {self.target_encoding!r}: use one of "
                             f"{', '.join(TARGET_ENCODINGS)}")
        require_fields_positive(self, ("depth_full_scale_m", "velocity_bound_mps", "distance_bound_m"))

    @property
    def depth_shape(self) -> tuple[int, int, int]:
        """(k, H, W)."""
        return self.stack_size, self.height_px, self.width_px

    @property
    def target_dim(self) -> int:
        """2 for the unit vector, 1 for the distance."""
        return 2 if self.target_encoding == "unit_vector" else 1

    @property
    def velocity_dim(self) -> int:
        """2 (the estimate's vx, vy), or 4 with the previous setpoint's."""
        return 2 * VELOCITY_DIM if self.previous_setpoint else VELOCITY_DIM

    def space(self) -> spaces.Dict:
        """The Gymnasium observation space: Dict(depth, velocity, target)."""
        from gymnasium import spaces

        v = np.float32(self.velocity_bound_mps)
        if self.target_encoding == "unit_vector":
            target = spaces.Box(-1.0, 1.0, (2,), np.float32)
        else:
            target = spaces.Box(0.0, np.float32(self.distance_bound_m), (1,), np.float32)
        return spaces.Dict({
            DEPTH_KEY: spaces.Box(0, 255, self.depth_shape, np.uint8),
            VELOCITY_KEY: spaces.Box(-v, v, (self.velocity_dim,), np.float32),
            TARGET_KEY: target,
        })


def encode_depth(depth_m: ArrayLike, spec: ObservationSpec) -> NDArray[np.uint8]:
    """One rendered depth image (H, W, metres) as the stack's uint8 frame: shallow or deep, per the spec."""
    d = np.asarray(depth_m, dtype=np.float32)
    if d.shape != (spec.height_px, spec.width_px):
        raise ValueError(f"encode_depth: image shape {d.shape} does not match the spec's "
                         f"({spec.height_px}, {spec.width_px})")
    if spec.depth_mode == "shallow":
        d = shallow_depth(d, spec.depth_full_scale_m)
    return depth_to_uint8(d, spec.depth_full_scale_m)


class DepthStack:
    """k uint8 depth frames, `stack_stride` policy steps apart, oldest first; `reset` fills all with the first.

    It keeps the last (k - 1) * stride + 1 frames and hands out every stride-th, newest last: with
    stride 3 at 10 Hz the stack reaches 0.9 s back at the LSTM cost of 4 frames, long enough to remember
    an obstacle that has left the field of view beside the vehicle.
    """

    def __init__(self, spec: ObservationSpec) -> None:
        self._stride = spec.stack_stride
        k, height, width = spec.depth_shape
        self._history = np.zeros(((k - 1) * self._stride + 1, height, width), dtype=np.uint8)

    def reset(self, frame: NDArray[np.uint8]) -> None:
        """Start an episode: every slot holds `frame` (no history yet, so the vehicle looks motionless)."""
        self._history[:] = frame

    def push(self, frame: NDArray[np.uint8]) -> None:
        """Append the newest frame, dropping the oldest."""
        self._history[:-1] = self._history[1:]
        self._history[-1] = frame

    def array(self) -> NDArray[np.uint8]:
        """A copy of the stack (k, H, W): the caller may keep it (replay buffers do)."""
        return self._history[::self._stride].copy()


def route_velocity(velocity_ned_mps: ArrayLike, route: RouteFrame) -> NDArray[np.float64]:
    """Horizontal velocity (2,) in the route frame (x along the route, y left) of a NED velocity."""
    return route.mission_to_route(ned_to_mission(velocity_ned_mps))[:2]


def route_to_goal(position_ned_m: ArrayLike, route: RouteFrame) -> NDArray[np.float64]:
    """Horizontal vector (2,) from a NED position to the route's goal, in the route frame, metres."""
    return route.mission_to_route(route.goal_m - ned_to_mission(position_ned_m))[:2]


def target_observation(position_ned_m: ArrayLike, route: RouteFrame, spec: ObservationSpec) -> NDArray[np.float32]:
    """The state's target term: unit vector (2,) to the goal, or the distance (1,) to it, horizontal.

    At the goal itself (a zero vector, which arrival ends before) the unit vector is the route's
    direction (1, 0).
    """
    to_goal = route_to_goal(position_ned_m, route)
    distance = float(math.hypot(to_goal[0], to_goal[1]))
    if spec.target_encoding == "distance":
        return np.array([min(distance, spec.distance_bound_m)], dtype=np.float32)
    if distance < 1e-9:
        return np.array([1.0, 0.0], dtype=np.float32)
    unit = np.clip(to_goal / distance, -1.0, 1.0)
    return unit.astype(np.float32)


def velocity_observation(velocity_ned_mps: ArrayLike, route: RouteFrame, spec: ObservationSpec,
                         previous_setpoint_mps: ArrayLike | None = None) -> NDArray[np.float32]:
    """The state's velocity term in m/s, route frame, clipped to the spec's bound: the estimate's (vx, vy),
    then, where the spec has it, the previous horizontal setpoint (`policy.action.SetpointShaper.previous_mps`)."""
    v = route_velocity(velocity_ned_mps, route)
    if spec.previous_setpoint:
        if previous_setpoint_mps is None:
            raise ValueError("velocity_observation: this spec's velocity term carries the previous setpoint; "
                             "pass previous_setpoint_mps")
        v = np.concatenate([v, np.asarray(previous_setpoint_mps, dtype=np.float64).reshape(2)])
    return np.clip(v, -spec.velocity_bound_mps, spec.velocity_bound_mps).astype(np.float32)
