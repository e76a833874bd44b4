"""PX4-like multicopter flight controller: the cascade PX4 runs, on the vehicle's estimate.

    position P  ->  velocity PID  ->  acceleration  ->  thrust vector + yaw  ->  attitude setpoint
    (PositionControl, outer rate: 50 Hz)                                          |
    attitude P (quaternion, yaw de-prioritised)  ->  body-rate PID  ->  mixer  ->  rotor thrust fractions
    (AttitudeControl, RateControl, Mixer: every physics step, 250 Hz)

Structure and equations follow PX4-Autopilot's `PositionControl.cpp` (velocity integrator anti-windup,
tilt limit, vertical thrust priority with `MPC_THR_XY_MARG`), `ControlMath::bodyzToAttitude`,
`AttitudeControl.cpp` (reduced-attitude first, yaw weighted by `MC_YAW_WEIGHT`) and `RateControl.cpp`
(PID with `*_K` scale, D on the measured rate, integrator limits). Units: torques are normalised
(-1..1); collective thrust is the fraction of the four rotors' maximum thrust. Gains are PX4 parameters
read from a `ParameterStore`; `docs/vehicle.md` lists the values tuned for this vehicle.

All vectors are plain floats or tuples in NED / FRD; NaN in a setpoint component means "not
controlled" as in PX4's trajectory_setpoint. What runs every physics step (attitude control, rate
control, mixer) is compiled in `sim._fcu_kernels` (same arithmetic as the Python it replaced); position
control (50 Hz) is Python.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from sim import _fcu_kernels as _k
from sim.autopilot.params import ParameterStore
from sim.autopilot.setpoints import AttitudeSetpoint, TrajectorySetpoint
from sim.vehicle.quadrotor import STANDARD_GRAVITY_MPS2

NAN = math.nan
Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


def _nz(v: float) -> float:
    return 0.0 if v != v else v


def _constrain(v: float, lo: float, hi: float) -> float:
    return lo if v < lo else (hi if v > hi else v)


def quat_mul(a: Quat, b: Quat) -> Quat:
    """Hamilton product a * b."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return _k.quat_mul(float(aw), float(ax), float(ay), float(az), float(bw), float(bx), float(by), float(bz))


def quat_inv(q: Quat) -> Quat:
    """Inverse of a unit quaternion."""
    return (q[0], -q[1], -q[2], -q[3])


def quat_dcm_z(q: Quat) -> Vec3:
    """Third column of the rotation matrix: the body z axis expressed in NED."""
    w, x, y, z = q
    return _k.quat_dcm_z(float(w), float(x), float(y), float(z))


def quat_from_two_vectors(src: Vec3, dst: Vec3) -> Quat:
    """Shortest rotation taking unit vector `src` to unit vector `dst` (PX4 Quaternion(src, dst))."""
    s0, s1, s2 = src
    d0, d1, d2 = dst
    return _k.quat_from_two_vectors(float(s0), float(s1), float(s2), float(d0), float(d1), float(d2), 2.0)


