"""The bridge's position/velocity estimator: a Kalman filter (filterpy) over the vehicle's telemetry.

State (9): position NED (m), velocity NED (m/s), accelerometer bias in body FRD (m/s^2). The attitude is
not estimated: it is taken from the vehicle's ATTITUDE_QUATERNION (or ATTITUDE), which makes the model
linear in the state, so filterpy's linear `KalmanFilter` with a per-step transition matrix is exact.

Prediction, per HIGHRES_IMU sample over the interval since the previous one:
    a_ned = R(q) (f_frd - b) + g,   g = (0, 0, 9.80665)
    p += v dt + a_ned dt^2 / 2,     v += a_ned dt,     b constant (random walk)
with white acceleration noise and a bias random walk (`EkfConfig`). f is the specific force the
accelerometer reads (about (0, 0, -9.81) in hover).

Updates: position and velocity measurements from LOCAL_POSITION_NED, GPS_RAW_INT and (optionally)
GLOBAL_POSITION_INT, the geodetic ones mapped to NED around the home with `sim.world.frames.geodetic_to_ned`.
Every measurement is gated BEFORE `update()`, as PX4 EKF2 does: per axis the test ratio
    innovation^2 / (gate_sigma^2 * innovation_variance)
and a group (horizontal position, vertical position, velocity) is fused only if its largest ratio is at
most 1. Ratios, innovations and decisions are kept for the log (`test_ratios`, `pop_innovations`).

Dead reckoning: the vehicle's LOCAL_POSITION_NED is GPS-aided only while GPS fixes are accepted. Once the
bridge has accepted no GPS_RAW_INT position for `gps_aiding_timeout_s` (lost, no 3D fix, or rejected by
the gate, as a jump is), `TelemetryFusion` fuses the vehicle's position and velocity with a sigma that
grows with the time since the last accepted fix, and keeps the filter's variance at least at that
(`floor_variance`): fusing one drifting source at 30 Hz as if its errors were white would shrink the
variance far below the error it really has. So the position uncertainty the watchdog checks
(`SafetyConfig.max_position_sigma_m`) grows while the vehicle dead-reckons.

Frames: the filter works in the mission's NED frame, whose geodetic origin is the reference given to
`TelemetryFusion` (the mission's home). GPS fixes are mapped around that reference. LOCAL_POSITION_NED is in
the vehicle's own local frame, whose origin is where the vehicle's estimator put it: the built-in autopilot
puts it at the mission's origin, real PX4 where the vehicle was at its first GPS fix. The vehicle says where
in HOME_POSITION (its home in geodetic and in local coordinates, so origin = home - (x, y, z)) and in
GPS_GLOBAL_ORIGIN; `TelemetryFusion` keeps that origin's offset in the mission frame (`local_offset_ned_m`),
adds it to every LOCAL_POSITION_NED and `to_vehicle_local` takes it off position setpoints.

Clock: vehicle time in seconds (time_usec / time_boot_ms). The filter is deterministic: the same inputs
give bit-identical outputs. docs/bridge-ekf.md documents states, noise, gates and health rules.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import KalmanFilter
from numpy.typing import ArrayLike, NDArray
from pymavlink.dialects.v20 import common as mavlink2

from bridge.config import DEFAULT_EKF_CONFIG, EkfConfig
from bridge.vehicle_clock import message_vehicle_time_s
from sim.world.frames import GeodeticPoint, geodetic_to_ned, ned_to_geodetic

STANDARD_GRAVITY_MPS2 = 9.80665
_GRAVITY_NED = np.array([0.0, 0.0, STANDARD_GRAVITY_MPS2])
_I3 = np.eye(3)
_POS = slice(0, 3)
_VEL = slice(3, 6)
_BIAS = slice(6, 9)
STATE_NAMES = ("north_m", "east_m", "down_m", "v_north_mps", "v_east_mps", "v_down_mps",
               "bias_x_mps2", "bias_y_mps2", "bias_z_mps2")

# Gate groups: which axes of a measurement are accepted or rejected together (PX4 EKF2 gates horizontal
# GNSS position as one, its height on its own, and GNSS velocity as one).
POSITION_GROUPS: tuple[tuple[str, tuple[int, ...]], ...] = (("pos_h", (0, 1)), ("pos_v", (2,)))
VELOCITY_GROUPS: tuple[tuple[str, tuple[int, ...]], ...] = (("vel", (0, 1, 2)),)
HORIZONTAL_VELOCITY_GROUPS: tuple[tuple[str, tuple[int, ...]], ...] = (("vel_h", (0, 1)),)


def quaternion_to_rotation(quaternion_wxyz: ArrayLike) -> NDArray[np.float64]:
    """Rotation matrix (3, 3) of a (w, x, y, z) quaternion that rotates body FRD vectors into NED."""
    w, x, y, z = np.asarray(quaternion_wxyz, dtype=np.float64)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not (n > 1e-9 and math.isfinite(n)):
        raise ValueError(f"quaternion {quaternion_wxyz!r} must be finite and non-zero")
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def euler_to_quaternion(roll_rad: float, pitch_rad: float, yaw_rad: float) -> NDArray[np.float64]:
    """(w, x, y, z) of MAVLink ATTITUDE's roll, pitch, yaw (ZYX order, body FRD -> NED)."""
    cr, sr = math.cos(roll_rad / 2), math.sin(roll_rad / 2)
    cp, sp = math.cos(pitch_rad / 2), math.sin(pitch_rad / 2)
    cy, sy = math.cos(yaw_rad / 2), math.sin(yaw_rad / 2)
    return np.array([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy])


