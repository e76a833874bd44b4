"""What the vehicle publishes: one builder per telemetry message, from the Autopilot's estimate and status.

Mirrors PX4's MAVLink streams (src/modules/mavlink/streams/*.hpp: HEARTBEAT, SYS_STATUS, ATTITUDE,
LOCAL_POSITION_NED, GLOBAL_POSITION_INT, GPS_RAW_INT, ESTIMATOR_STATUS, ALTITUDE, VFR_HUD, ODOMETRY, ...): the
same fields, units, frames and "unknown" values as PX4 v1.16.1 sends them, built from the Autopilot's
*estimate* (never the ground truth) and its controllers' setpoints (ATTITUDE_TARGET, POSITION_TARGET_LOCAL_NED),
stamped with simulated time. STATUSTEXT is chunked as MAVLink's STATUSTEXT chunking says. When each stream is sent is
`sim.mavlink.streams`'; which instance it goes out on, the endpoint's.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

from pymavlink.dialects.v20 import common as mavlink2

from sim.mavlink.framing import STREAM_PACKERS, FieldValues, MAVMessage
from sim.mavlink.identity import VehicleIdentity
from sim.mavlink.instance import MavlinkInstance
from sim.mavlink.px4 import (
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
    px4_base_mode,
    px4_custom_mode,
)
from sim.world.frames import ned_to_geodetic

if TYPE_CHECKING:  # only duck-typed here; importing it would load JSBSim
    from sim.autopilot.stack import Autopilot

M = mavlink2

# The vehicle's SYS_STATUS sensors: gyro, accel, mag, baro, GPS and the controllers PX4 reports.
SENSORS_PRESENT = (M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                   | M.MAV_SYS_STATUS_SENSOR_3D_MAG | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
                   | M.MAV_SYS_STATUS_SENSOR_GPS | M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
                   | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION | M.MAV_SYS_STATUS_SENSOR_YAW_POSITION
                   | M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
                   | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | M.MAV_SYS_STATUS_AHRS
                   | M.MAV_SYS_STATUS_PREARM_CHECK)
_ALWAYS_HEALTHY = SENSORS_PRESENT & ~(M.MAV_SYS_STATUS_SENSOR_GPS | M.MAV_SYS_STATUS_PREARM_CHECK)

GNSS_DATA_TIMEOUT_S = 1.0
"""EKF2 stops GNSS fusion when no usable fix came for 2 x GNSS_MAX_INTERVAL (0.5 s): "GPS data stopped"."""

# ESTIMATOR_STATUS.flags of a GNSS-aided solution, as EKF2's get_ekf_soln_status sets them when it fuses GNSS
# (velocity and height are GNSS-aided here: the SITL's estimator fuses no barometer).
_GNSS_AIDED_FLAGS = (M.ESTIMATOR_VELOCITY_HORIZ | M.ESTIMATOR_VELOCITY_VERT | M.ESTIMATOR_POS_HORIZ_REL
                     | M.ESTIMATOR_POS_HORIZ_ABS | M.ESTIMATOR_POS_VERT_ABS | M.ESTIMATOR_PRED_POS_HORIZ_REL
                     | M.ESTIMATOR_PRED_POS_HORIZ_ABS)

UINT16_UNKNOWN = 0xFFFF
INT16_UNKNOWN = 0x7FFF
STATUSTEXT_CHUNK_CHARS = 50

_NO_REPR_OFFSET_Q = (0.0, 0.0, 0.0, 0.0)
"""ATTITUDE_QUATERNION.repr_offset_q of a vehicle without a rotated estimator frame (pymavlink's default)."""

# The covariance entries PX4's ODOMETRY stream fills (the diagonal of the row-major upper-right triangles);
# every other entry is NaN, as PX4 sends it.
_POSE_COV_DIAGONAL = (0, 6, 11, 15, 18, 20)
"""pose_covariance: x, y, z, roll, pitch, yaw."""
_VELOCITY_COV_DIAGONAL = (0, 6, 11)
"""velocity_covariance: vx, vy, vz."""
_NAN_COVARIANCE = (math.nan,) * 21
_POSITION_TARGET_BITS = (PT_IGNORE_X, PT_IGNORE_Y, PT_IGNORE_Z, PT_IGNORE_VX, PT_IGNORE_VY, PT_IGNORE_VZ, PT_IGNORE_AX,
                         PT_IGNORE_AY, PT_IGNORE_AZ, PT_IGNORE_YAW, PT_IGNORE_YAW_RATE)
"""POSITION_TARGET_LOCAL_NED's ignore bits, in the order of x, y, z, vx, vy, vz, afx, afy, afz, yaw, yaw_rate."""


def time_boot_ms(time_s: float) -> int:
    """time_boot_ms of a simulated time (via whole microseconds, so that 0.052 s is 52 ms, never 51)."""
    return (round(time_s * 1e6) // 1000) & 0xFFFFFFFF


def time_usec(time_s: float) -> int:
    """A time_usec field of a simulated time (never negative)."""
    return max(0, round(time_s * 1e6))


def _f(value: float) -> float:
    """A float field; NaN stays NaN (MAVLink's "unknown")."""
    return float(value)


def _clamp_int(value: float, lo: int, hi: int) -> int:
    if not math.isfinite(value):
        return 0
    return max(lo, min(hi, round(value)))


class Telemetry:
    """The message builders of an Autopilot: `builders[msg_id](link)` is the message to send now, or
    None when there is none yet (no GPS fix, no new fix, no valid position)."""

    def __init__(self, autopilot: Autopilot, identity: VehicleIdentity) -> None:
        self.autopilot = autopilot
        self.identity = identity
        self._statustext_id = 0  # id of the last chunked STATUSTEXT
        # The estimate and its geodetic position change only when the Autopilot steps: build them once
        # per step for all messages and instances (the snapshot and the projection cost microseconds each).
        self._cache_time_s = math.nan
        self._cached_estimate: Any = None
        self._cached_geodetic: Any = None
        self.builders: Mapping[int, Callable[[MavlinkInstance], MAVMessage | FieldValues | None]] = {
            M.MAVLINK_MSG_ID_HEARTBEAT: self._build_heartbeat,
            M.MAVLINK_MSG_ID_SYS_STATUS: self._build_sys_status,
            M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._build_extended_sys_state,
            M.MAVLINK_MSG_ID_HOME_POSITION: self._build_home_position,
            M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._build_global_position_int,
            M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._build_local_position_ned,
            M.MAVLINK_MSG_ID_ATTITUDE: self._build_attitude,
            M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: self._build_attitude_quaternion,
            M.MAVLINK_MSG_ID_HIGHRES_IMU: self._build_highres_imu,
            M.MAVLINK_MSG_ID_GPS_RAW_INT: self._build_gps_raw_int,
            M.MAVLINK_MSG_ID_BATTERY_STATUS: self._build_battery_status,
            M.MAVLINK_MSG_ID_ESTIMATOR_STATUS: self._build_estimator_status,
            M.MAVLINK_MSG_ID_ALTITUDE: self._build_altitude,
            M.MAVLINK_MSG_ID_VFR_HUD: self._build_vfr_hud,
            M.MAVLINK_MSG_ID_ATTITUDE_TARGET: self._build_attitude_target,
            M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: self._build_position_target_local_ned,
            M.MAVLINK_MSG_ID_ODOMETRY: self._build_odometry,
            M.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self.autopilot_version,
            M.MAVLINK_MSG_ID_TIMESYNC: self._build_timesync_request,
        }
        """Message id -> builder; the ids REQUEST_MESSAGE and SET_MESSAGE_INTERVAL accept."""

    def build_requested(self, link: MavlinkInstance, msg_id: int) -> MAVMessage | FieldValues | None:
        """The message a client asked for (REQUEST_MESSAGE), or None when it is not available now; a request
        always gets the newest GPS fix, even one already streamed."""
        builder = self.builders.get(msg_id)
        if builder is None:
            return None
        if msg_id == M.MAVLINK_MSG_ID_GPS_RAW_INT:
            link.last_gps_sent_s = -math.inf
        return builder(link)

    def statustext_messages(self, link: MavlinkInstance, severity: int, text: str) -> list[MAVMessage]:
        """STATUSTEXT of one text: one message, or chunks sharing a non-zero id when it is longer than 50."""
        raw = text.encode("utf-8", errors="replace")
        if len(raw) <= STATUSTEXT_CHUNK_CHARS:
            return [link.encoder.statustext_encode(int(severity), raw)]
        self._statustext_id = self._statustext_id % 0xFFFF + 1
        chunks = [raw[i:i + STATUSTEXT_CHUNK_CHARS] for i in range(0, len(raw), STATUSTEXT_CHUNK_CHARS)]
        return [link.encoder.statustext_encode(int(severity), c, self._statustext_id, seq)
                for seq, c in enumerate(chunks)]

    def autopilot_version(self, link: MavlinkInstance) -> MAVMessage:
        """AUTOPILOT_VERSION: the identity's capabilities, flight-software version and UID."""
        ident = self.identity
        return link.encoder.autopilot_version_encode(
            ident.capabilities, ident.flight_sw_version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, ident.uid)

    # -- the Autopilot's state, once per step --------------------------------------------------------

    def _estimate(self) -> Any:
        """The Autopilot's estimate, snapshotted once per simulation step."""
        now_s = self.autopilot.time_s
        if now_s != self._cache_time_s:
            self._cache_time_s = now_s
            self._cached_estimate = self.autopilot.estimate
            self._cached_geodetic = None
        return self._cached_estimate

    def _estimate_geodetic(self) -> Any:
        """Geodetic position of the estimate (PX4's projection around home), once per step."""
        est = self._estimate()
        if self._cached_geodetic is None:
            self._cached_geodetic = ned_to_geodetic(est.position_ned_m, self.autopilot.home)
        return self._cached_geodetic

    def _main_sub_mode(self) -> tuple[int, int]:
        nav = self.autopilot.nav_state
        return int(nav.px4_main_mode), int(nav.px4_sub_mode)

    def _system_status(self) -> int:
        # PX4's HEARTBEAT: armed -> CRITICAL while a failsafe is active, else ACTIVE; disarmed -> STANDBY.
        ap = self.autopilot
        if ap.crashed:
            return M.MAV_STATE_EMERGENCY
        if not ap.armed:
            return M.MAV_STATE_STANDBY
        return M.MAV_STATE_CRITICAL if ap.failsafe else M.MAV_STATE_ACTIVE

    def _prearm_ok(self) -> bool:
        # The Autopilot's own arming checks (sim/autopilot/stack.py arm()): a valid position estimate, not crashed.
        ap = self.autopilot
        est = self._estimate()
        return bool(est.position_valid and est.velocity_valid and ap.gps is not None and not ap.crashed)

    def _gnss_fusion_active(self) -> bool:
        """EKF2's control_status `gps` flag: the estimator runs and a 3D fix came within GNSS_DATA_TIMEOUT_S.

        A fix rejected by the gate (a glitch) keeps it set, as in EKF2, until the estimator resets to GNSS;
        a receiver reporting no fix (a GPS loss) clears it with its first such report, as EKF2's GNSS
        quality check (fix type >= 3) stops the fusion.
        """
        ap = self.autopilot
        gps = ap.gps
        return bool(gps is not None and gps.has_3d_fix and ap.time_s - gps.time_s <= GNSS_DATA_TIMEOUT_S
                    and ap.estimator.initialised)

    # -- the builders --------------------------------------------------------------------------------

    def _build_heartbeat(self, link: MavlinkInstance) -> MAVMessage:
        main, sub = self._main_sub_mode()
        ident = self.identity
        return link.encoder.heartbeat_encode(ident.mav_type, ident.autopilot,
                                             px4_base_mode(main, self.autopilot.armed),
                                             px4_custom_mode(main, sub), self._system_status())

    def _build_sys_status(self, link: MavlinkInstance) -> MAVMessage:
        ap = self.autopilot
        health = _ALWAYS_HEALTHY
        # PX4's commander counts the GPS present and healthy only while EKF2 fuses GNSS (estimatorCheck.cpp:
        # setIsPresent(gps) under CS_GNSS_POS), so a lost GPS clears the bit while the position, dead-reckoned,
        # is still valid.
        if self._gnss_fusion_active() and self._estimate().position_valid:
            health |= M.MAV_SYS_STATUS_SENSOR_GPS
        if self._prearm_ok():
            health |= M.MAV_SYS_STATUS_PREARM_CHECK
        bat = ap.battery
        return link.encoder.sys_status_encode(
            SENSORS_PRESENT, SENSORS_PRESENT, health, 0,
            _clamp_int(bat.voltage_v * 1000.0, 0, 0xFFFE), _clamp_int(bat.current_a * 100.0, -1, 0x7FFF),
            _clamp_int(bat.remaining_frac * 100.0, 0, 100), 0, 0, 0, 0, 0, 0)

    def _build_extended_sys_state(self, link: MavlinkInstance) -> MAVMessage:
        return link.encoder.extended_sys_state_encode(M.MAV_VTOL_STATE_UNDEFINED,
                                                      int(self.autopilot.landed_state))

    def _build_home_position(self, link: MavlinkInstance) -> MAVMessage | None:
        ap = self.autopilot
        # PX4 publishes home once it has a global position; before the first fix there is none.
        if ap.gps is None or not self._estimate().position_valid:
            return None
        home = ap.home
        return link.encoder.home_position_encode(
            round(home.lat_deg * 1e7), round(home.lon_deg * 1e7), round(home.alt_m * 1000.0),
            0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, time_usec(ap.time_s))

    def _build_global_position_int(self, link: MavlinkInstance) -> FieldValues | None:
        est = self._estimate()
        if not est.position_valid:
            return None
        pos = est.position_ned_m
        geo = self._estimate_geodetic()
        vel = est.velocity_ned_mps
        yaw_deg = math.degrees(float(est.euler_rad[2])) % 360.0
        return FieldValues(STREAM_PACKERS[M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT], (
            time_boot_ms(est.time_s), round(geo.lat_deg * 1e7), round(geo.lon_deg * 1e7),
            round(geo.alt_m * 1000.0), round(-float(pos[2]) * 1000.0),
            _clamp_int(vel[0] * 100.0, -32767, 32767), _clamp_int(vel[1] * 100.0, -32767, 32767),
            _clamp_int(vel[2] * 100.0, -32767, 32767), round(yaw_deg * 100.0) % 36000))

    def _build_local_position_ned(self, link: MavlinkInstance) -> FieldValues | None:
        est = self._estimate()
        if not est.position_valid:
            return None
        p, v = est.position_ned_m.tolist(), est.velocity_ned_mps.tolist()
        return FieldValues(STREAM_PACKERS[M.MAVLINK_MSG_ID_LOCAL_POSITION_NED],
                           (time_boot_ms(est.time_s), p[0], p[1], p[2], v[0], v[1], v[2]))

    def _build_attitude(self, link: MavlinkInstance) -> FieldValues:
        est = self._estimate()
        e, w = est.euler_rad.tolist(), est.angular_velocity_frd_radps.tolist()
        return FieldValues(STREAM_PACKERS[M.MAVLINK_MSG_ID_ATTITUDE],
                           (time_boot_ms(est.time_s), e[0], e[1], e[2], w[0], w[1], w[2]))

    def _build_attitude_quaternion(self, link: MavlinkInstance) -> FieldValues:
        est = self._estimate()
        q, w = est.quaternion_wxyz.tolist(), est.angular_velocity_frd_radps.tolist()
        return FieldValues(STREAM_PACKERS[M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION],
                           (time_boot_ms(est.time_s), q[0], q[1], q[2], q[3], w[0], w[1], w[2], _NO_REPR_OFFSET_Q))

    def _build_highres_imu(self, link: MavlinkInstance) -> FieldValues:
        imu = self.autopilot.imu
        a, g, m = imu.accel_frd_mps2.tolist(), imu.gyro_frd_radps.tolist(), imu.mag_frd_gauss.tolist()
        # fields_updated: accel, gyro, mag (bits 0-8), abs pressure, pressure altitude, temperature.
        updated = 0x1FF | 0x200 | 0x800 | 0x1000
        return FieldValues(STREAM_PACKERS[M.MAVLINK_MSG_ID_HIGHRES_IMU], (
            time_usec(imu.time_s), a[0], a[1], a[2], g[0], g[1], g[2], m[0], m[1], m[2],
            _f(imu.pressure_hpa), 0.0, _f(imu.pressure_altitude_m), _f(imu.temperature_degc), updated, 0))

    def _build_gps_raw_int(self, link: MavlinkInstance) -> MAVMessage | None:
        gps = self.autopilot.gps
        if gps is None or gps.time_s <= link.last_gps_sent_s:
            return None  # PX4 sends GPS_RAW_INT per new fix
        link.last_gps_sent_s = gps.time_s
        v = gps.velocity_ned_mps
        ground_speed = math.hypot(float(v[0]), float(v[1]))
        cog_cdeg = round(math.degrees(math.atan2(float(v[1]), float(v[0]))) % 360.0 * 100.0) % 36000
        # HDOP/VDOP approximated as eph/epv over a 1 m user-equivalent range error.
        return link.encoder.gps_raw_int_encode(
            time_usec(gps.time_s), int(gps.fix_type), round(gps.lat_deg * 1e7), round(gps.lon_deg * 1e7),
            round(gps.alt_m * 1000.0), _clamp_int(gps.eph_m * 100.0, 0, 0xFFFE),
            _clamp_int(gps.epv_m * 100.0, 0, 0xFFFE), _clamp_int(ground_speed * 100.0, 0, 0xFFFE),
            cog_cdeg if ground_speed > 0.05 else UINT16_UNKNOWN, int(gps.satellites_visible),
            round(gps.alt_m * 1000.0), _clamp_int(gps.eph_m * 1000.0, 0, 0xFFFFFFFF),
            _clamp_int(gps.epv_m * 1000.0, 0, 0xFFFFFFFF), 0, 0, 0)

    def _build_battery_status(self, link: MavlinkInstance) -> MAVMessage:
        bat = self.autopilot.battery
        # PX4 without per-cell data: total voltage in the first cell, the rest "unknown".
        voltages = [_clamp_int(bat.voltage_v * 1000.0, 0, 0xFFFE)] + [UINT16_UNKNOWN] * 9
        return link.encoder.battery_status_encode(
            0, M.MAV_BATTERY_FUNCTION_ALL, M.MAV_BATTERY_TYPE_LIPO, INT16_UNKNOWN, voltages,
            _clamp_int(bat.current_a * 100.0, -1, 0x7FFF), -1, -1,
            _clamp_int(bat.remaining_frac * 100.0, 0, 100), 0, M.MAV_BATTERY_CHARGE_STATE_OK)

    def _build_estimator_status(self, link: MavlinkInstance) -> MAVMessage:
        """ESTIMATOR_STATUS as PX4's stream fills it from EKF2 (get_ekf_soln_status, get_innovation_test_status).

        Test ratios are EKF2's: the square root of innovation^2 / (gate^2 * innovation variance) of the
        newest fix, per group (horizontal position, height, velocity), NaN while GNSS is not fused (EKF2
        reports NaN without an aiding source of that kind). What the SITL's estimator does not model is
        sent as EKF2 sends it without that sensor: mag 0 (no magnetometer fusion: the heading error is a
        model, not a filter), hagl NaN (no range finder), tas 0 (no airspeed). The accuracies are the
        estimate's eph/epv (EKF2's local position accuracy), inf before the first fix.
        """
        est = self._estimate()
        ratios = self.autopilot.estimator.test_ratios
        gnss = self._gnss_fusion_active()
        flags = M.ESTIMATOR_ATTITUDE | (_GNSS_AIDED_FLAGS if gnss else M.ESTIMATOR_CONST_POS_MODE)
        if ratios["pos_h"] > 1.0 or ratios["vel"] > 1.0:
            flags |= M.ESTIMATOR_GPS_GLITCH  # EKF2: the newest GNSS position or velocity innovation was rejected

        def ratio(group: str) -> float:
            return math.sqrt(ratios[group]) if gnss else math.nan

        return link.encoder.estimator_status_encode(
            time_usec(est.time_s), flags, ratio("vel"), ratio("pos_h"), ratio("pos_v"), 0.0, math.nan, 0.0,
            float(est.eph_m), float(est.epv_m))

    def _build_altitude(self, link: MavlinkInstance) -> FieldValues:
        """ALTITUDE as PX4's stream fills it: the barometric altitude (AMSL, standard atmosphere), and from the
        estimate its AMSL altitude, -z, and the height above home; no terrain or range finder (NaN). Before
        the estimate is valid only the barometric altitude."""
        ap = self.autopilot
        est = self._estimate()
        sensors = ap.sensors
        monotonic = float(sensors.pressure_altitude_m) if sensors.pressure_hpa > 0.0 else math.nan
        amsl = local = math.nan
        if est.position_valid:
            local = -float(est.position_ned_m[2])
            amsl = ap.home.alt_m + local  # the estimate's geodetic altitude (PX4's projection keeps heights)
        # altitude_relative: the height above home, which is the local frame's origin here (HOME_POSITION
        # x = y = z = 0), so altitude_local.
        return FieldValues(STREAM_PACKERS[M.MAVLINK_MSG_ID_ALTITUDE],
                           (time_usec(ap.time_s), monotonic, amsl, local, local, math.nan, math.nan))

    def _build_vfr_hud(self, link: MavlinkInstance) -> FieldValues:
        """VFR_HUD as PX4 v1.16.1 sends it from a multicopter without an airspeed sensor: airspeed 0, ground
        speed and climb rate of the estimate (climb 0 while the velocity is not valid), heading in whole
        degrees (0..359, truncated), throttle in whole percent of the commanded collective thrust (0 when
        disarmed), the estimate's AMSL altitude (the barometric one while the position is not valid)."""
        ap = self.autopilot
        est = self._estimate()
        vn, ve, vd = est.velocity_ned_mps.tolist()
        heading = int(math.degrees(float(est.euler_rad[2]) % (2.0 * math.pi))) % 360
        throttle = _clamp_int(math.floor(100.0 * ap.thrust_setpoint), 0, 100)
        if est.position_valid:
            alt = ap.home.alt_m - float(est.position_ned_m[2])
        else:
            alt = float(ap.sensors.pressure_altitude_m)
        climb = -vd if est.velocity_valid else 0.0
        return FieldValues(STREAM_PACKERS[M.MAVLINK_MSG_ID_VFR_HUD],
                           (0.0, math.hypot(vn, ve), heading, throttle, alt, climb))

    def _build_attitude_target(self, link: MavlinkInstance) -> FieldValues:
        """ATTITUDE_TARGET as PX4's stream fills it (type_mask 0): the attitude setpoint, the body-rate setpoint
        and the collective thrust (`Autopilot.attitude_target`)."""
        ap = self.autopilot
        q, rates, thrust = ap.attitude_target
        return FieldValues(STREAM_PACKERS[M.MAVLINK_MSG_ID_ATTITUDE_TARGET],
                           (time_boot_ms(ap.time_s), 0, q, rates[0], rates[1], rates[2], thrust))

    def _build_position_target_local_ned(self, link: MavlinkInstance) -> FieldValues | None:
        """POSITION_TARGET_LOCAL_NED as PX4's stream fills it from the position controller's setpoint
        (`Autopilot.position_target`): MAV_FRAME_LOCAL_NED, an ignore bit of the type mask for each NaN field.
        Not sent while the position controller is off (an attitude setpoint flies), as PX4 publishes none."""
        ap = self.autopilot
        target = ap.position_target
        if target is None:
            return None
        (x, y, z), (vx, vy, vz), (ax, ay, az) = (target.position_ned_m, target.velocity_ned_mps,
                                                 target.acceleration_ned_mps2)
        yaw, yaw_rate = target.yaw_rad, target.yaw_rate_radps
        mask = 0
        for bit, value in zip(_POSITION_TARGET_BITS, (x, y, z, vx, vy, vz, ax, ay, az, yaw, yaw_rate), strict=True):
            if value != value:
                mask |= bit
        return FieldValues(STREAM_PACKERS[M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED],
                           (time_boot_ms(ap.time_s), M.MAV_FRAME_LOCAL_NED, mask, x, y, z, vx, vy, vz, ax, ay, az,
                            yaw, yaw_rate))

    def _build_odometry(self, link: MavlinkInstance) -> FieldValues | None:
        """ODOMETRY as PX4 v1.16.1 sends EKF2's vehicle_odometry: pose in MAV_FRAME_LOCAL_NED, and the velocity
        in the frame child_frame_id names, which is MAV_FRAME_LOCAL_NED too (EKF2's velocity frame is NED; the
        velocity is not rotated into the body); quaternion body FRD -> NED; body rates FRD. The covariances
        are NaN but for their diagonals: the estimate's position and velocity variance per axis (its 1-sigma
        model squared) and the attitude error model's variance. estimator_type MAV_ESTIMATOR_TYPE_AUTOPILOT,
        reset_counter the estimator's resets to GNSS, quality 0 (unknown), as PX4 sends them. None until
        the position estimate is valid."""
        ap = self.autopilot
        est = self._estimate()
        if not est.position_valid:
            return None
        p, v = est.position_ned_m.tolist(), est.velocity_ned_mps.tolist()
        w = est.angular_velocity_frd_radps.tolist()
        var_h, var_v = float(est.eph_m) ** 2, float(est.epv_m) ** 2
        noise = ap.noise
        att, heading = noise.attitude_error_std_rad ** 2, noise.heading_error_std_rad ** 2
        pose = list(_NAN_COVARIANCE)
        for i, value in zip(_POSE_COV_DIAGONAL, (var_h, var_h, var_v, att, att, heading), strict=True):
            pose[i] = value
        var_vel = ap.estimator.velocity_sigma_mps() ** 2
        velocity = list(_NAN_COVARIANCE)
        for i in _VELOCITY_COV_DIAGONAL:
            velocity[i] = var_vel
        return FieldValues(STREAM_PACKERS[M.MAVLINK_MSG_ID_ODOMETRY], (
            time_usec(est.time_s), M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_LOCAL_NED, p[0], p[1], p[2],
            est.quaternion_wxyz.tolist(), v[0], v[1], v[2], w[0], w[1], w[2], pose, velocity,
            ap.estimator.resets & 0xFF, M.MAV_ESTIMATOR_TYPE_AUTOPILOT, 0))

    def _build_timesync_request(self, link: MavlinkInstance) -> FieldValues:
        return FieldValues(STREAM_PACKERS[M.MAVLINK_MSG_ID_TIMESYNC], (0, time_usec(self.autopilot.time_s) * 1000))
