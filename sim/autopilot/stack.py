"""The simulated PX4 autopilot: commander (arming, modes, failsafes, geofence, crash) over the vehicle.

`Autopilot` owns the JSBSim vehicle, its sensors, the estimator and the controller, and steps them in
lockstep (`step()` = one physics tick of `dt_s`). Its API is the one in docs/sitl-design.md: the
MAVLink endpoint and the Gymnasium env drive it the same way. Positions are PX4 local NED with home at
the mission origin; the vehicle publishes its estimate, never the truth.

PX4 behaviour reproduced (commander + navigator + flight tasks, simplified):
* nav states with PX4's numbers and custom-mode (main, sub) pairs; boot in AUTO_LOITER (Hold);
* arming needs a valid position estimate, the vehicle landed and not crashed (or force);
  auto-disarm COM_DISARM_LAND s after landing, COM_DISARM_PRFLT s after arming without take-off;
* take-off climbs at MPC_TKO_SPEED to MIS_TAKEOFF_ALT (or the given altitude), then loiters there;
* hold brakes (MPC_ACC_HOR) and keeps the position; position mode with centred sticks does the same;
* land descends at MPC_LAND_SPEED, detects touchdown from the estimate and the thrust, disarms;
* offboard accepts SET_POSITION_TARGET_LOCAL_NED and SET_ATTITUDE_TARGET as PX4 interprets them;
  entry needs a setpoint younger than COM_OF_LOSS_T; a stream gap of COM_OF_LOSS_T triggers
  COM_OBL_RC_ACT; bad setpoints (NaN, out of range, unsupported mask/frame) are refused and counted;
* leaving the geofence (the mission container shrunk by `geofence_margin_m`) triggers GF_ACTION, and
  arming outside it is denied (PX4's pre-arm geofence check);
* a failsafe action taken (offboard loss, geofence) sets `failsafe` until the user commands a mode or
  the vehicle disarms (PX4's vehicle_status.failsafe; HEARTBEAT then reports MAV_STATE_CRITICAL);
* DO_REPOSITION (`reposition`) in Hold glides the hold point to a new position, as PX4's navigator does;
* touching an obstacle or wall (exact geometry, every physics step), or hitting the floor hard or on
  its side, crashes the vehicle: disarmed, "Crash detected" (MAV_SEVERITY_CRITICAL), logged.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum

import numpy as np
from numpy.typing import ArrayLike

from sim.autopilot.controller import (
    AttitudeControl,
    AttitudeSetpoint,
    InnerLoop,
    MixerConfig,
    PositionControl,
    RateControl,
    TrajectorySetpoint,
    thrust_to_attitude,
)
from sim.autopilot.estimator import EstimatorConfig, StateEstimator, VehicleEstimate
from sim.autopilot.params import ParameterStore
from sim.mavlink.px4 import (
    AT_IGNORE_ATTITUDE,
    AT_IGNORE_PITCH_RATE,
    AT_IGNORE_ROLL_RATE,
    AT_IGNORE_THROTTLE,
    AT_IGNORE_YAW_RATE,
    MAV_FRAME_BODY_NED,
    MAV_FRAME_BODY_OFFSET_NED,
    MAV_FRAME_LOCAL_NED,
    MAV_FRAME_LOCAL_OFFSET_NED,
    POSITION_TARGET_FRAMES,
    PT_FORCE_SET,
    PT_IGNORE_AX,
    PT_IGNORE_AY,
    PT_IGNORE_AZ,
    PT_IGNORE_VX,
    PT_IGNORE_VY,
    PT_IGNORE_VZ,
    PT_IGNORE_X,
    PT_IGNORE_Y,
    PT_IGNORE_YAW,
    PT_IGNORE_YAW_RATE,
    PT_IGNORE_Z,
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
from sim.vehicle.quadrotor import QuadrotorVehicle, VehicleConfig, VehicleTruth
from sim.vehicle.sensors import BatteryState, GpsSample, ImuSample, SensorConfig, SensorNoise, SensorSuite
from sim.world.frames import GeodeticPoint, mission_to_ned, ned_to_mission
from sim.world.geofence import GEOFENCE_MARGIN_M, Geofence
from sim.world.mission import Mission
from sim.world.truth_log import TruthLogWriter

NAN = math.nan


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
        return _PX4_MODES[self][0]

    @property
    def px4_sub_mode(self) -> int:
        """PX4 custom_mode sub mode of this nav state (sim.mavlink.px4.Px4AutoSubMode numbers for AUTO), else 0."""
        return _PX4_MODES[self][1]

    @property
    def px4_custom_mode(self) -> int:
        """HEARTBEAT custom_mode as PX4 packs it: main << 16 | sub << 24."""
        return px4_custom_mode(*_PX4_MODES[self])


# nav_state -> (main, sub), as PX4's get_px4_custom_mode (px4_custom_mode.h) maps them.
_PX4_MODES = {
    NavState.MANUAL: (PX4_MAIN_MANUAL, 0), NavState.ALTCTL: (PX4_MAIN_ALTCTL, 0),
    NavState.POSCTL: (PX4_MAIN_POSCTL, 0), NavState.AUTO_MISSION: (PX4_MAIN_AUTO, PX4_SUB_AUTO_MISSION),
    NavState.AUTO_LOITER: (PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER), NavState.AUTO_RTL: (PX4_MAIN_AUTO, PX4_SUB_AUTO_RTL),
    NavState.ACRO: (PX4_MAIN_ACRO, 0), NavState.OFFBOARD: (PX4_MAIN_OFFBOARD, 0),
    NavState.STAB: (PX4_MAIN_STABILIZED, 0), NavState.AUTO_TAKEOFF: (PX4_MAIN_AUTO, PX4_SUB_AUTO_TAKEOFF),
    NavState.AUTO_LAND: (PX4_MAIN_AUTO, PX4_SUB_AUTO_LAND),
}
_IMPLEMENTED = (NavState.ALTCTL, NavState.POSCTL, NavState.AUTO_LOITER, NavState.AUTO_TAKEOFF,
                NavState.AUTO_LAND, NavState.OFFBOARD)


class LandedState(IntEnum):
    """MAVLink MAV_LANDED_STATE."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


