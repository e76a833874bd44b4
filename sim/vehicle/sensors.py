"""Simulated sensors: IMU (accelerometer, gyro), magnetometer, barometer, GPS, battery monitor.

Each sensor reads the vehicle's ground truth and adds its own errors: white noise, a bias that walks
(IMU), a slowly drifting first-order Gauss-Markov error (GPS position, barometer). All noise levels are
in `SensorNoise` (units in the names); `SensorNoise.none()` gives perfect sensors for tests.

Randomness: one `numpy.random.SeedSequence(seed)` per `SensorSuite`, split into one Generator per
sensor, so a seed makes every run bit-identical, and a sensor's noise does not depend on how often the
others are sampled. The IMU draws its normals in blocks of one second (one numpy call instead of 250).
The IMU and battery arithmetic of every physics step is compiled (`sim._fcu_kernels`).

Faults (`sim.vehicle.faults`, `snakefly sitl --fault`): `set_faults` gives the suite a schedule; a GPS jump
offsets every fix, a GPS loss turns fixes into NO_FIX reports (no position), an IMU bias step adds to the
accelerometer's walking bias at its start (and takes it off at its end).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np
from numpy.typing import NDArray

from sim import _fcu_kernels as _k
from sim.validation import require_fields_positive, require_non_negative
from sim.vehicle.faults import FaultSchedule
from sim.vehicle.quadrotor import QuadrotorVehicle
from sim.world.frames import GeodeticPoint, ned_to_geodetic


@dataclass(frozen=True)
class SensorNoise:
    """Noise levels of every simulated sensor; all standard deviations (1 sigma).

    White noise is per sample at the sensor's rate; a random walk grows by `*_per_rts` per square
    root of a second; a drift is a first-order Gauss-Markov error with the given stationary standard
    deviation and correlation time. Defaults: a good consumer MEMS IMU (ICM-20602-class noise at 250 Hz)
    and a GNSS about as clean as PX4 SITL's simulated one (a few cm), far cleaner than a real
    single-band receiver (1-2 m wander); see docs/vehicle.md.
    """

    accel_white_std_mps2: float = 0.03
    accel_bias_walk_mps2_per_rts: float = 0.0005
    gyro_white_std_radps: float = 0.002
    gyro_bias_walk_radps_per_rts: float = 0.00005
    mag_white_std_gauss: float = 0.003
    baro_white_std_m: float = 0.05
    baro_drift_std_m: float = 0.1
    baro_drift_time_s: float = 100.0
    gps_position_white_std_h_m: float = 0.05
    gps_position_white_std_v_m: float = 0.08
    gps_position_drift_std_h_m: float = 0.05
    gps_position_drift_std_v_m: float = 0.08
    gps_drift_time_s: float = 60.0
    gps_velocity_white_std_mps: float = 0.05
    attitude_error_std_rad: float = 0.004
    """Roll/pitch error of the estimator's attitude (about 0.23 deg), see sim/autopilot/estimator.py."""
    heading_error_std_rad: float = 0.01
    """Yaw error of the estimator's attitude (about 0.6 deg)."""
    attitude_error_time_s: float = 5.0
    """Correlation time of the attitude estimation errors."""

    def __post_init__(self) -> None:
        times = ("baro_drift_time_s", "gps_drift_time_s", "attitude_error_time_s")
        for f in fields(self):
            if f.name not in times:
                require_non_negative("SensorNoise", f.name, getattr(self, f.name))
        require_fields_positive(self, times, unit="seconds")

    @classmethod
    def none(cls) -> SensorNoise:
        """Perfect sensors: every noise, bias and drift is zero."""
        zero = {f.name: 0.0 for f in fields(cls) if not f.name.endswith("_time_s")}
        return cls(**zero)


@dataclass(frozen=True)
class SensorConfig:
    """Rates and fixed facts of the sensors (not noise)."""

    mag_rate_hz: float = 50.0
    baro_rate_hz: float = 50.0
    gps_rate_hz: float = 10.0
    gps_first_fix_s: float = 0.5
    """Time after boot of the first GPS fix (PX4 SITL gets one almost at once)."""
    gps_satellites: int = 12
    earth_field_ned_gauss: tuple[float, float, float] = (0.2127, 0.0108, 0.4290)
    """Earth's field at PX4's SITL home (Zurich, WMM: 0.479 G, inclination 63.6 deg, declination 2.9 deg);
    a fixed field rotated into the body, enough for a heading reference."""
    sea_level_pressure_hpa: float = 1013.25
    temperature_degc: float = 25.0
    battery_cells: int = 3
    battery_capacity_ah: float = 5.0
    hover_current_a: float = 9.0
    """About 100 W at 11.1 V to hover 1 kg."""
    idle_current_a: float = 0.3


