"""The take-off from the ground, as PX4 v1.16 flies it: spool-up, thrust ramp, and a gentle climb.

Three PX4 pieces, each simplified to what a take-off needs:

* `TakeoffHandling` is PX4's `TakeoffHandling` (src/modules/mc_pos_control/Takeoff/Takeoff.cpp), run by the
  position controller. After arming, the motors stay at idle for COM_SPOOLUP_TIME (spool-up). Then the
  vehicle waits until a setpoint asks to take off. The ramp that follows (MPC_TKO_RAMP_T) moves the upward
  velocity limit from -g / MPC_Z_VEL_P_ACC to the full climb rate. At -g / MPC_Z_VEL_P_ACC the velocity
  controller asks for zero thrust. Until the ramp starts, the controller's integrators are held at zero.
  During the ramp the minimum thrust is 0 instead of MPC_THR_MIN, and the tilt is limited to
  MPC_TILTMAX_LND. The states are PX4's `takeoff_status` numbers.
* `TakeoffClimb` is the vertical part of FlightTaskAuto's take-off (src/modules/flight_mode_manager/tasks/
  Auto/FlightTaskAuto.cpp, `_updateTrajConstraints`, and PositionSmoothing's jerk-limited velocity). While
  the vehicle has not taken off, PX4's FlightModeManager keeps resetting the task. Its trajectory then
  starts at 0.7 m/s *down* with no acceleration. From there it accelerates upwards at no more than
  MPC_TKO_SPEED / MPC_TKO_RAMP_T (0.5 m/s^2 by default), with a jerk of MPC_JERK_AUTO, up to MPC_TKO_SPEED.
  Near the target it brakes with the same limits. PX4 keeps the trajectory's height at the vehicle's
  own, so the climb is velocity control: the setpoint is the trajectory's vertical velocity.
* `HoldApproach` is the same trajectory once the take-off is complete (NAV_MC_ALT_RAD below the target) and
  the navigator has switched to Hold. PX4 stays in the same flight task (FlightTaskAuto), so its
  jerk-limited trajectory goes on from where the take-off left it, now with Hold's limits: MPC_ACC_UP_MAX
  and MPC_Z_VEL_MAX_UP upwards, MPC_JERK_AUTO, towards the take-off height, and its height is its own (no
  longer the vehicle's). Its setpoint carries position, velocity and acceleration.
* `max_speed_from_distance` is PX4's `math::trajectory::computeMaxSpeedFromDistance`, the braking curve.

The first two together make PX4's slow take-off. PX4 v1.16.1 leaves the ground about 4.6 s after the
take-off command, and reaches 90 % of 2.5 m after about 8.5 s (docs/px4.md). The thrust ramp winds the
vertical velocity integrator downwards while the vehicle still sits on the ground. So the vehicle lifts
off only when the climb setpoint has undone that, about 3 s into the ramp.
"""

from __future__ import annotations

import math
from enum import IntEnum

from sim.autopilot.params import ParameterStore
from sim.vehicle.quadrotor import STANDARD_GRAVITY_MPS2

TAKEOFF_START_DOWN_MPS = 0.7
"""The trajectory's vertical velocity (down) while the vehicle has not taken off: FlightTaskAuto::reActivate."""
TAKEOFF_WANTED_UP_MPS = 0.3
"""FlightTaskAuto wants a take-off when its unsmoothed vertical velocity climbs faster than this."""
ACC_UP_MAX_MPS2 = 4.0
"""PX4's MPC_ACC_UP_MAX default, the bound on the take-off's acceleration (reached only with MPC_TKO_RAMP_T
below 0.4 s; not a parameter here), and Hold's upward acceleration limit after the take-off."""
ACC_DOWN_MAX_MPS2 = 3.0
"""PX4's MPC_ACC_DOWN_MAX default: Hold's downward acceleration limit after the take-off (not a parameter here)."""
APPROACH_DONE_M = 0.005
APPROACH_DONE_MPS = 0.005
"""`HoldApproach` has arrived within this distance of its target and below this speed."""


