"""The simulated PX4 multicopter: the vehicle and the autopilot's modules, stepped in lockstep in PX4's order.

`Autopilot` owns the JSBSim vehicle, its sensors, the estimator and the controller, and the PX4 modules
that decide what they do; `step()` is one physics tick of `dt_s`. Its API is the one in
docs/sitl-design.md: the MAVLink endpoint and the Gymnasium env drive it the same way. Positions are PX4
local NED with home at the mission origin; the vehicle publishes its estimate, never the truth.

The parts, each in its own module, as PX4 splits them:
* `commander` - arming and its checks, nav states and mode switching, failsafes (offboard loss, geofence),
  auto-disarm, disarm on a crash (PX4's commander);
* `navigator` - take-off, hold, land, DO_REPOSITION and the setpoints of those modes (PX4's navigator and
  its flight tasks);
* `takeoff` - spool-up after arming and the thrust ramp of a take-off (PX4's TakeoffHandling in its position
  controller), and the take-off's climb (FlightTaskAuto's);
* `offboard` - the typed offboard setpoints, their checks and freshness (what PX4's mavlink_receiver
  publishes and the commander watches); `sim.mavlink.setpoints` decodes the MAVLink messages into them;
* `land_detector` - the landed state (PX4's land_detector);
* `crash` - collisions from the exact geometry (what PX4's failure detector would see of them);
* `mavlink_log` - the status texts (PX4's mavlink_log);
* `estimator`, `controller`, `params` - EKF2's output, the position / attitude / rate cascade and mixer,
  the PX4 parameters.

One physics step: vehicle, sensors, estimator, crash check; every `position_loop_divider` steps the
commander cycle (failsafes, land detector, auto-disarm, take-off completion) and the outer loop (the
mode's setpoint from the navigator or the offboard intake, the take-off handling, then position control);
then the inner loop (attitude and rate control, mixer) every step.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
from numpy.typing import ArrayLike

from sim.autopilot.commander import Commander, CommandResult, NavState
from sim.autopilot.config import AutopilotConfig
from sim.autopilot.controller import (
    AttitudeControl,
    InnerLoop,
    MixerConfig,
    PositionControl,
    RateControl,
    thrust_to_attitude,
)
from sim.autopilot.crash import Crash, CrashDetector, load_scene
from sim.autopilot.estimator import EstimatorConfig, StateEstimator, VehicleEstimate
from sim.autopilot.land_detector import LandDetector, LandedState
from sim.autopilot.mavlink_log import Severity, StatusListener, StatusLog
from sim.autopilot.navigator import Navigator
from sim.autopilot.offboard import OffboardIntake, wants_air
from sim.autopilot.params import ParameterStore
from sim.autopilot.setpoints import AttitudeSetpoint, PositionTarget, SetpointLimits, TrajectorySetpoint
from sim.autopilot.takeoff import TakeoffHandling, TakeoffState
from sim.vehicle.quadrotor import QuadrotorVehicle, VehicleConfig, VehicleTruth
from sim.vehicle.sensors import BatteryState, GpsSample, ImuSample, SensorConfig, SensorNoise, SensorSuite
from sim.world.frames import GeodeticPoint, mission_to_ned, ned_to_mission
from sim.world.geofence import Geofence
from sim.world.mission import Mission
from sim.world.truth_log import TruthLogWriter

# The names the callers of the Autopilot take from here (they are defined by its parts).
__all__ = ["Autopilot", "AutopilotConfig", "CommandResult", "LandedState", "NavState", "Severity"]

NAN = math.nan
IDLE_ACCELERATION_NED_MPS2 = (0.0, 0.0, 100.0)
"""The acceleration setpoint of PX4's "no thrust" setpoint (motors idle): 100 m/s^2 down."""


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
        self.truth_log = truth_log

        self.dt_s = self.vehicle.dt_s
        self._log_period = max(1, round(1.0 / (self.config.truth_log_rate_hz * self.dt_s)))
        cfg = self.config
        self.geofence = Geofence.of_container(mission.container, cfg.geofence_margin_m)
        self.log = StatusLog(self._clock)
        """The status texts of every part (`pop_status_texts`, `status_listener`)."""
        self.crash_detector = CrashDetector(cfg, load_scene(mission))
        self.land_detector = LandDetector(cfg, self.params, self.log, -self.vehicle.config.rest_height_m)
        limits = cfg.setpoint_limits
        self.offboard = OffboardIntake(limits, self.params, self.log, self._clock)
        self.navigator = Navigator(cfg, self.params, self.geofence, self.vehicle.config, self.log)
        self.commander = Commander(cfg, self.params, self.geofence, self.log, self.navigator, self.land_detector,
                                   self.offboard, self._clock, self._on_armed, self._on_disarmed)
        self.takeoff_handling = TakeoffHandling(self.params)
        """Spool-up and take-off ramp (PX4's TakeoffHandling); its `state` is PX4's takeoff_status."""
        self._reset_flight()

    def _clock(self) -> float:
        return self.vehicle.time_s

    def _reset_flight(self) -> None:
        """Every part as on a vehicle just booted: disarmed on the ground, in Hold, no setpoint, no texts."""
        self.commander.reset()
        self.land_detector.reset()
        self.offboard.reset()
        self.navigator.reset(self.vehicle.yaw_rad)
        self.takeoff_handling.reset()
        self.crash_detector.reset(on_ground=True)
        self.log.clear()
        self._step_count = 0
        self._att_sp = AttitudeSetpoint((1.0, 0.0, 0.0, 0.0), 0.0)
        self._yaw_rate_ff = 0.0
        self._motors_idle = True
        self._position_controlled = False  # the last outer loop ran the position controller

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
        scene = self.crash_detector.scene
        if scene is not None and scene.distance((x, y, z)) <= radius:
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

        self._reset_flight()
        hover = self.params.get("MPC_THR_HOVER")
        self.commander.start_airborne(now, self.estimator)
        self.land_detector.set_in_air()
        self.takeoff_handling.set_flying()
        self.crash_detector.reset(on_ground=False)
        self._motors_idle = False
        self.navigator.yaw_sp_rad = float(yaw_rad)
        self.navigator.hold_target = (start[0], start[1], start[2])
        self._att_sp = AttitudeSetpoint(_yaw_quaternion(float(yaw_rad)), hover)
        self.offboard.start_with(TrajectorySetpoint(
            position_ned_m=(NAN, NAN, NAN), velocity_ned_mps=(0.0, 0.0, 0.0),
            acceleration_ned_mps2=(NAN, NAN, NAN), yaw_rad=float(yaw_rad), yaw_rate_radps=NAN), now)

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
        return self.navigator.hold_target

    @property
    def armed(self) -> bool:
        """The motors are armed."""
        return self.commander.armed

    @property
    def crashed(self) -> bool:
        """The vehicle crashed (it stays so; arming is denied)."""
        return self.commander.crashed

    @property
    def nav_state(self) -> NavState:
        """The mode (PX4's nav_state)."""
        return self.commander.nav_state

    @property
    def landed_state(self) -> LandedState:
        """The land detector's verdict (MAV_LANDED_STATE)."""
        return self.land_detector.state

    @property
    def failsafe(self) -> bool:
        """A failsafe action is in force (PX4's vehicle_status.failsafe): set when the offboard-loss or
        geofence failsafe acts, cleared by the user's next mode command or by disarming."""
        return self.commander.failsafe

    @property
    def thrust_setpoint(self) -> float:
        """The collective thrust the controllers command now, 0..1 of the rotors' maximum (PX4's
        vehicle_thrust_setpoint; VFR_HUD.throttle): 0 while disarmed or with the motors at idle."""
        if not self.commander.armed or self._motors_idle:
            return 0.0
        return float(self._att_sp.collective_thrust)

    @property
    def attitude_target(self) -> tuple[tuple[float, float, float, float], tuple[float, float, float], float]:
        """What the attitude controller is given now (PX4's vehicle_attitude_setpoint and vehicle_rates_setpoint;
        ATTITUDE_TARGET): the attitude setpoint (body FRD -> NED, w x y z), the body-rate setpoint (FRD, rad/s:
        the setpoint's own, or what the attitude controller makes of the attitude now) and `thrust_setpoint`."""
        sp = self._att_sp
        rates = sp.body_rates_frd_radps
        if not all(r == r for r in rates):
            offboard_attitude = self.commander.nav_state == NavState.OFFBOARD and self.offboard.attitude_active
            ff = 0.0 if offboard_attitude else self._yaw_rate_ff
            rates = self._att_ctl.update(self.estimator.q, sp.quaternion_wxyz, ff)
        q = sp.quaternion_wxyz
        return ((float(q[0]), float(q[1]), float(q[2]), float(q[3])),
                (float(rates[0]), float(rates[1]), float(rates[2])), self.thrust_setpoint)

    @property
    def position_target(self) -> PositionTarget | None:
        """What the position controller flies now (PX4's vehicle_local_position_setpoint;
        POSITION_TARGET_LOCAL_NED); None while an attitude setpoint flies (the position controller is off).

        With the motors at idle (disarmed, spooling up, landed) it is PX4's "no thrust" setpoint: no position
        or velocity, `IDLE_ACCELERATION_NED_MPS2`, the current heading.
        """
        if not self.commander.armed or self._motors_idle:
            return PositionTarget((NAN, NAN, NAN), (NAN, NAN, NAN), IDLE_ACCELERATION_NED_MPS2,
                                  float(self.estimator.euler()[2]), 0.0)
        pc = self._pos_ctl
        sp = pc.last_setpoint
        if not self._position_controlled or sp is None:
            return None
        vel = tuple(NAN if free else float(v) for v, free in zip(pc.vel_sp, pc.free_axes, strict=True))
        yaw = sp.yaw_rad if sp.yaw_rad == sp.yaw_rad else self.navigator.yaw_sp_rad
        yaw_rate = sp.yaw_rate_radps if sp.yaw_rate_radps == sp.yaw_rate_radps else 0.0
        pos = sp.position_ned_m
        return PositionTarget((float(pos[0]), float(pos[1]), float(pos[2])), (vel[0], vel[1], vel[2]),
                              pc.acc_sp, float(yaw), float(yaw_rate))

    @property
    def rejected_setpoints(self) -> int:
        """Offboard setpoints refused since boot (by the intake's checks or the MAVLink decoder)."""
        return self.offboard.rejected_setpoints

    @property
    def setpoint_limits(self) -> SetpointLimits:
        """The largest setpoint components the offboard intake accepts (what the MAVLink decoder checks too)."""
        return self.offboard.limits

    @property
    def status_listener(self) -> StatusListener | None:
        """Told every status text as it is said: (simulated time s, MAV_SEVERITY, text with its detail, e.g.
        "Crash detected: collision with obstacles[1] (cylinder)"). None (the default, as in the policy env):
        the texts are only queued for `pop_status_texts`. `snakefly sitl` sets its console here (sim/sitl/cli.py)."""
        return self.log.listener

    @status_listener.setter
    def status_listener(self, listener: StatusListener | None) -> None:
        self.log.listener = listener

    def pop_status_texts(self) -> list[tuple[int, str]]:
        """(MAV_SEVERITY, text) queued since the last call (the STATUSTEXTs, PX4's wording, no detail)."""
        return self.log.pop()

    # ---------------------------------------------------------------------------------------------
    # Commands (the commander's) and offboard setpoints (the intake's)
    # ---------------------------------------------------------------------------------------------
    def arm(self, force: bool = False) -> CommandResult:
        """Arm (MAV_CMD_COMPONENT_ARM_DISARM p1=1); checks skipped with force (p2 = 21196)."""
        return self.commander.arm(self.estimator, force)

    def disarm(self, force: bool = False) -> CommandResult:
        """Disarm; in the air only with force (PX4 refuses otherwise)."""
        return self.commander.disarm(force)

    def takeoff(self, altitude_m: float | None = None) -> CommandResult:
        """AUTO_TAKEOFF to `altitude_m` above home (None, NaN or infinite: MIS_TAKEOFF_ALT).

        As PX4's navigator (takeoff.cpp): an altitude below MIS_TAKEOFF_ALT is raised to it, with the
        STATUSTEXT "Using minimum takeoff altitude" (MAVProxy's `takeoff 3` sends 3 m AMSL, far below home).
        """
        return self.commander.takeoff(self.estimator, altitude_m)

    def land(self) -> CommandResult:
        """AUTO_LAND at the current position."""
        return self.commander.land(self.estimator)

    def hold(self) -> CommandResult:
        """AUTO_LOITER (Hold) at the current position."""
        return self.commander.hold(self.estimator)

    def set_px4_mode(self, main_mode: int, sub_mode: int = 0) -> CommandResult:
        """Switch mode by PX4 custom mode numbers (DO_SET_MODE p2, p3 / SET_MODE)."""
        return self.commander.set_px4_mode(self.estimator, main_mode, sub_mode)

    def reposition(self, position_ned_m: tuple[float, float, float], yaw_rad: float = NAN,
                   speed_mps: float = NAN, change_mode: bool = True) -> CommandResult:
        """MAV_CMD_DO_REPOSITION: glide to `position_ned_m` and hold there (`Commander.reposition`)."""
        return self.commander.reposition(self.estimator, position_ned_m, yaw_rad, speed_mps, change_mode)

    def set_trajectory_setpoint(self, setpoint: TrajectorySetpoint) -> bool:
        """The newest offboard trajectory setpoint (NED, NaN = not controlled); False (counted) if refused."""
        return self.offboard.submit_trajectory(setpoint)

    def set_attitude_setpoint(self, setpoint: AttitudeSetpoint) -> bool:
        """The newest offboard attitude setpoint (unit quaternion, thrust 0..1, NaN rates from the attitude);
        False (counted) if refused."""
        return self.offboard.submit_attitude(setpoint)

    def refuse_setpoint(self, why: str) -> bool:
        """Count a setpoint the MAVLink side could not decode and say `why`, as a refused one; returns False."""
        return self.offboard.refuse(why)

    def _on_armed(self) -> None:
        self._pos_ctl.reset()
        self._rate_ctl.reset()

    def _on_disarmed(self) -> None:
        # Stop the rotors at once: a disarm between steps must not fly one more step on the old command.
        self.vehicle.set_rotor_commands((0.0, 0.0, 0.0, 0.0))
        self._pos_ctl.reset()
        self._rate_ctl.reset()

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
        """One physics tick: vehicle, sensors, estimator, crash check, commander and outer loop (50 Hz),
        inner loop."""
        commander = self.commander
        self.vehicle.step()
        self.sensors.update(commander.armed)
        self.estimator.update()
        self._step_count += 1
        if not commander.crashed:
            crash = self.crash_detector.check(self.vehicle)
            if crash is not None:
                self._crash(crash)
        divider = self.config.position_loop_divider
        if self._step_count % divider == 0:
            period_s = divider * self.dt_s
            commander.update(self.estimator, self._att_sp.collective_thrust, period_s)
            self._outer_loop(period_s)
        self._inner_loop()
        if self.truth_log is not None and self._step_count % self._log_period == 0:
            self._log_row("")

    def _log_row(self, event: str) -> None:
        assert self.truth_log is not None
        v = self.vehicle
        self.truth_log.write(v.time_s, (v.px_m, v.py_m, v.pz_m), (v.vx_mps, v.vy_mps, v.vz_mps),
                             v.acceleration_ned(), v.quaternion_wxyz(), v.rotor_commands,
                             int(self.commander.nav_state), self.commander.armed, self.commander.crashed, event)

    def _crash(self, crash: Crash) -> None:
        """Crashed: the commander disarms; the truth log gets the event's first word."""
        self.commander.crash(crash.detail)
        if self.truth_log is not None:
            self._log_row(crash.event.split(" ")[0])

    def _mode_setpoint(self, dt_s: float) -> TrajectorySetpoint | AttitudeSetpoint | None:
        """What the current mode asks of the controllers (None: keep motors idle), as PX4's flight mode
        manager picks it: the offboard intake's setpoint in OFFBOARD, the navigator's otherwise."""
        state = self.commander.nav_state
        landed = self.land_detector.state == LandedState.ON_GROUND
        nav = self.navigator
        if state == NavState.OFFBOARD:
            sp, nav.yaw_sp_rad = self.offboard.mode_setpoint(nav.yaw_sp_rad, dt_s, landed, self.estimator)
            return sp
        return nav.mode_setpoint(state, landed, self.estimator, dt_s, self.takeoff_handling.taken_off)

    def _wants_takeoff(self, sp: TrajectorySetpoint) -> bool:
        """The mode's setpoint asks to lift off: the take-off target above (AUTO_TAKEOFF), else a setpoint that
        climbs (`sim.autopilot.offboard.wants_air`)."""
        if self.commander.nav_state == NavState.AUTO_TAKEOFF:
            return self.navigator.takeoff_wanted(self.estimator)
        return wants_air(sp, self.estimator)

    def _motors_to_idle(self) -> None:
        self._motors_idle = True
        self._pos_ctl.reset()
        self._rate_ctl.reset()

    def _outer_loop(self, dt_s: float) -> None:
        tko = self.takeoff_handling
        if not self.commander.armed:
            tko.update_state(False, True, False, self.time_s)
            self._motors_idle = True
            return
        sp = self._mode_setpoint(dt_s)
        if isinstance(sp, AttitudeSetpoint):
            # PX4's position controller does not run for attitude setpoints, and its take-off handling with it.
            tko.set_flying()
            if self._motors_idle:
                self.land_detector.motors_spun_up()
            self._motors_idle = False
            self._position_controlled = False
            self._att_sp = sp
            return
        want = sp is not None and tko.state <= TakeoffState.READY_FOR_TAKEOFF and self._wants_takeoff(sp)
        tko.update_state(True, self.land_detector.state == LandedState.ON_GROUND, want, self.time_s)
        if sp is None or not tko.taken_off:
            self._motors_to_idle()  # spooling up, or nothing asks to lift off: idle, integrators held at zero
            return
        if self._motors_idle:
            self.land_detector.motors_spun_up()
        self._motors_idle = False
        e = self.estimator
        if tko.flying:
            tilt, thrust_min = None, None
            takeoff = self.commander.nav_state == NavState.AUTO_TAKEOFF
            vel_limit_up = self.params.get("MPC_TKO_SPEED") if takeoff else None
        else:  # the take-off ramp (PX4's rampup): tilt as on the ground, thrust from zero, ramped climb limit
            tilt, thrust_min = math.radians(self.params.get("MPC_TILTMAX_LND")), 0.0
            vel_limit_up = tko.update_ramp(dt_s, self.params.get("MPC_Z_VEL_MAX_UP"))
            vz = sp.velocity_ned_mps[2]
            if vz == vz and sp.acceleration_ned_mps2[2] == sp.acceleration_ned_mps2[2]:
                # As PX4: the ramp is not amended by an acceleration feed-forward.
                a = sp.acceleration_ned_mps2
                sp = replace(sp, acceleration_ned_mps2=(a[0], a[1], NAN))
        thr = self._pos_ctl.update(sp, tuple(e.pos), tuple(e.vel), dt_s, tilt_max_rad=tilt,
                                   vel_limit_up=vel_limit_up, thrust_min=thrust_min)
        self._position_controlled = True
        yaw = sp.yaw_rad if sp.yaw_rad == sp.yaw_rad else self.navigator.yaw_sp_rad
        q_sp, collective = thrust_to_attitude(thr, yaw)
        self._att_sp = AttitudeSetpoint(q_sp, collective)
        self._yaw_rate_ff = sp.yaw_rate_radps if sp.yaw_rate_radps == sp.yaw_rate_radps else 0.0

    def _inner_loop(self) -> None:
        if not self.commander.armed:
            self.vehicle.set_rotor_commands((0.0, 0.0, 0.0, 0.0))
            return
        if self._motors_idle:
            u = self.config.idle_thrust
            self.vehicle.set_rotor_commands((u, u, u, u))
            return
        # Attitude control (unless the setpoint gives all three body rates), rate control and mixer.
        offboard_attitude = self.commander.nav_state == NavState.OFFBOARD and self.offboard.attitude_active
        ff = 0.0 if offboard_attitude else self._yaw_rate_ff
        integrate = not self.land_detector.on_ground
        self._inner.update(self.estimator.attitude_and_rates, self._att_sp, ff, self.dt_s, integrate,
                           self._rotor_cmd)
        self.vehicle.set_rotor_commands(self._rotor_cmd)


def _yaw_quaternion(yaw_rad: float) -> tuple[float, float, float, float]:
    """Level attitude heading `yaw_rad` (NED), as a (w, x, y, z) quaternion."""
    return (math.cos(0.5 * yaw_rad), 0.0, 0.0, math.sin(0.5 * yaw_rad))
