"""The JSBSim quadrotor on its own: resting, clean local frame, rotor signs, motor lag (real JSBSim)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.vehicle.quadrotor import STANDARD_GRAVITY_MPS2, QuadrotorVehicle, VehicleConfig


def test_sits_still_on_the_floor_without_thrust():
    v = QuadrotorVehicle(start_ned_m=(3.0, -1.0, 0.0), yaw_rad=0.7)
    for _ in range(1250):  # 5 s
        v.step()
    t = v.truth
    assert t.on_ground
    assert np.allclose(t.position_ned_m[:2], [3.0, -1.0], atol=1e-6)
    assert t.position_ned_m[2] == pytest.approx(-v.config.rest_height_m, abs=2e-3)
    assert np.linalg.norm(t.velocity_ned_mps) < 1e-5
    assert t.euler_rad[2] == pytest.approx(0.7, abs=1e-6)
    # Resting: the accelerometer reads -g along body z.
    assert t.specific_force_frd_mps2 == pytest.approx([0.0, 0.0, -STANDARD_GRAVITY_MPS2], abs=1e-4)


def test_hover_thrust_in_the_air_shows_no_earth_rotation_or_drift():
    """Level, constant hover thrust, started in the air: no Coriolis drift, no Earth rate in the rates."""
    v = QuadrotorVehicle(start_ned_m=(0.0, 0.0, -10.0))
    h = v.config.hover_thrust_fraction
    v.set_rotor_commands([h] * 4)
    for _ in range(250):  # let the rotors spin up (the vehicle drops a little meanwhile)
        v.step()
    p0 = v.truth.position_ned_m.copy()
    max_rate = 0.0
    for _ in range(2500):  # 10 s
        v.step()
        max_rate = max(max_rate, abs(v.p_radps), abs(v.q_radps), abs(v.r_radps))
    t = v.truth
    assert np.linalg.norm(t.position_ned_m[:2] - p0[:2]) < 1e-3
    # Earth's rate is 7.3e-5 rad/s; a rotating planet would show it here.
    assert max_rate < 1e-7
    assert abs(t.euler_rad[0]) < 1e-6 and abs(t.euler_rad[1]) < 1e-6


@pytest.mark.parametrize(("rotors", "axis", "sign"), [
    ((0, 2), 1, +1),   # front rotors harder -> pitch up (positive q)
    ((1, 2), 0, +1),   # left rotors (rear-left, front-left) harder -> roll right (positive p)
    ((0, 1), 2, +1),   # counter-clockwise rotors harder -> yaw right (positive r)
])
def test_rotor_layout_signs(rotors, axis, sign):
    v = QuadrotorVehicle(start_ned_m=(0.0, 0.0, -10.0))
    h = v.config.hover_thrust_fraction
    u = [h * 0.9] * 4
    for i in rotors:
        u[i] = h * 1.1
    v.set_rotor_commands(u)
    for _ in range(25):
        v.step()
    rates = (v.p_radps, v.q_radps, v.r_radps)
    assert sign * rates[axis] > 1e-3
    others = [abs(rates[k]) for k in range(3) if k != axis]
    assert max(others) < 0.1 * abs(rates[axis])


def test_motor_lag_is_first_order_with_the_configured_time_constant():
    cfg = VehicleConfig()
    v = QuadrotorVehicle(cfg, start_ned_m=(0.0, 0.0, -10.0))
    v.set_rotor_commands([1.0] * 4)
    steps = round(cfg.motor_time_constant_s / cfg.dt_s)
    for _ in range(steps):
        v.step()
    frac = v.rotor_speeds_radps[0] / cfg.rotor_max_speed_radps
    expected = 1.0 - math.exp(-steps * cfg.dt_s / cfg.motor_time_constant_s)
    assert frac == pytest.approx(expected, rel=1e-9)


def test_full_thrust_climbs_with_the_expected_acceleration():
    v = QuadrotorVehicle(start_ned_m=(0.0, 0.0, -10.0))
    v.set_rotor_commands([1.0] * 4)
    for _ in range(50):
        v.step()
    # 4 x 4.18 N on 1 kg minus gravity, minus a little vertical drag at this speed.
    expected = 4 * v.config.rotor_max_thrust_n / v.config.mass_kg - STANDARD_GRAVITY_MPS2
    assert -v.acceleration_ned()[2] == pytest.approx(expected, rel=0.05)


def test_bad_start_is_refused_with_a_clear_message():
    with pytest.raises(ValueError, match="start_ned_m"):
        QuadrotorVehicle(start_ned_m=(0.0, float("nan"), 0.0))