@dataclass(frozen=True)
class ImuSample:
    """The newest IMU-side readings (HIGHRES_IMU): accel, gyro at every step; mag, baro at their rates."""

    time_s: float
    accel_frd_mps2: NDArray[np.float64]
    """Specific force (what an accelerometer measures): -9.81 on z when level at rest."""
    gyro_frd_radps: NDArray[np.float64]
    mag_frd_gauss: NDArray[np.float64]
    pressure_hpa: float
    temperature_degc: float
    pressure_altitude_m: float


@dataclass(frozen=True)
class GpsSample:
    """One GPS fix (GPS_RAW_INT): WGS84 position, NED velocity, accuracy and fix quality."""

    time_s: float
    lat_deg: float
    lon_deg: float
    alt_m: float
    velocity_ned_mps: NDArray[np.float64]
    eph_m: float
    epv_m: float
    fix_type: int
    """GPS_FIX_TYPE: 3 = 3D fix, 1 = no fix (the receiver reports, but has no position to give)."""
    satellites_visible: int
    position_ned_m: NDArray[np.float64]
    """The same fix in local NED (what the estimator fuses; PX4 projects lat/lon the same way)."""

    @property
    def has_3d_fix(self) -> bool:
        """Whether the fix carries a usable 3D position (fix_type >= 3)."""
        return self.fix_type >= GPS_FIX_TYPE_3D


GPS_FIX_TYPE_NO_FIX = 1
GPS_FIX_TYPE_3D = 3
GPS_NO_FIX_ACCURACY_M = 99.99
"""eph/epv a receiver without a fix reports (PX4's GPS_RAW_INT then says 9999 cm)."""


@dataclass(frozen=True)
class BatteryState:
    """BATTERY_STATUS / SYS_STATUS battery fields."""

    voltage_v: float
    current_a: float
    remaining_frac: float


def pressure_hpa_at(altitude_m: float, sea_level_hpa: float) -> float:
    """ISA pressure at a geometric altitude (troposphere)."""
    return sea_level_hpa * (1.0 - 2.25577e-5 * altitude_m) ** 5.25588


def _gauss_markov(value: float, std: float, time_s: float, dt_s: float, normal: float) -> float:
    """One exact step of a first-order Gauss-Markov process with stationary `std`."""
    phi = math.exp(-dt_s / time_s)
    return value * phi + std * math.sqrt(1.0 - phi * phi) * normal


