"""The navigator: what the vehicle flies in its automatic and position-holding modes, as PX4's navigator does.

PX4's navigator module runs the AUTO modes (takeoff.cpp, loiter.cpp, land.cpp) and DO_REPOSITION, and its
flight tasks turn them into `trajectory_setpoint`s; this module does both, simplified:
* take-off climbs to the take-off altitude (at least MIS_TAKEOFF_ALT, "Using minimum takeoff altitude"
  otherwise) above where it started, as FlightTaskAuto's take-off does (`sim.autopilot.takeoff.TakeoffClimb`:
  a vertical velocity that accelerates at MPC_TKO_SPEED / MPC_TKO_RAMP_T to MPC_TKO_SPEED and brakes
  before the target); complete within NAV_MC_ALT_RAD of the target height, after which Hold climbs the rest
  on the same jerk-limited trajectory, with Hold's limits (`sim.autopilot.takeoff.HoldApproach`), as PX4's
  FlightTaskAuto goes on from the take-off into Hold;
* Hold (AUTO_LOITER) and position mode brake at MPC_ACC_HOR and keep the point where the vehicle stops
  (clamped into the geofence); altitude mode keeps only the height;
* land descends at MPC_Z_V_AUTO_DN, slowing to MPC_LAND_SPEED between MPC_LAND_ALT1 and MPC_LAND_ALT2,
  at the position where it began (the land detector, `sim.autopilot.land_detector`, ends it);
* DO_REPOSITION in Hold glides the hold point to the target: a trapezoid in speed (ramp at MPC_ACC_HOR,
  cruise, brake at `reposition_brake_fraction` of it), with velocity and acceleration feed-forward.
The heading setpoint `yaw_sp_rad` is the one these modes hold; offboard setpoints turn it too. The
commander (`sim.autopilot.commander`) tells the navigator of each mode entry (`on_mode_entry`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from sim.autopilot.commander import NavState
from sim.autopilot.config import AutopilotConfig
from sim.autopilot.estimator import StateEstimator
from sim.autopilot.mavlink_log import Severity, StatusLog
from sim.autopilot.params import ParameterStore
from sim.autopilot.setpoints import TrajectorySetpoint
from sim.autopilot.takeoff import HoldApproach, TakeoffClimb
from sim.vehicle.quadrotor import VehicleConfig
from sim.world.frames import mission_to_ned, ned_to_mission
from sim.world.geofence import Geofence

NAN = math.nan
Vec3 = tuple[float, float, float]
TAKEOFF_ALTITUDE_QUIET_M = 0.1
"""PX4 says nothing when it raises a take-off altitude by less than this."""


def wrap_pi(angle_rad: float) -> float:
    """`angle_rad` wrapped into [-pi, pi)."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


@dataclass
class Reposition:
    """A DO_REPOSITION under way: the hold point moves to `goal_ned_m`, ramping its speed at MPC_ACC_HOR."""

    goal_ned_m: Vec3
    speed_mps: float
    """Horizontal cruise speed."""
    horizontal_mps: float = 0.0
    vertical_mps: float = 0.0
    """Current speeds of the moving hold point (the trapezoid's state)."""


