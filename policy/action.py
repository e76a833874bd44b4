"""From the actor's action to the offboard velocity setpoint: one function for the env and the bridge.

The actor outputs (a_x, a_y) in [-1, 1]^2: a horizontal velocity in the route frame, as a fraction of
the speed limit. Altitude is held by a proportional climb-rate command towards the route's height at
the vehicle's progress, and yaw points along the route, so the camera faces the way the route goes.
Both the Gymnasium env and the companion-computer bridge call `action_to_setpoint`, so the vehicle
receives in the SITL and on a real PX4 exactly the setpoints it trained with.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from sim.validation import require_fields_positive
from sim.world.frames import mission_to_ned, ned_to_mission, yaw_mission_to_ned
from sim.world.route import RouteFrame


@dataclass(frozen=True)
class ActionConfig:
    """How an action becomes a velocity setpoint."""

    speed_limit_mps: float = 2.0
    """Horizontal speed of a full-scale action component; the horizontal norm is clipped to it too."""
    altitude_gain_per_s: float = 1.0
    """Climb-rate command per metre of altitude error (proportional altitude hold)."""
    climb_rate_limit_mps: float = 1.0
    """Largest climb or sink rate the altitude hold commands."""

    def __post_init__(self) -> None:
        require_fields_positive(self, ("speed_limit_mps", "altitude_gain_per_s", "climb_rate_limit_mps"))


@dataclass(frozen=True)
class VelocitySetpoint:
    """A SET_POSITION_TARGET_LOCAL_NED velocity setpoint: NED velocity and yaw."""

    velocity_ned_mps: NDArray[np.float64]
    yaw_ned_rad: float


def action_to_setpoint(action: ArrayLike, position_ned_m: ArrayLike, route: RouteFrame,
                       config: ActionConfig) -> VelocitySetpoint:
    """Velocity setpoint for an action at the vehicle's (estimated) position.

    v_route = v_max * a, with |v_route| clipped to v_max;  v_z = clip(k (z_route(s) - z), +-v_z,max);
    yaw = the route's heading. Raises ValueError on a non-finite or out-of-range action: the caller
    must not fly an action it cannot trust.
    """
    a = np.asarray(action, dtype=np.float64)
    if a.shape != (2,) or not np.all(np.isfinite(a)) or np.any(np.abs(a) > 1.0 + 1e-6):
        raise ValueError(f"action {a.tolist()} is not two finite numbers in [-1, 1]")
    v_route = config.speed_limit_mps * np.clip(a, -1.0, 1.0)
    speed = float(np.hypot(v_route[0], v_route[1]))
    if speed > config.speed_limit_mps:
        v_route *= config.speed_limit_mps / speed
    position_m = ned_to_mission(position_ned_m)
    z_ref = route.point_at(route.progress_m(position_m))[2]
    vz = float(np.clip(config.altitude_gain_per_s * (z_ref - position_m[2]),
                       -config.climb_rate_limit_mps, config.climb_rate_limit_mps))
    v_mission = route.route_to_mission(np.array([v_route[0], v_route[1], vz]))
    return VelocitySetpoint(velocity_ned_mps=mission_to_ned(v_mission),
                            yaw_ned_rad=yaw_mission_to_ned(route.heading_rad))
