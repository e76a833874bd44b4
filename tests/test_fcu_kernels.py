"""The compiled per-step paths do what the plain Python did: kernels, contact bound, MAVLink framing.

* The numba kernels (sim/_fcu_kernels.py) compute, bit for bit, what their own source computes when the
  interpreter runs it (`kernel.py_func`): each kernel on thousands of random inputs (a literal `** 2`,
  x * x compiled but libm's pow interpreted, differs for about 1 input in 1000), and a seeded flight
  through take-off, offboard flight and an airborne reset with every kernel interpreted in a child
  process.
* `QuadrotorVehicle.on_ground` skips reading JSBSim's contacts when no contact point can reach the floor:
  it must agree with the contacts at every step of a fall onto the floor.
* `FramePacker` builds the same bytes as pymavlink's `pack` (unsigned); a signed link falls back to
  pymavlink and its frames verify with the key.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import random
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from numba.core.registry import CPUDispatcher
from pymavlink.dialects.v20 import common as mavlink2

from sim import _fcu_kernels as k
from sim.autopilot.controller import AttitudeControl, MixerConfig, RateControl
from sim.autopilot.params import ParameterStore
from sim.mavlink import framing
from sim.mavlink.framing import STREAM_PACKERS, FieldValues
from sim.mavlink.identity import VehicleIdentity
from sim.mavlink.instance import InstanceConfig, MavlinkInstance
from sim.vehicle.quadrotor import QuadrotorVehicle

ROOT = Path(__file__).resolve().parent.parent

_FLIGHT = r"""
import json, sys
from numba.core.registry import CPUDispatcher
import sim._fcu_kernels as kernels
if sys.argv[1] == "interpreted":  # before anything imports the kernels' users
    for name, obj in list(vars(kernels).items()):
        if isinstance(obj, CPUDispatcher):
            setattr(kernels, name, obj.py_func)
from sim.autopilot.setpoints import TrajectorySetpoint
from sim.autopilot.stack import Autopilot
from sim.world.mission import load_mission
ap = Autopilot(load_mission("train"), seed=11)
rows = []
def run(seconds):
    for _ in range(round(seconds / ap.dt_s)):
        ap.step()
        v, e, s = ap.vehicle, ap.estimator, ap.sensors
        rows.append([v.px_m, v.py_m, v.pz_m, v.roll_rad, v.pitch_rad, v.yaw_rad, *v.rotor_commands,
                     *v.rotor_speeds_radps, *e.pos, *e.vel, *e.acc, *e.q, *e.rates, *s.accel, *s.gyro,
                     s.battery_current_a, float(v.on_ground())])