@dataclass(frozen=True)
class EkfState:
    """A snapshot of the estimate at `time_s` (vehicle time): means and the full covariance."""

    time_s: float
    position_ned_m: NDArray[np.float64]
    velocity_ned_mps: NDArray[np.float64]
    accel_bias_frd_mps2: NDArray[np.float64]
    covariance: NDArray[np.float64]
    """(9, 9) in the order of STATE_NAMES."""

    @property
    def position_variance_m2(self) -> NDArray[np.float64]:
        """Variances of north, east, down."""
        return np.diag(self.covariance)[_POS].copy()

    @property
    def velocity_variance_m2ps2(self) -> NDArray[np.float64]:
        """Variances of the three velocity components."""
        return np.diag(self.covariance)[_VEL].copy()


@dataclass(frozen=True)
class InnovationRecord:
    """One gate decision: which sensor and axis group, the innovations, their variances, the ratio."""

    sensor: str
    group: str
    time_s: float
    innovation: tuple[float, ...]
    innovation_variance: tuple[float, ...]
    test_ratio: float
    """Largest per-axis innovation^2 / (gate^2 * innovation variance); > 1 is rejected."""
    accepted: bool


@dataclass(frozen=True)
class EkfHealth:
    """Whether the estimate can be flown on, and why not."""

    healthy: bool
    diverged: bool
    reasons: tuple[str, ...]
    time_since_position_s: float
    consecutive_position_rejections: int
    max_position_variance_m2: float


