"""From the actor's action to the offboard velocity setpoint: one pipeline for the env and the bridge.

The actor outputs (a_x, a_y) in [-1, 1]^2: a horizontal velocity in the route frame, as a fraction of
the speed limit. The action pipeline (`ActionConfig.pipeline`) turns it into the horizontal setpoint u_t:

    direct        u_t = v_max a_t                                   (the paper's; u may jump each step)
    rate_limited  u_t = u_{t-1} + clip_norm(v_max a_t - u_{t-1}, du_max)   (an acceleration limit)
    low_pass      u_t = u_{t-1} + alpha (v_max a_t - u_{t-1}),  alpha = dt / (tau + dt)

with |v_max a_t| clipped to v_max first. Other than direct, the pipeline has a state, u_{t-1}, and the
actor sees it (the velocity observation gains it, `policy.observation`), so the lag it introduces is part
of what the actor learns. Altitude is held by a proportional climb-rate command towards the route's height
at the vehicle's progress, and yaw points along the route, so the camera faces the way the route goes.
Both the Gymnasium env and the companion-computer bridge run `SetpointShaper` and `route_setpoint`, and
the bundle records the `ActionConfig` whole (`policy.contract`), so the vehicle receives in the SITL and
on a real PX4 exactly the setpoints it trained with.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from sim.validation import require_fields_positive
from sim.world.frames import mission_to_ned, ned_to_mission, yaw_mission_to_ned

if TYPE_CHECKING:  # the bundle loader imports this module for ActionConfig: no mission model (pydantic) there
    from sim.world.route import RouteFrame

ACTION_PIPELINES = ("direct", "rate_limited", "low_pass")
"""How an action becomes the horizontal setpoint (the module docstring has the formulas)."""


@dataclass(frozen=True)
class ActionConfig:
    """How an action becomes a velocity setpoint."""

    speed_limit_mps: float = 2.0
    """Horizontal speed of a full-scale action component; the horizontal norm is clipped to it too."""
    altitude_gain_per_s: float = 1.0
    """Climb-rate command per metre of altitude error (proportional altitude hold)."""
    climb_rate_limit_mps: float = 1.0
    """Largest climb or sink rate the altitude hold commands."""
    pipeline: str = "direct"
    """Action pipeline: 'direct' (setpoint = action x speed limit), 'rate_limited' (the setpoint moves towards
    it by at most max_setpoint_change_mps per step) or 'low_pass' (first-order lag, setpoint_time_constant_s)."""
    max_setpoint_change_mps: float = 0.2
    """rate_limited: largest change of the horizontal setpoint per policy step, m/s (0.2 at 10 Hz: 2 m/s^2)."""
    setpoint_time_constant_s: float = 0.3
    """low_pass: time constant of the first-order lag from the wanted velocity to the setpoint, seconds."""

    def __post_init__(self) -> None:
        require_fields_positive(self, ("speed_limit_mps", "altitude_gain_per_s", "climb_rate_limit_mps",
                                       "max_setpoint_change_mps", "setpoint_time_constant_s"))
        if self.pipeline not in ACTION_PIPELINES:
            raise ValueError(f"ActionConfig.pipeline = {self.pipeline!r}: use one of {', '.join(ACTION_PIPELINES)}")

    @property
    def stateful(self) -> bool:
        """Whether the pipeline keeps the previous setpoint (and the actor observes it)."""
        return self.pipeline != "direct"


@dataclass(frozen=True)
class VelocitySetpoint:
    """A SET_POSITION_TARGET_LOCAL_NED velocity setpoint: NED velocity and yaw."""

    velocity_ned_mps: NDArray[np.float64]
    yaw_ned_rad: float


def wanted_velocity(action: ArrayLike, config: ActionConfig) -> NDArray[np.float64]:
    """v_max a, with its norm clipped to v_max: the route-frame horizontal velocity (2,) the action asks for.

    Raises ValueError on a non-finite or out-of-range action: the caller must not fly an action it cannot
    trust.
    """
    a = np.asarray(action, dtype=np.float64)
    if a.shape != (2,) or not np.all(np.isfinite(a)) or np.any(np.abs(a) > 1.0 + 1e-6):
        raise ValueError(f"action {a.tolist()} is not two finite numbers in [-1, 1]")
    v_route = config.speed_limit_mps * np.clip(a, -1.0, 1.0)
    speed = float(np.hypot(v_route[0], v_route[1]))
    if speed > config.speed_limit_mps:
        v_route *= config.speed_limit_mps / speed
    return v_route


class SetpointShaper:
    """The action pipeline with its state u_{t-1}: the horizontal setpoint last sent, route frame, m/s.

    `shape(action)` gives u_t and keeps it; `sent(u)` replaces the state with what was actually sent when
    that differs (a guard's zero, the bridge's goal capture, a velocity limiter), so the next step starts from
    the vehicle's last command; `reset()` starts an episode or actor phase from hover (u = 0).
    """

    def __init__(self, config: ActionConfig, period_s: float) -> None:
        if not period_s > 0:
            raise ValueError(f"SetpointShaper: period_s = {period_s!r} must be > 0 (one policy step, seconds)")
        self.config = config
        self.period_s = float(period_s)
        self._alpha = self.period_s / (config.setpoint_time_constant_s + self.period_s)
        self._previous = np.zeros(2)

    def reset(self) -> None:
        """Start from hover: u_{t-1} = 0."""
        self._previous = np.zeros(2)

    @property
    def previous_mps(self) -> NDArray[np.float64]:
        """u_{t-1}: the horizontal setpoint last sent (route frame, m/s), a copy."""
        return self._previous.copy()

    def shape(self, action: ArrayLike) -> NDArray[np.float64]:
        """u_t for an action (route frame, m/s, (2,)), which becomes the state; ValueError on a bad action."""
        want = wanted_velocity(action, self.config)
        kind = self.config.pipeline
        if kind == "direct":
            u = want
        elif kind == "rate_limited":
            change = want - self._previous
            norm = float(np.hypot(change[0], change[1]))
            limit = self.config.max_setpoint_change_mps
            u = self._previous + (change * (limit / norm) if norm > limit else change)
        else:  # low_pass
            u = self._previous + self._alpha * (want - self._previous)
        self._previous = u
        return u.copy()

    def sent(self, velocity_route_mps: ArrayLike) -> None:
        """The horizontal setpoint actually sent (route frame, m/s): the next step's u_{t-1}."""
        u = np.asarray(velocity_route_mps, dtype=np.float64)
        if u.shape != (2,) or not np.all(np.isfinite(u)):
            raise ValueError(f"SetpointShaper.sent: {u.tolist()} is not two finite numbers (route frame, m/s)")
        self._previous = u.copy()


