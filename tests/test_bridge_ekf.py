"""The bridge's EKF on synthetic but physically consistent data.

The trajectory is analytic (position, velocity, acceleration in closed form; attitude from closed-form
Euler angles built with scipy, independently of the EKF's own quaternion code); the IMU reads the
specific force R^T (a - g) plus a constant bias and white noise; position sensors read the truth plus
white noise of known standard deviation. Everything is seeded, so the figures are repeatable.
"""

from __future__ import annotations

import itertools
import math
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2
from scipy.spatial.transform import Rotation

from bridge.config import EkfConfig
from bridge.ekf import (
    STANDARD_GRAVITY_MPS2,
    PositionVelocityEkf,
    TelemetryFusion,
    euler_to_quaternion,
    quaternion_to_rotation,
)
from bridge.vehicle_clock import message_vehicle_time_s
from sim.world.frames import PX4_SITL_HOME, ned_to_geodetic

G_NED = np.array([0.0, 0.0, STANDARD_GRAVITY_MPS2])
IMU_RATE_HZ = 50.0
POS_RATE_HZ = 30.0
GPS_RATE_HZ = 5.0
TRUE_BIAS_FRD = np.array([0.08, -0.05, 0.1])
ACCEL_NOISE_MPS2 = 0.05
LOCAL_SIGMA_M = 0.1
LOCAL_VEL_SIGMA_MPS = 0.1
GPS_SIGMA_M = 0.5