class PositionVelocityEkf:
    """Position, velocity and accelerometer-bias Kalman filter; see the module docstring.

    Feed it in vehicle time: `predict_imu` for every IMU sample, `update_position` /
    `update_velocity` for measurements (the first position initialises it), `predict_to` to read the
    state at the policy step's time without changing the filter.
    """

    def __init__(self, config: EkfConfig = DEFAULT_EKF_CONFIG) -> None:
        self.config = config
        self.reset()

    def reset(self) -> None:
        """Forget everything (e.g. after a vehicle restart): uninitialised, no IMU sample held."""
        self._kf = KalmanFilter(dim_x=9, dim_z=3)
        self.initialized = False
        self.time_s = math.nan
        self._accel_frd: NDArray[np.float64] | None = None
        self._rotation: NDArray[np.float64] | None = None
        self._accel_time_s = -math.inf
        self._last_position_time_s = -math.inf
        self._consecutive_rejections = 0
        self._diverged_reason: str | None = None
        self._ratios: dict[str, float] = {}
        self._records: deque[InnovationRecord] = deque(maxlen=self.config.max_innovation_records)
        self.counters = {"imu_samples": 0, "imu_late": 0, "stale_measurements": 0, "accepted": 0, "rejected": 0}

    # -- initialisation ------------------------------------------------------------------------------

    def initialize(self, time_s: float, position_ned_m: ArrayLike, position_sigma_m: ArrayLike,
                   velocity_ned_mps: ArrayLike | None = None, velocity_sigma_mps: ArrayLike | None = None) -> None:
        """Start the filter at a measured position (and velocity, else zero with the default prior)."""
        cfg = self.config
        p = _vec3(position_ned_m, "position_ned_m")
        ps = _vec3(position_sigma_m, "position_sigma_m")
        v = np.zeros(3) if velocity_ned_mps is None else _vec3(velocity_ned_mps, "velocity_ned_mps")
        vs = np.full(3, cfg.initial_velocity_sigma_mps) if velocity_sigma_mps is None \
            else _vec3(velocity_sigma_mps, "velocity_sigma_mps")
        self._kf.x = np.concatenate([p, v, np.zeros(3)]).reshape(9, 1)
        self._kf.P = np.diag(np.concatenate([ps ** 2, vs ** 2, np.full(3, cfg.initial_accel_bias_sigma_mps2 ** 2)]))
        self.time_s = float(time_s)
        self.initialized = True
        self._last_position_time_s = float(time_s)
        self._consecutive_rejections = 0
        self._diverged_reason = None

    # -- prediction ----------------------------------------------------------------------------------

    def _transition(self, dt_s: float, accel_held: bool) \
            -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """F, B u and Q over dt for the held IMU sample (or zero acceleration when none is held)."""
        cfg = self.config
        F = np.eye(9)
        F[_POS, _VEL] = dt_s * _I3
        Bu = np.zeros((9, 1))
        if accel_held and self._accel_frd is not None and self._rotation is not None:
            R = self._rotation
            F[_POS, _BIAS] = -0.5 * dt_s * dt_s * R
            F[_VEL, _BIAS] = -dt_s * R
            a = R @ self._accel_frd + _GRAVITY_NED
            Bu[_POS, 0] = 0.5 * dt_s * dt_s * a
            Bu[_VEL, 0] = dt_s * a
        q = cfg.accel_noise_mps2_per_rthz ** 2
        Q = np.zeros((9, 9))
        Q[_POS, _POS] = (q * dt_s ** 3 / 3.0) * _I3
        Q[_POS, _VEL] = Q[_VEL, _POS] = (q * dt_s ** 2 / 2.0) * _I3
        Q[_VEL, _VEL] = (q * dt_s) * _I3
        Q[_BIAS, _BIAS] = (cfg.accel_bias_noise_mps3_per_rthz ** 2 * dt_s) * _I3
        return F, Bu, Q

    def _segments(self, t0_s: float, t1_s: float) -> list[tuple[float, bool]]:
        """Split [t0, t1] into (dt, acceleration held?): the IMU sample is held for max_accel_hold_s."""
        hold_end = self._accel_time_s + self.config.max_accel_hold_s
        if t1_s <= hold_end:
            return [(t1_s - t0_s, True)]
        if t0_s >= hold_end:
            return [(t1_s - t0_s, False)]
        return [(hold_end - t0_s, True), (t1_s - hold_end, False)]

    def _advance(self, t_s: float) -> None:
        for dt, held in self._segments(self.time_s, t_s):
            if dt > 0.0:
                F, Bu, Q = self._transition(dt, held)
                self._kf.predict(u=np.ones((1, 1)), B=Bu, F=F, Q=Q)
        self.time_s = float(t_s)
        self._check_divergence()

    def predict_imu(self, time_s: float, specific_force_frd_mps2: ArrayLike, quaternion_wxyz: ArrayLike) -> bool:
        """Propagate to an IMU sample's time with that sample, then hold it for the next interval.

        A sample describes the interval that ends at its time (as PX4's integrated IMU samples do), but
        at most `max_accel_hold_s` of it: after a gap, the time before that is propagated with the
        previous sample (while it is held) and then with zero acceleration. A sample not newer than the
        filter's time (late, or before initialisation) only replaces the held sample. Returns True when
        the state was propagated.
        """
        f = _vec3(specific_force_frd_mps2, "specific_force_frd_mps2")
        R = quaternion_to_rotation(quaternion_wxyz)
        t = float(time_s)
        self.counters["imu_samples"] += 1
        propagate = self.initialized and t > self.time_s
        if self.initialized and not propagate:
            self.counters["imu_late"] += 1
        if propagate:
            start_s = max(self.time_s, t - self.config.max_accel_hold_s)
            if start_s > self.time_s:
                self._advance(start_s)
        self._accel_frd, self._rotation, self._accel_time_s = f, R, t
        if propagate:
            self._advance(t)
        return propagate

    def predict_to(self, time_s: float) -> EkfState:
        """The state propagated to `time_s` (held IMU sample, then zero acceleration), filter unchanged.

        A time at or before the filter's time returns the current state (no back-propagation).
        """
        if not self.initialized:
            raise RuntimeError("predict_to() before the EKF is initialised (no position measurement yet)")
        x, P = self._kf.x.copy(), self._kf.P.copy()
        t0 = self.time_s
        if time_s > t0:
            for dt, held in self._segments(t0, float(time_s)):
                if dt > 0.0:
                    F, Bu, Q = self._transition(dt, held)
                    x = F @ x + Bu
                    P = F @ P @ F.T + Q
        return _snapshot(max(t0, float(time_s)), x, P)

    @property
    def state(self) -> EkfState:
        """The estimate at the filter's own time."""
        if not self.initialized:
            raise RuntimeError("EKF state read before it is initialised (no position measurement yet)")
        return _snapshot(self.time_s, self._kf.x, self._kf.P)

    # -- updates -------------------------------------------------------------------------------------

    def _prepare(self, sensor: str, time_s: float) -> float | None:
        """Bring the filter to a measurement's time; returns its age (>= 0), or None if it is stale."""
        if time_s > self.time_s:
            self._advance(time_s)
            return 0.0
        age = self.time_s - time_s
        if age > self.config.max_measurement_age_s:
            self.counters["stale_measurements"] += 1
            return None
        return age

    def _gate_and_fuse(self, sensor: str, time_s: float, z: NDArray[np.float64], sigma: NDArray[np.float64],
                       offset: int, groups: Sequence[tuple[str, tuple[int, ...]]],
                       floor_variance: bool = False) -> dict[str, bool]:
        kf = self._kf
        gate2 = self.config.gate_sigma ** 2
        accepted_axes: list[int] = []
        decisions: dict[str, bool] = {}
        x = kf.x[:, 0]
        P = kf.P
        for group, axes in groups:
            idx = [offset + a for a in axes]
            innov = np.array([z[a] - x[i] for a, i in zip(axes, idx, strict=True)])
            var = np.array([P[i, i] + sigma[a] ** 2 for a, i in zip(axes, idx, strict=True)])
            ratios = innov ** 2 / (gate2 * var)
            ratio = float(np.max(ratios)) if np.all(np.isfinite(ratios)) else math.inf
            ok = ratio <= 1.0
            decisions[group] = ok
            self._ratios[f"{sensor}.{group}"] = ratio
            self._records.append(InnovationRecord(sensor, group, float(time_s), tuple(float(v) for v in innov),
                                                  tuple(float(v) for v in var), ratio, ok))
            self.counters["accepted" if ok else "rejected"] += 1
            if ok:
                accepted_axes.extend(axes)
        if accepted_axes:
            k = len(accepted_axes)
            H = np.zeros((k, 9))
            for row, a in enumerate(accepted_axes):
                H[row, offset + a] = 1.0
            zz = np.array([z[a] for a in accepted_axes]).reshape(k, 1)
            R = np.diag([sigma[a] ** 2 for a in accepted_axes])
            kf.update(zz, R=R, H=H)
            if floor_variance:
                self._floor_variance([offset + a for a in accepted_axes], [sigma[a] ** 2 for a in accepted_axes])
        return decisions

    def _floor_variance(self, indices: Sequence[int], floors: Sequence[float]) -> None:
        """Raise P[i, i] to at least each floor by scaling row and column i (D P D stays positive definite)."""
        P = np.array(self._kf.P, dtype=np.float64)
        for i, floor in zip(indices, floors, strict=True):
            if 0.0 < P[i, i] < floor:
                scale = math.sqrt(floor / P[i, i])
                P[i, :] *= scale
                P[:, i] *= scale
        self._kf.P = P

    def update_position(self, sensor: str, time_s: float, position_ned_m: ArrayLike,
                        sigma_m: ArrayLike, *, floor_variance: bool = False) -> dict[str, bool]:
        """Gate and fuse a position (NED, m) with per-axis standard deviations; the first one initialises.

        A measurement slightly older than the filter's time is moved forward by the estimated velocity
        times its age. With `floor_variance` the fused axes' variances are kept at least at sigma^2 (a
        source whose errors are one slow drift, not white noise). Returns the gate decision per group
        ({"pos_h": True, "pos_v": False}); empty when the measurement initialised the filter or was stale.
        """
        z = _vec3(position_ned_m, "position_ned_m")
        sigma = _vec3(sigma_m, "sigma_m")
        if not self.initialized:
            self.initialize(time_s, z, sigma)
            return {}
        age = self._prepare(sensor, time_s)
        if age is None:
            return {}
        if age > 0.0:
            z = z + self._kf.x[_VEL, 0] * age
        decisions = self._gate_and_fuse(sensor, time_s, z, sigma, 0, POSITION_GROUPS, floor_variance)
        if any(decisions.values()):
            self._last_position_time_s = self.time_s
            self._consecutive_rejections = 0
        else:
            self._consecutive_rejections += 1
        self._check_divergence()
        return decisions

    def update_velocity(self, sensor: str, time_s: float, velocity_ned_mps: ArrayLike, sigma_mps: ArrayLike,
                        *, horizontal_only: bool = False, floor_variance: bool = False) -> dict[str, bool]:
        """Gate and fuse a velocity (NED, m/s); `horizontal_only` uses north and east only (GPS_RAW_INT);
        `floor_variance` as in `update_position`."""
        z = _vec3(velocity_ned_mps, "velocity_ned_mps")
        sigma = _vec3(sigma_mps, "sigma_mps")
        if not self.initialized:
            return {}
        if self._prepare(sensor, time_s) is None:
            return {}
        groups = HORIZONTAL_VELOCITY_GROUPS if horizontal_only else VELOCITY_GROUPS
        decisions = self._gate_and_fuse(sensor, time_s, z, sigma, 3, groups, floor_variance)
        self._check_divergence()
        return decisions

    # -- health and logs -----------------------------------------------------------------------------

    def _check_divergence(self) -> None:
        if self._diverged_reason is not None or not self.initialized:
            return
        x, P = self._kf.x, self._kf.P
        cfg = self.config
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(P))):
            self._diverged_reason = "state or covariance is not finite"
        elif float(np.max(np.diag(P)[_POS])) > cfg.diverged_position_variance_m2:
            self._diverged_reason = (f"position variance {float(np.max(np.diag(P)[_POS])):.1f} m^2 above "
                                     f"{cfg.diverged_position_variance_m2:g} m^2")
        elif self._consecutive_rejections >= cfg.diverged_consecutive_rejections:
            self._diverged_reason = (f"{self._consecutive_rejections} position measurements in a row rejected "
                                     f"by the {cfg.gate_sigma:g}-sigma gate")

    @property
    def diverged(self) -> bool:
        """Latched until `reset()`: variance beyond the divergence limit, non-finite, or a run of rejections."""
        return self._diverged_reason is not None

    def health(self, time_s: float | None = None) -> EkfHealth:
        """Health at `time_s` (default: the filter's time); healthy means safe to fly on."""
        cfg = self.config
        if not self.initialized:
            return EkfHealth(False, False, ("not initialised: no position measurement yet",), math.inf, 0, math.inf)
        now = self.time_s if time_s is None else max(float(time_s), self.time_s)
        reasons = []
        if self._diverged_reason is not None:
            reasons.append(f"diverged: {self._diverged_reason}")
        since = now - self._last_position_time_s
        if since > cfg.max_time_without_position_s:
            reasons.append(f"no accepted position update for {since:.2f} s "
                           f"(limit {cfg.max_time_without_position_s:g} s)")
        max_var = float(np.max(np.diag(self._kf.P)[_POS]))
        if max_var > cfg.max_position_variance_m2:
            reasons.append(f"position variance {max_var:.2f} m^2 above {cfg.max_position_variance_m2:g} m^2")
        return EkfHealth(not reasons, self.diverged, tuple(reasons), since, self._consecutive_rejections, max_var)

    @property
    def test_ratios(self) -> dict[str, float]:
        """The latest test ratio of each "sensor.group" ("gps.pos_h", "local_position.vel", ...)."""
        return dict(self._ratios)

    def pop_innovations(self) -> list[InnovationRecord]:
        """Gate decisions since the last call, oldest first (for the policy log)."""
        records = list(self._records)
        self._records.clear()
        return records