class CommandResult(IntEnum):
    """MAVLink MAV_RESULT."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4


class Severity(IntEnum):
    """MAVLink MAV_SEVERITY."""

    EMERGENCY = 0
    ALERT = 1
    CRITICAL = 2
    ERROR = 3
    WARNING = 4
    NOTICE = 5
    INFO = 6
    DEBUG = 7


@dataclass(frozen=True)
class AutopilotConfig:
    """Commander settings that are not PX4 parameters (units in the names)."""

    position_loop_divider: int = 5
    """Position control and commander logic run every this many physics steps (50 Hz at 250 Hz)."""
    idle_thrust: float = 0.05
    """Rotor thrust fraction while armed on the ground (PX4 spins armed motors at idle)."""
    geofence_margin_m: float = GEOFENCE_MARGIN_M
    """The fence is the container shrunk by this much on its walls and ceiling (sim.world.geofence, where the
    mission checker takes the room a route needs inside it from)."""
    max_setpoint_position_m: float = 10_000.0
    max_setpoint_velocity_mps: float = 50.0
    max_setpoint_acceleration_mps2: float = 50.0
    max_setpoint_yaw_rate_radps: float = 20.0
    takeoff_acceptance_m: float = 0.2
    """Take-off is complete (switch to loiter) within this height of the target."""
    landed_speed_mps: float = 0.25
    """Land detector: vertical speed below this ..."""
    landed_thrust_ratio: float = 0.8
    """... and collective thrust below this fraction of hover thrust ..."""
    landed_time_s: float = 0.5
    """... for this long means landed."""
    floor_crash_speed_mps: float = 3.0
    """Touching the floor faster than this (vertical) is a crash."""
    floor_crash_tilt_rad: float = math.radians(60.0)
    """Resting on the floor tilted more than this is a crash (tipped over)."""
    truth_log_rate_hz: float = 50.0
    airborne_reset_time_s: float = 1.0
    """Time since boot at which `reset_airborne` puts the vehicle in the air: after the first GPS fix,
    as if it had taken off earlier, so that GPS fixes arrive at their normal cadence from the start."""
    reposition_speed_mps: float = 5.0
    """Horizontal speed of a DO_REPOSITION that gives none (PX4's MPC_XY_CRUISE default, 5 m/s)."""
    reposition_brake_fraction: float = 0.5
    """A reposition ramps up at MPC_ACC_HOR and brakes at this fraction of it (tuned: the goal is
    overshot by under 0.2 m after a 5 m/s glide; PX4 shapes the same move with its jerk limit)."""


@dataclass
class _Reposition:
    """A DO_REPOSITION under way: the hold point moves to `goal_ned_m`, ramping its speed at MPC_ACC_HOR."""

    goal_ned_m: tuple[float, float, float]
    speed_mps: float
    """Horizontal cruise speed."""
    horizontal_mps: float = 0.0
    vertical_mps: float = 0.0
    """Current speeds of the moving hold point (the trapezoid's state)."""


@dataclass
class _Offboard:
    """The newest accepted offboard setpoint."""

    time_s: float = -math.inf
    trajectory: TrajectorySetpoint | None = None
    attitude: AttitudeSetpoint | None = None


class Autopilot:
    """The simulated PX4 multicopter (see the module docstring and docs/sitl-design.md)."""

    def __init__(self, mission: Mission, *, seed: int = 0, noise: SensorNoise | None = None,
                 params: dict[str, float] | None = None, start_ned_m: ArrayLike | None = None,
                 truth_log: TruthLogWriter | None = None, config: AutopilotConfig | None = None,
                 vehicle_config: VehicleConfig | None = None, sensor_config: SensorConfig | None = None,
                 estimator_config: EstimatorConfig | None = None, start_yaw_rad: float = 0.0) -> None:
        """Put the vehicle disarmed on the floor at `start_ned_m` (default: below the route start)."""
        self.mission = mission
        self.config = config or AutopilotConfig()
        self.params = ParameterStore(params)
        if start_ned_m is None:
            sx, sy, _ = mission.route.start
            start_ned_m = mission_to_ned((sx, sy, 0.0))
        self.noise = noise if noise is not None else SensorNoise()
        self.vehicle = QuadrotorVehicle(vehicle_config, start_ned_m, start_yaw_rad)
        self.home: GeodeticPoint = mission.home.geodetic()
        self.sensors = SensorSuite(self.vehicle, self.home, seed, self.noise, sensor_config)
        self.estimator = StateEstimator(self.vehicle, self.sensors, self.noise, estimator_config)
        self._pos_ctl = PositionControl(self.params)
        self._att_ctl = AttitudeControl(self.params)
        self._rate_ctl = RateControl(self.params)
        self._mixer = MixerConfig(idle_thrust=self.config.idle_thrust)
        self._inner = InnerLoop(self._att_ctl, self._rate_ctl, self._mixer)
        self._rotor_cmd = np.zeros(4)  # the inner loop's output, handed to the vehicle every step
        self._scene = _load_scene(mission)
        self.truth_log = truth_log

        self.dt_s = self.vehicle.dt_s
        self._log_period = max(1, round(1.0 / (self.config.truth_log_rate_hz * self.dt_s)))
        self._reset_commander()
        self.geofence = Geofence.of_container(mission.container, self.config.geofence_margin_m)

    def _reset_commander(self) -> None:
        """Commander, mode and offboard state of a vehicle just booted: disarmed on the ground, in Hold."""
        self.armed = False
        self.crashed = False
        self.nav_state = NavState.AUTO_LOITER
        self.landed_state = LandedState.ON_GROUND
        self.rejected_setpoints = 0
        self._status: deque[tuple[int, str]] = deque(maxlen=256)
        self._offboard = _Offboard()
        self._step_count = 0
        self._hold_target: tuple[float, float, float] | None = None
        self._yaw_sp = self.vehicle.yaw_rad
        self._takeoff_target_z = 0.0
        self._takeoff_xy = (0.0, 0.0)
        self._land_xy = (0.0, 0.0)
        self._landed_timer_s = 0.0
        self._landed_since_s = 0.0
        self._armed_since_s = 0.0
        self._inside_fence = True
        self._att_sp = AttitudeSetpoint((1.0, 0.0, 0.0, 0.0), 0.0)
        self._yaw_rate_ff = 0.0
        self._motors_idle = True
        self._collision_clear_m = -1.0
        self._collision_ref = (0.0, 0.0, 0.0)
        self._was_on_ground = True
        self._last_descent_mps = 0.0
        self.failsafe = False
        """A failsafe action is in force (PX4's vehicle_status.failsafe): set when the offboard-loss or
        geofence failsafe acts, cleared by the user's next mode command or by disarming."""
        self._reposition: _Reposition | None = None

    def reset_airborne(self, position_ned_m: ArrayLike, yaw_rad: float, seed: int) -> None:
        """Start a new flight hovering at `position_ned_m`, heading `yaw_rad`: armed, in OFFBOARD, converged.

        For the policy env (one episode per call, no take-off): the same JSBSim instance is reset to a
        level, motionless vehicle with the rotors at hover speed; the sensors and the estimator are
        rebuilt from `seed` (so a seed gives bit-identical flights, whatever flew before) and the
        estimate starts from a GPS fix, as the estimator's first fix initialises it, already valid;
        controller integrators are cleared; the commander is armed, IN_AIR, in OFFBOARD with a
        zero-velocity setpoint holding `yaw_rad`. Time restarts at `config.airborne_reset_time_s`.
        Parameters and the truth log are kept (nothing is written to the log). `sensors` and `estimator`
        are new objects afterwards: hold the Autopilot, not them, across resets.
        Raises ValueError if the position is not finite, outside the geofence or touching an obstacle.
        """
        start = [float(c) for c in position_ned_m]
        if len(start) != 3 or not all(math.isfinite(c) for c in start):
            raise ValueError(f"reset_airborne: position_ned_m = {position_ned_m!r}: give three finite numbers "
                             f"(north, east, down, metres)")
        if not math.isfinite(yaw_rad):
            raise ValueError(f"reset_airborne: yaw_rad = {yaw_rad!r} must be finite")
        x, y, z = (float(c) for c in ned_to_mission(start))
        z0 = self.vehicle.config.rest_height_m + self.vehicle.config.collision_radius_m
        if not (self.geofence.contains((x, y, z)) and z0 <= z):
            raise ValueError(f"reset_airborne: mission-frame start ({x:.3f}, {y:.3f}, {z:.3f}) m is outside the "
                             f"geofence ({self.geofence.describe()}, z >= {z0:.3f} m); start inside it")
        radius = self.vehicle.config.collision_radius_m
        if self._scene is not None and self._scene.distance((x, y, z)) <= radius:
            raise ValueError(f"reset_airborne: mission-frame start ({x:.3f}, {y:.3f}, {z:.3f}) m is within the "
                             f"collision radius {radius} m of an obstacle; move the start")
        now = self.config.airborne_reset_time_s
        self.vehicle.reset_hovering(start, float(yaw_rad), now)
        self.sensors = SensorSuite(self.vehicle, self.home, seed, self.noise, self.sensors.config)
        self.estimator = StateEstimator(self.vehicle, self.sensors, self.noise, self.estimator.config)
        # The estimator initialises itself from its first GPS fix; take that fix now and start as if it
        # had been fusing for a while, so the estimate is valid at once.
        self.sensors.sample_gps_now()
        self.estimator.start_converged()
        self._pos_ctl.reset()
        self._rate_ctl.reset()

        self._reset_commander()
        hover = self.params.get("MPC_THR_HOVER")
        self.armed = True
        self._armed_since_s = now
        self.nav_state = NavState.OFFBOARD
        self.landed_state = LandedState.IN_AIR
        self._was_on_ground = False
        self._motors_idle = False
        self._yaw_sp = float(yaw_rad)
        self._hold_target = (start[0], start[1], start[2])
        self._att_sp = AttitudeSetpoint(_yaw_quaternion(float(yaw_rad)), hover)
        self._offboard = _Offboard(time_s=now, trajectory=TrajectorySetpoint(
            position_ned_m=(NAN, NAN, NAN), velocity_ned_mps=(0.0, 0.0, 0.0),
            acceleration_ned_mps2=(NAN, NAN, NAN), yaw_rad=float(yaw_rad), yaw_rate_radps=NAN))
        self._inside_fence = self._inside_geofence()

    # ---------------------------------------------------------------------------------------------
    # Published state
    # ---------------------------------------------------------------------------------------------
    @property
    def time_s(self) -> float:
        """Simulated time since boot."""
        return self.vehicle.time_s

    @property
    def estimate(self) -> VehicleEstimate:
        """The vehicle's own estimate (what LOCAL_POSITION_NED / ATTITUDE carry)."""
        return self.estimator.snapshot()

    @property
    def imu(self) -> ImuSample:
        """Newest IMU, magnetometer and barometer readings."""
        return self.sensors.imu

    @property
    def gps(self) -> GpsSample | None:
        """Newest GPS fix, None before the first."""
        return self.sensors.gps

    @property
    def battery(self) -> BatteryState:
        """Battery state."""
        return self.sensors.battery

    @property
    def truth(self) -> VehicleTruth:
        """Ground truth (logs, collision, rewards; never sent as the estimate)."""
        return self.vehicle.truth

    @property
    def hold_position_ned_m(self) -> tuple[float, float, float] | None:
        """Where Hold / position mode keeps the vehicle (NaN on free axes), None before any hold."""
        return self._hold_target

    status_listener: Callable[[float, int, str], None] | None = None
    """Told every status text as it is said: (simulated time s, MAV_SEVERITY, text with its detail, e.g.
    "Crash detected: collision with obstacles[1] (cylinder)"). None (the default, as in the policy env): the
    texts are only queued for `pop_status_texts`. `snakefly sitl` sets its console here (sim/sitl.py)."""

    def pop_status_texts(self) -> list[tuple[int, str]]:
        """(MAV_SEVERITY, text) queued since the last call (the STATUSTEXTs, PX4's wording, no detail)."""
        if not self._status:
            return []
        out = list(self._status)
        self._status.clear()
        return out

    def _say(self, severity: Severity, text: str, detail: str = "") -> None:
        """Queue a status text; the listener also gets `detail` after it (what the short STATUSTEXT leaves out)."""
        self._status.append((int(severity), text))
        if self.status_listener is not None:
            self.status_listener(self.time_s, int(severity), f"{text}: {detail}" if detail else text)

    # ---------------------------------------------------------------------------------------------
    # Stepping
    # ---------------------------------------------------------------------------------------------
    def run_for(self, duration_s: float) -> None:
        """Step for `duration_s` of simulated time (rounded to whole steps)."""
        if not (math.isfinite(duration_s) and duration_s >= 0.0):
            raise ValueError(f"run_for: duration_s = {duration_s!r} must be a finite number >= 0 seconds")
        for _ in range(round(duration_s / self.dt_s)):
            self.step()

    def step(self) -> None:
        """One physics tick: vehicle, sensors, estimator, collision, commander/position (50 Hz), inner loop."""
        self.vehicle.step()
        self.sensors.update(self.armed)
        self.estimator.update()
        self._step_count += 1
        self._check_collision()
        if self._step_count % self.config.position_loop_divider == 0:
            self._commander()
            self._outer_loop(self.config.position_loop_divider * self.dt_s)
        self._inner_loop()
        if self.truth_log is not None and self._step_count % self._log_period == 0:
            self._log_row("")

    def _log_row(self, event: str) -> None:
        assert self.truth_log is not None
        v = self.vehicle
        self.truth_log.write(v.time_s, (v.px_m, v.py_m, v.pz_m), (v.vx_mps, v.vy_mps, v.vz_mps),
                             v.acceleration_ned(), v.quaternion_wxyz(), v.rotor_commands,
                             int(self.nav_state), self.armed, self.crashed, event)

    # ---------------------------------------------------------------------------------------------
    # Commands
    # ---------------------------------------------------------------------------------------------
    def arm(self, force: bool = False) -> CommandResult:
        """Arm (MAV_CMD_COMPONENT_ARM_DISARM p1=1); checks skipped with force (p2 = 21196)."""
        if self.armed:
            return CommandResult.ACCEPTED
        if self.crashed:
            self._say(Severity.CRITICAL, "Arming denied: vehicle crashed")
            return CommandResult.DENIED
        if not force:
            if not self.estimator.position_valid:
                self._say(Severity.CRITICAL, "Arming denied: no valid position estimate")
                return CommandResult.DENIED
            if self.landed_state != LandedState.ON_GROUND:
                self._say(Severity.CRITICAL, "Arming denied: vehicle not landed")
                return CommandResult.DENIED
            if not self.geofence.contains(ned_to_mission(self.estimator.pos)):
                # PX4's pre-arm geofence check (GF_ACTION enabled): no arming where the fence would act at once.
                self._say(Severity.CRITICAL, "Arming denied: vehicle outside geofence")
                return CommandResult.DENIED
            if self.nav_state == NavState.OFFBOARD and not self._offboard_fresh():
                self._say(Severity.CRITICAL, "Arming denied: no offboard setpoint")
                return CommandResult.DENIED
        self.armed = True
        self._armed_since_s = self.time_s
        self._pos_ctl.reset()
        self._rate_ctl.reset()
        self._yaw_sp = self.estimator.euler()[2]
        self._say(Severity.INFO, "Armed by external command")
        return CommandResult.ACCEPTED

    def disarm(self, force: bool = False) -> CommandResult:
        """Disarm; in the air only with force (PX4 refuses otherwise)."""
        if not self.armed:
            return CommandResult.ACCEPTED
        if not force and self.landed_state not in (LandedState.ON_GROUND,):
            self._say(Severity.CRITICAL, "Disarming denied: not landed")
            return CommandResult.DENIED
        self._do_disarm("Disarmed by external command")
        return CommandResult.ACCEPTED

    def _do_disarm(self, text: str, severity: Severity = Severity.INFO) -> None:
        self.armed = False
        self.failsafe = False
        self.vehicle.set_rotor_commands((0.0, 0.0, 0.0, 0.0))
        self._pos_ctl.reset()
        self._rate_ctl.reset()
        self._say(severity, text)

    def takeoff(self, altitude_m: float | None = None) -> CommandResult:
        """AUTO_TAKEOFF to `altitude_m` above home (None, NaN or infinite: MIS_TAKEOFF_ALT).

        As PX4's navigator (takeoff.cpp): an altitude below MIS_TAKEOFF_ALT is raised to it, with the
        STATUSTEXT "Using minimum takeoff altitude" (MAVProxy's `takeoff 3` sends 3 m AMSL, far below home).
        """
        minimum_m = self.params.get("MIS_TAKEOFF_ALT")
        if altitude_m is None or not math.isfinite(altitude_m):
            altitude_m = minimum_m
        elif altitude_m < minimum_m:
            if altitude_m < minimum_m - 0.1:  # PX4 says nothing about a difference under 10 cm
                self._say(Severity.CRITICAL, f"Using minimum takeoff altitude: {minimum_m:.2f} m")
            altitude_m = minimum_m
        if self.crashed or not self.estimator.position_valid:
            self._say(Severity.CRITICAL, "Takeoff denied: no valid position estimate")
            return CommandResult.DENIED
        pos = self.estimator.pos
        self._takeoff_target_z = -float(altitude_m)
        self._takeoff_xy = (pos[0], pos[1])
        self._enter(NavState.AUTO_TAKEOFF)
        self.failsafe = False  # the user took over (PX4 clears a failsafe on a user mode change)
        return CommandResult.ACCEPTED

    def land(self) -> CommandResult:
        """AUTO_LAND at the current position."""
        if self.crashed or not self.estimator.position_valid:
            return CommandResult.DENIED
        self._enter(NavState.AUTO_LAND)
        self.failsafe = False
        return CommandResult.ACCEPTED

    def hold(self) -> CommandResult:
        """AUTO_LOITER (Hold) at the current position."""
        if self.crashed or not self.estimator.position_valid:
            return CommandResult.DENIED
        self._enter(NavState.AUTO_LOITER)
        self.failsafe = False
        return CommandResult.ACCEPTED

    def set_px4_mode(self, main_mode: int, sub_mode: int = 0) -> CommandResult:
        """Switch mode by PX4 custom mode numbers (DO_SET_MODE p2, p3 / SET_MODE)."""
        target = None
        for state, (main, sub) in _PX4_MODES.items():
            if main == main_mode and (main != PX4_MAIN_AUTO or sub == sub_mode):
                target = state
                break
        if target is None:
            if main_mode == PX4_MAIN_AUTO and sub_mode == PX4_SUB_AUTO_READY:
                return CommandResult.UNSUPPORTED
            known = main_mode in range(PX4_MAIN_MANUAL, PX4_MAIN_RATTITUDE + 1)
            return CommandResult.DENIED if known else CommandResult.UNSUPPORTED
        if target not in _IMPLEMENTED:
            return CommandResult.UNSUPPORTED
        if target == self.nav_state:
            self.failsafe = False  # the user asks for the mode it is in: a take-over all the same
            return CommandResult.ACCEPTED
        if target == NavState.AUTO_TAKEOFF:
            return self.takeoff()
        if target == NavState.OFFBOARD:
            if not self._offboard_fresh():
                self._say(Severity.CRITICAL, "Switching to Offboard is currently not possible: no setpoint")
                return CommandResult.TEMPORARILY_REJECTED
            if not self.estimator.velocity_valid:
                self._say(Severity.CRITICAL, "Switching to Offboard is currently not possible: no velocity")
                return CommandResult.TEMPORARILY_REJECTED
        elif not self.estimator.position_valid:
            return CommandResult.TEMPORARILY_REJECTED
        self._enter(target)
        self.failsafe = False
        return CommandResult.ACCEPTED

    def reposition(self, position_ned_m: tuple[float, float, float], yaw_rad: float = NAN,
                   speed_mps: float = NAN, change_mode: bool = True) -> CommandResult:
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
        if self.crashed or not self.estimator.position_valid:
            return CommandResult.TEMPORARILY_REJECTED
        in_hold = self.nav_state == NavState.AUTO_LOITER
        pause = all(c != c for c in goal) and yaw != yaw
        flying = self.armed and self.landed_state != LandedState.ON_GROUND
        if flying and not pause and (change_mode or in_hold):
            # Check the target before anything changes: a DENIED command has no effect at all.
            here = self._hold_target if in_hold and self._hold_target is not None else tuple(self.estimator.pos)
            if not self._reposition_target_ok(tuple(g if g == g else float(h)
                                                    for g, h in zip(goal, here, strict=True))):
                return CommandResult.DENIED
        if change_mode:
            if not in_hold:
                self._enter(NavState.AUTO_LOITER)
            self.failsafe = False
        elif not in_hold:
            return CommandResult.ACCEPTED
        if not flying:
            return CommandResult.ACCEPTED
        if pause:
            self._enter(NavState.AUTO_LOITER)  # brake, hold where the vehicle stops
            return CommandResult.ACCEPTED
        here = self._hold_target if self._hold_target is not None else tuple(self.estimator.pos)
        target = tuple(g if g == g else float(h) for g, h in zip(goal, here, strict=True))
        if yaw == yaw:
            self._yaw_sp = _wrap_pi(yaw)
        cruise = speed if speed == speed and speed > 0.0 else self.config.reposition_speed_mps
        cruise = min(cruise, self.params.get("MPC_XY_VEL_MAX"))
        self._hold_target = (float(here[0]), float(here[1]), float(here[2]))
        previous = self._reposition
        self._reposition = _Reposition((target[0], target[1], target[2]), cruise)
        if previous is not None:  # a new target while gliding: keep the hold point's speed, no jerk to 0
            self._reposition.horizontal_mps = min(previous.horizontal_mps, cruise)
            self._reposition.vertical_mps = previous.vertical_mps
        return CommandResult.ACCEPTED

    def _reposition_target_ok(self, target_ned_m: tuple[float, ...]) -> bool:
        x, y, z = ned_to_mission(target_ned_m)
        z0 = self.vehicle.config.rest_height_m + self.vehicle.config.collision_radius_m
        if not self.geofence.contains((x, y, z)):
            self._say(Severity.CRITICAL, "Reposition is outside geofence")
            return False
        if z < z0:
            self._say(Severity.CRITICAL, f"Reposition denied: {z:.2f} m is below the lowest hover height {z0:.2f} m")
            return False
        return True

    def _reposition_setpoint(self, dt_s: float) -> TrajectorySetpoint:
        """Move the hold point one outer-loop period towards the reposition goal (trapezoidal speed:
        ramp at MPC_ACC_HOR, cruise, brake to stop at the goal); the setpoint carries its velocity."""
        rp = self._reposition
        assert rp is not None and self._hold_target is not None
        acc = self.params.get("MPC_ACC_HOR")
        # Brake more gently than the ramp: the vehicle lags the moving point a little, and a hard stop of
        # the point would make it overshoot the goal.
        brake = self.config.reposition_brake_fraction * acc
        hx, hy, hz = self._hold_target
        gx, gy, gz = rp.goal_ned_m
        dx, dy, dz = gx - hx, gy - hy, gz - hz
        dist_xy = math.hypot(dx, dy)
        v_xy = min(rp.speed_mps, rp.horizontal_mps + acc * dt_s, math.sqrt(2.0 * brake * dist_xy))
        step_xy = min(dist_xy, v_xy * dt_s)
        v_max_z = self.params.get("MPC_Z_V_AUTO_UP") if dz < 0 else self.params.get("MPC_Z_V_AUTO_DN")
        v_z = min(v_max_z, rp.vertical_mps + acc * dt_s, math.sqrt(2.0 * brake * abs(dz)))
        step_z = min(abs(dz), v_z * dt_s)
        ux, uy = (dx / dist_xy, dy / dist_xy) if dist_xy > 0.0 else (0.0, 0.0)
        uz = math.copysign(1.0, dz)
        a_xy, a_z = (v_xy - rp.horizontal_mps) / dt_s, (v_z - rp.vertical_mps) / dt_s
        self._hold_target = (hx + ux * step_xy, hy + uy * step_xy, hz + uz * step_z)
        rp.horizontal_mps, rp.vertical_mps = v_xy, v_z
        if step_xy >= dist_xy and step_z >= abs(dz):
            self._hold_target = rp.goal_ned_m
            self._reposition = None  # arrived: an ordinary hold from now on
            return TrajectorySetpoint(position_ned_m=self._hold_target, yaw_rad=self._yaw_sp)
        # Velocity and acceleration feed-forward of the moving point, so that the vehicle follows it
        # instead of lagging and overshooting at the end.
        return TrajectorySetpoint(position_ned_m=self._hold_target,
                                  velocity_ned_mps=(ux * v_xy, uy * v_xy, uz * v_z),
                                  acceleration_ned_mps2=(ux * a_xy, uy * a_xy, uz * a_z), yaw_rad=self._yaw_sp)

    def _enter(self, state: NavState) -> None:
        e = self.estimator
        pos = e.pos
        self._reposition = None  # any mode change ends a reposition (a new one starts after it)
        if state in (NavState.AUTO_LOITER, NavState.POSCTL):
            # Brake at MPC_ACC_HOR, then hold where the vehicle stops (PX4's loiter / position mode).
            acc = self.params.get("MPC_ACC_HOR")
            vx, vy = e.vel[:2]
            speed = math.hypot(vx, vy)
            t_stop = speed / (2.0 * acc)
            self._hold_target = self._clamp_to_fence((pos[0] + vx * t_stop, pos[1] + vy * t_stop, pos[2]))
        if state == NavState.AUTO_LAND:
            self._land_xy = (pos[0], pos[1])
        if state == NavState.ALTCTL:
            self._hold_target = (NAN, NAN, pos[2])
        if state != NavState.OFFBOARD:
            self._yaw_sp = e.euler()[2]
        self.nav_state = state
        self._say(Severity.INFO, f"Mode: {state.name}")

    # ---------------------------------------------------------------------------------------------
    # Offboard setpoints
    # ---------------------------------------------------------------------------------------------
    def _reject(self, why: str) -> bool:
        self.rejected_setpoints += 1
        if self.rejected_setpoints <= 5 or self.rejected_setpoints % 100 == 0:
            self._say(Severity.WARNING, f"Offboard setpoint rejected ({self.rejected_setpoints}): {why}")
        return False

    def set_position_target_local_ned(self, type_mask: int, position_ned_m, velocity_ned_mps,
                                      acceleration_ned_mps2, yaw_rad: float, yaw_rate_radps: float,
                                      frame: int = MAV_FRAME_LOCAL_NED) -> bool:
        """SET_POSITION_TARGET_LOCAL_NED as PX4 reads it; False (counted) if refused."""
        cfg = self.config
        try:
            mask = int(type_mask)
            frame = int(frame)
            pos = [float(v) for v in position_ned_m]
            vel = [float(v) for v in velocity_ned_mps]
            acc = [float(v) for v in acceleration_ned_mps2]
            yaw = float(yaw_rad)
            yaw_rate = float(yaw_rate_radps)
        except (TypeError, ValueError):
            return self._reject("fields are not numbers")
        if len(pos) != 3 or len(vel) != 3 or len(acc) != 3:
            return self._reject("position, velocity and acceleration need three components")
        if not 0 <= mask <= 0xFFFF:
            return self._reject(f"type_mask {type_mask} out of range")
        if frame not in POSITION_TARGET_FRAMES:
            return self._reject(f"frame {frame} not supported (use 1 LOCAL_NED, 7, 8 or 9)")
        if mask & PT_FORCE_SET:
            return self._reject("force setpoints are not supported")
        use_p = [not mask & b for b in (PT_IGNORE_X, PT_IGNORE_Y, PT_IGNORE_Z)]
        use_v = [not mask & b for b in (PT_IGNORE_VX, PT_IGNORE_VY, PT_IGNORE_VZ)]
        use_a = [not mask & b for b in (PT_IGNORE_AX, PT_IGNORE_AY, PT_IGNORE_AZ)]
        use_yaw = not mask & PT_IGNORE_YAW
        use_yaw_rate = not mask & PT_IGNORE_YAW_RATE
        if not (any(use_p) or any(use_v) or any(use_a)):
            return self._reject("type_mask ignores position, velocity and acceleration")
        for used, values, limit, what in ((use_p, pos, cfg.max_setpoint_position_m, "position"),
                                          (use_v, vel, cfg.max_setpoint_velocity_mps, "velocity"),
                                          (use_a, acc, cfg.max_setpoint_acceleration_mps2, "acceleration")):
            for u, value in zip(used, values, strict=True):
                if u and not (math.isfinite(value) and abs(value) <= limit):
                    return self._reject(f"{what} component {value!r} is NaN or beyond {limit}")
        if use_yaw and not (math.isfinite(yaw) and abs(yaw) <= 4.0 * math.pi):
            return self._reject(f"yaw {yaw!r} is NaN or out of range")
        if use_yaw_rate and not (math.isfinite(yaw_rate) and abs(yaw_rate) <= cfg.max_setpoint_yaw_rate_radps):
            return self._reject(f"yaw rate {yaw_rate!r} is NaN or out of range")
        e = self.estimator
        if frame in (MAV_FRAME_BODY_NED, MAV_FRAME_BODY_OFFSET_NED):
            # PX4 rotates body-frame setpoints by the current heading only.
            psi = e.euler()[2]
            c, s = math.cos(psi), math.sin(psi)
            pos = [c * pos[0] - s * pos[1], s * pos[0] + c * pos[1], pos[2]]
            vel = [c * vel[0] - s * vel[1], s * vel[0] + c * vel[1], vel[2]]
            acc = [c * acc[0] - s * acc[1], s * acc[0] + c * acc[1], acc[2]]
        if frame in (MAV_FRAME_LOCAL_OFFSET_NED, MAV_FRAME_BODY_OFFSET_NED):
            est_pos = e.pos
            pos = [pos[i] + est_pos[i] for i in range(3)]
        traj = TrajectorySetpoint(
            position_ned_m=tuple(pos[i] if use_p[i] else NAN for i in range(3)),
            velocity_ned_mps=tuple(vel[i] if use_v[i] else NAN for i in range(3)),
            acceleration_ned_mps2=tuple(acc[i] if use_a[i] else NAN for i in range(3)),
            yaw_rad=yaw if use_yaw else NAN,
            yaw_rate_radps=yaw_rate if use_yaw_rate else NAN,
        )
        self._offboard = _Offboard(time_s=self.time_s, trajectory=traj)
        return True

    def set_attitude_target(self, type_mask: int, quaternion_wxyz, body_rates_frd_radps, thrust: float) -> bool:
        """SET_ATTITUDE_TARGET (attitude and/or body rates, collective thrust 0..1); False if refused."""
        try:
            mask = int(type_mask)
            q = [float(v) for v in quaternion_wxyz]
            rates = [float(v) for v in body_rates_frd_radps]
            thr = float(thrust)
        except (TypeError, ValueError):
            return self._reject("fields are not numbers")
        if len(q) != 4 or len(rates) != 3 or not 0 <= mask <= 0xFF:
            return self._reject("attitude target needs a quaternion (4), rates (3) and a type_mask 0..255")
        if mask & AT_IGNORE_THROTTLE:
            return self._reject("a thrust value is required")
        if not (math.isfinite(thr) and 0.0 <= thr <= 1.0):
            return self._reject(f"thrust {thr!r} must be within 0..1")
        use_att = not mask & AT_IGNORE_ATTITUDE
        use_rate = [not mask & b for b in (AT_IGNORE_ROLL_RATE, AT_IGNORE_PITCH_RATE, AT_IGNORE_YAW_RATE)]
        if use_att:
            n = math.sqrt(sum(c * c for c in q)) if all(math.isfinite(c) for c in q) else NAN
            if not (abs(n - 1.0) < 1e-2):
                return self._reject(f"quaternion {q} is not a unit quaternion")
            qn = (q[0] / n, q[1] / n, q[2] / n, q[3] / n)
        else:
            if not all(use_rate):
                return self._reject("attitude ignored: all three body rates are required")
            qn = (1.0, 0.0, 0.0, 0.0)
        for u, r in zip(use_rate, rates, strict=True):
            if u and not (math.isfinite(r) and abs(r) <= self.config.max_setpoint_yaw_rate_radps):
                return self._reject(f"body rate {r!r} is NaN or out of range")
        # With an attitude, PX4 ignores the body rates; without one, all three rates are the setpoint.
        sp = AttitudeSetpoint(qn, thr) if use_att else AttitudeSetpoint(qn, thr, (rates[0], rates[1], rates[2]))
        self._offboard = _Offboard(time_s=self.time_s, attitude=sp)
        return True

    def _offboard_fresh(self) -> bool:
        return self.time_s - self._offboard.time_s < self.params.get("COM_OF_LOSS_T")

    # ---------------------------------------------------------------------------------------------
    # Commander (50 Hz)
    # ---------------------------------------------------------------------------------------------
    def _commander(self) -> None:
        if not self.armed:
            return
        now = self.time_s
        p = self.params
        # Offboard loss failsafe.
        if self.nav_state == NavState.OFFBOARD and not self._offboard_fresh():
            action = int(p.get("COM_OBL_RC_ACT"))
            target = {0: NavState.POSCTL, 1: NavState.ALTCTL, 4: NavState.AUTO_LAND}.get(action, NavState.AUTO_LOITER)
            self._say(Severity.CRITICAL, "Failsafe activated: no offboard signal")
            if action in (6, 7):
                self._do_disarm("Failsafe: offboard loss, disarming", Severity.CRITICAL)
                return
            self._enter(target)
            self.failsafe = True
        # Geofence: the estimate leaving the container's inner fence.
        inside = self._inside_geofence()
        if self._inside_fence and not inside:
            action = int(p.get("GF_ACTION"))
            if action >= 1:
                self._say(Severity.CRITICAL, "Geofence violated")
            if action == 2 and self.nav_state not in (NavState.AUTO_LOITER, NavState.AUTO_LAND):
                self._enter(NavState.AUTO_LOITER)
            elif action == 5 and self.nav_state != NavState.AUTO_LAND:
                self._enter(NavState.AUTO_LAND)
            if action in (2, 5):
                self.failsafe = True
        self._inside_fence = inside
        # Land detector (PX4 land_detector, simplified: slow, low thrust, for a while).
        e = self.estimator
        cfg = self.config
        hover = p.get("MPC_THR_HOVER")
        # Landing while still on the floor (a take-off stopped before lift-off) is a landing too: PX4's land
        # detector never left "landed", so the vehicle disarms COM_DISARM_LAND after it, as after any landing.
        spooling_down = self.landed_state == LandedState.TAKEOFF and self.nav_state == NavState.AUTO_LAND
        if self.landed_state in (LandedState.IN_AIR, LandedState.LANDING) or spooling_down:
            vel = e.vel
            slow = abs(vel[2]) < cfg.landed_speed_mps and math.hypot(vel[0], vel[1]) < 2 * cfg.landed_speed_mps
            low_thrust = self._att_sp.collective_thrust < cfg.landed_thrust_ratio * hover
            if slow and low_thrust:
                self._landed_timer_s += cfg.position_loop_divider * self.dt_s
            else:
                self._landed_timer_s = 0.0
            if self._landed_timer_s >= cfg.landed_time_s:
                self.landed_state = LandedState.ON_GROUND
                self._landed_since_s = now
                self._landed_timer_s = 0.0
                self._say(Severity.INFO, "Landing detected")
                if self.nav_state == NavState.AUTO_LAND:
                    self._yaw_sp = e.euler()[2]
            elif self.nav_state == NavState.AUTO_LAND:
                self.landed_state = LandedState.LANDING
            elif self.landed_state == LandedState.LANDING:
                self.landed_state = LandedState.IN_AIR
        elif self.landed_state == LandedState.TAKEOFF and self.estimator.pos[2] < self._ground_z() - 0.3:
            self.landed_state = LandedState.IN_AIR
        # Auto-disarm after landing / before take-off.
        if self.landed_state == LandedState.ON_GROUND:
            t_land = p.get("COM_DISARM_LAND")
            t_pre = p.get("COM_DISARM_PRFLT")
            if self._landed_since_s > self._armed_since_s and t_land > 0 and now - self._landed_since_s >= t_land:
                self._do_disarm("Disarmed by landing")
            elif self._landed_since_s <= self._armed_since_s and t_pre > 0 and now - self._armed_since_s >= t_pre:
                self._do_disarm("Disarmed: no takeoff after arming")
        # Take-off complete -> loiter at the take-off point.
        if self.nav_state == NavState.AUTO_TAKEOFF and \
                abs(e.pos[2] - self._takeoff_target_z) < cfg.takeoff_acceptance_m:
            self._say(Severity.INFO, "Takeoff complete")
            self._enter(NavState.AUTO_LOITER)
            self._hold_target = (self._takeoff_xy[0], self._takeoff_xy[1], self._takeoff_target_z)

    def _ground_z(self) -> float:
        # Estimated down-coordinate of the vehicle's CG when resting on the floor.
        return -self.vehicle.config.rest_height_m

    def _inside_geofence(self) -> bool:
        # Predictive, like PX4's GF_PREDICT: the point where braking at MPC_ACC_HOR would stop.
        e = self.estimator
        pos, vel = e.pos, e.vel
        acc = self.params.get("MPC_ACC_HOR")
        t_stop = math.hypot(vel[0], vel[1]) / (2.0 * acc)
        vz_up = min(0.0, vel[2])
        p = (pos[0] + vel[0] * t_stop, pos[1] + vel[1] * t_stop, pos[2] + vz_up * abs(vz_up) / (2.0 * acc))
        return self.geofence.contains(ned_to_mission(p))

    def _clamp_to_fence(self, p_ned: tuple[float, float, float]) -> tuple[float, float, float]:
        n, e, d = mission_to_ned(self.geofence.clamp(ned_to_mission(p_ned)))
        return (float(n), float(e), float(d))

    # ---------------------------------------------------------------------------------------------
    # Control
    # ---------------------------------------------------------------------------------------------
    def _mode_setpoint(self, dt_s: float) -> TrajectorySetpoint | AttitudeSetpoint | None:
        """What the current mode asks of the position controller (None: keep motors idle)."""
        p = self.params
        e = self.estimator
        state = self.nav_state
        if state == NavState.AUTO_TAKEOFF:
            x, y = self._takeoff_xy
            return TrajectorySetpoint(position_ned_m=(x, y, self._takeoff_target_z), yaw_rad=self._yaw_sp)
        if state in (NavState.AUTO_LOITER, NavState.POSCTL, NavState.ALTCTL):
            if self.landed_state == LandedState.ON_GROUND:
                return None
            assert self._hold_target is not None
            if self._reposition is not None and state == NavState.AUTO_LOITER:
                return self._reposition_setpoint(dt_s)
            if state == NavState.ALTCTL:
                return TrajectorySetpoint(position_ned_m=(NAN, NAN, self._hold_target[2]),
                                          acceleration_ned_mps2=(0.0, 0.0, NAN), yaw_rad=self._yaw_sp)
            return TrajectorySetpoint(position_ned_m=self._hold_target, yaw_rad=self._yaw_sp)
        if state == NavState.AUTO_LAND:
            if self.landed_state == LandedState.ON_GROUND:
                return None
            height = self._ground_z() - e.pos[2]
            alt1, alt2 = p.get("MPC_LAND_ALT1"), p.get("MPC_LAND_ALT2")
            v_land, v_dn = p.get("MPC_LAND_SPEED"), p.get("MPC_Z_V_AUTO_DN")
            if height <= alt2:
                vz = v_land
            elif height >= alt1 or alt1 <= alt2:
                vz = v_dn
            else:
                vz = v_land + (v_dn - v_land) * (height - alt2) / (alt1 - alt2)
            x, y = self._land_xy
            return TrajectorySetpoint(position_ned_m=(x, y, NAN), velocity_ned_mps=(NAN, NAN, vz), yaw_rad=self._yaw_sp)
        if state == NavState.OFFBOARD:
            sp = self._offboard
            if sp.attitude is not None:
                return sp.attitude
            traj = sp.trajectory
            assert traj is not None
            if traj.yaw_rad == traj.yaw_rad:
                self._yaw_sp = traj.yaw_rad
            elif traj.yaw_rate_radps == traj.yaw_rate_radps:
                self._yaw_sp = _wrap_pi(self._yaw_sp + traj.yaw_rate_radps * dt_s)
            if self.landed_state == LandedState.ON_GROUND and not self._offboard_wants_air(traj):
                return None
            return TrajectorySetpoint(traj.position_ned_m, traj.velocity_ned_mps, traj.acceleration_ned_mps2,
                                      self._yaw_sp, traj.yaw_rate_radps)
        return None

    def _offboard_wants_air(self, traj: TrajectorySetpoint) -> bool:
        e = self.estimator
        vz, pz, az = traj.velocity_ned_mps[2], traj.position_ned_m[2], traj.acceleration_ned_mps2[2]
        return (vz == vz and vz < -0.3) or (pz == pz and pz < e.pos[2] - 0.3) or (az == az and az < -0.5)

    def _outer_loop(self, dt_s: float) -> None:
        if not self.armed:
            self._motors_idle = True
            return
        sp = self._mode_setpoint(dt_s)
        if sp is None:
            self._motors_idle = True
            self._pos_ctl.reset()
            self._rate_ctl.reset()
            return
        if self._motors_idle and self.landed_state == LandedState.ON_GROUND:
            self.landed_state = LandedState.TAKEOFF
        self._motors_idle = False
        if isinstance(sp, AttitudeSetpoint):
            self._att_sp = sp
            return
        e = self.estimator
        on_ground = self.landed_state in (LandedState.ON_GROUND, LandedState.TAKEOFF)
        tilt = math.radians(self.params.get("MPC_TILTMAX_LND")) if on_ground else None
        vel_limit_up = self.params.get("MPC_TKO_SPEED") if self.nav_state == NavState.AUTO_TAKEOFF else None
        thr = self._pos_ctl.update(sp, tuple(e.pos), tuple(e.vel), dt_s, tilt_max_rad=tilt,
                                   integrate=not on_ground, vel_limit_up=vel_limit_up)
        q_sp, collective = thrust_to_attitude(thr, sp.yaw_rad if sp.yaw_rad == sp.yaw_rad else self._yaw_sp)
        self._att_sp = AttitudeSetpoint(q_sp, collective)
        self._yaw_rate_ff = sp.yaw_rate_radps if sp.yaw_rate_radps == sp.yaw_rate_radps else 0.0

    def _inner_loop(self) -> None:
        if not self.armed:
            self.vehicle.set_rotor_commands((0.0, 0.0, 0.0, 0.0))
            return
        if self._motors_idle:
            u = self.config.idle_thrust
            self.vehicle.set_rotor_commands((u, u, u, u))
            return
        # Attitude control (unless the setpoint gives all three body rates), rate control and mixer.
        ff = self._yaw_rate_ff if self.nav_state != NavState.OFFBOARD or self._offboard.attitude is None else 0.0
        integrate = self.landed_state not in (LandedState.ON_GROUND, LandedState.TAKEOFF)
        self._inner.update(self.estimator.attitude_and_rates, self._att_sp, ff, self.dt_s, integrate,
                           self._rotor_cmd)
        self.vehicle.set_rotor_commands(self._rotor_cmd)

    # ---------------------------------------------------------------------------------------------
    # Collision
    # ---------------------------------------------------------------------------------------------
    def _check_collision(self) -> None:
        if self.crashed:
            return
        v = self.vehicle
        radius = v.config.collision_radius_m
        # Floor: touching down is normal; hard or sideways contact is a crash.
        on_ground = v.on_ground()
        if on_ground and not self._was_on_ground and self._last_descent_mps > self.config.floor_crash_speed_mps:
            self._crash(f"crash_floor impact {self._last_descent_mps:.1f} m/s",
                        f"floor impact at {self._last_descent_mps:.1f} m/s")
            return
        if on_ground:
            tilt = math.acos(max(-1.0, min(1.0, math.cos(v.roll_rad) * math.cos(v.pitch_rad))))
            if tilt > self.config.floor_crash_tilt_rad:
                self._crash("crash_floor tipped over", "tipped over on the floor")
                return
        self._was_on_ground = on_ground
        self._last_descent_mps = v.vz_mps
        if self._scene is None:
            return
        # Obstacles, walls and ceiling: exact distance, queried only when the vehicle may have moved
        # close enough (the distance changes by at most the distance travelled).
        x, y, z = v.px_m, -v.py_m, -v.pz_m
        rx, ry, rz = self._collision_ref
        moved = math.sqrt((x - rx) ** 2 + (y - ry) ** 2 + (z - rz) ** 2)
        if moved < self._collision_clear_m:
            return
        # The floor is handled above: check the sphere raised just clear of it.
        zq = max(z, radius + 1e-3)
        d = self._scene.distance((x, y, zq))
        self._collision_ref = (x, y, z)
        self._collision_clear_m = d - radius
        if d <= radius:
            self._crash("collision", f"collision with {self._what_was_hit((x, y, zq))}")

    def _what_was_hit(self, point: tuple[float, float, float]) -> str:
        """What a collision at `point` (mission frame) touched: the mission's obstacle, as its file names it
        (`obstacles[1] (cylinder)`), or the container's "wall" or "ceiling" (the floor is checked apart)."""
        assert self._scene is not None
        _, index = self._scene.distance_and_obstacle(point)
        if index >= 0:
            return f"obstacles[{index}] ({self._scene.mission.obstacles[index].shape})"
        c = self._scene.mission.container
        x, y, z = point
        wall_gap = min(x, c.length_m - x, c.width_m / 2 - y, c.width_m / 2 + y)
        return "ceiling" if c.height_m - z < wall_gap else "wall"

    def _crash(self, event: str, detail: str) -> None:
        """Crashed: "Crash detected" (the STATUSTEXT, as PX4 says it; `detail`, what was hit, only to the
        status listener), then disarmed if armed; the truth log gets the event's first word."""
        self.crashed = True
        self._say(Severity.CRITICAL, "Crash detected", detail)
        if self.armed:
            self._do_disarm("Disarmed by crash", Severity.CRITICAL)
        if self.truth_log is not None:
            self._log_row(event.split(" ")[0])


def _yaw_quaternion(yaw_rad: float) -> tuple[float, float, float, float]:
    """Level attitude heading `yaw_rad` (NED), as a (w, x, y, z) quaternion."""
    return (math.cos(0.5 * yaw_rad), 0.0, 0.0, math.sin(0.5 * yaw_rad))


def _wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _load_scene(mission: Mission):
    """The mission's exact geometry (sim.world.geometry, written separately); None if it is not available."""
    try:
        from sim.world.geometry import Scene
    except ImportError:  # pragma: no cover - geometry is part of the package; guard for partial checkouts
        return None
    return Scene.from_mission(mission)


