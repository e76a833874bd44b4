"""The bridge's watchdog and guards: what makes the flight program stop the vehicle, and how.

Every guard answers one question and returns a reason (text) when the answer is "stop"; the mission
sequence (bridge/sequence.py) then sends one zero-velocity setpoint and commands HOLD. Nothing here
sends anything or keeps an old command: a setpoint is either computed fresh from fresh state by the
actor, or it is zero, or there is none.

* `Watchdog`: the age (local clock) of the newest measurement the EKF fused, the EKF's health, its
  position uncertainty (`max_position_sigma_m`), and the actor's inference time. `last_state_trip` says
  which state check tripped last (`StateTrip`), so the sequence can tell a link loss from the rest.
* `ActionGuard`: rejects NaN / out-of-range actions (each -> zero velocity) and asks for HOLD when they
  persist.
* `VelocityLimiter`: clamps the commanded speed and, if configured, rate-limits its change (off by default).
* `Corridor`: a geofence around the route segment.
* `VehicleMonitor`: the vehicle's side: leaving OFFBOARD without being told (its failsafe), a crash
  (STATUSTEXT "Crash ..." or a disarm the bridge did not ask for), and the HEARTBEAT mode.

Limits are in `bridge.config.SafetyConfig`; docs/bridge.md ("Safety") lists each guard and its test.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pymavlink.dialects.v20 import common as mavlink2

from bridge.config import DEFAULT_SAFETY_CONFIG, SafetyConfig
from bridge.ekf import EkfHealth
from sim.mavlink.px4 import PX4_MAIN_OFFBOARD, px4_mode_name, px4_mode_parts
from sim.world.frames import ned_to_mission
from sim.world.geofence import Geofence
from sim.world.mission import Container
from sim.world.route import RouteFrame

M = mavlink2


@dataclass(frozen=True)
class WatchdogState:
    """What the watchdog saw at one policy step (logged with every step)."""

    state_age_s: float
    """Local seconds since the newest fused measurement arrived (inf before the first)."""
    ekf_healthy: bool
    inference_s: float | None
    consecutive_bad_actions: int
    corridor_deviation_m: float | None
    trip_reason: str | None
    """Why this step stopped the vehicle, or None."""

    def as_dict(self) -> dict[str, object]:
        """JSON-ready (inf becomes None)."""
        return {"state_age_s": None if not math.isfinite(self.state_age_s) else self.state_age_s,
                "ekf_healthy": self.ekf_healthy, "inference_s": self.inference_s,
                "consecutive_bad_actions": self.consecutive_bad_actions,
                "corridor_deviation_m": self.corridor_deviation_m, "trip_reason": self.trip_reason}


class StateTrip(StrEnum):
    """Which of `Watchdog.check_state`'s checks stopped the vehicle."""

    STALE = "stale"
    """No measurement fused for max_state_age_s: telemetry stopped arriving (a link loss) or all of it is rejected."""
    EKF_UNHEALTHY = "ekf_unhealthy"
    POSITION_UNCERTAIN = "position_uncertain"


class Watchdog:
    """State age, EKF health, position uncertainty and inference time against `SafetyConfig` limits.

    `note_fused(local_s)` whenever a measurement was fused; `state_age_s(now)` is the local time since
    the newest one. Telemetry that stops arriving freezes the vehicle clock the bridge sees, so the
    age is measured on the companion computer's own monotonic clock.
    """

    def __init__(self, config: SafetyConfig = DEFAULT_SAFETY_CONFIG) -> None:
        self.config = config
        self._last_fused_local_s = -math.inf
        self.last_state_trip: StateTrip | None = None
        """What the newest `check_state` call tripped on (None: it passed)."""

    def note_fused(self, local_s: float) -> None:
        """A measurement that arrived at local time `local_s` was fused by the EKF."""
        self._last_fused_local_s = max(self._last_fused_local_s, float(local_s))

    def state_age_s(self, now_local_s: float) -> float:
        """Local seconds since the newest fused measurement arrived (inf before the first)."""
        return float(now_local_s) - self._last_fused_local_s

    def check_state(self, now_local_s: float, health: EkfHealth) -> str | None:
        """A reason to stop when the state is stale, the EKF unhealthy or its position too uncertain, else None."""
        age = self.state_age_s(now_local_s)
        sigma_m = math.sqrt(health.max_position_variance_m2) if health.max_position_variance_m2 >= 0.0 else math.nan
        if age > self.config.max_state_age_s:
            self.last_state_trip = StateTrip.STALE
            return (f"state stale: newest fused measurement arrived {age:.3f} s ago "
                    f"(limit {self.config.max_state_age_s:g} s)")
        if not health.healthy:
            self.last_state_trip = StateTrip.EKF_UNHEALTHY
            return "EKF unhealthy: " + "; ".join(health.reasons)
        if not sigma_m <= self.config.max_position_sigma_m:  # NaN trips too
            self.last_state_trip = StateTrip.POSITION_UNCERTAIN
            return (f"position uncertain: EKF position sigma {sigma_m:.2f} m above the limit "
                    f"{self.config.max_position_sigma_m:g} m (max_position_sigma_m)")
        self.last_state_trip = None
        return None

    def check_inference(self, inference_s: float) -> str | None:
        """A reason to stop when one inference took longer than the limit, else None."""
        if inference_s > self.config.max_inference_s:
            return (f"actor inference took {inference_s * 1e3:.1f} ms "
                    f"(limit {self.config.max_inference_s * 1e3:.0f} ms)")
        return None