class TakeoffState(IntEnum):
    """PX4's takeoff_status.takeoff_state."""

    DISARMED = 1
    SPOOLUP = 2
    READY_FOR_TAKEOFF = 3
    RAMPUP = 4
    FLIGHT = 5


def max_speed_from_distance(jerk: float, accel: float, distance_m: float, final_speed: float = 0.0) -> float:
    """The highest speed from which a jerk- and acceleration-limited brake stops within `distance_m` at
    `final_speed` (PX4's math::trajectory::computeMaxSpeedFromDistance)."""
    b = 4.0 * accel * accel / jerk
    c = -2.0 * accel * distance_m - final_speed * final_speed
    return max(0.5 * (-b + math.sqrt(b * b - 4.0 * c)), final_speed)


def _sign(x: float) -> float:
    return 1.0 if x > 0.0 else (-1.0 if x < 0.0 else 0.0)


def velocity_smoothing_step(x: float, v: float, a: float, v_sp: float, accel: float, jerk: float,
                            dt_s: float) -> tuple[float, float, float]:
    """One cycle of PX4's VelocitySmoothing (src/lib/motion_planning/VelocitySmoothing.cpp) on one axis: the
    time-optimal jerk-limited profile from (x, v, a) to the velocity `v_sp` (|a| <= `accel`, |da/dt| <=
    `jerk`; updateDurations), followed for `dt_s` (updateTraj); the new (x, v, a)."""
    # computeDirection: towards v_sp from the velocity reached by cancelling the acceleration now.
    v_zero_acc = v
    if abs(a) > 1e-9:
        j0 = -_sign(a) * jerk
        t0 = -a / j0
        v_zero_acc = v + a * t0 + 0.5 * j0 * t0 * t0
    direction = _sign(v_sp - v_zero_acc) or _sign(a)
    t1 = t2 = t3 = 0.0
    if direction != 0.0:
        j = direction * jerk
        dv = v_sp - v
        delta = 2.0 * a * a + 4.0 * j * dv  # computeT1
        if delta >= 0.0:
            root = math.sqrt(delta)
            for t1_c in ((-a + 0.5 * root) / j, (-a - 0.5 * root) / j):
                if t1_c >= 0.0 and a / j + t1_c >= 0.0:
                    t1 = t1_c
                    break
        if a + j * t1 > accel:  # saturateT1ForAccel
            t1 = (accel - a) / j
        elif a + j * t1 < -accel:
            t1 = (-accel - a) / j
        t1 = max(t1, 0.0)
        t3 = max(a / j + t1, 0.0)  # computeT3
        den = a + j * t1  # computeT2
        if abs(den) > 1e-9:
            t2 = max((-0.5 * t1 * t1 * j - t1 * t3 * j - t1 * a + 0.5 * t3 * t3 * j - t3 * a + dv) / den, 0.0)
    # updateTraj: follow the phases (jerk +j, 0, -j, then constant velocity) for dt_s.
    left = dt_s
    for phase_s, phase_j in ((t1, direction * jerk), (t2, 0.0), (t3, -direction * jerk), (math.inf, None)):
        t = min(left, phase_s)
        if t <= 0.0:
            continue
        if phase_j is None:  # the profile is over: constant velocity
            a, phase_j = 0.0, 0.0
        x += v * t + 0.5 * a * t * t + phase_j * t * t * t / 6.0
        v += a * t + 0.5 * phase_j * t * t
        a += phase_j * t
        left -= t
        if left <= 0.0:
            break
    return x, v, a


