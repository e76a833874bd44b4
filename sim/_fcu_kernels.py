"""Compiled per-physics-step arithmetic of the simulated vehicle: rotors, sensors, estimate, inner loop.

Why: at 250 Hz the vehicle's Python (rotor model, IMU, estimator prediction, attitude and rate control,
mixer) cost about 50 us per step against JSBSim's few microseconds; numpy on 3-vectors does not help
(each call costs more than the arithmetic). These numba kernels do that work on preallocated float64
arrays, one call per concern and step. The modules that own the concepts (`sim.vehicle.quadrotor`,
`sim.vehicle.sensors`, `sim.autopilot.estimator`, `sim.autopilot.controller`) hold the arrays and call the
kernels; nothing else should.

Each array's layout is given by the named indices below (`VEH_*`, `SENS_*`, `EST_*`, `RATE_*`, ...).

Same results as the Python these kernels replaced, bit for bit: every expression keeps the Python
operation order (LLVM does not reassociate without fast-math, which is off); math.sin/cos/acos/asin/exp
and sqrt are libm's, as in CPython; Python's `min`/`max`/`_constrain` semantics (including NaN) are
written out. One trap: CPython evaluates `x ** 2` with libm's pow, which differs from x * x in the last
bit for about 1 input in 1000, while LLVM turns a constant exponent 2 into x * x; the kernels that square
like the old Python did therefore take the exponent 2.0 as a run-time value (`*_SQUARE_EXPONENT`), which
keeps libm's pow. math.hypot is avoided (numba's differs from CPython's in the last bit).
"""

from __future__ import annotations

import math

from numba import njit

FT_M = 0.3048
LBF_N = 4.4482216152605
STANDARD_GRAVITY_MPS2 = 9.80665

_kernel = njit(cache=True)

# Rotor layout, PX4/AirSim quad X order, spin direction (+1: counter-clockwise seen from above, its drag
# torque yaws the body right). Kept here because the rotor kernel is compiled with it.
ROTOR_SPIN = (1.0, 1.0, -1.0, -1.0)

# ------------------------------------------------------------------------------------------------------
# Vehicle (sim.vehicle.quadrotor.QuadrotorVehicle.kernel_state): ground truth in local NED, SI units.
# ------------------------------------------------------------------------------------------------------
VEH_PX, VEH_PY, VEH_PZ = 0, 1, 2
VEH_VX, VEH_VY, VEH_VZ = 3, 4, 5
VEH_ROLL, VEH_PITCH, VEH_YAW = 6, 7, 8
VEH_P, VEH_Q, VEH_R = 9, 10, 11
VEH_FX, VEH_FY, VEH_FZ = 12, 13, 14
"""Specific force, body FRD."""
VEH_QW, VEH_QX, VEH_QY, VEH_QZ = 15, 16, 17, 18
"""Attitude quaternion of (roll, pitch, yaw), body FRD -> NED."""
VEH_SIZE = 19

# Rotor force outputs (sim.vehicle.quadrotor: one BODY force per rotor in lbf, then the yaw moment in lbf ft).
ROTOR_FORCE_YAW = 4
ROTOR_FORCES_SIZE = 5


