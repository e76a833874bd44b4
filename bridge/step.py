"""One actor step: EKF state -> depth -> observation -> action -> guarded velocity setpoint.

This is the only place the actor phase's per-step logic lives. The flight loop
(`MissionFlight`, bridge/sequence.py) and the replay (lab/replay.py) both run `PolicyStep.run`, so
a replay recomputes exactly what the bridge sent and the two cannot drift apart
(tests/test_replay.py checks every setpoint of real flights).

A step at vehicle time t, right after the EKF took the message whose stamp reached t:

1. the EKF's health at t and the watchdog's state check (state age on the local clock, EKF health);
2. the EKF predicted to t, the newest attitude;
3. unless tripped: depth rendered at that pose, the observation (policy.observation, as the env builds
   it), the actor, the inference-time check, the action guard (NaN / out of range, persistent ->
   trip), the route corridor;
4. arrival (`GoalAcceptance`: the estimate within the acceptance radius of the goal, or past the goal
   within it);
5. the setpoint: zero after a trip, a rejected action or arrival (the limiter restarts from zero);
   inside the goal ball short of the acceptance radius, straight at the goal (capture); else the actor's
   velocity (the bundle's action pipeline, `PolicyRuntime.setpoint`); both through the `VelocityLimiter`,
   and what leaves it is the pipeline's previous setpoint of the next step (`PolicyRuntime.sent`).

What the caller does with the result -- send it, command HOLD, log it -- is the caller's: the flight
sends first and logs after (`step_record`), so logging never adds to the setpoint's latency.

Decisions on the companion computer's clock (state age, inference time) enter only through the
`Watchdog` the step is given: in flight the real one; in a replay `LoggedClockWatchdog`, which feeds
the logged age and inference time to the same checks.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from bridge.config import DEFAULT_SAFETY_CONFIG, FlightConfig, SafetyConfig
from bridge.depth_source import DepthSource
from bridge.ekf import STATE_NAMES, EkfHealth, EkfState, PositionVelocityEkf, TelemetryFusion
from bridge.runtime import ActorOutput, PolicyRuntime
from bridge.safety import ActionGuard, Corridor, VelocityLimiter, Watchdog, WatchdogState
from sim.errors import UserInputError
from sim.world.frames import mission_to_ned, ned_to_mission
from sim.world.trials import within_radius

SETPOINT_ACTOR = "actor"
"""Setpoint kind: the actor's velocity through the limiter."""
SETPOINT_ZERO = "zero"
"""Setpoint kind: zero velocity (a trip, a rejected action, arrival)."""
SETPOINT_CAPTURE = "capture"
"""Setpoint kind: straight at the goal, the estimate inside the goal ball but not yet within the acceptance radius."""
NO_ATTITUDE_TRIP = "no attitude received yet"


ARRIVAL_ACCEPTANCE_RADIUS = "within the acceptance radius"
"""Arrival rule that fired: the estimate is within the acceptance radius of the goal."""
ARRIVAL_PASSED_GOAL = "passed the goal"
"""Arrival rule that fired: the estimate's progress along the route leg reached the goal, laterally within the
acceptance radius, between two steps."""


class ArrivalRuleError(UserInputError):
    """The mission's goal ball is too small for the flight's arrival margin (no acceptance radius is left)."""