def route_setpoint(velocity_route_mps: ArrayLike, position_ned_m: ArrayLike, route: RouteFrame,
                   config: ActionConfig) -> VelocitySetpoint:
    """The velocity setpoint for a horizontal route-frame velocity at the vehicle's (estimated) position.

    v_z = clip(k (z_route(s) - z), +-v_z,max); yaw = the route's heading.
    """
    u = np.asarray(velocity_route_mps, dtype=np.float64)
    position_m = ned_to_mission(position_ned_m)
    z_ref = route.point_at(route.progress_m(position_m))[2]
    vz = float(np.clip(config.altitude_gain_per_s * (z_ref - position_m[2]),
                       -config.climb_rate_limit_mps, config.climb_rate_limit_mps))
    v_mission = route.route_to_mission(np.array([u[0], u[1], vz]))
    return VelocitySetpoint(velocity_ned_mps=mission_to_ned(v_mission),
                            yaw_ned_rad=yaw_mission_to_ned(route.heading_rad))


def action_to_setpoint(action: ArrayLike, position_ned_m: ArrayLike, route: RouteFrame,
                       config: ActionConfig) -> VelocitySetpoint:
    """The direct pipeline's setpoint for an action: v_route = v_max a (norm clipped to v_max), altitude hold
    and yaw as `route_setpoint`. ValueError on a non-finite or out-of-range action. A stateful pipeline goes
    through `SetpointShaper.shape` instead."""
    return route_setpoint(wanted_velocity(action, config), position_ned_m, route, config)