def truth(t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Position, velocity, acceleration (NED) and the body->NED quaternion (w, x, y, z) at time t."""
    p = np.array([3.0 * math.sin(0.4 * t) + 1.0 * t, 2.0 * (1.0 - math.cos(0.3 * t)), -5.0 + 0.5 * math.sin(0.5 * t)])
    v = np.array([1.2 * math.cos(0.4 * t) + 1.0, 0.6 * math.sin(0.3 * t), 0.25 * math.cos(0.5 * t)])
    a = np.array([-0.48 * math.sin(0.4 * t), 0.18 * math.cos(0.3 * t), -0.125 * math.sin(0.5 * t)])
    roll, pitch, yaw = 0.1 * math.sin(0.7 * t), -0.08 * math.cos(0.5 * t), 0.2 * t
    x, y, z, w = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_quat()
    return p, v, a, np.array([w, x, y, z])


def specific_force(t: float, bias: np.ndarray = TRUE_BIAS_FRD) -> tuple[np.ndarray, np.ndarray]:
    """What a perfect accelerometer (plus `bias`) reads at t, and the attitude quaternion."""
    _, _, a, q = truth(t)
    R = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()
    return R.T @ (a - G_NED) + bias, q


def events(duration_s: float, *, gps: bool = False, local: bool = True, t0_s: float = 0.0):
    """Time-ordered (time, kind) of IMU samples and measurements; rates not multiples of each other."""
    out = [(t0_s + k / IMU_RATE_HZ, "imu") for k in range(1, int(duration_s * IMU_RATE_HZ) + 1)]
    if local:
        out += [(t0_s + 0.013 + k / POS_RATE_HZ, "local") for k in range(int(duration_s * POS_RATE_HZ))]
    if gps:
        out += [(t0_s + 0.007 + k / GPS_RATE_HZ, "gps") for k in range(int(duration_s * GPS_RATE_HZ))]
    return sorted(out)


def run(ekf: PositionVelocityEkf, duration_s: float, rng: np.random.Generator, *, gps: bool = False,
        local: bool = True, t0_s: float = 0.0, accel_noise: float = ACCEL_NOISE_MPS2):
    """Feed the EKF; return (times, position errors, velocity errors) after each position measurement."""
    times, perr, verr = [], [], []
    for t, kind in events(duration_s, gps=gps, local=local, t0_s=t0_s):
        if kind == "imu":
            f, q = specific_force(t)
            ekf.predict_imu(t, f + rng.normal(0.0, accel_noise, 3), q)
            continue
        p, v, _, _ = truth(t)
        if kind == "local":
            ekf.update_position("local_position", t, p + rng.normal(0.0, LOCAL_SIGMA_M, 3), np.full(3, LOCAL_SIGMA_M))
            ekf.update_velocity("local_position", t, v + rng.normal(0.0, LOCAL_VEL_SIGMA_MPS, 3),
                                np.full(3, LOCAL_VEL_SIGMA_MPS))
        else:
            ekf.update_position("gps", t, p + rng.normal(0.0, GPS_SIGMA_M, 3), np.full(3, GPS_SIGMA_M))
        s = ekf.state
        times.append(t)
        perr.append(s.position_ned_m - truth(s.time_s)[0])
        verr.append(s.velocity_ned_mps - truth(s.time_s)[1])
    return np.array(times), np.array(perr), np.array(verr)


def test_quaternion_helpers_match_scipy() -> None:
    for t in (0.0, 1.3, 7.7):
        _, _, _, q = truth(t)
        R_scipy = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()
        assert np.allclose(quaternion_to_rotation(q), R_scipy, atol=1e-12)
        roll, pitch, yaw = 0.1 * math.sin(0.7 * t), -0.08 * math.cos(0.5 * t), 0.2 * t
        assert np.allclose(quaternion_to_rotation(euler_to_quaternion(roll, pitch, yaw)), R_scipy, atol=1e-12)


def test_converges_with_local_position_and_is_deterministic() -> None:
    ekf = PositionVelocityEkf()
    times, perr, verr = run(ekf, 30.0, np.random.default_rng(1))
    settled = times > 5.0
    pos_rms = float(np.sqrt(np.mean(np.sum(perr[settled] ** 2, axis=1))))
    vel_rms = float(np.sqrt(np.mean(np.sum(verr[settled] ** 2, axis=1))))
    # Measurement noise alone is 0.1 per axis (0.17 3D); the filter must do better than the raw readings.
    assert pos_rms < 0.1, pos_rms
    assert vel_rms < 0.12, vel_rms  # raw velocity readings: 0.17 m/s 3D
    assert ekf.health().healthy, ekf.health()
    # The vertical bias is observable in this motion; it must be learnt to within 0.05 m/s^2.
    assert abs(ekf.state.accel_bias_frd_mps2[2] - TRUE_BIAS_FRD[2]) < 0.05, ekf.state.accel_bias_frd_mps2
    # Every ratio of a consistent sensor stays under the gate.
    assert all(r <= 1.0 for r in ekf.test_ratios.values()), ekf.test_ratios
    again = PositionVelocityEkf()
    run(again, 30.0, np.random.default_rng(1))
    assert np.array_equal(again.state.covariance, ekf.state.covariance)
    assert np.array_equal(again.state.position_ned_m, ekf.state.position_ned_m)


def test_test_ratio_is_px4s_formula() -> None:
    ekf = PositionVelocityEkf(EkfConfig(gate_sigma=5.0))
    ekf.initialize(0.0, [0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [0.0, 0.0, 0.0], [1.0, 1.0, 1.0])
    # Innovation 3 m north on a prior variance of 1 m^2 and a measurement variance of 4 m^2:
    # ratio = 3^2 / (5^2 * (1 + 4)) = 0.072.
    decisions = ekf.update_position("gps", 0.0, [3.0, 0.0, 0.0], [2.0, 2.0, 2.0])
    assert decisions == {"pos_h": True, "pos_v": True}
    assert ekf.test_ratios["gps.pos_h"] == pytest.approx(9.0 / (25.0 * 5.0), rel=1e-12)
    assert ekf.test_ratios["gps.pos_v"] == pytest.approx(0.0, abs=1e-15)
    record = ekf.pop_innovations()[0]
    assert record.group == "pos_h" and record.innovation[0] == pytest.approx(3.0)
    assert record.innovation_variance[0] == pytest.approx(5.0)


def test_gps_jump_of_50_m_is_rejected_and_leaves_the_state_alone() -> None:
    rng = np.random.default_rng(2)
    ekf = PositionVelocityEkf()
    run(ekf, 10.0, rng, gps=True, local=False)
    assert ekf.health().healthy
    t_jump = 10.2
    while ekf.time_s < t_jump - 1.0 / IMU_RATE_HZ:
        t = ekf.time_s + 1.0 / IMU_RATE_HZ
        f, q = specific_force(t)
        ekf.predict_imu(t, f, q)
    expected = ekf.predict_to(t_jump)  # what the state is at t_jump without the measurement
    p_true = truth(t_jump)[0]
    ekf.pop_innovations()
    decisions = ekf.update_position("gps", t_jump, p_true + np.array([50.0, 0.0, 0.0]), np.full(3, GPS_SIGMA_M))
    assert decisions == {"pos_h": False, "pos_v": True}
    ratio = ekf.test_ratios["gps.pos_h"]
    assert ratio > 1.0
    # Shown in the records for the log.
    rejected = [r for r in ekf.pop_innovations() if r.group == "pos_h"]
    assert len(rejected) == 1 and not rejected[0].accepted and rejected[0].test_ratio == ratio
    # Horizontal state untouched by the jump (the vertical axis was fused normally).
    after = ekf.state
    assert np.allclose(after.position_ned_m[:2], expected.position_ned_m[:2], atol=1e-9)
    assert abs(after.position_ned_m[0] - p_true[0]) < 1.0
    # The next normal fixes are accepted again.
    _, perr, _ = run(ekf, 2.0, rng, gps=True, local=False, t0_s=t_jump)
    assert ekf.test_ratios["gps.pos_h"] <= 1.0
    assert float(np.max(np.abs(perr[:, 0]))) < 1.0
    assert ekf.health().healthy


def test_gps_loss_grows_the_variance_and_health_reports_it() -> None:
    rng = np.random.default_rng(3)
    ekf = PositionVelocityEkf()
    run(ekf, 10.0, rng, gps=True, local=False)
    health = ekf.health()
    assert health.healthy, health
    var0 = float(np.max(ekf.state.position_variance_m2))
    variances = []
    t = ekf.time_s
    for _ in range(int(6.0 * IMU_RATE_HZ)):
        t += 1.0 / IMU_RATE_HZ
        f, q = specific_force(t)
        ekf.predict_imu(t, f + rng.normal(0.0, ACCEL_NOISE_MPS2, 3), q)
        variances.append(float(np.max(ekf.state.position_variance_m2)))
    assert all(b >= a for a, b in itertools.pairwise(variances))  # grows monotonically
    assert variances[-1] > 10.0 * var0
    health = ekf.health()
    assert not health.healthy
    assert any("no accepted position update" in r for r in health.reasons), health.reasons
    assert any("position variance" in r for r in health.reasons), health.reasons
    assert health.time_since_position_s > 5.9


def test_divergence_from_a_run_of_rejections_latches_until_reset() -> None:
    rng = np.random.default_rng(4)
    cfg = EkfConfig()
    ekf = PositionVelocityEkf(cfg)
    run(ekf, 5.0, rng)
    t = ekf.time_s
    for k in range(cfg.diverged_consecutive_rejections):
        t += 1.0 / POS_RATE_HZ
        assert not ekf.diverged, k
        ekf.update_position("local_position", t, truth(t)[0] + np.array([30.0, -30.0, 20.0]),
                            np.full(3, LOCAL_SIGMA_M))
    assert ekf.diverged
    health = ekf.health()
    assert not health.healthy and health.diverged
    assert any("rejected" in r for r in health.reasons), health.reasons
    # Good data again does not clear a latched divergence; reset() does.
    run(ekf, 1.0, rng, t0_s=t)
    assert ekf.diverged
    ekf.reset()
    assert not ekf.diverged and not ekf.initialized


def test_divergence_from_variance_without_position() -> None:
    rng = np.random.default_rng(5)
    cfg = EkfConfig()
    ekf = PositionVelocityEkf(cfg)
    run(ekf, 3.0, rng)
    t = ekf.time_s
    diverged_at = None
    for _ in range(int(60.0 * IMU_RATE_HZ)):
        t += 1.0 / IMU_RATE_HZ
        f, q = specific_force(t)
        ekf.predict_imu(t, f, q)
        if ekf.diverged:
            diverged_at = t
            break
    assert diverged_at is not None
    assert float(np.max(ekf.state.position_variance_m2)) > cfg.diverged_position_variance_m2
    assert "position variance" in ekf.health().reasons[0]


def test_predict_to_matches_constant_velocity_propagation_and_leaves_the_filter_alone() -> None:
    """A vehicle cruising at constant velocity, level, its accelerometer reading exactly -g."""
    cfg = EkfConfig()
    ekf = PositionVelocityEkf(cfg)
    v_true = np.array([2.0, -1.0, 0.5])
    q_level = np.array([1.0, 0.0, 0.0, 0.0])
    f_hover = np.array([0.0, 0.0, -STANDARD_GRAVITY_MPS2])
    ekf.initialize(0.0, [0.0, 0.0, -5.0], np.full(3, 0.1), v_true, np.full(3, 0.1))
    t = 0.0
    for _ in range(100):
        t += 1.0 / IMU_RATE_HZ
        ekf.predict_imu(t, f_hover, q_level)
    before = ekf.state
    # After the IMU sample stops being held, prediction is pure constant velocity.
    t_policy = t + cfg.max_accel_hold_s + 0.05
    out = ekf.predict_to(t_policy)
    dt = t_policy - before.time_s
    # Within the hold the held sample's acceleration (minus the bias estimate) still acts; beyond it none.
    R = quaternion_to_rotation(q_level)
    a_held = R @ (f_hover - before.accel_bias_frd_mps2) + G_NED
    hold = cfg.max_accel_hold_s
    expected_v = before.velocity_ned_mps + a_held * hold
    expected_p = before.position_ned_m + before.velocity_ned_mps * dt + a_held * hold * (0.5 * hold + (dt - hold))
    assert np.allclose(out.velocity_ned_mps, expected_v, atol=1e-12)
    assert np.allclose(out.position_ned_m, expected_p, atol=1e-12)
    # The bias is still at its prior mean (no update happened), so the propagation is exactly v * dt.
    assert np.allclose(before.accel_bias_frd_mps2, 0.0)
    assert np.allclose(out.position_ned_m, before.position_ned_m + v_true * dt, atol=1e-12)
    assert out.time_s == pytest.approx(t_policy)
    assert np.all(out.position_variance_m2 > before.position_variance_m2)
    # The filter itself did not move.
    assert ekf.time_s == before.time_s
    assert np.array_equal(ekf.state.position_ned_m, before.position_ned_m)
    assert np.array_equal(ekf.state.covariance, before.covariance)
    # Asking for the past returns the present.
    assert ekf.predict_to(before.time_s - 1.0).time_s == before.time_s


def test_stale_measurement_is_dropped_and_late_imu_counted() -> None:
    ekf = PositionVelocityEkf()
    ekf.initialize(10.0, [0.0, 0.0, 0.0], np.full(3, 0.1))
    assert ekf.update_position("gps", 9.0, [100.0, 0.0, 0.0], np.full(3, 0.5)) == {}
    assert ekf.counters["stale_measurements"] == 1
    assert not ekf.predict_imu(9.99, [0.0, 0.0, -STANDARD_GRAVITY_MPS2], [1.0, 0.0, 0.0, 0.0])
    assert ekf.counters["imu_late"] == 1
    with pytest.raises(ValueError, match="position_ned_m"):
        ekf.update_position("gps", 10.0, [math.nan, 0.0, 0.0], np.full(3, 0.5))


def _packed(encoder: mavlink2.MAVLink, parser: mavlink2.MAVLink, msg: mavlink2.MAVLink_message):
    """Through real MAVLink 2 bytes and back."""
    return parser.parse_buffer(msg.pack(encoder))[0]


def test_telemetry_fusion_reads_real_mavlink_messages() -> None:
    """HOME_POSITION, ATTITUDE_QUATERNION, HIGHRES_IMU, LOCAL_POSITION_NED and GPS_RAW_INT as PX4 sends
    them (units on the wire: ms, us, degE7, mm, cm/s, cdeg) -> the EKF's NED estimate."""
    enc = mavlink2.MAVLink(None, 1, 1)
    parser = mavlink2.MAVLink(None, 0, 0)
    home = PX4_SITL_HOME
    fusion = TelemetryFusion()
    fusion.handle(_packed(enc, parser, enc.home_position_encode(
        round(home.lat_deg * 1e7), round(home.lon_deg * 1e7), round(home.alt_m * 1000), 0, 0, 0, [1, 0, 0, 0],
        0, 0, 0, 0)))
    rng = np.random.default_rng(6)
    for t, kind in events(8.0, gps=True):
        p, v, _, q = truth(t)
        if kind == "imu":
            f, _ = specific_force(t)
            fusion.handle(_packed(enc, parser, enc.attitude_quaternion_encode(round(t * 1000), *q, 0, 0, 0)))
            msg = _packed(enc, parser, enc.highres_imu_encode(round(t * 1e6), *f, 0, 0, 0, 0, 0, 0, 1013, 0, 0, 20,
                                                              0x1FF))
            assert message_vehicle_time_s(msg) == pytest.approx(t, abs=1e-6)
            fusion.handle(msg)
        elif kind == "local":
            z = p + rng.normal(0.0, LOCAL_SIGMA_M, 3)
            fusion.handle(_packed(enc, parser, enc.local_position_ned_encode(round(t * 1000), *z, *v)))
        else:
            geo = ned_to_geodetic(p + rng.normal(0.0, GPS_SIGMA_M, 3), home)
            speed = math.hypot(v[0], v[1])
            cog_cdeg = round(math.degrees(math.atan2(v[1], v[0])) % 360.0 * 100) % 36000
            fusion.handle(_packed(enc, parser, enc.gps_raw_int_encode(
                round(t * 1e6), 3, round(geo.lat_deg * 1e7), round(geo.lon_deg * 1e7), round(geo.alt_m * 1000),
                50, 80, round(speed * 100), cog_cdeg, 12, 0, 500, 800, 300, 0, 0)))
    ekf = fusion.ekf
    s = ekf.state
    p_true, v_true, _, _ = truth(s.time_s)
    assert np.linalg.norm(s.position_ned_m - p_true) < 0.2
    assert np.linalg.norm(s.velocity_ned_mps - v_true) < 0.2
    assert fusion.skipped == {"imu_without_attitude": 0, "gps_without_home": 0, "gps_no_3d_fix": 0}
    ratios = ekf.test_ratios
    for key in ("local_position.pos_h", "local_position.pos_v", "local_position.vel", "gps.pos_h", "gps.pos_v",
                "gps.vel_h"):
        assert key in ratios and ratios[key] <= 1.0, (key, ratios)
    assert ekf.health().healthy


def test_ekf_on_real_sitl_telemetry_tracks_the_truth(tmp_path) -> None:
    """The SITL (JSBSim vehicle, noisy sensors, its own estimator) over real UDP: the bridge's EKF, fed the
    telemetry of a take-off, stays within a bound of the SITL's ground-truth log."""
    import socket

    from bridge.config import LinkConfig
    from bridge.link import MavlinkLink
    from sim.sitl.runner import SitlConfig, SitlServer
    from sim.world.truth_log import read_truth_log

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = int(s.getsockname()[1])
    server = SitlServer(SitlConfig(mission="ts1", speed=2.0, offboard_local_port=0, offboard_remote_port=port,
                                   gcs_local_port=None, log_dir=tmp_path)).start()
    link = MavlinkLink(f"udpin:127.0.0.1:{port}", LinkConfig())
    fusion = TelemetryFusion()
    samples = []

    def pump(duration_s: float) -> None:
        deadline = time.monotonic() + duration_s
        while time.monotonic() < deadline:
            for msg in link.poll(0.05):
                if msg.get_srcSystem() == 1 and msg.get_srcComponent() == 1:
                    fusion.handle(msg)
                    if msg.get_type() == "LOCAL_POSITION_NED" and fusion.ekf.initialized:
                        s = fusion.ekf.state
                        samples.append((s.time_s, *s.position_ned_m, *s.velocity_ned_mps))

    try:
        link.wait_for_autopilot(10.0)
        pump(1.5)
        assert link.arm().accepted
        assert link.takeoff(3.0).accepted
        pump(6.0)  # at --speed 2: 12 s, PX4's take-off (spool-up 1 s, ramp 3 s) climbs about 2.5 m
    finally:
        link.close()
        server.stop()
    truth_path = server.runner.truth_log_path
    log = read_truth_log(truth_path)
    data = np.array(samples)
    assert len(data) > 100
    t = data[:, 0]
    true_p = np.stack([np.interp(t, log.t_s, log.position_ned_m[:, i]) for i in range(3)], axis=1)
    true_v = np.stack([np.interp(t, log.t_s, log.velocity_ned_mps[:, i]) for i in range(3)], axis=1)
    pos_rms = float(np.sqrt(np.mean(np.sum((data[:, 1:4] - true_p) ** 2, axis=1))))
    vel_rms = float(np.sqrt(np.mean(np.sum((data[:, 4:7] - true_v) ** 2, axis=1))))
    climbed = float(-true_p[-1, 2])
    print(f"SITL EKF: {len(data)} samples, position RMS {pos_rms:.3f} m, velocity RMS {vel_rms:.3f} m/s, "
          f"climbed {climbed:.2f} m, ratios {fusion.ekf.test_ratios}, counters {fusion.ekf.counters}")
    assert climbed > 1.0  # the vehicle really flew
    assert pos_rms < 0.25, pos_rms  # measured 0.07 m
    assert vel_rms < 0.25, vel_rms  # measured 0.03 m/s
    assert fusion.ekf.health().healthy, fusion.ekf.health()
    assert fusion.ekf.counters["rejected"] <= 0.02 * fusion.ekf.counters["accepted"], fusion.ekf.counters