@dataclass(frozen=True)
class GoalAcceptance:
    """When the route ends, judged on the estimate: PX4's acceptance radius, plus "passed the goal".

    The estimate-side counterpart of the truth rule. Success is judged on the truth, by
    `sim.world.trials` (the true position in the goal ball |p - g| <= r_g, r_g = `route.goal_radius_m`; a
    crash in the same step wins), as the env and the full pipeline judge it; the bridge only has its
    estimate p^, which is a few centimetres off. So the bridge accepts the goal within an acceptance radius
    r_a = r_g - `FlightConfig.arrival_margin_m` (as a PX4 waypoint within its acceptance radius,
    NAV_ACC_RAD): |p^ - g| <= r_a, the same ball test (`sim.world.trials.within_radius`) on a smaller
    ball; and, so that a step period cannot jump over the ball, when the estimate passed the goal between
    two steps: its progress along the route leg (start -> goal) reached the goal's, and where it did it was
    within r_a of the route line. Pure geometry in the mission frame; the flight and its replay call it
    alike (PolicyStep).
    """

    goal_m: NDArray[np.float64]
    leg_direction: NDArray[np.float64]
    """Unit vector along the route leg, start -> goal (mission frame)."""
    acceptance_radius_m: float
    goal_radius_m: float
    """The route's goal ball, on which success is judged (the capture zone lies between it and the acceptance)."""

    @classmethod
    def for_route(cls, start_m: ArrayLike, goal_m: ArrayLike, goal_radius_m: float,
                  flight: FlightConfig) -> GoalAcceptance:
        """The rule for a route; ArrivalRuleError when the margin leaves no acceptance radius."""
        start = np.asarray(start_m, dtype=np.float64)
        goal = np.asarray(goal_m, dtype=np.float64)
        radius = float(goal_radius_m) - flight.arrival_margin_m
        if not radius > 0.0:
            raise ArrivalRuleError(f"route.goal_radius_m = {goal_radius_m:g} m is not larger than "
                                   f"FlightConfig.arrival_margin_m = {flight.arrival_margin_m:g} m: no acceptance "
                                   f"radius is left; give the mission a larger goal radius or the flight a smaller "
                                   f"margin")
        leg = goal - start
        return cls(goal, leg / float(np.linalg.norm(leg)), radius, float(goal_radius_m))

    def capture_velocity_mps(self, position_m: ArrayLike, speed_mps: float,
                              period_s: float) -> NDArray[np.float64] | None:
        """Horizontal velocity (mission frame) straight at the goal, if the estimate is inside the goal ball.

        The actors learned to stop at the ball's edge (env episodes end there, on the truth), so the
        estimate may never reach the acceptance radius: the last few centimetres go straight at the goal, at
        `speed_mps` and no faster than reaches it in one step. None outside the ball.
        """
        rel = self.goal_m - np.asarray(position_m, dtype=np.float64)
        if not within_radius(rel, self.goal_radius_m):
            return None
        rel[2] = 0.0
        distance = float(np.linalg.norm(rel))
        speed = min(speed_mps, distance / period_s)
        return rel * (speed / distance) if distance > 0.0 else rel

    def check(self, position_m: ArrayLike, previous_m: ArrayLike | None = None) -> str | None:
        """Which rule says the goal is reached at `position_m` (mission frame), else None.

        `previous_m`: the estimate at the previous step (None at the first step of an actor phase); the
        "passed" rule needs it.
        """
        rel = np.asarray(position_m, dtype=np.float64) - self.goal_m
        r = self.acceptance_radius_m
        if within_radius(rel, r):
            return ARRIVAL_ACCEPTANCE_RADIUS
        if previous_m is None:
            return None
        prev = np.asarray(previous_m, dtype=np.float64) - self.goal_m
        s0, s1 = float(prev @ self.leg_direction), float(rel @ self.leg_direction)
        if not s0 < 0.0 <= s1:  # only a crossing of the goal's plane forwards passes the goal
            return None
        crossing = prev + (s0 / (s0 - s1)) * (rel - prev)  # on the goal's plane: its norm is the lateral offset
        return ARRIVAL_PASSED_GOAL if within_radius(crossing, r) else None


class StepSchedule:
    """When the next actor step is due (vehicle time): every period, and no burst of catch-up steps after a gap."""

    def __init__(self, policy_rate_hz: float) -> None:
        self.period_s = 1.0 / float(policy_rate_hz)
        self.next_s = math.inf

    def start(self, t_s: float) -> None:
        """The first step runs on the first message stamped at or after `t_s`."""
        self.next_s = float(t_s)

    def stop(self) -> None:
        """No more steps until `start`."""
        self.next_s = math.inf

    def due(self, stamp_s: float) -> bool:
        """Whether a message with this vehicle-time stamp triggers a step."""
        return stamp_s >= self.next_s

    def advance(self, t_s: float) -> None:
        """A step ran at `t_s`: the next is one period later (or one period after t_s when behind)."""
        self.next_s += self.period_s
        if self.next_s <= t_s:
            self.next_s = t_s + self.period_s


