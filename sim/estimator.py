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
* Validity as PX4's: position and velocity are valid once the filter has fused GPS for
  `valid_after_fix_s`, and invalid again if no fix arrives for `gps_timeout_s`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from sim.sensors import SensorNoise, SensorSuite
from sim.vehicle import STANDARD_GRAVITY_MPS2, QuadrotorVehicle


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
    gps_timeout_s: float = 1.0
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
    epv_m: float


def quaternion_to_euler(w: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    """ZYX Euler angles (roll, pitch, yaw) of a unit quaternion."""
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    s = 2.0 * (w * y - z * x)
    pitch = math.asin(1.0 if s > 1.0 else (-1.0 if s < -1.0 else s))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


class StateEstimator:
    """Runs once per physics step after the sensors; see the module docstring for the model."""

    def __init__(self, vehicle: QuadrotorVehicle, sensors: SensorSuite, noise: SensorNoise,
                 config: EstimatorConfig | None = None) -> None:
        self.vehicle = vehicle
        self.sensors = sensors
        self.noise = noise
        self.config = config or EstimatorConfig()
        self._rng = sensors.estimator_rng
        self._dt = vehicle.dt_s
        n = noise
        e = self._rng.standard_normal(3)
        self._att_err = [n.attitude_error_std_rad * e[0], n.attitude_error_std_rad * e[1],
                         n.heading_error_std_rad * e[2]]
        self._gyro_bias_est = [0.0, 0.0, 0.0]
        self._step = 0
        self.initialised = False
        self._init_time_s = 0.0
        self._last_fix_s = -math.inf
        self.pos = [0.0, 0.0, 0.0]
        self.vel = [0.0, 0.0, 0.0]
        self.acc = [0.0, 0.0, 0.0]
        self.q = (1.0, 0.0, 0.0, 0.0)
        self.rates = [0.0, 0.0, 0.0]
        self.time_s = vehicle.time_s
        self._update_attitude()

    # ------------------------------------------------------------------------------------------------
    def update(self) -> None:
        """Fuse the newest sensor readings."""
        cfg = self.config
        self._step += 1
        self.time_s = self.sensors.time_s
        if self._step % cfg.attitude_error_period_steps == 0:
            self._advance_attitude_error()
        self._update_attitude()
        self._predict()
        if self.sensors.gps_updated:
            self._fuse_gps()

    def _advance_attitude_error(self) -> None:
        n = self.noise
        dt = self.config.attitude_error_period_steps * self._dt
        phi = math.exp(-dt / n.attitude_error_time_s)
        k = math.sqrt(1.0 - phi * phi)
        z = self._rng.standard_normal(3)
        stds = (n.attitude_error_std_rad, n.attitude_error_std_rad, n.heading_error_std_rad)
        for i in range(3):
            self._att_err[i] = self._att_err[i] * phi + stds[i] * k * z[i]

    def _update_attitude(self) -> None:
        tw, tx, ty, tz = self.vehicle.quaternion_wxyz()
        # Small rotation of the error angles, applied in the body frame: q_est = q_true * dq.
        ex, ey, ez = (0.5 * a for a in self._att_err)
        norm = 1.0 / math.sqrt(1.0 + ex * ex + ey * ey + ez * ez)
        dw, dx, dy, dz = norm, ex * norm, ey * norm, ez * norm
        self.q = (tw * dw - tx * dx - ty * dy - tz * dz,
                  tw * dx + tx * dw + ty * dz - tz * dy,
                  tw * dy - tx * dz + ty * dw + tz * dx,
                  tw * dz + tx * dy - ty * dx + tz * dw)
        g = self.sensors.gyro
        a = self._dt / self.config.gyro_bias_time_s
        true_bias = self.sensors.gyro_bias
        be = self._gyro_bias_est
        for i in range(3):
            be[i] += (true_bias[i] - be[i]) * a
        self.rates = [g[0] - be[0], g[1] - be[1], g[2] - be[2]]

    def _predict(self) -> None:
        w, x, y, z = self.q
        fx, fy, fz = self.sensors.accel
        ax = (1 - 2 * (y * y + z * z)) * fx + 2 * (x * y - w * z) * fy + 2 * (x * z + w * y) * fz
        ay = 2 * (x * y + w * z) * fx + (1 - 2 * (x * x + z * z)) * fy + 2 * (y * z - w * x) * fz
        az = 2 * (x * z - w * y) * fx + 2 * (y * z + w * x) * fy + (1 - 2 * (x * x + y * y)) * fz
        az += STANDARD_GRAVITY_MPS2
        acc_in = (ax, ay, az)
        k = self._dt / (self.config.acceleration_filter_time_s + self._dt)
        dt = self._dt
        for i in range(3):
            self.acc[i] += (acc_in[i] - self.acc[i]) * k
            if self.initialised:
                self.pos[i] += self.vel[i] * dt + 0.5 * acc_in[i] * dt * dt
                self.vel[i] += acc_in[i] * dt

    def _fuse_gps(self) -> None:
        gps = self.sensors.gps
        assert gps is not None
        if not self.initialised:
            self.pos = [float(c) for c in gps.position_ned_m]
            self.vel = [float(c) for c in gps.velocity_ned_mps]
            self.initialised = True
            self._init_time_s = self.time_s
            self._last_fix_s = self.time_s
            return
        cfg = self.config
        for i in range(3):
            ep = float(gps.position_ned_m[i]) - self.pos[i]
            ev = float(gps.velocity_ned_mps[i]) - self.vel[i]
            self.pos[i] += cfg.position_gain * ep
            self.vel[i] += cfg.velocity_gain * ev + cfg.position_to_velocity_gain * ep
        self._last_fix_s = self.time_s

    # ------------------------------------------------------------------------------------------------
    @property
    def position_valid(self) -> bool:
        """PX4's xy_valid / z_valid: GPS fused long enough and recently."""
        return (self.initialised and self.time_s - self._init_time_s >= self.config.valid_after_fix_s
                and self.time_s - self._last_fix_s <= self.config.gps_timeout_s)

    @property
    def velocity_valid(self) -> bool:
        """PX4's v_xy_valid / v_z_valid (same rule as the position here)."""
        return self.position_valid

    def euler(self) -> tuple[float, float, float]:
        """Estimated (roll, pitch, yaw)."""
        return quaternion_to_euler(*self.q)

    def snapshot(self) -> VehicleEstimate:
        """The estimate now, as a frozen object."""
        gps = self.sensors.gps
        return VehicleEstimate(
            time_s=self.time_s,
            position_ned_m=np.array(self.pos),
            velocity_ned_mps=np.array(self.vel),
            acceleration_ned_mps2=np.array(self.acc),
            quaternion_wxyz=np.array(self.q),
            euler_rad=np.array(self.euler()),
            angular_velocity_frd_radps=np.array(self.rates),
            position_valid=self.position_valid,
            velocity_valid=self.velocity_valid,
            eph_m=gps.eph_m if gps is not None else math.inf,
            epv_m=gps.epv_m if gps is not None else math.inf,
        )
