"""The PX4-like cascade: mixer, attitude geometry, and closed-loop figures on the real JSBSim vehicle."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.autopilot.controller import (
    AttitudeControl,
    MixerConfig,
    body_z_to_attitude,
    mix,
    quat_dcm_z,
    thrust_to_attitude,
)
from sim.autopilot.estimator import quaternion_to_euler
from sim.autopilot.params import ParameterStore
from sim.autopilot.setpoints import TrajectorySetpoint
from sim.autopilot.stack import Autopilot
from sim.vehicle.sensors import SensorNoise
from sim.world.mission import parse_mission

OPEN = parse_mission("""
name: open_test
container: {length_m: 60.0, width_m: 30.0, height_m: 15.0}
route: {start: [5.0, 0.0, 2.0], goal: [55.0, 0.0, 2.0]}
obstacles: []
""")


def test_mixer_hover_and_torque_signs():
    cfg = MixerConfig()
    assert mix(0.6, (0.0, 0.0, 0.0), cfg) == pytest.approx([0.6] * 4)
    u = mix(0.5, (0.2, 0.0, 0.0), cfg)  # roll right: left rotors (1 rear-left, 2 front-left) harder
    assert u[1] > 0.5 and u[2] > 0.5 and u[0] < 0.5 and u[3] < 0.5
    u = mix(0.5, (0.0, 0.2, 0.0), cfg)  # pitch up: front rotors (0, 2) harder
    assert u[0] > 0.5 and u[2] > 0.5
    u = mix(0.5, (0.0, 0.0, 0.2), cfg)  # yaw right: counter-clockwise rotors (0, 1) harder
    assert u[0] > 0.5 and u[1] > 0.5


def test_mixer_keeps_roll_pitch_within_limits_and_gives_up_yaw_first():
    u = mix(0.95, (0.5, 0.0, 1.0), MixerConfig())
    assert all(0.0 <= c <= 1.0 for c in u)
    assert u[1] - u[0] == pytest.approx(0.5, abs=1e-9)  # the full roll differential survives


def test_body_z_to_attitude_heading_and_tilt():
    q = body_z_to_attitude((0.0, 0.0, 1.0), 0.8)
    roll, pitch, yaw = quaternion_to_euler(*q)
    assert (roll, pitch, yaw) == pytest.approx((0.0, 0.0, 0.8), abs=1e-9)
    # Thrust tilted towards north: the nose pitches down.
    q, collective = thrust_to_attitude((0.2, 0.0, -0.5), 0.0)
    assert quat_dcm_z(q) == pytest.approx(tuple(-c / math.hypot(0.2, 0.5) for c in (0.2, 0.0, -0.5)))
    assert collective == pytest.approx(math.hypot(0.2, 0.5))
    assert quaternion_to_euler(*q)[1] < 0.0


def test_attitude_control_turns_towards_the_setpoint():
    ctl = AttitudeControl(ParameterStore())
    level = (1.0, 0.0, 0.0, 0.0)
    rolled = body_z_to_attitude((0.0, -math.sin(0.1), math.cos(0.1)), 0.0)  # body z tilted: roll right
    rates = ctl.update(level, rolled)
    assert rates[0] > 0.0 and abs(rates[1]) < 1e-6
    assert rates[0] == pytest.approx(6.5 * 0.1, rel=0.02)  # MC_ROLL_P times the error


def _hovering(noise: SensorNoise, seed: int = 3) -> Autopilot:
    ap = Autopilot(OPEN, seed=seed, noise=noise)
    ap.run_for(1.2)
    assert ap.arm() == 0 and ap.takeoff(3.0) == 0
    ap.run_for(11.0)  # PX4's take-off: spool-up, ramp, a gentle climb and the last 0.8 m in Hold
    return ap


def _velocity_step(ap: Autopilot, vx: float, duration_s: float) -> np.ndarray:
    ap.set_trajectory_setpoint(TrajectorySetpoint(velocity_ned_mps=(0.0, 0.0, 0.0)))
    assert ap.set_px4_mode(6) == 0
    out = []
    for k in range(round(duration_s / ap.dt_s)):
        if k % 5 == 0:
            ap.set_trajectory_setpoint(TrajectorySetpoint(velocity_ned_mps=(vx, 0.0, 0.0)))
        ap.step()
        out.append(ap.truth.velocity_ned_mps[0])
    return np.array(out)


@pytest.mark.parametrize("noise", [SensorNoise.none(), SensorNoise()], ids=["no-noise", "default-noise"])
def test_velocity_step_overshoot_and_steady_state(noise):
    ap = _hovering(noise)
    v = _velocity_step(ap, 2.0, 6.0)
    overshoot = (v.max() - 2.0) / 2.0
    assert overshoot <= 0.10
    assert abs(v[-250:].mean() - 2.0) < 0.1
    assert ap.nav_state.name == "OFFBOARD" and not ap.crashed


def test_hover_hold_error_under_default_noise():
    ap = _hovering(SensorNoise(), seed=1)
    target = np.array(ap.hold_position_ned_m)
    err = []
    for k in range(round(15.0 / ap.dt_s)):
        ap.step()
        if k % 5 == 0:
            err.append(ap.truth.position_ned_m - target)
    rms = math.sqrt(float((np.array(err) ** 2).sum(axis=1).mean()))
    assert rms <= 0.2
