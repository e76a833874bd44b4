"""The vehicle's own state estimate: what PX4's EKF2 would publish (LOCAL_POSITION_NED, ATTITUDE).

Choice (cheap, and close to what a flight controller's filter delivers):

* Position and velocity come from a real sensor-fusion filter: per NED axis a two-state
  (position, velocity) complementary filter with fixed gains (a steady-state Kalman filter), predicted
  at every step with the accelerometer rotated into NED by the estimated attitude plus gravity, and
  corrected at every GPS fix (10 Hz) with the fix's position and velocity. So the estimate carries the
  GPS's drift and noise, the accelerometer's bias, the filter's lag - and never the truth.
* Attitude is the true attitude rotated by a small, slowly varying error (first-order Gauss-Markov per
  axis, `SensorNoise.attitude_error_std_rad` / `heading_error_std_rad`), standing in for EKF2's attitude
  error; angular velocity is the gyro minus the filter's bias estimate, which follows the gyro's true
  bias with a 20 s lag (EKF2 learns gyro bias on a similar time scale).
* The per-step arithmetic is compiled (`sim._fcu_kernels.estimator_step`); GPS fusion (10 Hz) and the
  attitude error process (50 Hz) stay Python.
* GPS fixes are gated as EKF2 gates them (EKF2_GPS_P_GATE = EKF2_GPS_V_GATE = 5 standard deviations):
  per group (horizontal position, vertical position, velocity) the test ratio
  innovation^2 / (gate^2 * (sigma_estimate^2 + sigma_gps^2)) must be at most 1, or that group is not
  fused. sigma_gps is the receiver's eph/epv floored at EKF2_GPS_P_NOISE (0.5 m); sigma_estimate is the
  filter's own uncertainty: `steady_position_sigma_m` while fused, growing while it is not (velocity
  error times the time since the last fused position, plus half an acceleration error times the square
  of the time since the last velocity aiding). So a 50 m jump is rejected, and a glitch that ends is
  fused again as soon as it agrees.
* Without GPS (a lost receiver reports NO_FIX, or every fix is rejected) the filter dead-reckons on the
  accelerometer, its uncertainty growing as above. Validity as PX4's: position and velocity are valid
  once GPS has been fused for `valid_after_fix_s`, and stay valid while dead-reckoning for at most
  `dead_reckoning_timeout_s` (EKF2_NOAID_TOUT, 5 s) since the last aiding (GPS velocity counts, as in
  EKF2). When horizontal position has not been fused for `position_reset_timeout_s` (EKF2's
  reset_timeout_max, 7 s) and a 3D fix is there, position and velocity are reset to it (counted in
  `resets`), as EKF2 resets to GNSS after a long rejection.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from sim import _fcu_kernels as _k
from sim.vehicle.quadrotor import QuadrotorVehicle
from sim.vehicle.sensors import GpsSample, SensorNoise, SensorSuite


@dataclass(frozen=True)
class EstimatorConfig:
    """Gains and timing of the estimator (per GPS update gains of the position/velocity filter)."""

    position_gain: float = 0.15
    """Fraction of the position innovation added to the position at each fix."""
    velocity_gain: float = 0.15
    """Fraction of the velocity innovation added to the velocity at each fix."""
    position_to_velocity_gain: float = 0.05
    """Velocity correction per metre of position innovation, per fix (in 1/s times the fix period)."""
    valid_after_fix_s: float = 0.5
    dead_reckoning_timeout_s: float = 5.0
    """Valid for at most this long after the last GPS aiding (position or velocity): EKF2_NOAID_TOUT 5 s."""
    position_reset_timeout_s: float = 7.0
    """No horizontal position fused this long -> reset to the next 3D fix (EKF2 reset_timeout_max 7 s)."""
    gate_sigma: float = 5.0
    """Innovation gate in standard deviations (EKF2_GPS_P_GATE, EKF2_GPS_V_GATE)."""
    gps_position_noise_min_m: float = 0.5
    """Floor of the fix's position sigma in the gate (EKF2_GPS_P_NOISE)."""
    gps_velocity_noise_min_mps: float = 0.3
    """Floor of the fix's velocity sigma in the gate (EKF2_GPS_V_NOISE)."""
    steady_position_sigma_m: float = 0.3
    """The filter's position sigma while GPS is fused every fix (its gains are fixed, so this is a model)."""
    steady_velocity_sigma_mps: float = 0.1
    """The filter's velocity sigma while GPS is fused."""
    dead_reckoning_accel_error_mps2: float = 0.2
    """Acceleration error the dead reckoning integrates (attitude error times g, accelerometer bias):
    without velocity aiding the position sigma grows by half of it times the elapsed time squared."""
    gyro_bias_time_s: float = 20.0
    acceleration_filter_time_s: float = 0.03
    """Low-pass on the published acceleration (PX4 publishes a filtered value as well)."""
    attitude_error_period_steps: int = 5
    """The attitude error process is advanced every this many steps (50 Hz at dt 1/250 s)."""