def body_z_to_attitude(body_z: Vec3, yaw_rad: float) -> Quat:
    """Attitude whose body z axis (down) is `body_z` (unit, NED) and whose heading is `yaw_rad`.

    PX4 ControlMath::bodyzToAttitude.
    """
    bz = body_z
    y_c = (-math.sin(yaw_rad), math.cos(yaw_rad), 0.0)
    # body_x = y_C x body_z
    bx = (y_c[1] * bz[2] - y_c[2] * bz[1], y_c[2] * bz[0] - y_c[0] * bz[2], y_c[0] * bz[1] - y_c[1] * bz[0])
    if bz[2] < 0.0:
        bx = (-bx[0], -bx[1], -bx[2])
    n = math.sqrt(bx[0] ** 2 + bx[1] ** 2 + bx[2] ** 2)
    bx = (0.0, 0.0, 1.0) if n < 1e-08 else (bx[0] / n, bx[1] / n, bx[2] / n)
    by = (bz[1] * bx[2] - bz[2] * bx[1], bz[2] * bx[0] - bz[0] * bx[2], bz[0] * bx[1] - bz[1] * bx[0])
    # Rotation matrix columns bx, by, bz -> quaternion (Shepperd).
    m00, m01, m02 = bx[0], by[0], bz[0]
    m10, m11, m12 = bx[1], by[1], bz[1]
    m20, m21, m22 = bx[2], by[2], bz[2]
    tr = m00 + m11 + m22
    if tr > 0.0:
        s = math.sqrt(tr + 1.0) * 2.0
        return (0.25 * s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s)
    if m00 > m11 and m00 > m22:
        s = math.sqrt(1.0 + m00 - m11 - m22) * 2.0
        return ((m21 - m12) / s, 0.25 * s, (m01 + m10) / s, (m02 + m20) / s)
    if m11 > m22:
        s = math.sqrt(1.0 + m11 - m00 - m22) * 2.0
        return ((m02 - m20) / s, (m01 + m10) / s, 0.25 * s, (m12 + m21) / s)
    s = math.sqrt(1.0 + m22 - m00 - m11) * 2.0
    return ((m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, 0.25 * s)


class PositionControl:
    """PX4's PositionControl: position P, velocity PID with anti-windup, thrust vector with limits."""

    def __init__(self, params: ParameterStore) -> None:
        self.params = params
        self._revision = -1
        self.vel_int = [0.0, 0.0, 0.0]
        self._prev_vel: Vec3 | None = None
        self._vel_dot = [0.0, 0.0, 0.0]
        self.vel_sp: Vec3 = (0.0, 0.0, 0.0)
        self.thr_sp: Vec3 = (0.0, 0.0, 0.0)
        self.last_setpoint: TrajectorySetpoint | None = None
        """The setpoint of the last `update` (what POSITION_TARGET_LOCAL_NED reports), None before one."""
        self.acc_sp: Vec3 = (0.0, 0.0, 0.0)
        """The velocity controller's acceleration setpoint of the last `update` (NED, m/s^2)."""
        self.free_axes: tuple[bool, bool, bool] = (True, True, True)
        """The axes the last `update` did not control (neither position nor velocity set)."""
        self._load()

    def _load(self) -> None:
        p = self.params
        self._revision = p.revision
        self.kp_xy, self.kp_z = p.get("MPC_XY_P"), p.get("MPC_Z_P")
        self.kv_p_xy, self.kv_p_z = p.get("MPC_XY_VEL_P_ACC"), p.get("MPC_Z_VEL_P_ACC")
        self.kv_i_xy, self.kv_i_z = p.get("MPC_XY_VEL_I_ACC"), p.get("MPC_Z_VEL_I_ACC")
        self.kv_d_xy, self.kv_d_z = p.get("MPC_XY_VEL_D_ACC"), p.get("MPC_Z_VEL_D_ACC")
        self.vel_max_xy = p.get("MPC_XY_VEL_MAX")
        self.vel_max_up, self.vel_max_dn = p.get("MPC_Z_VEL_MAX_UP"), p.get("MPC_Z_VEL_MAX_DN")
        self.thr_hover = p.get("MPC_THR_HOVER")
        self.thr_min, self.thr_max = p.get("MPC_THR_MIN"), p.get("MPC_THR_MAX")
        self.thr_xy_margin = p.get("MPC_THR_XY_MARG")
        self.tilt_max_rad = math.radians(p.get("MPC_TILTMAX_AIR"))

    def reset(self) -> None:
        """Clear integrators and derivative memory (on arming, mode entry from the ground)."""
        self.vel_int = [0.0, 0.0, 0.0]
        self._prev_vel = None
        self._vel_dot = [0.0, 0.0, 0.0]

    def update(self, sp: TrajectorySetpoint, pos: Vec3, vel: Vec3, dt_s: float, tilt_max_rad: float | None = None,
               integrate: bool = True, vel_limit_up: float | None = None, thrust_min: float | None = None) -> Vec3:
        """Thrust setpoint in NED (normalised, points up i.e. negative z when hovering).

        `tilt_max_rad`, `vel_limit_up` and `thrust_min` override MPC_TILTMAX_AIR, MPC_Z_VEL_MAX_UP and
        MPC_THR_MIN for this call (the take-off ramp uses MPC_TILTMAX_LND, its ramped limit, which may be
        negative, i.e. a descent, and a minimum thrust of 0); `integrate` False freezes the integrators.
        """
        if self.params.revision != self._revision:
            self._load()
        tilt_max = self.tilt_max_rad if tilt_max_rad is None else tilt_max_rad
        thr_min = self.thr_min if thrust_min is None else thrust_min
        # --- position P -> velocity setpoint
        vp = [0.0, 0.0, 0.0]
        kp = (self.kp_xy, self.kp_xy, self.kp_z)
        for i in range(3):
            ps = sp.position_ned_m[i]
            if ps == ps:
                vp[i] = (ps - pos[i]) * kp[i]
        ff = [_nz(v) for v in sp.velocity_ned_mps]
        # Horizontal: the position correction keeps priority over the feed-forward (PX4 constrainXY).
        vx, vy = _constrain_xy(vp[0], vp[1], ff[0], ff[1], self.vel_max_xy)
        up = self.vel_max_up if vel_limit_up is None else min(self.vel_max_up, vel_limit_up)
        vz = _constrain(vp[2] + ff[2], -up, self.vel_max_dn)
        # An axis with neither position nor velocity setpoint is not velocity-controlled.
        free = [not (sp.position_ned_m[i] == sp.position_ned_m[i] or sp.velocity_ned_mps[i] == sp.velocity_ned_mps[i])
                for i in range(3)]
        vel_sp = [vx, vy, vz]
        # --- velocity derivative (for D), from the estimate, low-passed (PX4 MPC_VELD_LP 5 Hz)
        if self._prev_vel is not None and dt_s > 0:
            k = dt_s / (dt_s + 1.0 / (2 * math.pi * 5.0))
            for i in range(3):
                self._vel_dot[i] += ((vel[i] - self._prev_vel[i]) / dt_s - self._vel_dot[i]) * k
        self._prev_vel = vel
        # --- velocity PID -> acceleration setpoint
        kvp = (self.kv_p_xy, self.kv_p_xy, self.kv_p_z)
        kvi = (self.kv_i_xy, self.kv_i_xy, self.kv_i_z)
        kvd = (self.kv_d_xy, self.kv_d_xy, self.kv_d_z)
        err = [0.0, 0.0, 0.0]
        acc_sp = [0.0, 0.0, 0.0]
        for i in range(3):
            if free[i]:
                vel_sp[i] = vel[i]
            err[i] = vel_sp[i] - vel[i]
            acc_sp[i] = err[i] * kvp[i] + self.vel_int[i] - self._vel_dot[i] * kvd[i] + _nz(sp.acceleration_ned_mps2[i])
        self.vel_sp = (vel_sp[0], vel_sp[1], vel_sp[2])
        self.last_setpoint = sp
        self.acc_sp = (acc_sp[0], acc_sp[1], acc_sp[2])
        self.free_axes = (free[0], free[1], free[2])
        thr = self._acceleration_control(acc_sp, tilt_max, thr_min)
        # --- thrust saturation: vertical first, keep a margin for horizontal control
        tz = max(thr[2], -self.thr_max)
        tz = min(tz, -thr_min) if tz < 0 else -thr_min
        thr_max_sq = self.thr_max * self.thr_max
        allowed_margin = min(abs(tz), self.thr_xy_margin)
        if tz * tz + allowed_margin * allowed_margin > thr_max_sq:
            tz = -math.sqrt(max(0.0, thr_max_sq - allowed_margin * allowed_margin))
        txy_max = math.sqrt(max(0.0, thr_max_sq - tz * tz))
        tx, ty = thr[0], thr[1]
        txy = math.hypot(tx, ty)
        if txy > txy_max > 0:
            tx, ty = tx * txy_max / txy, ty * txy_max / txy
        elif txy_max <= 0:
            tx = ty = 0.0
        self.thr_sp = (tx, ty, tz)
        # --- integrator with PX4's anti-windup
        if integrate:
            # Vertical: stop integrating into a saturated thrust direction.
            if (tz >= -thr_min and err[2] >= 0.0) or (tz <= -self.thr_max and err[2] <= 0.0):
                err[2] = 0.0
            # Horizontal: tracking anti-reset windup on the acceleration that the thrust cannot produce.
            g_per_thr = STANDARD_GRAVITY_MPS2 / self.thr_hover
            ax_prod, ay_prod = tx * g_per_thr, ty * g_per_thr
            if acc_sp[0] ** 2 + acc_sp[1] ** 2 > ax_prod ** 2 + ay_prod ** 2 and self.kv_p_xy > 0:
                arw = 2.0 / self.kv_p_xy
                err[0] -= arw * (acc_sp[0] - ax_prod)
                err[1] -= arw * (acc_sp[1] - ay_prod)
            for i in range(3):
                if not free[i]:
                    self.vel_int[i] += err[i] * kvi[i] * dt_s
            g = STANDARD_GRAVITY_MPS2
            self.vel_int[2] = _constrain(self.vel_int[2], -g, g)
        return self.thr_sp

    def _acceleration_control(self, acc_sp: list[float], tilt_max: float, thr_min: float) -> Vec3:
        g = STANDARD_GRAVITY_MPS2
        # Tilt from the horizontal acceleration only (PX4 MPC_ACC_DECOUPLE = 1).
        bx, by, bz = -acc_sp[0], -acc_sp[1], g
        n = math.sqrt(bx * bx + by * by + bz * bz)
        bx, by, bz = bx / n, by / n, bz / n
        # Limit the tilt of body z from the vertical (PX4 ControlMath::limitTilt).
        cos_tilt = bz
        if cos_tilt < math.cos(tilt_max):
            h = math.hypot(bx, by)
            s = math.sin(tilt_max)
            bx, by, bz = bx / h * s, by / h * s, math.cos(tilt_max)
        thrust_ned_z = acc_sp[2] * (self.thr_hover / g) - self.thr_hover
        collective = min(thrust_ned_z / bz, -thr_min)
        # (bx, by, bz) is the body z axis (down); collective < 0, so the thrust vector points along -body z.
        return (bx * collective, by * collective, bz * collective)


def _constrain_xy(px: float, py: float, fx: float, fy: float, vmax: float) -> tuple[float, float]:
    """PX4 ControlMath::constrainXY: add feed-forward `f` to the priority part `p` within `vmax`."""
    pn = math.hypot(px, py)
    if pn >= vmax:
        return px / pn * vmax, py / pn * vmax
    sx, sy = px + fx, py + fy
    if math.hypot(sx, sy) <= vmax:
        return sx, sy
    # Scale the feed-forward so that |p + s f| = vmax (positive root).
    fn2 = fx * fx + fy * fy
    if fn2 <= 0.0:
        return px, py
    b = 2.0 * (px * fx + py * fy)
    c = pn * pn - vmax * vmax
    s = (-b + math.sqrt(max(0.0, b * b - 4.0 * fn2 * c))) / (2.0 * fn2)
    return px + s * fx, py + s * fy


def thrust_to_attitude(thr_sp: Vec3, yaw_rad: float) -> tuple[Quat, float]:
    """Attitude setpoint and collective thrust of a NED thrust vector (PX4 thrustToAttitude)."""
    n = math.sqrt(thr_sp[0] ** 2 + thr_sp[1] ** 2 + thr_sp[2] ** 2)
    if n < 1e-8:
        body_z: Vec3 = (0.0, 0.0, 1.0)
    else:
        body_z = (-thr_sp[0] / n, -thr_sp[1] / n, -thr_sp[2] / n)
    return body_z_to_attitude(body_z, yaw_rad), n


class AttitudeControl:
    """PX4's quaternion attitude controller: rate setpoint from attitude error, yaw de-prioritised."""

    def __init__(self, params: ParameterStore) -> None:
        self.params = params
        self._revision = -1
        self.kernel_gains = np.zeros(_k.ATT_SIZE)
        """Gains as the compiled controller reads them (layout `sim._fcu_kernels.ATT_*`)."""
        self._load()

    def _load(self) -> None:
        p = self.params
        self._revision = p.revision
        self.gain = (p.get("MC_ROLL_P"), p.get("MC_PITCH_P"), p.get("MC_YAW_P"))
        self.yaw_w = _constrain(p.get("MC_YAW_WEIGHT"), 0.0, 1.0)
        self.rate_max = (math.radians(p.get("MC_ROLLRATE_MAX")), math.radians(p.get("MC_PITCHRATE_MAX")),
                         math.radians(p.get("MC_YAWRATE_MAX")))
        g = self.kernel_gains
        g[_k.ATT_GAIN:_k.ATT_GAIN + 3] = self.gain
        g[_k.ATT_YAW_WEIGHT] = self.yaw_w
        g[_k.ATT_RATE_MAX:_k.ATT_RATE_MAX + 3] = self.rate_max
        g[_k.ATT_SQUARE_EXPONENT] = 2.0

    def refresh(self) -> None:
        """Re-read the gains if a parameter changed since the last call (cheap when none did)."""
        if self.params.revision != self._revision:
            self._load()

    def update(self, q: Quat, qd: Quat, yawspeed_ff_radps: float = 0.0) -> Vec3:
        """Body rate setpoint (FRD, rad/s) to turn attitude `q` into `qd`."""
        self.refresh()
        qw, qx, qy, qz = q
        dw, dx, dy, dz = qd
        return _k.attitude_rates(float(qw), float(qx), float(qy), float(qz), float(dw), float(dx), float(dy),
                                 float(dz), float(yawspeed_ff_radps), self.kernel_gains)


class RateControl:
    """PX4's body-rate PID: torque = K (P e + I int(e) - D d(rate)/dt), D term low-passed."""

    def __init__(self, params: ParameterStore, dterm_cutoff_hz: float = 30.0) -> None:
        self.params = params
        self._revision = -1
        self.dterm_cutoff_hz = dterm_cutoff_hz
        self.kernel_state = np.zeros(_k.RATE_STATE_SIZE)
        """Integrators and derivative memory (layout `sim._fcu_kernels.RATE_*`); never write it."""
        self.kernel_gains = np.zeros(_k.RG_SIZE)
        """Gains as the compiled controller reads them (layout `sim._fcu_kernels.RG_*`)."""
        self._load()

    def _load(self) -> None:
        p = self.params
        self._revision = p.revision
        axes = (("MC_ROLLRATE", "MC_RR_INT_LIM"), ("MC_PITCHRATE", "MC_PR_INT_LIM"), ("MC_YAWRATE", "MC_YR_INT_LIM"))
        self.kp = tuple(p.get(a + "_K") * p.get(a + "_P") for a, _ in axes)
        self.ki = tuple(p.get(a + "_K") * p.get(a + "_I") for a, _ in axes)
        self.kd = tuple(p.get(a + "_K") * p.get(a + "_D") for a, _ in axes)
        self.int_lim = tuple(p.get(lim) for _, lim in axes)
        g = self.kernel_gains
        g[_k.RG_KP:_k.RG_KP + 3] = self.kp
        g[_k.RG_KI:_k.RG_KI + 3] = self.ki
        g[_k.RG_KD:_k.RG_KD + 3] = self.kd
        g[_k.RG_INT_LIM:_k.RG_INT_LIM + 3] = self.int_lim
        g[_k.RG_DTERM_CUTOFF_HZ] = self.dterm_cutoff_hz
        g[_k.RG_SQUARE_EXPONENT] = 2.0

    def refresh(self) -> None:
        """Re-read the gains if a parameter changed since the last call (cheap when none did)."""
        if self.params.revision != self._revision:
            self._load()

    @property
    def integral(self) -> list[float]:
        """The three rate integrators (normalised torque)."""
        return self.kernel_state[_k.RATE_INTEGRAL:_k.RATE_INTEGRAL + 3].tolist()

    def reset(self) -> None:
        """Clear the integrators and derivative memory."""
        self.kernel_state[:] = 0.0

    def update(self, rate: Vec3, rate_sp: Vec3, dt_s: float, integrate: bool) -> Vec3:
        """Normalised torque (-1..1 per axis) from measured and desired body rates."""
        self.refresh()
        r0, r1, r2 = rate
        s0, s1, s2 = rate_sp
        return _k.rate_control(self.kernel_state, self.kernel_gains, float(r0), float(r1), float(r2), float(s0),
                               float(s1), float(s2), float(dt_s), bool(integrate))


@dataclass(frozen=True)
class MixerConfig:
    """How normalised torque maps to rotor thrust: per unit torque, each rotor changes by this fraction."""

    torque_scale: float = 0.5
    idle_thrust: float = 0.0
    """Lower bound of each rotor's thrust fraction while armed (PX4 spins armed motors at idle)."""

    def kernel_array(self) -> NDArray[np.float64]:
        """The mixer settings as the compiled mixer reads them (layout `sim._fcu_kernels.MIX_*`)."""
        m = np.zeros(_k.MIX_SIZE)
        m[_k.MIX_TORQUE_SCALE] = self.torque_scale
        m[_k.MIX_IDLE_THRUST] = self.idle_thrust
        return m


def mix(thrust: float, torque: Vec3, config: MixerConfig) -> list[float]:
    """Quad X mixer with roll/pitch priority over yaw and collective shift to stay within limits.

    Rotor i: u_i = thrust + s (-y_i roll + x_i pitch + spin_i yaw), signs from the rotor layout
    (`sim._fcu_kernels.mix_rotors`, compiled: it runs every physics step).
    """
    u = np.empty(4)
    r, p, y = torque
    _k.mix_rotors(float(thrust), float(r), float(p), float(y), config.kernel_array(), u)
    return u.tolist()


class InnerLoop:
    """Attitude control, rate control and mixer of one vehicle, run as one compiled call per physics step.

    Same arithmetic as `attitude.update` (skipped when the setpoint gives all three body rates), then
    `rate.update`, then `mix`; the controllers keep their state and gains (and `reset()`).
    """

    def __init__(self, attitude: AttitudeControl, rate: RateControl, mixer: MixerConfig) -> None:
        self.attitude = attitude
        self.rate = rate
        self.mixer = mixer
        self._mixer_array = mixer.kernel_array()
        self._sp: AttitudeSetpoint | None = None
        self._sp_array = np.zeros(_k.ASP_SIZE)

    def update(self, q_rates: NDArray[np.float64], sp: AttitudeSetpoint, yawspeed_ff_radps: float, dt_s: float,
               integrate: bool, out: NDArray[np.float64]) -> None:
        """Rotor thrust fractions (float64[4] `out`) for setpoint `sp` from the estimate `q_rates`.

        q_rates: float64[7] (qw, qx, qy, qz, p, q, r), e.g. `StateEstimator.attitude_and_rates`;
        `yawspeed_ff_radps` is added as a yaw rate along the world z axis (NaN or 0: none).
        """
        self.attitude.refresh()
        self.rate.refresh()
        if sp is not self._sp:  # a new setpoint arrives at 50 Hz at most: convert it once
            a = self._sp_array
            a[_k.ASP_QW:_k.ASP_QZ + 1] = sp.quaternion_wxyz
            a[_k.ASP_THRUST] = sp.collective_thrust
            a[_k.ASP_RATES:_k.ASP_RATES + 3] = sp.body_rates_frd_radps
            self._sp = sp
        _k.attitude_rate_mix(q_rates, self._sp_array, float(yawspeed_ff_radps), self.attitude.kernel_gains,
                             self.rate.kernel_state, self.rate.kernel_gains, self._mixer_array, float(dt_s),
                             bool(integrate), out)