class ActionGuard:
    """Accepts only two finite actions in [-1, 1]; counts rejections in a row."""

    def __init__(self, config: SafetyConfig = DEFAULT_SAFETY_CONFIG) -> None:
        self.config = config
        self.consecutive_rejections = 0
        self.total_rejections = 0

    def check(self, action: ArrayLike | None, error: str | None = None) -> str | None:
        """None when the action can be flown; otherwise why not (and the rejection is counted).

        `error` is the runtime's message when the actor produced nothing usable (e.g. NaN output).
        """
        reason = error
        if reason is None:
            a = np.asarray(action, dtype=np.float64) if action is not None else None
            if a is None or a.shape != (2,):
                reason = f"action {action!r} is not two numbers"
            elif not np.all(np.isfinite(a)):
                reason = f"action {a.tolist()} is not finite"
            elif np.any(np.abs(a) > 1.0 + 1e-6):
                reason = f"action {a.tolist()} is outside [-1, 1]"
        if reason is None:
            self.consecutive_rejections = 0
            return None
        self.consecutive_rejections += 1
        self.total_rejections += 1
        return reason

    @property
    def persistent(self) -> bool:
        """Whether rejections have lasted `max_consecutive_bad_actions` steps: time to HOLD."""
        return self.consecutive_rejections >= self.config.max_consecutive_bad_actions


class VelocityLimiter:
    """Clamps a commanded NED velocity: horizontal speed, vertical speed, and (if configured) change per step.

    The speed clamps sit above what `policy.action.action_to_setpoint` can command, so they only catch
    faults. With `max_acceleration_mps2` set, the change is limited to `max_acceleration_mps2 * dt` (vector
    norm) from the previous command, so the limiter's output, not the actor's raw output, is what the next
    step starts from; by default there is no such limit, because the env the actors trained in sends every
    setpoint unchanged and they rely on it (docs/results.md, "Full pipeline, TS1").
    """

    def __init__(self, config: SafetyConfig = DEFAULT_SAFETY_CONFIG) -> None:
        self.config = config
        self._previous: NDArray[np.float64] | None = None

    def reset(self, velocity_ned_mps: ArrayLike | None = None) -> None:
        """Start from a velocity (e.g. the vehicle's estimate), or from nothing (no rate limit first)."""
        self._previous = None if velocity_ned_mps is None else np.asarray(velocity_ned_mps, dtype=np.float64).copy()

    def limit(self, velocity_ned_mps: ArrayLike, dt_s: float) -> tuple[NDArray[np.float64], bool]:
        """(limited velocity, whether anything was clamped)."""
        cfg = self.config
        v = np.asarray(velocity_ned_mps, dtype=np.float64).copy()
        clamped = False
        speed_h = float(math.hypot(v[0], v[1]))
        if speed_h > cfg.max_horizontal_speed_mps:
            v[:2] *= cfg.max_horizontal_speed_mps / speed_h
            clamped = True
        if abs(v[2]) > cfg.max_vertical_speed_mps:
            v[2] = math.copysign(cfg.max_vertical_speed_mps, v[2])
            clamped = True
        if cfg.max_acceleration_mps2 is not None and self._previous is not None and dt_s > 0.0:
            dv = v - self._previous
            step = float(np.linalg.norm(dv))
            max_step = cfg.max_acceleration_mps2 * dt_s
            if step > max_step:
                v = self._previous + dv * (max_step / step)
                clamped = True
        self._previous = v.copy()
        return v, clamped