class TakeoffHandling:
    """Spool-up and thrust ramp of a take-off (PX4's TakeoffHandling); `state` is a `TakeoffState`."""

    def __init__(self, params: ParameterStore) -> None:
        self.params = params
        self.reset()

    def reset(self) -> None:
        """Disarmed (a vehicle just booted)."""
        self.state = TakeoffState.DISARMED
        self.ramp_progress = 0.0
        self._armed_since_s: float | None = None

    def set_flying(self) -> None:
        """In flight already (a flight that starts in the air, or a mode that skips the take-off)."""
        self.state = TakeoffState.FLIGHT

    @property
    def taken_off(self) -> bool:
        """The ramp has begun: the position controller flies (PX4: takeoff_state >= RAMPUP)."""
        return self.state >= TakeoffState.RAMPUP

    @property
    def flying(self) -> bool:
        """The ramp is over (PX4: takeoff_state == FLIGHT): full tilt, MPC_THR_MIN."""
        return self.state == TakeoffState.FLIGHT

    def update_state(self, armed: bool, landed: bool, want_takeoff: bool, now_s: float) -> None:
        """One position-control cycle of the state machine (Takeoff.cpp, updateTakeoffState).

        `landed`: the land detector says on the ground; `want_takeoff`: the setpoint asks to climb.
        """
        if not armed:
            self._armed_since_s = None
            self.state = TakeoffState.DISARMED
            return
        if self._armed_since_s is None:
            self._armed_since_s = now_s
        state = self.state
        if state == TakeoffState.DISARMED:
            state = TakeoffState.SPOOLUP
        if state == TakeoffState.SPOOLUP and now_s - self._armed_since_s >= self.params.get("COM_SPOOLUP_TIME"):
            state = TakeoffState.READY_FOR_TAKEOFF
        if state == TakeoffState.READY_FOR_TAKEOFF and want_takeoff:
            state = TakeoffState.RAMPUP
            self.ramp_progress = 0.0
        if state == TakeoffState.RAMPUP and self.ramp_progress >= 1.0:
            state = TakeoffState.FLIGHT
        if state == TakeoffState.FLIGHT and landed:
            state = TakeoffState.READY_FOR_TAKEOFF
        self.state = state

    def update_ramp(self, dt_s: float, desired_up_mps: float) -> float:
        """The upward velocity limit this cycle (Takeoff.cpp, updateRamp): -g / MPC_Z_VEL_P_ACC before the
        ramp, ramping to `desired_up_mps` over MPC_TKO_RAMP_T, then `desired_up_mps`."""
        init = -STANDARD_GRAVITY_MPS2 / max(self.params.get("MPC_Z_VEL_P_ACC"), 0.01)
        if self.state < TakeoffState.RAMPUP:
            return init
        if self.state == TakeoffState.RAMPUP:
            ramp_s = self.params.get("MPC_TKO_RAMP_T")
            self.ramp_progress = self.ramp_progress + dt_s / ramp_s if ramp_s > dt_s else 1.0
            if self.ramp_progress < 1.0:
                return init + self.ramp_progress * (desired_up_mps - init)
        return desired_up_mps


class TakeoffClimb:
    """The vertical velocity of an AUTO_TAKEOFF climb (FlightTaskAuto's take-off trajectory), NED (+ down)."""

    def __init__(self, params: ParameterStore) -> None:
        self.params = params
        self.hold()

    def hold(self) -> None:
        """Not taken off yet: the trajectory restarts at TAKEOFF_START_DOWN_MPS, no acceleration."""
        self.velocity_mps = TAKEOFF_START_DOWN_MPS
        self.acceleration_mps2 = 0.0

    def limits(self) -> tuple[float, float, float]:
        """(climb speed, acceleration, jerk) of the take-off: MPC_TKO_SPEED, MPC_TKO_SPEED / MPC_TKO_RAMP_T
        (at most ACC_UP_MAX_MPS2), MPC_JERK_AUTO."""
        p = self.params
        speed, ramp_s = p.get("MPC_TKO_SPEED"), p.get("MPC_TKO_RAMP_T")
        accel = min(ACC_UP_MAX_MPS2, speed / ramp_s) if ramp_s > 0.0 else ACC_UP_MAX_MPS2
        return speed, accel, p.get("MPC_JERK_AUTO")

    def wanted_up_mps(self, height_to_go_m: float) -> float:
        """The unsmoothed climb rate towards a target `height_to_go_m` above (PositionSmoothing's velocity
        target: MPC_TKO_SPEED, less near the target so that the brake stops there)."""
        speed, accel, jerk = self.limits()
        if height_to_go_m <= 0.0:
            return 0.0
        return min(speed, max_speed_from_distance(jerk, accel, height_to_go_m))

    def wants_takeoff(self, height_to_go_m: float) -> bool:
        """FlightTaskAuto's want_takeoff: the unsmoothed velocity climbs faster than TAKEOFF_WANTED_UP_MPS."""
        return self.wanted_up_mps(height_to_go_m) > TAKEOFF_WANTED_UP_MPS

    def step(self, height_to_go_m: float, dt_s: float) -> float:
        """Advance one cycle of `dt_s` towards the climb rate for `height_to_go_m`; the new velocity (NED)."""
        _, accel, jerk = self.limits()
        target = -self.wanted_up_mps(height_to_go_m)
        v, a = self.velocity_mps, self.acceleration_mps2
        dv = target - v
        # The acceleration that still lets the jerk limit bring it to zero as the velocity arrives.
        a_wanted = math.copysign(min(accel, math.sqrt(2.0 * jerk * abs(dv))), dv)
        step = jerk * dt_s
        a += max(-step, min(step, a_wanted - a))
        v_next = v + a * dt_s
        if (target - v_next) * dv <= 0.0:  # arrived (or would pass it): stay on the target
            v_next, a = target, 0.0
        self.velocity_mps, self.acceleration_mps2 = v_next, a
        return v_next