@dataclass(frozen=True)
class VehicleEstimate:
    """What the autopilot believes and publishes. Local NED (home = mission origin), SI units."""

    time_s: float
    position_ned_m: NDArray[np.float64]
    velocity_ned_mps: NDArray[np.float64]
    acceleration_ned_mps2: NDArray[np.float64]
    quaternion_wxyz: NDArray[np.float64]
    """Body FRD -> NED."""
    euler_rad: NDArray[np.float64]
    """(roll, pitch, yaw)."""
    angular_velocity_frd_radps: NDArray[np.float64]
    position_valid: bool
    velocity_valid: bool
    eph_m: float
    """Horizontal 1-sigma of the position estimate (grows while dead-reckoning), as EKF2's local position eph."""
    epv_m: float


def quaternion_to_euler(w: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    """ZYX Euler angles (roll, pitch, yaw) of a unit quaternion."""
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    s = 2.0 * (w * y - z * x)
    pitch = math.asin(1.0 if s > 1.0 else (-1.0 if s < -1.0 else s))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


class StateEstimator:
    """Runs once per physics step after the sensors; see the module docstring for the model.

    The per-step arithmetic (attitude, gyro bias, prediction) is compiled (`sim._fcu_kernels`); the
    estimate lives in `kernel_state` (layout `EST_*` there) and is read through `pos`, `vel`, `acc`, `q`,
    `rates`, `euler()` and `snapshot()`.
    """

    def __init__(self, vehicle: QuadrotorVehicle, sensors: SensorSuite, noise: SensorNoise,
                 config: EstimatorConfig | None = None) -> None:
        self.vehicle = vehicle
        self.sensors = sensors
        self.noise = noise
        self.config = config or EstimatorConfig()
        self._rng = sensors.estimator_rng
        self._dt = vehicle.dt_s
        self.kernel_state = np.zeros(_k.EST_SIZE)
        """The estimate and its error model's state (layout `sim._fcu_kernels.EST_*`); never write it."""
        self.kernel_state[_k.EST_QW] = 1.0
        self.attitude_and_rates = self.kernel_state[_k.EST_QW:_k.EST_RATES + 3]
        """Live view of (qw, qx, qy, qz, p, q, r): what the inner loop's kernel reads."""
        params = np.zeros(_k.EP_SIZE)
        params[_k.EP_DT_S] = self._dt
        params[_k.EP_BIAS_ALPHA] = self._dt / self.config.gyro_bias_time_s
        params[_k.EP_ACC_K] = self._dt / (self.config.acceleration_filter_time_s + self._dt)
        self._kernel_params = params
        n = noise
        e = self._rng.standard_normal(3)
        self.kernel_state[_k.EST_ATT_ERR:_k.EST_ATT_ERR + 3] = (
            n.attitude_error_std_rad * e[0], n.attitude_error_std_rad * e[1], n.heading_error_std_rad * e[2])
        self._step = 0
        self.initialised = False
        self._init_time_s = 0.0
        self._last_pos_h_fused_s = -math.inf
        self._last_pos_v_fused_s = -math.inf
        self._last_vel_fused_s = -math.inf
        self.time_s = vehicle.time_s
        self.resets = 0
        """Resets of position and velocity to GPS after `position_reset_timeout_s` without fusion."""
        self.rejected = {"pos_h": 0, "pos_v": 0, "vel": 0}
        """Gate rejections per group."""
        self.no_fix_reports = 0
        """GPS reports without a 3D fix (not fused)."""
        self.test_ratios = {"pos_h": 0.0, "pos_v": 0.0, "vel": 0.0}
        """The newest fix's test ratio per group (> 1: rejected), as EKF2's estimator_innovation_test_ratios."""
        self._run_kernel(predict=False)

    @property
    def pos(self) -> list[float]:
        """Estimated position, NED, m."""
        return self.kernel_state[_k.EST_POS:_k.EST_POS + 3].tolist()

    @property
    def vel(self) -> list[float]:
        """Estimated velocity, NED, m/s."""
        return self.kernel_state[_k.EST_VEL:_k.EST_VEL + 3].tolist()

    @property
    def acc(self) -> list[float]:
        """Estimated (low-passed) acceleration, NED, m/s^2."""
        return self.kernel_state[_k.EST_ACC:_k.EST_ACC + 3].tolist()

    @property
    def q(self) -> tuple[float, float, float, float]:
        """Estimated attitude quaternion (w, x, y, z), body FRD -> NED."""
        return tuple(self.kernel_state[_k.EST_QW:_k.EST_QZ + 1].tolist())

    @property
    def rates(self) -> list[float]:
        """Estimated body rates, FRD, rad/s (gyro minus the bias estimate)."""
        return self.kernel_state[_k.EST_RATES:_k.EST_RATES + 3].tolist()

    # ------------------------------------------------------------------------------------------------
    def update(self) -> None:
        """Fuse the newest sensor readings."""
        cfg = self.config
        self._step += 1
        self.time_s = self.sensors.time_s
        if self._step % cfg.attitude_error_period_steps == 0:
            self._advance_attitude_error()
        self._run_kernel(predict=True)
        if self.sensors.gps_updated:
            self._fuse_gps()

    def start_converged(self) -> None:
        """Start from the sensors' newest GPS fix as if fusing had begun `valid_after_fix_s` ago.

        For a vehicle that has been flying for a while (`Autopilot.reset_airborne`): position and
        velocity come from the fix, as the first fix initialises them, and are valid at once.
        Raises RuntimeError if the estimator already runs or the sensors have no fix yet.
        """
        if self.initialised:
            raise RuntimeError("StateEstimator.start_converged: the estimator is already initialised; "
                               "call it on a new estimator")
        if self.sensors.gps is None:
            raise RuntimeError("StateEstimator.start_converged: the sensors have no GPS fix yet; take one first "
                               "(SensorSuite.sample_gps_now)")
        self._fuse_gps()
        self._init_time_s = self.time_s - self.config.valid_after_fix_s

    def _advance_attitude_error(self) -> None:
        n = self.noise
        dt = self.config.attitude_error_period_steps * self._dt
        phi = math.exp(-dt / n.attitude_error_time_s)
        k = math.sqrt(1.0 - phi * phi)
        z = self._rng.standard_normal(3)
        stds = (n.attitude_error_std_rad, n.attitude_error_std_rad, n.heading_error_std_rad)
        err = self.kernel_state
        for i in range(3):
            j = _k.EST_ATT_ERR + i
            err[j] = err[j] * phi + stds[i] * k * z[i]

    def _run_kernel(self, predict: bool) -> None:
        """Attitude and rates from the truth and the gyro; with `predict`, the position/velocity prediction."""
        _k.estimator_step(self.kernel_state, self._kernel_params, self.vehicle.kernel_state,
                          self.sensors.kernel_state, predict, self.initialised)

    def _initialise_from(self, gps: GpsSample) -> None:
        x = self.kernel_state
        x[_k.EST_POS:_k.EST_POS + 3] = [float(c) for c in gps.position_ned_m]
        x[_k.EST_VEL:_k.EST_VEL + 3] = [float(c) for c in gps.velocity_ned_mps]
        self._last_pos_h_fused_s = self._last_pos_v_fused_s = self._last_vel_fused_s = self.time_s

    def position_sigma_m(self) -> tuple[float, float]:
        """(horizontal, vertical) 1-sigma of the position estimate now (the gate's model, see the module)."""
        cfg = self.config
        since_vel = self.time_s - self._last_vel_fused_s
        drift = 0.5 * cfg.dead_reckoning_accel_error_mps2 * since_vel * since_vel
        out = []
        for last in (self._last_pos_h_fused_s, self._last_pos_v_fused_s):
            since = self.time_s - last
            out.append(math.sqrt(cfg.steady_position_sigma_m ** 2 + (cfg.steady_velocity_sigma_mps * since) ** 2
                                 + drift * drift))
        return out[0], out[1]

    def velocity_sigma_mps(self) -> float:
        """1-sigma of the velocity estimate now: steady while aided, growing with the acceleration error."""
        cfg = self.config
        since = self.time_s - self._last_vel_fused_s
        return math.hypot(cfg.steady_velocity_sigma_mps, cfg.dead_reckoning_accel_error_mps2 * since)

    def _fuse_gps(self) -> None:
        gps = self.sensors.gps
        assert gps is not None
        if not gps.has_3d_fix:
            self.no_fix_reports += 1
            return
        x = self.kernel_state
        if not self.initialised:
            self._initialise_from(gps)
            self.initialised = True
            self._init_time_s = self.time_s
            return
        cfg = self.config
        if self.time_s - self._last_pos_h_fused_s >= cfg.position_reset_timeout_s:
            # EKF2: horizontal position rejected (or absent) for reset_timeout_max -> reset to GNSS.
            self._initialise_from(gps)
            self.resets += 1
            return
        sigma_h, sigma_v = self.position_sigma_m()
        gate2 = cfg.gate_sigma ** 2
        gps_h = max(gps.eph_m, cfg.gps_position_noise_min_m)
        gps_v = max(gps.epv_m, cfg.gps_position_noise_min_m)
        gps_vel = cfg.gps_velocity_noise_min_mps
        ep = [float(gps.position_ned_m[i]) - x.item(_k.EST_POS + i) for i in range(3)]
        ev = [float(gps.velocity_ned_mps[i]) - x.item(_k.EST_VEL + i) for i in range(3)]
        vel_sigma = self.velocity_sigma_mps()
        ratios = {
            "pos_h": max(ep[0] ** 2, ep[1] ** 2) / (gate2 * (sigma_h ** 2 + gps_h ** 2)),
            "pos_v": ep[2] ** 2 / (gate2 * (sigma_v ** 2 + gps_v ** 2)),
            "vel": max(e * e for e in ev) / (gate2 * (vel_sigma ** 2 + gps_vel ** 2)),
        }
        self.test_ratios = ratios
        accept = {}
        for group, ratio in ratios.items():
            accept[group] = math.isfinite(ratio) and ratio <= 1.0
            if not accept[group]:
                self.rejected[group] += 1
        for i in range(3):
            pos_ok = accept["pos_h"] if i < 2 else accept["pos_v"]
            p, v = _k.EST_POS + i, _k.EST_VEL + i
            dv = 0.0
            if pos_ok:
                x[p] = x.item(p) + cfg.position_gain * ep[i]
                dv += cfg.position_to_velocity_gain * ep[i]
            if accept["vel"]:
                dv += cfg.velocity_gain * ev[i]
            x[v] = x.item(v) + dv
        if accept["pos_h"]:
            self._last_pos_h_fused_s = self.time_s
        if accept["pos_v"]:
            self._last_pos_v_fused_s = self.time_s
        if accept["vel"]:
            self._last_vel_fused_s = self.time_s

    # ------------------------------------------------------------------------------------------------
    @property
    def position_valid(self) -> bool:
        """PX4's xy_valid / z_valid: GPS fused long enough, and aided (position or velocity) recently enough."""
        last_aiding = max(self._last_pos_h_fused_s, self._last_vel_fused_s)
        return (self.initialised and self.time_s - self._init_time_s >= self.config.valid_after_fix_s
                and self.time_s - last_aiding <= self.config.dead_reckoning_timeout_s)

    @property
    def velocity_valid(self) -> bool:
        """PX4's v_xy_valid / v_z_valid (same rule as the position here)."""
        return self.position_valid

    def euler(self) -> tuple[float, float, float]:
        """Estimated (roll, pitch, yaw)."""
        return quaternion_to_euler(*self.q)

    def snapshot(self) -> VehicleEstimate:
        """The estimate now, as a frozen object."""
        x = self.kernel_state
        eph, epv = self.position_sigma_m() if self.initialised else (math.inf, math.inf)
        return VehicleEstimate(
            time_s=self.time_s,
            position_ned_m=x[_k.EST_POS:_k.EST_POS + 3].copy(),
            velocity_ned_mps=x[_k.EST_VEL:_k.EST_VEL + 3].copy(),
            acceleration_ned_mps2=x[_k.EST_ACC:_k.EST_ACC + 3].copy(),
            quaternion_wxyz=x[_k.EST_QW:_k.EST_QZ + 1].copy(),
            euler_rad=np.array(self.euler()),
            angular_velocity_frd_radps=x[_k.EST_RATES:_k.EST_RATES + 3].copy(),
            position_valid=self.position_valid,
            velocity_valid=self.velocity_valid,
            eph_m=eph,
            epv_m=epv,
        )