@dataclass(frozen=True)
class StepResult:
    """Everything one step decided, for the caller to send, act on and log."""

    t_s: float
    now_local_s: float
    state: EkfState
    """The EKF predicted to t_s."""
    health: EkfHealth
    quaternion_wxyz: NDArray[np.float64] | None
    observation: dict[str, NDArray[np.generic]] | None
    actor: ActorOutput | None
    rejected: str | None
    """Why the action was rejected (zero velocity sent), else None."""
    trip: str | None
    """Why this step stops the vehicle (zero, then HOLD), else None."""
    arrival: str | None
    """The arrival rule that ended the route (ARRIVAL_*), else None."""
    kind: str
    """SETPOINT_ACTOR, SETPOINT_CAPTURE or SETPOINT_ZERO."""
    velocity_ned_mps: NDArray[np.float64]
    clamped: bool
    yaw_ned_rad: float

    @property
    def arrived(self) -> bool:
        """Whether this step ended the route at the goal."""
        return self.arrival is not None

    @property
    def position_ned_m(self) -> NDArray[np.float64]:
        """The estimated position the step used."""
        return self.state.position_ned_m

    @property
    def depth_stack(self) -> NDArray[np.uint8] | None:
        """The depth stack the actor saw, None when it did not run."""
        return None if self.observation is None else self.observation["depth"]  # type: ignore[return-value]

    @property
    def action(self) -> NDArray[np.float32] | None:
        """The actor's action, None when it did not run or gave nothing usable."""
        return None if self.actor is None else self.actor.action


class PolicyStep:
    """The actor step of the route phase; see the module docstring. One instance per flight (or replay).

    `start(velocity)` at the start of the actor phase, then `run(fusion, t_s, now_local_s)` per step.
    The guards are the caller's objects (the flight also uses the watchdog between steps and reports the
    guard's totals).
    """

    def __init__(self, runtime: PolicyRuntime, depth: DepthSource, *, watchdog: Watchdog, guard: ActionGuard,
                 limiter: VelocityLimiter, corridor: Corridor, goal_radius_m: float, flight: FlightConfig,
                 policy_rate_hz: float) -> None:
        self.runtime = runtime
        self.depth = depth
        self.watchdog = watchdog
        self.guard = guard
        self.limiter = limiter
        self.corridor = corridor
        self.goal_radius_m = float(goal_radius_m)
        self.flight = flight
        self.period_s = 1.0 / float(policy_rate_hz)
        self.goal_m = runtime.route.goal_m
        self.acceptance = GoalAcceptance.for_route(runtime.route.start_m, runtime.route.goal_m, goal_radius_m, flight)
        self.yaw_ned_rad = runtime.route_yaw_ned_rad
        self._zero = np.zeros(3)
        self._previous_m: NDArray[np.float64] | None = None

    def start(self, velocity_ned_mps: ArrayLike | None) -> None:
        """The actor phase begins: forget the depth history, start the limiter from this velocity (None: free)."""
        self.runtime.reset()
        self.limiter.reset(velocity_ned_mps)
        self._previous_m = None  # "passed the goal" looks at steps of this actor phase only

    def run(self, fusion: TelemetryFusion, t_s: float, now_local_s: float) -> StepResult:
        """One step at vehicle time t_s (local clock `now_local_s`); nothing is sent or logged here."""
        ekf = fusion.ekf
        health = ekf.health(t_s)
        trip = self.watchdog.check_state(now_local_s, health)
        state = ekf.predict_to(t_s)
        pos, vel = state.position_ned_m, state.velocity_ned_mps
        quaternion = fusion.quaternion_wxyz
        obs = out = None
        rejected = None
        if trip is None and quaternion is not None:
            frame = self.depth.frame(t_s, pos, quaternion)
            obs = self.runtime.observe(frame.depth_m, pos, vel)
            out = self.runtime.act(obs)
            trip = self.watchdog.check_inference(out.inference_s)
            rejected = self.guard.check(out.action, out.error)
            if rejected is not None and self.guard.persistent:
                trip = f"{self.guard.consecutive_rejections} bad actions in a row, the last: {rejected}"
            trip = trip or self.corridor.check(pos, vel)
        elif trip is None:
            trip = NO_ATTITUDE_TRIP
        position_m = ned_to_mission(pos)
        arrival = None if trip is not None else self.acceptance.check(position_m, self._previous_m)
        self._previous_m = position_m
        if trip is not None or rejected is not None or arrival is not None or out is None or out.action is None:
            velocity = self._zero.copy()
            kind, clamped = SETPOINT_ZERO, False
            self.limiter.reset(velocity)
        else:
            capture_mps = self.acceptance.capture_velocity_mps(position_m, self.flight.capture_speed_mps, self.period_s)
            if capture_mps is None:
                commanded = self.runtime.setpoint(out.action, pos).velocity_ned_mps
                kind = SETPOINT_ACTOR
            else:  # altitude hold and yaw as the actor's setpoint has them, the horizontal straight at the goal
                commanded = self.runtime.hold_setpoint(pos).velocity_ned_mps.copy()
                commanded[:2] = mission_to_ned(capture_mps)[:2]
                kind = SETPOINT_CAPTURE
            velocity, clamped = self.limiter.limit(commanded, self.period_s)
        self.runtime.sent(velocity)
        return StepResult(t_s, now_local_s, state, health, quaternion, obs, out, rejected, trip, arrival, kind,
                          velocity, clamped, self.yaw_ned_rad)