class Corridor:
    """Where the actor may fly: within `half_width_m` of the route segment, or with None inside `fence`.

    The fence is the mission's geofence (the container less 1 m on its walls and ceiling), predicted as the
    built-in autopilot predicts it (PX4's GF_PREDICT): the point where the vehicle would stop braking at
    `braking_mps2` must be inside. The bridge checks it itself because not every autopilot holds it: PX4 gets
    no fence from the mission file.
    """

    def __init__(self, route: RouteFrame, half_width_m: float | None, fence: Geofence | None = None,
                 braking_mps2: float = 3.0) -> None:
        if half_width_m is None and fence is None:
            raise ValueError("Corridor: give half_width_m, or a fence for half_width_m = None")
        self.route = route
        self.half_width_m = None if half_width_m is None else float(half_width_m)
        self.fence = fence
        self.braking_mps2 = float(braking_mps2)

    @classmethod
    def for_mission(cls, route: RouteFrame, container: Container, safety: SafetyConfig) -> Corridor:
        """The corridor `safety` asks for in a mission: a tube of `corridor_half_width_m`, None: its geofence."""
        fence = None if safety.corridor_half_width_m is not None else Geofence.of_container(container)
        return cls(route, safety.corridor_half_width_m, fence, safety.fence_braking_mps2)

    def deviation_m(self, position_ned_m: ArrayLike) -> float:
        """Distance (m) from a NED position to the route segment."""
        return self.route.deviation_m(ned_to_mission(position_ned_m))

    def check(self, position_ned_m: ArrayLike, velocity_ned_mps: ArrayLike = (0.0, 0.0, 0.0)) -> str | None:
        """A reason to stop when the vehicle is outside the corridor (for the fence: would stop outside), else None."""
        if self.half_width_m is not None:
            d = self.deviation_m(position_ned_m)
            if d > self.half_width_m:
                return f"left the route corridor: {d:.2f} m from the route (limit {self.half_width_m:g} m)"
            return None
        assert self.fence is not None
        stop_m = self.fence.predicted_stop_m(ned_to_mission(position_ned_m), ned_to_mission(velocity_ned_mps),
                                             self.braking_mps2)
        outside_m = -self.fence.inside_distance_m(stop_m)
        if outside_m > 0.0:
            return (f"would leave the mission's geofence (the container less 1 m): braking at "
                    f"{self.braking_mps2:g} m/s^2 it stops {outside_m:.2f} m outside")
        return None


class VehicleMonitor:
    """What the vehicle says about itself: mode, armed, crash; flags changes the bridge did not ask for.

    Call `handle(msg)` with every message of the autopilot. The sequence calls `expect_offboard(True)`
    once OFFBOARD is confirmed and `expect_offboard(False)` before it commands another mode, and
    `expect_disarm()` before landing; a mode change or disarm outside those is the vehicle's doing.
    """

    def __init__(self) -> None:
        self.custom_mode: int | None = None
        self.armed: bool | None = None
        self.landed_state: int | None = None
        self.crash_reason: str | None = None
        self.failsafe_reason: str | None = None
        self.mode_changes: list[tuple[float | None, str]] = []
        self.status_texts: list[str] = []
        self._expect_offboard = False
        self._disarm_expected = False
        self._sensors_health: int | None = None
        self._sensors_present: int | None = None

    @property
    def mode_name(self) -> str:
        """PX4 mode of the newest HEARTBEAT, "UNKNOWN" before one."""
        return "UNKNOWN" if self.custom_mode is None else px4_mode_name(self.custom_mode)

    @property
    def in_offboard(self) -> bool:
        """Whether the newest HEARTBEAT says OFFBOARD."""
        return self.custom_mode is not None and px4_mode_parts(self.custom_mode)[0] == PX4_MAIN_OFFBOARD

    def expect_offboard(self, expected: bool) -> None:
        """Whether leaving OFFBOARD now would be the vehicle's own decision (a failsafe)."""
        self._expect_offboard = expected
        if expected:
            self.failsafe_reason = None

    def expect_disarm(self) -> None:
        """The bridge is landing: a disarm from now on is expected."""
        self._disarm_expected = True

    def sensor_healthy(self, bit: int) -> bool | None:
        """Whether SYS_STATUS marks a sensor bit (MAV_SYS_STATUS_SENSOR) healthy; None before SYS_STATUS."""
        if self._sensors_health is None:
            return None
        return bool(self._sensors_health & bit)

    def handle(self, msg: mavlink2.MAVLink_message, vehicle_time_s: float | None = None) -> None:
        """Use one message of the autopilot."""
        msg_id = msg.get_msgId()
        if msg_id == M.MAVLINK_MSG_ID_HEARTBEAT:
            self._on_heartbeat(msg, vehicle_time_s)
        elif msg_id == M.MAVLINK_MSG_ID_STATUSTEXT:
            text = str(msg.text).rstrip("\x00")
            self.status_texts.append(text)
            if "crash" in text.lower() and self.crash_reason is None:
                self.crash_reason = f"vehicle reports {text!r}"
        elif msg_id == M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            self.landed_state = int(msg.landed_state)
        elif msg_id == M.MAVLINK_MSG_ID_SYS_STATUS:
            self._sensors_health = int(msg.onboard_control_sensors_health)
            self._sensors_present = int(msg.onboard_control_sensors_present)

    def _on_heartbeat(self, msg: mavlink2.MAVLink_message, vehicle_time_s: float | None) -> None:
        mode = int(msg.custom_mode)
        armed = bool(int(msg.base_mode) & M.MAV_MODE_FLAG_SAFETY_ARMED)
        if mode != self.custom_mode:
            self.mode_changes.append((vehicle_time_s, px4_mode_name(mode)))
            if self._expect_offboard and px4_mode_parts(mode)[0] != PX4_MAIN_OFFBOARD \
                    and self.failsafe_reason is None:
                self.failsafe_reason = f"the vehicle left OFFBOARD for {px4_mode_name(mode)} by itself (failsafe)"
        if self.armed and not armed and not self._disarm_expected and self.crash_reason is None:
            self.crash_reason = "the vehicle disarmed in flight"
        self.custom_mode = mode
        self.armed = armed