run(1.0)
assert ap.arm() == 0 and ap.takeoff(2.0) == 0
run(2.0)
assert ap.set_trajectory_setpoint(TrajectorySetpoint(velocity_ned_mps=(1.0, -0.5, 0.0), yaw_rad=0.4))
assert ap.set_px4_mode(6) == 0
run(0.6)
ap.reset_airborne((4.0, 1.0, -3.0), 0.2, 5)
assert ap.set_trajectory_setpoint(TrajectorySetpoint(velocity_ned_mps=(0.5, 0.0, 0.0), yaw_rad=0.2))
run(0.4)
json.dump([[repr(c) for c in r] for r in rows], sys.stdout)
"""


def _flight(mode: str) -> list[list[str]]:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    out = subprocess.run([sys.executable, "-c", _FLIGHT, mode], cwd=ROOT, env=env, capture_output=True, text=True,
                         timeout=300, check=True)
    return json.loads(out.stdout)


def test_compiled_kernels_fly_bit_identically_to_their_python_source():
    compiled = _flight("compiled")
    interpreted = _flight("interpreted")
    assert len(compiled) == len(interpreted) == 1000
    for step, (a, b) in enumerate(zip(compiled, interpreted, strict=True)):
        assert a == b, f"step {step}: compiled and interpreted kernels differ"


def _unit_quaternion(rng: np.random.Generator) -> tuple[float, ...]:
    q = rng.standard_normal(4)
    return tuple((q / np.linalg.norm(q)).tolist())


@contextlib.contextmanager
def _kernels_interpreted() -> Iterator[None]:
    """Every kernel of sim._fcu_kernels replaced by its Python source, so kernels calling kernels are
    interpreted all the way down (the compiled callers are already compiled and keep their callees)."""
    compiled = {name: obj for name, obj in vars(k).items() if isinstance(obj, CPUDispatcher)}
    for name, obj in compiled.items():
        setattr(k, name, obj.py_func)
    try:
        yield
    finally:
        for name, obj in compiled.items():
            setattr(k, name, obj)


def _same(kernel, *args) -> bool:
    """Compiled and interpreted `kernel` give identical results and leave identical arrays."""
    copies = [a.copy() if isinstance(a, np.ndarray) else a for a in args]
    compiled = kernel(*args)
    with _kernels_interpreted():
        interpreted = kernel.py_func(*copies)
    arrays_equal = all(np.array_equal(a, b, equal_nan=True) for a, b in zip(args, copies, strict=True)
                       if isinstance(a, np.ndarray))
    return arrays_equal and np.array_equal(np.asarray(compiled, dtype=float), np.asarray(interpreted, dtype=float),
                                           equal_nan=True)


def test_controller_kernels_match_their_interpreted_source_on_random_inputs():
    rng = np.random.default_rng(0)
    att, rate = AttitudeControl(ParameterStore()), RateControl(ParameterStore())
    mixer = MixerConfig(idle_thrust=0.05).kernel_array()
    for i in range(4000):
        q = _unit_quaternion(rng)
        qd = (q[0], -q[1], -q[2], q[3]) if i % 5 == 0 else _unit_quaternion(rng)  # include 180 deg errors
        ff = (0.0, math.nan, float(rng.normal()))[i % 3]
        assert _same(k.attitude_rates, *q, *qd, ff, att.kernel_gains)
        state = rng.normal(0.0, 0.2, k.RATE_STATE_SIZE)
        state[k.RATE_HAS_PREV] = float(i % 2)
        assert _same(k.rate_control, state, rate.kernel_gains, *rng.normal(0, 4, 6), 0.004, i % 4 != 0)
        torque = rng.normal(0.0, 0.6, 3) * (rng.random(3) < 0.9)
        assert _same(k.mix_rotors, float(rng.uniform(-0.2, 1.2)), *torque, mixer, np.zeros(4))
        rates_sp = rng.normal(0, 2, 3) if i % 4 == 0 else (math.nan,) * 3
        sp = np.array([*qd, rng.uniform(0, 1), *rates_sp])
        assert _same(k.attitude_rate_mix, np.array([*q, *rng.normal(0, 2, 3)]), sp, ff, att.kernel_gains, state,
                     rate.kernel_gains, mixer, 0.004, i % 3 != 0, np.zeros(4))


def test_opposite_vector_rotation_matches_its_interpreted_source():
    rng = np.random.default_rng(2)
    for _ in range(20000):  # the 180 deg branch squares three numbers: about 1 case in 1000 shows a literal ** 2
        s = _unit_quaternion(rng)[:3]
        n = math.sqrt(sum(c * c for c in s))
        s = tuple(c / n for c in s)
        assert _same(k.quat_from_two_vectors, *s, *(-c for c in s), 2.0)


def test_vehicle_sensor_estimator_kernels_match_their_interpreted_source_on_random_inputs():
    rng = np.random.default_rng(1)
    sensor_params = rng.uniform(0.0, 0.1, k.SP_SIZE)
    sensor_params[k.SP_HOVER_THRUST] = 0.587
    est_params = np.array([0.004, 0.0002, 0.12])
    for i in range(2000):
        assert _same(k.euler_to_quaternion, *rng.uniform(-math.pi, math.pi, 3))
        assert _same(k.rotor_step, rng.uniform(0, 1, 4), rng.uniform(0, 670, 4), np.zeros(k.ROTOR_FORCES_SIZE),
                     0.55, 669.86, 9.3e-6, 0.0133)
        v = np.zeros(k.VEH_SIZE)
        assert _same(k.vehicle_state_from_jsbsim, v, *rng.normal(0, 20, 2), *rng.normal(0, 30, 6),
                     *rng.uniform(-1.5, 1.5, 2), rng.uniform(0, 2 * math.pi), *rng.normal(0, 3, 6))
        assert _same(k.clip_rotor_commands, rng.uniform(-0.5, 1.5, 4), np.zeros(4))
        sens = rng.normal(0, 0.1, k.SENS_SIZE)
        assert _same(k.imu_sample, sens, sensor_params, rng.standard_normal((3, 12)), i % 3, v)
        assert _same(k.battery_step, sens, sensor_params, rng.uniform(0, 1, 4), i % 2 == 0)
        assert _same(k.sensors_step, sens, sensor_params, rng.standard_normal((3, 12)), i % 3, v,
                     rng.uniform(0, 1, 4), i % 2 == 0)
        x = rng.normal(0, 1, k.EST_SIZE)
        assert _same(k.estimator_step, x, est_params, v, sens, i % 4 != 0, i % 3 != 0)


def test_contact_bound_agrees_with_the_contacts_during_a_fall():
    v = QuadrotorVehicle(start_ned_m=(0.0, 0.0, -1.5))
    # Tilted, so that a rotor tip (the farthest contact point) touches first.
    v.set_rotor_commands([0.3, 0.2, 0.2, 0.3])
    touched = None
    for step in range(500):
        v.step()
        # JSBSim's own contact flags, read directly (what on_ground reads when the bound lets it).
        contacts = any(node.get_double_value() > 0.5 for node in v._wow_nodes)
        assert v.on_ground() == contacts, f"step {step}: on_ground {v.on_ground()} but contacts {contacts}"
        if contacts and touched is None:
            touched = step
    assert touched is not None, "the vehicle never reached the floor"


def _random_field(ftype: str, rng: random.Random) -> float | int:
    """A random, zero (trailing-zero truncation) or extreme value of a MAVLink field type."""
    zero = rng.random() < 0.3
    if ftype == "float":
        return 0.0 if zero else rng.uniform(-1e4, 1e4)
    bits = int("".join(c for c in ftype if c.isdigit()))
    lo, hi = (0, 2 ** bits - 1) if ftype.startswith("uint") else (-(2 ** (bits - 1)), 2 ** (bits - 1) - 1)
    return 0 if zero else rng.choice([lo, hi, rng.randint(lo, hi)])


def _random_values(packer, rng: random.Random) -> tuple:
    cls = packer.msg_cls
    return tuple([_random_field(t, rng) for _ in range(n)] if n else _random_field(t, rng)
                 for t, n in zip(cls.fieldtypes, packer.field_array_lengths, strict=True))


@pytest.mark.parametrize("crc", ["fastcrc", "pymavlink x25crc"])
@pytest.mark.parametrize("msg_id", sorted(STREAM_PACKERS))
def test_frame_packer_builds_pymavlink_s_bytes(msg_id, crc, monkeypatch):
    if crc != "fastcrc":  # the fallback when pymavlink has no C CRC function
        monkeypatch.setattr(framing, "_MCRF4XX", None)
    packer = STREAM_PACKERS[msg_id]
    rng = random.Random(msg_id)
    mav = mavlink2.MAVLink(None, 1, 1)
    for i in range(300):
        values = _random_values(packer, rng)
        seq = i % 256
        mav.seq = seq
        assert packer.frame(values, seq, 1, 1) == packer.message(values).pack(mav), values


def test_signed_link_falls_back_to_pymavlink_signing():
    key = bytes(range(32))
    link = MavlinkInstance(InstanceConfig("signed", 0, 9), VehicleIdentity())
    receiver = MavlinkInstance(InstanceConfig("receiver", 0, 9), VehicleIdentity())
    try:
        link.remote_address = ("127.0.0.1", receiver.local_port)
        link.encoder.signing.secret_key = key
        link.encoder.signing.sign_outgoing = True
        link.encoder.signing.timestamp = 1
        values = (1234, 0.1, -0.2, 0.3, 0.01, 0.02, -0.03)
        link.send(FieldValues(STREAM_PACKERS[mavlink2.MAVLINK_MSG_ID_ATTITUDE], values))
        receiver.parser.signing.secret_key = key
        deadline = 200
        got = []
        while not got and deadline:
            got = receiver.receive()
            deadline -= 1
            if not got:
                time.sleep(0.01)
        assert len(got) == 1
        msg = got[0][0]
        assert msg.get_type() == "ATTITUDE" and msg.get_signed()
        assert msg.time_boot_ms == 1234 and math.isclose(msg.roll, 0.1, rel_tol=1e-6)
    finally:
        link.close()
        receiver.close()