def step_record(result: StepResult, *, ekf: PositionVelocityEkf, watchdog: Watchdog, guard: ActionGuard,
                corridor: Corridor, step: int, rx_count: int, read_us: int, sent_us: int,
                depth_index: int | None, cpu_us: int | None = None) -> dict[str, Any]:
    """The policy log's step record (docs/bridge.md, "Logs"); pops the EKF's gate decisions since the last step.

    Called after the setpoint was sent: nothing here is on the latency path. `cpu_us`: the thread's CPU
    time from handling the triggering message to the send.
    """
    state, health, out = result.state, result.health, result.actor
    obs = result.observation
    return {
        "step": step, "t_vehicle_s": result.t_s, "t_local_s": result.now_local_s, "rx_count": rx_count,
        "trigger_read_unix_us": read_us,
        "ekf": {"time_s": state.time_s, "position_ned_m": state.position_ned_m,
                "velocity_ned_mps": state.velocity_ned_mps, "accel_bias_frd_mps2": state.accel_bias_frd_mps2,
                "covariance_diagonal": dict(zip(STATE_NAMES, np.diag(state.covariance), strict=True)),
                "healthy": health.healthy, "health_reasons": list(health.reasons),
                "test_ratios": ekf.test_ratios,
                "gates": [[r.sensor, r.group, r.time_s, r.test_ratio, r.accepted] for r in ekf.pop_innovations()]},
        "quaternion_wxyz": result.quaternion_wxyz,
        "depth_index": depth_index,
        "actor": None if obs is None else {
            "velocity": obs["velocity"], "target": obs["target"],
            "action": None if out is None or out.action is None else out.action,
            "inference_s": None if out is None else out.inference_s,
            "error": None if out is None else out.error},
        "setpoint": {"kind": result.kind, "velocity_ned_mps": result.velocity_ned_mps,
                     "yaw_ned_rad": result.yaw_ned_rad, "clamped": result.clamped, "sent_unix_us": sent_us},
        "rejected_action": result.rejected,
        "arrival": result.arrival,
        "watchdog": WatchdogState(watchdog.state_age_s(result.now_local_s), health.healthy,
                                  None if out is None else out.inference_s, guard.consecutive_rejections,
                                  corridor.deviation_m(state.position_ned_m), result.trip).as_dict(),
        "latency_us": sent_us - read_us,
        "cpu_us": cpu_us,
    }


class LoggedClockWatchdog(Watchdog):
    """A `Watchdog` for replays: the local-clock inputs (state age, inference time) come from a step record.

    Everything the watchdog decides from them is its own code; only the two numbers the replay cannot
    measure are taken from the log. Call `use_record(record)` before each replayed step.
    """

    def __init__(self, config: SafetyConfig = DEFAULT_SAFETY_CONFIG) -> None:
        super().__init__(config)
        self._logged_age_s = math.inf
        self._logged_inference_s: float | None = None

    def use_record(self, record: Mapping[str, Any]) -> None:
        """Take the state age and inference time the flight logged for this step."""
        age = (record.get("watchdog") or {}).get("state_age_s")
        self._logged_age_s = math.inf if age is None else float(age)
        actor = record.get("actor") or {}
        inference = actor.get("inference_s")
        self._logged_inference_s = None if inference is None else float(inference)

    def state_age_s(self, now_local_s: float) -> float:
        """The logged state age (the flight measured it on its own clock)."""
        return self._logged_age_s

    def check_inference(self, inference_s: float) -> str | None:
        """The inference check on the logged inference time (the replay's own timing is not the flight's)."""
        logged = self._logged_inference_s
        return super().check_inference(inference_s if logged is None else logged)