@_kernel
def euler_to_quaternion(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """Quaternion (w, x, y, z) of ZYX Euler angles (body FRD -> NED)."""
    cr, sr = math.cos(roll * 0.5), math.sin(roll * 0.5)
    cp, sp = math.cos(pitch * 0.5), math.sin(pitch * 0.5)
    cy, sy = math.cos(yaw * 0.5), math.sin(yaw * 0.5)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


@_kernel
def rotor_forces(omega, forces, k_t: float, q_per_t: float) -> None:
    """Thrust k_T omega^2 per rotor (lbf) and the rotors' summed drag torque (lbf ft) into `forces`."""
    yaw_nm = 0.0
    for i in range(4):
        thrust_n = k_t * omega[i] * omega[i]
        forces[i] = thrust_n / LBF_N
        yaw_nm += ROTOR_SPIN[i] * q_per_t * thrust_n
    forces[ROTOR_FORCE_YAW] = yaw_nm / (LBF_N * FT_M)


@_kernel
def rotor_step(u, omega, forces, alpha: float, w_max: float, k_t: float, q_per_t: float) -> None:
    """One step of each rotor's first-order lag towards the speed of its command, then the forces."""
    for i in range(4):
        # Commanded speed for a thrust fraction: T/T_max = (omega / omega_max)^2.
        w_cmd = math.sqrt(u[i]) * w_max
        omega[i] += (w_cmd - omega[i]) * alpha
    rotor_forces(omega, forces, k_t, q_per_t)


@_kernel
def vehicle_state_from_jsbsim(s, origin_n: float, origin_e: float, h_sl_ft: float, ecef_y_ft: float,
                              ecef_z_ft: float, v_north_fps: float, v_east_fps: float, v_down_fps: float,
                              phi: float, theta: float, psi: float, p: float, q: float, r: float,
                              ax_fps2: float, ay_fps2: float, az_fps2: float) -> None:
    """Fill the vehicle state `s` (VEH_*) from JSBSim's values (order of QuadrotorVehicle._STATE_PROPS).

    The local frame is the tangent plane at lat = lon = 0 (north = ECEF z, east = ECEF y), shifted by
    the origin; JSBSim gives psi in [0, 2 pi), the state holds yaw in (-pi, pi].
    """
    s[VEH_PX] = origin_n + ecef_z_ft * FT_M
    s[VEH_PY] = origin_e + ecef_y_ft * FT_M
    s[VEH_PZ] = -h_sl_ft * FT_M
    s[VEH_VX] = v_north_fps * FT_M
    s[VEH_VY] = v_east_fps * FT_M
    s[VEH_VZ] = v_down_fps * FT_M
    yaw = psi - 2.0 * math.pi if psi > math.pi else psi
    s[VEH_ROLL] = phi
    s[VEH_PITCH] = theta
    s[VEH_YAW] = yaw
    s[VEH_P] = p
    s[VEH_Q] = q
    s[VEH_R] = r
    s[VEH_FX] = ax_fps2 * FT_M
    s[VEH_FY] = ay_fps2 * FT_M
    s[VEH_FZ] = az_fps2 * FT_M
    qw, qx, qy, qz = euler_to_quaternion(phi, theta, yaw)
    s[VEH_QW] = qw
    s[VEH_QX] = qx
    s[VEH_QY] = qy
    s[VEH_QZ] = qz


@_kernel
def clip_rotor_commands(commands, u) -> None:
    """u = commands clipped to 0..1, NaN as 0 (QuadrotorVehicle.set_rotor_commands)."""
    for i in range(4):
        c = commands[i]
        u[i] = 0.0 if not c > 0.0 else (1.0 if c > 1.0 else c)


# ------------------------------------------------------------------------------------------------------
# Sensors (sim.vehicle.sensors.SensorSuite.kernel_state) and their per-step constants.
# ------------------------------------------------------------------------------------------------------
SENS_ACCEL = 0
"""3 values: accelerometer, specific force FRD, m/s^2."""
SENS_GYRO = 3
"""3 values: gyro, FRD, rad/s."""
SENS_ACCEL_BIAS = 6
SENS_GYRO_BIAS = 9
SENS_BATTERY_CURRENT_A = 12
SENS_CONSUMED_AH = 13
SENS_SIZE = 14

SP_WALK_ACCEL = 0
"""Accelerometer bias random-walk step per sample (per-root-second level times sqrt(dt))."""
SP_WALK_GYRO = 1
SP_WHITE_ACCEL = 2
SP_WHITE_GYRO = 3
SP_DT_S = 4
SP_IDLE_CURRENT_A = 5
SP_HOVER_CURRENT_A = 6
SP_HOVER_THRUST = 7
"""Rotor thrust fraction that hovers (the battery load reference)."""
SP_SIZE = 8


@_kernel
def imu_sample(s, params, normals, row: int, v) -> None:
    """Accelerometer and gyro: truth of vehicle state `v` + walking bias + white noise.

    normals[row]: 12 standard normals (0-2 accel white, 3-5 gyro white, 6-8 accel walk, 9-11 gyro walk).
    """
    z = normals[row]
    walk_a, walk_g = params[SP_WALK_ACCEL], params[SP_WALK_GYRO]
    for i in range(3):
        s[SENS_ACCEL_BIAS + i] += walk_a * z[6 + i]
        s[SENS_GYRO_BIAS + i] += walk_g * z[9 + i]
    wa, wg = params[SP_WHITE_ACCEL], params[SP_WHITE_GYRO]
    for i in range(3):
        s[SENS_ACCEL + i] = v[VEH_FX + i] + s[SENS_ACCEL_BIAS + i] + wa * z[i]
        s[SENS_GYRO + i] = v[VEH_P + i] + s[SENS_GYRO_BIAS + i] + wg * z[3 + i]


@_kernel
def battery_step(s, params, u, armed: bool) -> None:
    """Battery current of the rotor load (hover current at hover thrust, ~load^1.5) and charge used."""
    if armed:
        hover = params[SP_HOVER_THRUST]
        load = ((((0.0 + u[0]) + u[1]) + u[2]) + u[3]) / (4.0 * hover) if hover > 0 else 0.0
        current = params[SP_IDLE_CURRENT_A] + params[SP_HOVER_CURRENT_A] * load ** 1.5
    else:
        current = params[SP_IDLE_CURRENT_A]
    s[SENS_BATTERY_CURRENT_A] = current
    s[SENS_CONSUMED_AH] += current * params[SP_DT_S] / 3600.0


@_kernel
def sensors_step(s, params, normals, row: int, v, u, armed: bool) -> None:
    """What the sensors do every physics step: `imu_sample`, then `battery_step` (one call for both)."""
    imu_sample(s, params, normals, row, v)
    battery_step(s, params, u, armed)


# ------------------------------------------------------------------------------------------------------
# Estimator (sim.autopilot.estimator.StateEstimator.kernel_state).
# ------------------------------------------------------------------------------------------------------
EST_POS = 0
"""3 values: position NED, m."""
EST_VEL = 3
EST_ACC = 6
"""3 values: low-passed acceleration NED, m/s^2."""
EST_QW, EST_QX, EST_QY, EST_QZ = 9, 10, 11, 12
EST_RATES = 13
"""3 values: body rates FRD, rad/s (gyro minus the bias estimate); right after the quaternion."""
EST_GYRO_BIAS = 16
"""3 values: the estimator's gyro bias estimate."""
EST_ATT_ERR = 19
"""3 values: attitude error angles (roll, pitch, heading), rad."""
EST_SIZE = 22

EP_DT_S = 0
EP_BIAS_ALPHA = 1
"""Per-step fraction of the gyro bias error learnt (dt / gyro_bias_time_s)."""
EP_ACC_K = 2
"""Per-step gain of the published acceleration's low-pass (dt / (tc + dt))."""
EP_SIZE = 3


@_kernel
def estimator_step(x, params, v, sens, predict: bool, initialised: bool) -> None:
    """Attitude (truth rotated by the error angles), rates minus bias estimate, then (if `predict`)
    the position/velocity prediction with the accelerometer rotated into NED plus gravity."""
    tw, tx, ty, tz = v[VEH_QW], v[VEH_QX], v[VEH_QY], v[VEH_QZ]
    # Small rotation of the error angles, applied in the body frame: q_est = q_true * dq.
    ex, ey, ez = 0.5 * x[EST_ATT_ERR], 0.5 * x[EST_ATT_ERR + 1], 0.5 * x[EST_ATT_ERR + 2]
    norm = 1.0 / math.sqrt(1.0 + ex * ex + ey * ey + ez * ez)
    dw, dx, dy, dz = norm, ex * norm, ey * norm, ez * norm
    w = tw * dw - tx * dx - ty * dy - tz * dz
    qx = tw * dx + tx * dw + ty * dz - tz * dy
    qy = tw * dy - tx * dz + ty * dw + tz * dx
    qz = tw * dz + tx * dy - ty * dx + tz * dw
    x[EST_QW] = w
    x[EST_QX] = qx
    x[EST_QY] = qy
    x[EST_QZ] = qz
    a = params[EP_BIAS_ALPHA]
    for i in range(3):
        x[EST_GYRO_BIAS + i] += (sens[SENS_GYRO_BIAS + i] - x[EST_GYRO_BIAS + i]) * a
    for i in range(3):
        x[EST_RATES + i] = sens[SENS_GYRO + i] - x[EST_GYRO_BIAS + i]
    if not predict:
        return
    fx, fy, fz = sens[SENS_ACCEL], sens[SENS_ACCEL + 1], sens[SENS_ACCEL + 2]
    # Specific force rotated into NED (R(q) f) plus gravity.
    ax = (1 - 2 * (qy * qy + qz * qz)) * fx + 2 * (qx * qy - w * qz) * fy + 2 * (qx * qz + w * qy) * fz
    ay = 2 * (qx * qy + w * qz) * fx + (1 - 2 * (qx * qx + qz * qz)) * fy + 2 * (qy * qz - w * qx) * fz
    az = 2 * (qx * qz - w * qy) * fx + 2 * (qy * qz + w * qx) * fy + (1 - 2 * (qx * qx + qy * qy)) * fz
    az += STANDARD_GRAVITY_MPS2
    k = params[EP_ACC_K]
    dt = params[EP_DT_S]
    acc_in = (ax, ay, az)
    for i in range(3):
        x[EST_ACC + i] += (acc_in[i] - x[EST_ACC + i]) * k
        if initialised:
            x[EST_POS + i] += x[EST_VEL + i] * dt + 0.5 * acc_in[i] * dt * dt
            x[EST_VEL + i] += acc_in[i] * dt


# ------------------------------------------------------------------------------------------------------
# Controller: attitude control, rate control, mixer (sim.autopilot.controller).
# ------------------------------------------------------------------------------------------------------
ATT_GAIN = 0
"""3 values: MC_ROLL_P, MC_PITCH_P, MC_YAW_P."""
ATT_YAW_WEIGHT = 3
ATT_RATE_MAX = 4
"""3 values: roll, pitch, yaw rate limits, rad/s."""
ATT_SQUARE_EXPONENT = 7
"""2.0 at run time (see the module docstring)."""
ATT_SIZE = 8

RATE_INTEGRAL = 0
"""3 values: rate integrators (RateControl state)."""
RATE_PREV = 3
"""3 values: the previous measured rate."""
RATE_DOT = 6
"""3 values: low-passed rate derivative."""
RATE_HAS_PREV = 9
"""1.0 once a previous rate is known (0.0 after reset)."""
RATE_STATE_SIZE = 10

RG_KP = 0
RG_KI = 3
RG_KD = 6
RG_INT_LIM = 9
RG_DTERM_CUTOFF_HZ = 12
RG_SQUARE_EXPONENT = 13
"""2.0 at run time (see the module docstring)."""
RG_SIZE = 14

MIX_TORQUE_SCALE = 0
MIX_IDLE_THRUST = 1
MIX_SIZE = 2

# PX4 reduces integration for large rate errors: i_factor = 1 - (e / 400 deg/s)^2.
_I_FACTOR_RATE_RADPS = math.radians(400.0)


@_kernel
def _constrain(v: float, lo: float, hi: float) -> float:
    return lo if v < lo else (hi if v > hi else v)


@_kernel
def _py_max(a: float, b: float) -> float:
    """Python's max(a, b): a unless b > a."""
    return b if b > a else a


@_kernel
def _py_min(a: float, b: float) -> float:
    """Python's min(a, b): a unless b < a."""
    return b if b < a else a


@_kernel
def quat_mul(aw: float, ax: float, ay: float, az: float,
             bw: float, bx: float, by: float, bz: float) -> tuple[float, float, float, float]:
    """Hamilton product a * b."""
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


@_kernel
def quat_dcm_z(w: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    """Third column of the rotation matrix: the body z axis expressed in NED."""
    return (2 * (w * y + x * z), 2 * (y * z - w * x), w * w - x * x - y * y + z * z)


@_kernel
def quat_from_two_vectors(s0: float, s1: float, s2: float, d0: float, d1: float, d2: float,
                          square_exponent: float) -> tuple[float, float, float, float]:
    """Shortest rotation taking unit vector s to unit vector d (PX4 Quaternion(src, dst))."""
    cx = s1 * d2 - s2 * d1
    cy = s2 * d0 - s0 * d2
    cz = s0 * d1 - s1 * d0
    dot = s0 * d0 + s1 * d1 + s2 * d2
    if dot < -0.99999:
        # Opposite vectors: rotate by pi about any axis orthogonal to src.
        if abs(s0) < 0.9:
            a0, a1, a2 = 0.0, -s2, s1
        else:
            a0, a1, a2 = -s2, 0.0, s0
        n = math.sqrt(a0 ** square_exponent + a1 ** square_exponent + a2 ** square_exponent)
        return (0.0, a0 / n, a1 / n, a2 / n)
    w = 1.0 + dot
    n = math.sqrt(w * w + cx * cx + cy * cy + cz * cz)
    return (w / n, cx / n, cy / n, cz / n)


@_kernel
def attitude_rates(qw: float, qx: float, qy: float, qz: float, dw: float, dx: float, dy: float, dz: float,
                   yawspeed_ff_radps: float, g) -> tuple[float, float, float]:
    """PX4 AttitudeControl: body rate setpoint (FRD, rad/s) turning attitude q into qd; gains `g` (ATT_*)."""
    e0, e1, e2 = quat_dcm_z(qw, qx, qy, qz)
    f0, f1, f2 = quat_dcm_z(dw, dx, dy, dz)
    rw, rx, ry, rz = quat_from_two_vectors(e0, e1, e2, f0, f1, f2, g[ATT_SQUARE_EXPONENT])
    # Roll or pitch error of 180 deg: the full attitude is as good a reduced target as any.
    flipped = abs(rx) > 1.0 - 1e-5 or abs(ry) > 1.0 - 1e-5
    if flipped:
        rw, rx, ry, rz = dw, dx, dy, dz
    else:
        rw, rx, ry, rz = quat_mul(rw, rx, ry, rz, qw, qx, qy, qz)
    mw, mx, my, mz = quat_mul(rw, -rx, -ry, -rz, dw, dx, dy, dz)
    if mw < 0.0:
        mw, mx, my, mz = -mw, -mx, -my, -mz
    mw = _constrain(mw, -1.0, 1.0)
    mz = _constrain(mz, -1.0, 1.0)
    yaw_w = g[ATT_YAW_WEIGHT]
    hw, hz = math.cos(yaw_w * math.acos(mw)), math.sin(yaw_w * math.asin(mz))
    ww, wx, wy, wz = quat_mul(rw, rx, ry, rz, hw, 0.0, 0.0, hz)
    ew, ex, ey, ez = quat_mul(qw, -qx, -qy, -qz, ww, wx, wy, wz)
    sign = 2.0 if ew >= 0.0 else -2.0
    r0 = sign * ex * g[ATT_GAIN]
    r1 = sign * ey * g[ATT_GAIN + 1]
    r2 = sign * ez * g[ATT_GAIN + 2]
    # Yaw rate feed-forward, expressed in the body frame (PX4 adds it along the world z axis).
    ff = yawspeed_ff_radps
    if ff == ff and ff != 0.0:
        w, x, y, z = qw, -qx, -qy, -qz
        # body = R^T (0, 0, 1)
        r0 += (2 * (x * z + w * y)) * ff
        r1 += (2 * (y * z - w * x)) * ff
        r2 += (1 - 2 * (x * x + y * y)) * ff
    lim = g[ATT_RATE_MAX], g[ATT_RATE_MAX + 1], g[ATT_RATE_MAX + 2]
    return (_constrain(r0, -lim[0], lim[0]), _constrain(r1, -lim[1], lim[1]), _constrain(r2, -lim[2], lim[2]))


@_kernel
def _rate_axis(st, g, i: int, rate: float, sp: float, dt_s: float, integrate: bool) -> float:
    """One axis of RateControl: the unconstrained torque, then the integrator update."""
    e = sp - rate
    out = g[RG_KP + i] * e + st[RATE_INTEGRAL + i] - g[RG_KD + i] * st[RATE_DOT + i]
    if integrate:
        # PX4 reduces integration for large errors (i_factor) to limit windup in flips.
        i_factor = _py_max(0.0, 1.0 - (e / _I_FACTOR_RATE_RADPS) ** g[RG_SQUARE_EXPONENT])
        lim = g[RG_INT_LIM + i]
        st[RATE_INTEGRAL + i] = _constrain(st[RATE_INTEGRAL + i] + i_factor * g[RG_KI + i] * e * dt_s, -lim, lim)
    return out


@_kernel
def rate_control(st, g, rate0: float, rate1: float, rate2: float, sp0: float, sp1: float, sp2: float,
                 dt_s: float, integrate: bool) -> tuple[float, float, float]:
    """PX4 RateControl: normalised torque from measured and desired rates; state `st` (RATE_*), gains `g`."""
    rate = (rate0, rate1, rate2)
    if st[RATE_HAS_PREV] != 0.0:
        k = dt_s / (dt_s + 1.0 / (2 * math.pi * g[RG_DTERM_CUTOFF_HZ]))
        for i in range(3):
            st[RATE_DOT + i] += ((rate[i] - st[RATE_PREV + i]) / dt_s - st[RATE_DOT + i]) * k
    for i in range(3):
        st[RATE_PREV + i] = rate[i]
    st[RATE_HAS_PREV] = 1.0
    out0 = _rate_axis(st, g, 0, rate0, sp0, dt_s, integrate)
    out1 = _rate_axis(st, g, 1, rate1, sp1, dt_s, integrate)
    out2 = _rate_axis(st, g, 2, rate2, sp2, dt_s, integrate)
    return (_constrain(out0, -1.0, 1.0), _constrain(out1, -1.0, 1.0), _constrain(out2, -1.0, 1.0))


@_kernel
def mix_rotors(thrust: float, roll: float, pitch: float, yaw: float, m, u) -> None:
    """Quad X mixer with roll/pitch priority over yaw and collective shift (sim.autopilot.controller.mix) into `u`.

    Rotor i: u_i = thrust + s (-y_i roll + x_i pitch + spin_i yaw); layout 0 FR, 1 RL, 2 FL, 3 RR.
    """
    s = m[MIX_TORQUE_SCALE]
    r, p, y = roll * s, pitch * s, yaw * s
    rp0, rp1, rp2, rp3 = -r + p, r - p, r + p, -r - p
    lo_lim, hi_lim = m[MIX_IDLE_THRUST], 1.0
    t = thrust
    rp_hi = _py_max(_py_max(_py_max(rp0, rp1), rp2), rp3)
    rp_lo = _py_min(_py_min(_py_min(rp0, rp1), rp2), rp3)
    span = rp_hi - rp_lo
    if span > hi_lim - lo_lim:
        k = (hi_lim - lo_lim) / span
        rp0, rp1, rp2, rp3 = rp0 * k, rp1 * k, rp2 * k, rp3 * k
        rp_hi, rp_lo = rp_hi * k, rp_lo * k
    if t + rp_hi > hi_lim:
        t = hi_lim - rp_hi
    elif t + rp_lo < lo_lim:
        t = lo_lim - rp_lo
    # Yaw within what is left: rotors 0, 1 get +y, rotors 2, 3 get -y.
    if y != 0.0:
        if y > 0.0:
            up_room = hi_lim - t - _py_max(rp0, rp1)
            dn_room = t + _py_min(rp2, rp3) - lo_lim
        else:
            up_room = hi_lim - t - _py_max(rp2, rp3)
            dn_room = t + _py_min(rp0, rp1) - lo_lim
        lim = _py_max(0.0, _py_min(up_room, dn_room))
        if abs(y) > lim:
            y = lim if y > 0.0 else -lim
    u[0] = _constrain(t + rp0 + y, lo_lim, hi_lim)
    u[1] = _constrain(t + rp1 + y, lo_lim, hi_lim)
    u[2] = _constrain(t + rp2 - y, lo_lim, hi_lim)
    u[3] = _constrain(t + rp3 - y, lo_lim, hi_lim)


# Attitude setpoint as the inner-loop kernel reads it (sim.autopilot.controller.AttitudeSetpoint).
ASP_QW, ASP_QX, ASP_QY, ASP_QZ = 0, 1, 2, 3
ASP_THRUST = 4
ASP_RATES = 5
"""3 values: body-rate setpoint override (NaN: from the attitude)."""
ASP_SIZE = 8


@_kernel
def attitude_rate_mix(q_rates, sp, yawspeed_ff_radps: float, att_gains, rate_state, rate_gains, mixer,
                      dt_s: float, integrate: bool, u) -> None:
    """One inner-loop step: attitude control (unless all three body-rate setpoints are given), rate
    control, mixer; rotor thrust fractions into `u`. q_rates: the estimate's (qw, qx, qy, qz, p, q, r);
    sp: the attitude setpoint (ASP_*)."""
    sp_p, sp_q, sp_r = sp[ASP_RATES], sp[ASP_RATES + 1], sp[ASP_RATES + 2]
    if sp_p == sp_p and sp_q == sp_q and sp_r == sp_r:
        r0, r1, r2 = sp_p, sp_q, sp_r
    else:
        r0, r1, r2 = attitude_rates(q_rates[0], q_rates[1], q_rates[2], q_rates[3], sp[ASP_QW], sp[ASP_QX],
                                    sp[ASP_QY], sp[ASP_QZ], yawspeed_ff_radps, att_gains)
    t0, t1, t2 = rate_control(rate_state, rate_gains, q_rates[4], q_rates[5], q_rates[6], r0, r1, r2,
                              dt_s, integrate)
    mix_rotors(sp[ASP_THRUST], t0, t1, t2, mixer, u)