class SensorSuite:
    """All sensors of one vehicle; call `update()` once per physics step after the vehicle moved.

    The per-step IMU and battery arithmetic is in `sim._fcu_kernels`; their readings live in
    `kernel_state` (layout `SENS_*` there) and are read through `accel`, `gyro`, `accel_bias`,
    `gyro_bias` and `battery_current_a`.
    """

    _IMU_BLOCK = 250

    def __init__(self, vehicle: QuadrotorVehicle, home: GeodeticPoint, seed: int,
                 noise: SensorNoise | None = None, config: SensorConfig | None = None) -> None:
        self.vehicle = vehicle
        self.home = home
        self.noise = noise if noise is not None else SensorNoise()
        self.config = config or SensorConfig()
        children = np.random.SeedSequence(seed).spawn(5)
        self._rng_imu, self._rng_mag, self._rng_baro, self._rng_gps, self._rng_est = (
            np.random.Generator(np.random.PCG64(c)) for c in children)
        self._dt = vehicle.dt_s
        self._imu_normals = np.zeros((self._IMU_BLOCK, 12))
        self._imu_index = self._IMU_BLOCK
        self.kernel_state = np.zeros(_k.SENS_SIZE)
        """IMU and battery readings (layout `sim._fcu_kernels.SENS_*`); read it, never write it."""
        n = self.noise
        params = np.zeros(_k.SP_SIZE)
        params[_k.SP_WALK_ACCEL] = n.accel_bias_walk_mps2_per_rts * math.sqrt(self._dt)
        params[_k.SP_WALK_GYRO] = n.gyro_bias_walk_radps_per_rts * math.sqrt(self._dt)
        params[_k.SP_WHITE_ACCEL] = n.accel_white_std_mps2
        params[_k.SP_WHITE_GYRO] = n.gyro_white_std_radps
        params[_k.SP_DT_S] = self._dt
        params[_k.SP_IDLE_CURRENT_A] = self.config.idle_current_a
        params[_k.SP_HOVER_CURRENT_A] = self.config.hover_current_a
        params[_k.SP_HOVER_THRUST] = vehicle.config.hover_thrust_fraction
        self._kernel_params = params
        self._baro_drift = self.noise.baro_drift_std_m * float(self._rng_baro.standard_normal())
        d = self._rng_gps.standard_normal(3)
        self._gps_drift = [n.gps_position_drift_std_h_m * d[0], n.gps_position_drift_std_h_m * d[1],
                           n.gps_position_drift_std_v_m * d[2]]
        self._mag_period = max(1, round(1.0 / (self.config.mag_rate_hz * self._dt)))
        self._baro_period = max(1, round(1.0 / (self.config.baro_rate_hz * self._dt)))
        self._gps_period = max(1, round(1.0 / (self.config.gps_rate_hz * self._dt)))
        self._step = 0
        self.gps: GpsSample | None = None
        self.gps_updated = False
        """True right after a step that produced a new GPS fix."""
        self.time_s = vehicle.time_s
        self.mag = [0.0, 0.0, 0.0]
        self.pressure_hpa = 0.0
        self.pressure_altitude_m = 0.0
        self._faults: FaultSchedule | None = None
        self._sample_imu()
        self._sample_mag()
        self._sample_baro()

    def set_faults(self, faults: FaultSchedule | None) -> None:
        """Inject these faults from now on (None or an empty schedule: none)."""
        self._faults = faults if faults else None

    @property
    def faults(self) -> FaultSchedule | None:
        """The injected fault schedule, if any."""
        return self._faults

    @property
    def estimator_rng(self) -> np.random.Generator:
        """The generator reserved for the estimator's own error model (same seed family)."""
        return self._rng_est

    @property
    def accel(self) -> list[float]:
        """Newest accelerometer reading (specific force, body FRD), m/s^2."""
        return self.kernel_state[_k.SENS_ACCEL:_k.SENS_ACCEL + 3].tolist()

    @property
    def gyro(self) -> list[float]:
        """Newest gyro reading (body FRD), rad/s."""
        return self.kernel_state[_k.SENS_GYRO:_k.SENS_GYRO + 3].tolist()

    @property
    def accel_bias(self) -> list[float]:
        """The accelerometer's true bias now (it walks), m/s^2."""
        return self.kernel_state[_k.SENS_ACCEL_BIAS:_k.SENS_ACCEL_BIAS + 3].tolist()

    @property
    def gyro_bias(self) -> list[float]:
        """The gyro's true bias now (it walks), rad/s."""
        return self.kernel_state[_k.SENS_GYRO_BIAS:_k.SENS_GYRO_BIAS + 3].tolist()

    @property
    def battery_current_a(self) -> float:
        """Current drawn in the last step, A."""
        return self.kernel_state.item(_k.SENS_BATTERY_CURRENT_A)

    # ------------------------------------------------------------------------------------------------
    def update(self, armed: bool) -> None:
        """Sample the sensors that are due at the vehicle's current time; `armed` drives the battery."""
        self._step += 1
        self.time_s = self.vehicle.time_s
        if self._faults is not None:
            for axis, change in self._faults.accel_bias_changes(self.time_s):
                # A step of the bias state itself: the walk and the white noise go on on top of it.
                self.kernel_state[_k.SENS_ACCEL_BIAS + axis] += change
        # IMU and battery in one compiled call (the battery is independent of the other sensors).
        if self._imu_index >= self._IMU_BLOCK:
            self._draw_imu_normals()
        _k.sensors_step(self.kernel_state, self._kernel_params, self._imu_normals, self._imu_index,
                        self.vehicle.kernel_state, self.vehicle.rotor_command_array, armed)
        self._imu_index += 1
        if self._step % self._mag_period == 0:
            self._sample_mag()
        if self._step % self._baro_period == 0:
            self._sample_baro()
        self.gps_updated = False
        if self.time_s >= self.config.gps_first_fix_s and self._step % self._gps_period == 0:
            self._sample_gps()
            self.gps_updated = True

    def sample_gps_now(self) -> GpsSample:
        """Take a GPS fix now, off the receiver's cadence (as if it had just arrived), and return it.

        For starting a vehicle that has been flying for a while (`Autopilot.reset_airborne`); draws from
        the GPS's own generator like any fix. `gps_updated` is left as it is.
        """
        self._sample_gps()
        assert self.gps is not None
        return self.gps

    def _draw_imu_normals(self) -> None:
        self._imu_normals = self._rng_imu.standard_normal((self._IMU_BLOCK, 12))
        self._imu_index = 0

    def _sample_imu(self) -> None:
        if self._imu_index >= self._IMU_BLOCK:
            self._draw_imu_normals()
        _k.imu_sample(self.kernel_state, self._kernel_params, self._imu_normals, self._imu_index,
                      self.vehicle.kernel_state)
        self._imu_index += 1

    def _sample_mag(self) -> None:
        w, x, y, z = self.vehicle.quaternion_wxyz()
        bn, be, bd = self.config.earth_field_ned_gauss
        # Body components = R^T * field_ned.
        mx = (1 - 2 * (y * y + z * z)) * bn + 2 * (x * y + w * z) * be + 2 * (x * z - w * y) * bd
        my = 2 * (x * y - w * z) * bn + (1 - 2 * (x * x + z * z)) * be + 2 * (y * z + w * x) * bd
        mz = 2 * (x * z + w * y) * bn + 2 * (y * z - w * x) * be + (1 - 2 * (x * x + y * y)) * bd
        s = self.noise.mag_white_std_gauss
        e = self._rng_mag.standard_normal(3) if s > 0.0 else (0.0, 0.0, 0.0)
        self.mag = [mx + s * e[0], my + s * e[1], mz + s * e[2]]

    def _sample_baro(self) -> None:
        n = self.noise
        dt = self._baro_period * self._dt
        z = self._rng_baro.standard_normal(2)
        self._baro_drift = _gauss_markov(self._baro_drift, n.baro_drift_std_m, n.baro_drift_time_s, dt, z[0])
        alt = self.home.alt_m - self.vehicle.pz_m + self._baro_drift + n.baro_white_std_m * z[1]
        self.pressure_altitude_m = alt
        self.pressure_hpa = pressure_hpa_at(alt, self.config.sea_level_pressure_hpa)

    def _sample_gps(self) -> None:
        n = self.noise
        v = self.vehicle
        dt = self._gps_period * self._dt
        z = self._rng_gps.standard_normal(9)
        drift_std = (n.gps_position_drift_std_h_m, n.gps_position_drift_std_h_m, n.gps_position_drift_std_v_m)
        white_std = (n.gps_position_white_std_h_m, n.gps_position_white_std_h_m, n.gps_position_white_std_v_m)
        for i in range(3):
            self._gps_drift[i] = _gauss_markov(self._gps_drift[i], drift_std[i], n.gps_drift_time_s, dt, z[i])
        truth = (v.px_m, v.py_m, v.pz_m)
        pos = np.array([truth[i] + self._gps_drift[i] + white_std[i] * z[3 + i] for i in range(3)])
        sv = n.gps_velocity_white_std_mps
        vel = np.array([v.vx_mps + sv * z[6], v.vy_mps + sv * z[7], v.vz_mps + sv * z[8]])
        # Reported accuracy: the 1-sigma of the error model, floored as real receivers do. A jump is a
        # fault the receiver does not know about: its accuracy stays what it was.
        eph = max(0.05, math.hypot(white_std[0], drift_std[0]))
        epv = max(0.05, math.hypot(white_std[2], drift_std[2]))
        fix_type, satellites = GPS_FIX_TYPE_3D, self.config.gps_satellites
        if self._faults is not None:
            pos = pos + np.array(self._faults.gps_offset_ned_m(self.time_s))
            if self._faults.gps_lost(self.time_s):
                # The receiver still reports at its rate, without a fix. The noise above was drawn anyway,
                # so the draws after the outage are the ones a run without it has.
                fix_type, satellites = GPS_FIX_TYPE_NO_FIX, 0
                eph = epv = GPS_NO_FIX_ACCURACY_M
                vel = np.zeros(3)
        geo = ned_to_geodetic(pos, self.home)
        self.gps = GpsSample(time_s=self.time_s, lat_deg=geo.lat_deg, lon_deg=geo.lon_deg, alt_m=geo.alt_m,
                             velocity_ned_mps=vel, eph_m=eph, epv_m=epv, fix_type=fix_type,
                             satellites_visible=satellites, position_ned_m=pos)

    # ------------------------------------------------------------------------------------------------
    @property
    def imu(self) -> ImuSample:
        """The newest IMU-side readings as a sample object."""
        ks = self.kernel_state
        return ImuSample(time_s=self.time_s, accel_frd_mps2=ks[_k.SENS_ACCEL:_k.SENS_ACCEL + 3].copy(),
                         gyro_frd_radps=ks[_k.SENS_GYRO:_k.SENS_GYRO + 3].copy(), mag_frd_gauss=np.array(self.mag),
                         pressure_hpa=self.pressure_hpa, temperature_degc=self.config.temperature_degc,
                         pressure_altitude_m=self.pressure_altitude_m)

    @property
    def battery(self) -> BatteryState:
        """Battery voltage (linear in charge, minus a 0.02 ohm/cell sag), current and remaining charge."""
        cfg = self.config
        remaining = max(0.0, 1.0 - self.kernel_state.item(_k.SENS_CONSUMED_AH) / cfg.battery_capacity_ah)
        cell_v = 3.5 + 0.7 * remaining - 0.02 * self.battery_current_a
        return BatteryState(voltage_v=cfg.battery_cells * cell_v, current_a=self.battery_current_a,
                            remaining_frac=remaining)