def _snapshot(time_s: float, x: NDArray[np.float64], P: NDArray[np.float64]) -> EkfState:
    flat = np.asarray(x, dtype=np.float64).reshape(9)
    return EkfState(float(time_s), flat[_POS].copy(), flat[_VEL].copy(), flat[_BIAS].copy(),
                    np.array(P, dtype=np.float64, copy=True))


def _vec3(value: ArrayLike, name: str) -> NDArray[np.float64]:
    v = np.asarray(value, dtype=np.float64).reshape(-1)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{name} = {value!r}: must be three finite numbers")
    return v


# ---------------------------------------------------------------------------------------------------
# MAVLink telemetry -> EKF
# ---------------------------------------------------------------------------------------------------

M = mavlink2
_UINT16_UNKNOWN = 0xFFFF
_GPS_FIX_3D = 3
SENSOR_LOCAL_POSITION = "local_position"
SENSOR_GPS = "gps"
SENSOR_GLOBAL_POSITION = "global_position"
ORIGIN_RESET_M = 0.05
"""A vehicle origin this far (any axis) from the one assumed before it was told drops the estimate made on it."""


def vehicle_local_origin(msg: mavlink2.MAVLink_message) -> GeodeticPoint | None:
    """The geodetic origin of the vehicle's local frame that a message tells: GPS_GLOBAL_ORIGIN directly, or
    HOME_POSITION (the home in geodetic and in local coordinates: origin = home - (x, y, z)); else None."""
    msg_id = msg.get_msgId()
    if msg_id == M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN:
        return GeodeticPoint(msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)
    if msg_id != M.MAVLINK_MSG_ID_HOME_POSITION:
        return None
    local = (float(msg.x), float(msg.y), float(msg.z))
    if not all(math.isfinite(c) for c in local):
        return None
    home = GeodeticPoint(msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)
    return ned_to_geodetic(tuple(-c for c in local), home)


