"""The commander: arming, nav states and mode switching, failsafes and auto-disarm, as PX4's commander does.

PX4's commander module owns vehicle_status: the arming state, the nav state (the mode, with PX4's numbers
and custom-mode (main, sub) pairs), the failsafe flag; it answers the arming and mode commands and acts
when something goes wrong. This one, simplified:
* boots disarmed in AUTO_LOITER (Hold); implements ALTCTL, POSCTL, AUTO_LOITER, AUTO_TAKEOFF, AUTO_LAND and
  OFFBOARD (`set_px4_mode` answers UNSUPPORTED or DENIED for the others, as PX4 does for unknown ones);
* pre-arm checks: a valid position estimate, landed, not crashed, inside the geofence (PX4's pre-arm
  geofence check with GF_ACTION enabled), and in OFFBOARD a fresh setpoint; `force` skips them (not the
  crash); disarming in the air needs force;
* auto-disarm COM_DISARM_LAND s after landing, COM_DISARM_PRFLT s after arming without take-off;
* offboard entry needs a setpoint younger than COM_OF_LOSS_T and a valid velocity; a stream gap of
  COM_OF_LOSS_T triggers COM_OBL_RC_ACT (position, altitude, land, hold; 6 and 7 disarm);
* leaving the geofence (predicted, as GF_PREDICT: where braking at MPC_ACC_HOR would stop) triggers
  GF_ACTION (2 Hold, 5 Land; 1 only warns);
* a failsafe action taken sets `failsafe` until the user commands a mode or the vehicle disarms (PX4's
  vehicle_status.failsafe; HEARTBEAT then reports MAV_STATE_CRITICAL);
* a crash (`sim.autopilot.crash` detects it) disarms: "Crash detected" (MAV_SEVERITY_CRITICAL);
* DO_REPOSITION switches to Hold (with the mode flag) and hands the target to the navigator.
Each mode entry is told to the navigator (`Navigator.on_mode_entry`), which sets the mode's targets.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from enum import IntEnum
from typing import TYPE_CHECKING

from sim.autopilot.config import AutopilotConfig
from sim.autopilot.estimator import StateEstimator
from sim.autopilot.land_detector import LandDetector, LandedState
from sim.autopilot.mavlink_log import Severity, StatusLog
from sim.autopilot.params import ParameterStore
from sim.mavlink.px4 import (
    PX4_MAIN_ACRO,
    PX4_MAIN_ALTCTL,
    PX4_MAIN_AUTO,
    PX4_MAIN_MANUAL,
    PX4_MAIN_OFFBOARD,
    PX4_MAIN_POSCTL,
    PX4_MAIN_RATTITUDE,
    PX4_MAIN_STABILIZED,
    PX4_SUB_AUTO_LAND,
    PX4_SUB_AUTO_LOITER,
    PX4_SUB_AUTO_MISSION,
    PX4_SUB_AUTO_READY,
    PX4_SUB_AUTO_RTL,
    PX4_SUB_AUTO_TAKEOFF,
    px4_custom_mode,
)
from sim.world.frames import ned_to_mission
from sim.world.geofence import Geofence

if TYPE_CHECKING:  # for annotations only: the navigator imports NavState from here, the intake the navigator
    from sim.autopilot.navigator import Navigator
    from sim.autopilot.offboard import OffboardIntake


class NavState(IntEnum):
    """PX4 vehicle_status nav_state numbers of the modes (not all are implemented, see set_px4_mode)."""

    MANUAL = 0
    ALTCTL = 1
    POSCTL = 2
    AUTO_MISSION = 3
    AUTO_LOITER = 4
    AUTO_RTL = 5
    ACRO = 10
    OFFBOARD = 14
    STAB = 15
    AUTO_TAKEOFF = 17
    AUTO_LAND = 18

    @property
    def px4_main_mode(self) -> int:
        """PX4 custom_mode main mode of this nav state (sim.mavlink.px4.Px4MainMode numbers)."""
        return PX4_MODES[self][0]

    @property
    def px4_sub_mode(self) -> int:
        """PX4 custom_mode sub mode of this nav state (sim.mavlink.px4.Px4AutoSubMode numbers for AUTO), else 0."""
        return PX4_MODES[self][1]

    @property
    def px4_custom_mode(self) -> int:
        """HEARTBEAT custom_mode as PX4 packs it: main << 16 | sub << 24."""
        return px4_custom_mode(*PX4_MODES[self])


PX4_MODES: dict[NavState, tuple[int, int]] = {
    NavState.MANUAL: (PX4_MAIN_MANUAL, 0), NavState.ALTCTL: (PX4_MAIN_ALTCTL, 0),
    NavState.POSCTL: (PX4_MAIN_POSCTL, 0), NavState.AUTO_MISSION: (PX4_MAIN_AUTO, PX4_SUB_AUTO_MISSION),
    NavState.AUTO_LOITER: (PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER), NavState.AUTO_RTL: (PX4_MAIN_AUTO, PX4_SUB_AUTO_RTL),
    NavState.ACRO: (PX4_MAIN_ACRO, 0), NavState.OFFBOARD: (PX4_MAIN_OFFBOARD, 0),
    NavState.STAB: (PX4_MAIN_STABILIZED, 0), NavState.AUTO_TAKEOFF: (PX4_MAIN_AUTO, PX4_SUB_AUTO_TAKEOFF),
    NavState.AUTO_LAND: (PX4_MAIN_AUTO, PX4_SUB_AUTO_LAND),
}
"""nav_state -> (main, sub), as PX4's get_px4_custom_mode (px4_custom_mode.h) maps them."""
IMPLEMENTED_NAV_STATES = (NavState.ALTCTL, NavState.POSCTL, NavState.AUTO_LOITER, NavState.AUTO_TAKEOFF,
                          NavState.AUTO_LAND, NavState.OFFBOARD)