class Navigator:
    """Take-off, hold, land and reposition targets, and the setpoints of those modes."""

    def __init__(self, config: AutopilotConfig, params: ParameterStore, geofence: Geofence,
                 vehicle_config: VehicleConfig, log: StatusLog) -> None:
        self.config = config
        self.params = params
        self.geofence = geofence
        self.log = log
        self.ground_z_m = -vehicle_config.rest_height_m
        """Estimated down-coordinate of the vehicle's CG when resting on the floor."""
        self.lowest_hover_m = vehicle_config.rest_height_m + vehicle_config.collision_radius_m
        """Lowest mission-frame height a reposition may go to (the vehicle clear of the floor)."""
        self.climb = TakeoffClimb(params)
        """The take-off's vertical velocity (FlightTaskAuto's take-off trajectory)."""
        self.reset(0.0)

    def reset(self, yaw_rad: float) -> None:
        """No target, heading `yaw_rad` (a vehicle just booted)."""
        self.hold_target: Vec3 | None = None
        """Where Hold / position mode keeps the vehicle (NaN on free axes), None before any hold."""
        self.yaw_sp_rad = yaw_rad
        """The heading the modes hold."""
        self.takeoff_target_z_m = 0.0
        self.takeoff_xy = (0.0, 0.0)
        self.land_xy = (0.0, 0.0)
        self.reposition: Reposition | None = None
        self.approach: HoldApproach | None = None
        """Hold's climb to the take-off height after the take-off completed (None: an ordinary hold)."""
        self.climb.hold()

    # ---------------------------------------------------------------------------------------------
    # Mode entry (the commander switched nav state)
    # ---------------------------------------------------------------------------------------------
    def on_mode_entry(self, state: NavState, estimator: StateEstimator) -> None:
        """Set the targets of mode `state`, entered now (any entry ends a reposition)."""
        e = estimator
        pos = e.pos
        self.reposition = None
        self.approach = None
        if state in (NavState.AUTO_LOITER, NavState.POSCTL):
            # Brake at MPC_ACC_HOR, then hold where the vehicle stops (PX4's loiter / position mode).
            acc = self.params.get("MPC_ACC_HOR")
            vx, vy = e.vel[:2]
            speed = math.hypot(vx, vy)
            t_stop = speed / (2.0 * acc)
            self.hold_target = self.clamp_to_fence((pos[0] + vx * t_stop, pos[1] + vy * t_stop, pos[2]))
        if state == NavState.AUTO_LAND:
            self.land_xy = (pos[0], pos[1])
        if state == NavState.ALTCTL:
            self.hold_target = (NAN, NAN, pos[2])
        if state != NavState.OFFBOARD:
            self.yaw_sp_rad = e.euler()[2]

    def hold_heading(self, estimator: StateEstimator) -> None:
        """Hold the heading the vehicle has now (on arming, on touchdown in AUTO_LAND)."""
        self.yaw_sp_rad = estimator.euler()[2]

    def clamp_to_fence(self, p_ned: Vec3) -> Vec3:
        """The nearest point to `p_ned` inside the geofence."""
        n, e, d = mission_to_ned(self.geofence.clamp(ned_to_mission(p_ned)))
        return (float(n), float(e), float(d))

    # ---------------------------------------------------------------------------------------------
    # Take-off
    # ---------------------------------------------------------------------------------------------
    def takeoff_altitude(self, altitude_m: float | None) -> float:
        """The altitude above home a take-off to `altitude_m` climbs to (None, NaN or infinite: MIS_TAKEOFF_ALT).

        As PX4's navigator (takeoff.cpp): an altitude below MIS_TAKEOFF_ALT is raised to it, with the
        STATUSTEXT "Using minimum takeoff altitude" (MAVProxy's `takeoff 3` sends 3 m AMSL, far below home).
        """
        minimum_m = self.params.get("MIS_TAKEOFF_ALT")
        if altitude_m is None or not math.isfinite(altitude_m):
            return minimum_m
        if altitude_m < minimum_m:
            if altitude_m < minimum_m - TAKEOFF_ALTITUDE_QUIET_M:
                self.log.say(Severity.CRITICAL, f"Using minimum takeoff altitude: {minimum_m:.2f} m")
            return minimum_m
        return altitude_m

    def start_takeoff(self, altitude_m: float, estimator: StateEstimator) -> None:
        """Climb to `altitude_m` above home over the current position."""
        pos = estimator.pos
        self.takeoff_target_z_m = -float(altitude_m)
        self.takeoff_xy = (pos[0], pos[1])
        # A new flight task starts from the vehicle's velocity (FlightTaskAuto::activate); on the ground the
        # Autopilot holds it at its start (`climb.hold`) until the take-off ramp begins.
        self.climb.velocity_mps, self.climb.acceleration_mps2 = float(estimator.vel[2]), 0.0

    def takeoff_wanted(self, estimator: StateEstimator) -> bool:
        """The take-off target is far enough above to climb to (FlightTaskAuto's want_takeoff)."""
        return self.climb.wants_takeoff(estimator.pos[2] - self.takeoff_target_z_m)

    def takeoff_reached(self, estimator: StateEstimator) -> bool:
        """The estimate is within NAV_MC_ALT_RAD of the take-off height (PX4's navigator: the take-off item is
        reached, and Hold takes over at the take-off point)."""
        return abs(estimator.pos[2] - self.takeoff_target_z_m) < self.params.get("NAV_MC_ALT_RAD")

    def hold_at_takeoff_point(self, estimator: StateEstimator | None = None) -> None:
        """Hold at the take-off target (the take-off is complete). With `estimator`, Hold climbs the rest on
        the take-off's jerk-limited trajectory, from its state now (`HoldApproach`), as PX4 does; without, it
        holds the target at once."""
        self.hold_target = (self.takeoff_xy[0], self.takeoff_xy[1], self.takeoff_target_z_m)
        self.approach = None
        if estimator is not None:
            self.approach = HoldApproach(self.params, float(estimator.pos[2]), self.climb.velocity_mps,
                                         self.climb.acceleration_mps2, self.takeoff_target_z_m)

    # ---------------------------------------------------------------------------------------------
    # Reposition
    # ---------------------------------------------------------------------------------------------
    def reposition_target_ok(self, target_ned_m: tuple[float, ...]) -> bool:
        """A reposition target inside the geofence and high enough to hover; else False, with the STATUSTEXT."""
        x, y, z = ned_to_mission(target_ned_m)
        z0 = self.lowest_hover_m
        if not self.geofence.contains((x, y, z)):
            self.log.say(Severity.CRITICAL, "Reposition is outside geofence")
            return False
        if z < z0:
            self.log.say(Severity.CRITICAL, f"Reposition denied: {z:.2f} m is below the lowest hover height {z0:.2f} m")
            return False
        return True

    def start_reposition(self, goal_ned_m: list[float], yaw_rad: float, speed_mps: float,
                         estimator: StateEstimator) -> None:
        """Glide the hold point to `goal_ned_m` (NaN components: the hold point's) at `speed_mps` (NaN or
        <= 0: `reposition_speed_mps`, at most MPC_XY_VEL_MAX), turning to `yaw_rad` (NaN: keep the heading)."""
        here = self.hold_target if self.hold_target is not None else tuple(estimator.pos)
        target = tuple(g if g == g else float(h) for g, h in zip(goal_ned_m, here, strict=True))
        if yaw_rad == yaw_rad:
            self.yaw_sp_rad = wrap_pi(yaw_rad)
        cruise = speed_mps if speed_mps == speed_mps and speed_mps > 0.0 else self.config.reposition_speed_mps
        cruise = min(cruise, self.params.get("MPC_XY_VEL_MAX"))
        self.hold_target = (float(here[0]), float(here[1]), float(here[2]))
        self.approach = None
        previous = self.reposition
        self.reposition = Reposition((target[0], target[1], target[2]), cruise)
        if previous is not None:  # a new target while gliding: keep the hold point's speed, no jerk to 0
            self.reposition.horizontal_mps = min(previous.horizontal_mps, cruise)
            self.reposition.vertical_mps = previous.vertical_mps

    def _reposition_setpoint(self, dt_s: float) -> TrajectorySetpoint:
        """Move the hold point one outer-loop period towards the reposition goal (trapezoidal speed:
        ramp at MPC_ACC_HOR, cruise, brake to stop at the goal); the setpoint carries its velocity."""
        rp = self.reposition
        assert rp is not None and self.hold_target is not None
        acc = self.params.get("MPC_ACC_HOR")
        # Brake more gently than the ramp: the vehicle lags the moving point a little, and a hard stop of
        # the point would make it overshoot the goal.
        brake = self.config.reposition_brake_fraction * acc
        hx, hy, hz = self.hold_target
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
        self.hold_target = (hx + ux * step_xy, hy + uy * step_xy, hz + uz * step_z)
        rp.horizontal_mps, rp.vertical_mps = v_xy, v_z
        if step_xy >= dist_xy and step_z >= abs(dz):
            self.hold_target = rp.goal_ned_m
            self.reposition = None  # arrived: an ordinary hold from now on
            return TrajectorySetpoint(position_ned_m=self.hold_target, yaw_rad=self.yaw_sp_rad)
        # Velocity and acceleration feed-forward of the moving point, so that the vehicle follows it
        # instead of lagging and overshooting at the end.
        return TrajectorySetpoint(position_ned_m=self.hold_target,
                                  velocity_ned_mps=(ux * v_xy, uy * v_xy, uz * v_z),
                                  acceleration_ned_mps2=(ux * a_xy, uy * a_xy, uz * a_z), yaw_rad=self.yaw_sp_rad)

    # ---------------------------------------------------------------------------------------------
    # Setpoints
    # ---------------------------------------------------------------------------------------------
    def mode_setpoint(self, state: NavState, landed: bool, estimator: StateEstimator,
                      dt_s: float, taken_off: bool = True) -> TrajectorySetpoint | None:
        """The setpoint of mode `state` for one outer-loop period `dt_s` (None: keep the motors idle).

        `landed`: the land detector says on the ground (Hold and land then keep the motors idle). None
        for the modes the navigator does not fly (OFFBOARD and the unimplemented ones). `taken_off`: the
        take-off ramp has begun (`TakeoffHandling.taken_off`); before, the take-off's climb is held at its
        start, as PX4's FlightModeManager re-activates the task until then.
        """
        if state == NavState.AUTO_TAKEOFF:
            return self._takeoff_setpoint(estimator, dt_s, taken_off)
        if state in (NavState.AUTO_LOITER, NavState.POSCTL, NavState.ALTCTL):
            if landed:
                return None
            assert self.hold_target is not None
            if self.reposition is not None and state == NavState.AUTO_LOITER:
                return self._reposition_setpoint(dt_s)
            if self.approach is not None and state == NavState.AUTO_LOITER:
                return self._approach_setpoint(dt_s)
            if state == NavState.ALTCTL:
                return TrajectorySetpoint(position_ned_m=(NAN, NAN, self.hold_target[2]),
                                          acceleration_ned_mps2=(0.0, 0.0, NAN), yaw_rad=self.yaw_sp_rad)
            return TrajectorySetpoint(position_ned_m=self.hold_target, yaw_rad=self.yaw_sp_rad)
        if state == NavState.AUTO_LAND:
            if landed:
                return None
            return self._land_setpoint(estimator)
        return None

    def _takeoff_setpoint(self, estimator: StateEstimator, dt_s: float, taken_off: bool) -> TrajectorySetpoint:
        """Hold the take-off point horizontally and climb at the take-off trajectory's velocity. The height
        setpoint is the vehicle's own, as PX4 keeps its trajectory's height there: only the velocity acts. At
        or above the target height (a take-off commanded in the air), a position setpoint at the target."""
        x, y = self.takeoff_xy
        to_go_m = estimator.pos[2] - self.takeoff_target_z_m
        if taken_off and to_go_m <= 0.0:
            return TrajectorySetpoint(position_ned_m=(x, y, self.takeoff_target_z_m), yaw_rad=self.yaw_sp_rad)
        climb = self.climb
        if taken_off:
            climb.step(to_go_m, dt_s)
        else:
            climb.hold()
        return TrajectorySetpoint(position_ned_m=(x, y, estimator.pos[2]),
                                  velocity_ned_mps=(NAN, NAN, climb.velocity_mps),
                                  acceleration_ned_mps2=(NAN, NAN, climb.acceleration_mps2), yaw_rad=self.yaw_sp_rad)

    def _approach_setpoint(self, dt_s: float) -> TrajectorySetpoint:
        """Hold after the take-off: the take-off point horizontally; vertically the jerk-limited trajectory's
        height, velocity and acceleration, until it has arrived at the take-off height (then an ordinary hold)."""
        approach = self.approach
        assert approach is not None and self.hold_target is not None
        z, vz, az = approach.step(dt_s)
        if approach.arrived:
            self.approach = None
            return TrajectorySetpoint(position_ned_m=self.hold_target, yaw_rad=self.yaw_sp_rad)
        x, y, _ = self.hold_target
        return TrajectorySetpoint(position_ned_m=(x, y, z), velocity_ned_mps=(NAN, NAN, vz),
                                  acceleration_ned_mps2=(NAN, NAN, az), yaw_rad=self.yaw_sp_rad)

    def _land_setpoint(self, estimator: StateEstimator) -> TrajectorySetpoint:
        p = self.params
        height = self.ground_z_m - estimator.pos[2]
        alt1, alt2 = p.get("MPC_LAND_ALT1"), p.get("MPC_LAND_ALT2")
        v_land, v_dn = p.get("MPC_LAND_SPEED"), p.get("MPC_Z_V_AUTO_DN")
        if height <= alt2:
            vz = v_land
        elif height >= alt1 or alt1 <= alt2:
            vz = v_dn
        else:
            vz = v_land + (v_dn - v_land) * (height - alt2) / (alt1 - alt2)
        x, y = self.land_xy
        return TrajectorySetpoint(position_ned_m=(x, y, NAN), velocity_ned_mps=(NAN, NAN, vz), yaw_rad=self.yaw_sp_rad)