class TelemetryFusion:
    """Feeds the vehicle's MAVLink messages into a `PositionVelocityEkf`.

    HIGHRES_IMU predicts (with the newest ATTITUDE_QUATERNION, or ATTITUDE when no quaternion came);
    LOCAL_POSITION_NED, GPS_RAW_INT (3D fix) and, if enabled in `EkfConfig.sources`, GLOBAL_POSITION_INT
    update. `home` is the geodetic origin of the filter's frame (the mission's home; the module docstring):
    GPS positions are mapped around it, and LOCAL_POSITION_NED is moved into it by the offset of the
    vehicle's local origin, which HOME_POSITION and GPS_GLOBAL_ORIGIN tell. Until the vehicle has told it,
    its local origin is taken to be `home`; when it then turns out to lie elsewhere, an estimate made before
    is dropped (`reset` of the EKF, only ever before arming: the bridge arms once HOME_POSITION came).
    Without `home`, the vehicle's local origin, once told, is the frame's origin (offset zero).
    Call `handle(msg)` for every message of the autopilot and `reset()` after a vehicle restart.
    """

    def __init__(self, ekf: PositionVelocityEkf | None = None, *, home: GeodeticPoint | None = None) -> None:
        self.ekf = ekf if ekf is not None else PositionVelocityEkf()
        self.home = home
        """The geodetic origin of the filter's (the mission's) frame; None until known."""
        self._initial_home = home
        self.vehicle_home: GeodeticPoint | None = None
        """The vehicle's home from its HOME_POSITION (where real PX4 armed; the built-in autopilot's mission home)."""
        self.vehicle_origin: GeodeticPoint | None = None
        """The geodetic origin of the vehicle's local frame (LOCAL_POSITION_NED 0, 0, 0), once the vehicle told it."""
        self.local_offset_ned_m = np.zeros(3)
        """Where the vehicle's local origin is in the filter's frame (NED, m): added to LOCAL_POSITION_NED."""
        self.origin_resets = 0
        """Times an estimate was dropped because the vehicle's local origin turned out elsewhere than assumed."""
        self.quaternion_wxyz: NDArray[np.float64] | None = None
        self._has_quaternion_message = False
        self.skipped = {"imu_without_attitude": 0, "gps_without_home": 0, "gps_no_3d_fix": 0}
        self.last_gps_accepted_s = -math.inf
        """Vehicle time of the newest GPS_RAW_INT position the gate accepted (-inf: none yet)."""

    def reset(self) -> None:
        """Reset the EKF and the attitude; the vehicle's home and local origin are learnt again."""
        self.ekf.reset()
        self.quaternion_wxyz = None
        self._has_quaternion_message = False
        self.home = self._initial_home
        self.vehicle_home = None
        self.vehicle_origin = None
        self.local_offset_ned_m = np.zeros(3)
        self.last_gps_accepted_s = -math.inf

    @property
    def origin_known(self) -> bool:
        """Whether the vehicle has told where its local frame's origin is (HOME_POSITION or GPS_GLOBAL_ORIGIN)."""
        return self.vehicle_origin is not None

    def to_vehicle_local(self, position_ned_m: ArrayLike) -> NDArray[np.float64]:
        """A position of the filter's (the mission's) NED frame in the vehicle's local frame, for a setpoint."""
        return np.asarray(position_ned_m, dtype=np.float64) - self.local_offset_ned_m

    def _set_vehicle_origin(self, origin: GeodeticPoint) -> None:
        """The vehicle's local origin is `origin`: set the offset (and drop an estimate made on a wrong guess)."""
        if self.home is None:
            self.home = origin
        offset = geodetic_to_ned(origin, self.home)
        if self.vehicle_origin is None and self.ekf.initialized \
                and float(np.max(np.abs(offset - self.local_offset_ned_m))) > ORIGIN_RESET_M:
            self.ekf.reset()  # it fused local positions as if the origin were the reference
            self.origin_resets += 1
        self.vehicle_origin = origin
        self.local_offset_ned_m = offset

    def dead_reckoning_s(self, time_s: float) -> float:
        """Vehicle seconds the vehicle has been dead-reckoning at `time_s` (0 while GPS-aided, see the module).

        Counted from the newest accepted GPS fix once none came for `gps_aiding_timeout_s`; 0 before the
        first accepted fix or when GPS is not one of `EkfConfig.sources` (nothing to tell then).
        """
        cfg = self.ekf.config
        if SENSOR_GPS not in cfg.sources or not math.isfinite(self.last_gps_accepted_s):
            return 0.0
        since = float(time_s) - self.last_gps_accepted_s
        return since if since > cfg.gps_aiding_timeout_s else 0.0

    def local_sigmas(self, time_s: float) -> tuple[float, float]:
        """(position sigma m, velocity sigma m/s) of the vehicle's LOCAL_POSITION_NED at `time_s`."""
        cfg = self.ekf.config
        t = self.dead_reckoning_s(time_s)
        a = cfg.vehicle_dead_reckoning_accel_error_mps2
        return (math.hypot(cfg.local_position_sigma_m, 0.5 * a * t * t),
                math.hypot(cfg.local_velocity_sigma_mps, a * t))

    def handle(self, msg: mavlink2.MAVLink_message) -> None:
        """Use one message if it is one the EKF needs; others are ignored."""
        msg_id = msg.get_msgId()
        cfg = self.ekf.config
        if msg_id == M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            self.quaternion_wxyz = np.array([msg.q1, msg.q2, msg.q3, msg.q4], dtype=np.float64)
            self._has_quaternion_message = True
        elif msg_id == M.MAVLINK_MSG_ID_ATTITUDE:
            if not self._has_quaternion_message:
                self.quaternion_wxyz = euler_to_quaternion(msg.roll, msg.pitch, msg.yaw)
        elif msg_id in (M.MAVLINK_MSG_ID_HOME_POSITION, M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN):
            if msg_id == M.MAVLINK_MSG_ID_HOME_POSITION:
                self.vehicle_home = GeodeticPoint(msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)
            origin = vehicle_local_origin(msg)
            if origin is not None:
                self._set_vehicle_origin(origin)
        elif msg_id == M.MAVLINK_MSG_ID_HIGHRES_IMU:
            if self.quaternion_wxyz is None:
                self.skipped["imu_without_attitude"] += 1
                return
            t = message_vehicle_time_s(msg)
            if t is not None:
                self.ekf.predict_imu(t, (msg.xacc, msg.yacc, msg.zacc), self.quaternion_wxyz)
        elif msg_id == M.MAVLINK_MSG_ID_LOCAL_POSITION_NED and SENSOR_LOCAL_POSITION in cfg.sources:
            t = message_vehicle_time_s(msg)
            if t is None:
                return
            sigma_p, sigma_v = self.local_sigmas(t)
            dead_reckoning = self.dead_reckoning_s(t) > 0.0
            position = self.local_offset_ned_m + np.array([msg.x, msg.y, msg.z], dtype=np.float64)
            self.ekf.update_position(SENSOR_LOCAL_POSITION, t, position, np.full(3, sigma_p),
                                     floor_variance=dead_reckoning)
            self.ekf.update_velocity(SENSOR_LOCAL_POSITION, t, (msg.vx, msg.vy, msg.vz), np.full(3, sigma_v),
                                     floor_variance=dead_reckoning)
        elif msg_id == M.MAVLINK_MSG_ID_GPS_RAW_INT and SENSOR_GPS in cfg.sources:
            self._handle_gps_raw(msg)
        elif msg_id == M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT and SENSOR_GLOBAL_POSITION in cfg.sources:
            t = message_vehicle_time_s(msg)
            if t is None:
                return
            if self.home is None:
                self.skipped["gps_without_home"] += 1
                return
            pos = geodetic_to_ned(GeodeticPoint(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3), self.home)
            self.ekf.update_position(SENSOR_GLOBAL_POSITION, t, pos, np.full(3, cfg.global_position_sigma_m))
            self.ekf.update_velocity(SENSOR_GLOBAL_POSITION, t, (msg.vx * 0.01, msg.vy * 0.01, msg.vz * 0.01),
                                     np.full(3, cfg.global_velocity_sigma_mps))

    def _handle_gps_raw(self, msg: mavlink2.MAVLink_message) -> None:
        cfg = self.ekf.config
        if int(msg.fix_type) < _GPS_FIX_3D:
            self.skipped["gps_no_3d_fix"] += 1
            return
        if self.home is None:
            self.skipped["gps_without_home"] += 1
            return
        t = message_vehicle_time_s(msg)
        if t is None:
            return
        pos = geodetic_to_ned(GeodeticPoint(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3), self.home)
        # MAVLink 2 accuracy fields in mm (0 = unknown); PX4 fills eph/epv with metres * 100.
        h_acc_m = _accuracy_m(getattr(msg, "h_acc", 0), msg.eph)
        v_acc_m = _accuracy_m(getattr(msg, "v_acc", 0), msg.epv)
        sigma_h = max(h_acc_m, cfg.gps_position_sigma_min_m)
        sigma_v = max(v_acc_m, cfg.gps_vertical_sigma_min_m)
        was_initialized = self.ekf.initialized
        decisions = self.ekf.update_position(SENSOR_GPS, t, pos, (sigma_h, sigma_h, sigma_v))
        if decisions.get("pos_h") or not was_initialized:
            self.last_gps_accepted_s = max(self.last_gps_accepted_s, t)
        if msg.vel != _UINT16_UNKNOWN and msg.cog != _UINT16_UNKNOWN:
            speed = msg.vel * 0.01
            course = math.radians(msg.cog * 0.01)
            vel_acc = getattr(msg, "vel_acc", 0) * 1e-3
            sigma_vel = max(vel_acc, cfg.gps_velocity_sigma_min_mps)
            self.ekf.update_velocity(SENSOR_GPS, t, (speed * math.cos(course), speed * math.sin(course), 0.0),
                                     (sigma_vel, sigma_vel, sigma_vel), horizontal_only=True)


def _accuracy_m(acc_mm: int, ep_cm: int) -> float:
    """GPS_RAW_INT accuracy in metres: the MAVLink 2 field (mm, 0 = unknown), else eph/epv, else 0."""
    if acc_mm:
        return acc_mm * 1e-3
    return ep_cm * 0.01 if ep_cm != _UINT16_UNKNOWN else 0.0