class HoldApproach:
    """Hold's climb of the take-off's last NAV_MC_ALT_RAD: FlightTaskAuto's jerk-limited vertical trajectory
    (PositionSmoothing's z axis) after the navigator has switched from the take-off to Hold.

    It starts from the take-off trajectory's state (its height, which during the take-off is the vehicle's,
    its vertical velocity and acceleration) and flies to `target_z_m` (NED) with Hold's limits: towards a
    target above, at most MPC_Z_VEL_MAX_UP and ACC_UP_MAX_MPS2; below, MPC_Z_VEL_MAX_DN and ACC_DOWN_MAX_MPS2;
    jerk MPC_JERK_AUTO. The speed it aims for is the braking curve's for the distance left
    (`max_speed_from_distance`, arriving at rest), so it slows to the target without overshooting it; PX4's
    VelocitySmoothing (`velocity_smoothing_step`) follows that speed, recomputed every cycle.
    """

    def __init__(self, params: ParameterStore, z_m: float, velocity_mps: float, acceleration_mps2: float,
                 target_z_m: float) -> None:
        self.params = params
        self.z_m = float(z_m)
        self.velocity_mps = float(velocity_mps)
        self.acceleration_mps2 = float(acceleration_mps2)
        self.target_z_m = float(target_z_m)

    @property
    def arrived(self) -> bool:
        """Within APPROACH_DONE_M of the target and slower than APPROACH_DONE_MPS."""
        return abs(self.z_m - self.target_z_m) < APPROACH_DONE_M and abs(self.velocity_mps) < APPROACH_DONE_MPS

    def step(self, dt_s: float) -> tuple[float, float, float]:
        """Advance one cycle of `dt_s`; the trajectory's (height, vertical velocity, vertical acceleration), NED."""
        p = self.params
        jerk = p.get("MPC_JERK_AUTO")
        to_go_m = self.z_m - self.target_z_m  # > 0: the target is above
        if to_go_m > 0.0:
            accel = ACC_UP_MAX_MPS2
            wanted = -min(p.get("MPC_Z_VEL_MAX_UP"), max_speed_from_distance(jerk, accel, to_go_m))
        else:
            accel = ACC_DOWN_MAX_MPS2
            wanted = min(p.get("MPC_Z_VEL_MAX_DN"), max_speed_from_distance(jerk, accel, -to_go_m))
        self.z_m, self.velocity_mps, self.acceleration_mps2 = velocity_smoothing_step(
            self.z_m, self.velocity_mps, self.acceleration_mps2, wanted, accel, jerk, dt_s)
        return self.z_m, self.velocity_mps, self.acceleration_mps2