"""The modes this commander can fly; `set_px4_mode` answers UNSUPPORTED for the others."""
OFFBOARD_LOSS_TARGETS = {0: NavState.POSCTL, 1: NavState.ALTCTL, 4: NavState.AUTO_LAND}
"""COM_OBL_RC_ACT -> the mode it switches to (any other non-disarming value: Hold)."""
OFFBOARD_LOSS_DISARM_ACTIONS = (6, 7)
"""COM_OBL_RC_ACT values that disarm (PX4's terminate and disarm)."""
GF_ACTION_HOLD = 2
GF_ACTION_LAND = 5


class CommandResult(IntEnum):
    """MAVLink MAV_RESULT."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4


class Commander:
    """vehicle_status (armed, nav state, failsafe, crashed) and the commands and checks that change it."""

    def __init__(self, config: AutopilotConfig, params: ParameterStore, geofence: Geofence, log: StatusLog,
                 navigator: Navigator, land_detector: LandDetector, offboard: OffboardIntake,
                 clock: Callable[[], float], on_armed: Callable[[], None], on_disarmed: Callable[[], None]) -> None:
        """`clock` gives the simulated time; `on_armed` / `on_disarmed` are called as the arming state changes
        (the controllers reset, the motors stop), before the status text."""
        self.config = config
        self.params = params
        self.geofence = geofence
        self.log = log
        self.navigator = navigator
        self.land_detector = land_detector
        self.offboard = offboard
        self._clock = clock
        self._on_armed = on_armed
        self._on_disarmed = on_disarmed
        self.reset()

    def reset(self) -> None:
        """Disarmed on the ground, in Hold, nothing in force (a vehicle just booted)."""
        self.armed = False
        self.crashed = False
        self.nav_state = NavState.AUTO_LOITER
        self.failsafe = False
        """A failsafe action is in force (PX4's vehicle_status.failsafe): set when the offboard-loss or
        geofence failsafe acts, cleared by the user's next mode command or by disarming."""
        self.armed_since_s = 0.0
        self.inside_fence = True
        """The estimate was inside the geofence at the last check (the action is taken on leaving it)."""

    def start_airborne(self, now_s: float, estimator: StateEstimator) -> None:
        """Armed at `now_s`, in OFFBOARD (a flight that starts in the air: the policy env's episode start)."""
        self.armed = True
        self.armed_since_s = now_s
        self.nav_state = NavState.OFFBOARD
        self.inside_fence = self.predicted_inside_fence(estimator)

    # ---------------------------------------------------------------------------------------------
    # Arming
    # ---------------------------------------------------------------------------------------------
    def arm(self, estimator: StateEstimator, force: bool = False) -> CommandResult:
        """Arm (MAV_CMD_COMPONENT_ARM_DISARM p1=1); checks skipped with force (p2 = 21196)."""
        if self.armed:
            return CommandResult.ACCEPTED
        if self.crashed:
            self.log.say(Severity.CRITICAL, "Arming denied: vehicle crashed")
            return CommandResult.DENIED
        if not force:
            if not estimator.position_valid:
                self.log.say(Severity.CRITICAL, "Arming denied: no valid position estimate")
                return CommandResult.DENIED
            if self.land_detector.state != LandedState.ON_GROUND:
                self.log.say(Severity.CRITICAL, "Arming denied: vehicle not landed")
                return CommandResult.DENIED
            if not self.geofence.contains(ned_to_mission(estimator.pos)):
                # PX4's pre-arm geofence check (GF_ACTION enabled): no arming where the fence would act at once.
                self.log.say(Severity.CRITICAL, "Arming denied: vehicle outside geofence")
                return CommandResult.DENIED
            if self.nav_state == NavState.OFFBOARD and not self.offboard.fresh(self._clock()):
                self.log.say(Severity.CRITICAL, "Arming denied: no offboard setpoint")
                return CommandResult.DENIED
        self.armed = True
        self.armed_since_s = self._clock()
        self._on_armed()
        self.navigator.hold_heading(estimator)
        self.log.say(Severity.INFO, "Armed by external command")
        return CommandResult.ACCEPTED

    def disarm(self, force: bool = False) -> CommandResult:
        """Disarm; in the air only with force (PX4 refuses otherwise)."""
        if not self.armed:
            return CommandResult.ACCEPTED
        if not force and self.land_detector.state != LandedState.ON_GROUND:
            self.log.say(Severity.CRITICAL, "Disarming denied: not landed")
            return CommandResult.DENIED
        self.do_disarm("Disarmed by external command")
        return CommandResult.ACCEPTED

    def do_disarm(self, text: str, severity: Severity = Severity.INFO) -> None:
        """Disarm now, whatever the state, and say `text` (a failsafe, a crash, auto-disarm, the user)."""
        self.armed = False
        self.failsafe = False
        self._on_disarmed()
        self.log.say(severity, text)

    def crash(self, detail: str) -> None:
        """The vehicle crashed: "Crash detected" (`detail`, what was hit, only to the listener), disarmed."""
        self.crashed = True
        self.log.say(Severity.CRITICAL, "Crash detected", detail)
        if self.armed:
            self.do_disarm("Disarmed by crash", Severity.CRITICAL)

    # ---------------------------------------------------------------------------------------------
    # Modes
    # ---------------------------------------------------------------------------------------------
    def enter(self, state: NavState, estimator: StateEstimator) -> None:
        """Switch to nav state `state` (the navigator sets its targets) and say so."""
        self.navigator.on_mode_entry(state, estimator)
        self.nav_state = state
        self.log.say(Severity.INFO, f"Mode: {state.name}")

    def takeoff(self, estimator: StateEstimator, altitude_m: float | None = None) -> CommandResult:
        """AUTO_TAKEOFF to `altitude_m` above home (None, NaN or infinite: MIS_TAKEOFF_ALT; at least that)."""
        altitude_m = self.navigator.takeoff_altitude(altitude_m)
        if self.crashed or not estimator.position_valid:
            self.log.say(Severity.CRITICAL, "Takeoff denied: no valid position estimate")
            return CommandResult.DENIED
        self.navigator.start_takeoff(altitude_m, estimator)
        self.enter(NavState.AUTO_TAKEOFF, estimator)
        self.failsafe = False  # the user took over (PX4 clears a failsafe on a user mode change)
        return CommandResult.ACCEPTED

    def land(self, estimator: StateEstimator) -> CommandResult:
        """AUTO_LAND at the current position."""
        if self.crashed or not estimator.position_valid:
            return CommandResult.DENIED
        self.enter(NavState.AUTO_LAND, estimator)
        self.failsafe = False
        return CommandResult.ACCEPTED

    def hold(self, estimator: StateEstimator) -> CommandResult:
        """AUTO_LOITER (Hold) at the current position."""
        if self.crashed or not estimator.position_valid:
            return CommandResult.DENIED
        self.enter(NavState.AUTO_LOITER, estimator)
        self.failsafe = False
        return CommandResult.ACCEPTED

    def set_px4_mode(self, estimator: StateEstimator, main_mode: int, sub_mode: int = 0) -> CommandResult:
        """Switch mode by PX4 custom mode numbers (DO_SET_MODE p2, p3 / SET_MODE)."""
        target = None
        for state, (main, sub) in PX4_MODES.items():
            if main == main_mode and (main != PX4_MAIN_AUTO or sub == sub_mode):
                target = state
                break
        if target is None:
            if main_mode == PX4_MAIN_AUTO and sub_mode == PX4_SUB_AUTO_READY:
                return CommandResult.UNSUPPORTED
            known = main_mode in range(PX4_MAIN_MANUAL, PX4_MAIN_RATTITUDE + 1)
            return CommandResult.DENIED if known else CommandResult.UNSUPPORTED
        if target not in IMPLEMENTED_NAV_STATES:
            return CommandResult.UNSUPPORTED
        if target == self.nav_state:
            self.failsafe = False  # the user asks for the mode it is in: a take-over all the same
            return CommandResult.ACCEPTED
        if target == NavState.AUTO_TAKEOFF:
            return self.takeoff(estimator)
        if target == NavState.OFFBOARD:
            if not self.offboard.fresh(self._clock()):
                self.log.say(Severity.CRITICAL, "Switching to Offboard is currently not possible: no setpoint")
                return CommandResult.TEMPORARILY_REJECTED
            if not estimator.velocity_valid:
                self.log.say(Severity.CRITICAL, "Switching to Offboard is currently not possible: no velocity")
                return CommandResult.TEMPORARILY_REJECTED
        elif not estimator.position_valid:
            return CommandResult.TEMPORARILY_REJECTED
        self.enter(target, estimator)
        self.failsafe = False
        return CommandResult.ACCEPTED

    def reposition(self, estimator: StateEstimator, position_ned_m: tuple[float, float, float],
                   yaw_rad: float = math.nan, speed_mps: float = math.nan, change_mode: bool = True) -> CommandResult:
        """MAV_CMD_DO_REPOSITION as PX4 runs it: fly to `position_ned_m` and hold there.

        `change_mode` (param2 bit MAV_DO_REPOSITION_FLAGS_CHANGE_MODE) switches to Hold first; without it
        the command acts only in Hold (PX4's navigator runs the reposition in its loiter mode) and is
        accepted without effect in other modes, as PX4's commander acknowledges it. NaN components keep
        the current hold point's (all three NaN and no yaw: brake and hold here, PX4's pause). `yaw_rad`
        NaN keeps the heading; `speed_mps` NaN or <= 0 is `reposition_speed_mps` (PX4's MPC_XY_CRUISE),
        at most MPC_XY_VEL_MAX. Disarmed or on the ground nothing moves (PX4 ignores the target then).
        A target outside the geofence, or too low to hover, is DENIED with a STATUSTEXT (PX4 acknowledges
        and then ignores it with that text; the SITL tells the client).
        """
        try:
            goal = [float(c) for c in position_ned_m]
            yaw, speed = float(yaw_rad), float(speed_mps)
        except (TypeError, ValueError):
            return CommandResult.DENIED
        if len(goal) != 3 or any(math.isinf(c) for c in goal) or math.isinf(yaw) or math.isinf(speed):
            return CommandResult.DENIED
        if self.crashed or not estimator.position_valid:
            return CommandResult.TEMPORARILY_REJECTED
        nav = self.navigator
        in_hold = self.nav_state == NavState.AUTO_LOITER
        pause = all(c != c for c in goal) and yaw != yaw
        flying = self.armed and self.land_detector.state != LandedState.ON_GROUND
        if flying and not pause and (change_mode or in_hold):
            # Check the target before anything changes: a DENIED command has no effect at all.
            here = nav.hold_target if in_hold and nav.hold_target is not None else tuple(estimator.pos)
            if not nav.reposition_target_ok(tuple(g if g == g else float(h)
                                                  for g, h in zip(goal, here, strict=True))):
                return CommandResult.DENIED
        if change_mode:
            if not in_hold:
                self.enter(NavState.AUTO_LOITER, estimator)
            self.failsafe = False
        elif not in_hold:
            return CommandResult.ACCEPTED
        if not flying:
            return CommandResult.ACCEPTED
        if pause:
            self.enter(NavState.AUTO_LOITER, estimator)  # brake, hold where the vehicle stops
            return CommandResult.ACCEPTED
        nav.start_reposition(goal, yaw, speed, estimator)
        return CommandResult.ACCEPTED

    # ---------------------------------------------------------------------------------------------
    # The commander cycle (position-loop rate)
    # ---------------------------------------------------------------------------------------------
    def update(self, estimator: StateEstimator, collective_thrust: float, period_s: float) -> None:
        """One cycle of `period_s`: offboard-loss and geofence failsafes, the land detector (with the thrust
        of the current attitude setpoint), auto-disarm, take-off completion."""
        if not self.armed:
            return
        e = estimator
        now = self._clock()
        p = self.params
        # Offboard loss failsafe.
        if self.nav_state == NavState.OFFBOARD and not self.offboard.fresh(now):
            action = int(p.get("COM_OBL_RC_ACT"))
            target = OFFBOARD_LOSS_TARGETS.get(action, NavState.AUTO_LOITER)
            self.log.say(Severity.CRITICAL, "Failsafe activated: no offboard signal")
            if action in OFFBOARD_LOSS_DISARM_ACTIONS:
                self.do_disarm("Failsafe: offboard loss, disarming", Severity.CRITICAL)
                return
            self.enter(target, e)
            self.failsafe = True
        # Geofence: the estimate leaving the container's inner fence.
        inside = self.predicted_inside_fence(e)
        if self.inside_fence and not inside:
            action = int(p.get("GF_ACTION"))
            if action >= 1:
                self.log.say(Severity.CRITICAL, "Geofence violated")
            if action == GF_ACTION_HOLD and self.nav_state not in (NavState.AUTO_LOITER, NavState.AUTO_LAND):
                self.enter(NavState.AUTO_LOITER, e)
            elif action == GF_ACTION_LAND and self.nav_state != NavState.AUTO_LAND:
                self.enter(NavState.AUTO_LAND, e)
            if action in (GF_ACTION_HOLD, GF_ACTION_LAND):
                self.failsafe = True
        self.inside_fence = inside
        # The land detector runs here, after the failsafes and before auto-disarm, so that both see it fresh.
        landing = self.nav_state == NavState.AUTO_LAND
        if self.land_detector.update(e, landing, collective_thrust, now, period_s) and landing:
            self.navigator.hold_heading(e)
        # Auto-disarm after landing / before take-off.
        land = self.land_detector
        if land.state == LandedState.ON_GROUND:
            t_land = p.get("COM_DISARM_LAND")
            t_pre = p.get("COM_DISARM_PRFLT")
            if land.landed_since_s > self.armed_since_s and t_land > 0 and now - land.landed_since_s >= t_land:
                self.do_disarm("Disarmed by landing")
            elif land.landed_since_s <= self.armed_since_s and t_pre > 0 and now - self.armed_since_s >= t_pre:
                self.do_disarm("Disarmed: no takeoff after arming")
        # Take-off complete -> loiter at the take-off point.
        if self.nav_state == NavState.AUTO_TAKEOFF and self.navigator.takeoff_reached(e):
            self.log.say(Severity.INFO, "Takeoff complete")
            self.enter(NavState.AUTO_LOITER, e)
            self.navigator.hold_at_takeoff_point(e)

    def predicted_inside_fence(self, estimator: StateEstimator) -> bool:
        """Whether the vehicle would stop inside the geofence if it braked now at MPC_ACC_HOR (GF_PREDICT)."""
        pos, vel = estimator.pos, estimator.vel
        acc = self.params.get("MPC_ACC_HOR")
        t_stop = math.hypot(vel[0], vel[1]) / (2.0 * acc)
        vz_up = min(0.0, vel[2])
        p = (pos[0] + vel[0] * t_stop, pos[1] + vel[1] * t_stop, pos[2] + vz_up * abs(vz_up) / (2.0 * acc))
        return self.geofence.contains(ned_to_mission(p))
