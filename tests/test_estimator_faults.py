"""Estimator faults injected in the SITL (sim/vehicle/faults.py): a 50 m GPS jump, a 5 s GPS loss, an IMU bias step.

Three layers, each with real parts:

1. The fault syntax (`snakefly sitl --fault`), its errors, and the SITL command line refusing a bad one.
2. The autopilot's own estimate (sim/autopilot/estimator.py) on a real `Autopilot` (JSBSim, sensors, controller)
   hovering in place: the 5-sigma gate rejects a 50 m jump and EKF2's 7 s reset follows if it stays; a
   lost GPS is dead-reckoned with growing uncertainty, valid for EKF2_NOAID_TOUT (5 s).
3. The bridge's EKF (bridge/ekf.py) fed MAVLink messages built from that autopilot's sensors and estimate
   at the SITL's rates (HIGHRES_IMU and ATTITUDE_QUATERNION 50 Hz, LOCAL_POSITION_NED 31 Hz, GPS_RAW_INT per
   fix, in MAVLink's units): its gates reject what they must, its test ratios show it, and the watchdog
   holds when its position sigma passes `SafetyConfig.max_position_sigma_m`.

Then two whole flights (lockstep SITL with `--fault`, the bridge as a process): a 2 s GPS glitch is
gated in the policy log and the flight arrives; a 5 s GPS loss makes the bridge hold and land.
"""

from __future__ import annotations

import math
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from bundles import write_constant_bundle
from fault_flights import (
    ROOT,
    bridge_process,
    finish_bridge,
    free_udp_port,
    reached_goal,
    start_sitl,
    truth_log_of,
)
from pymavlink.dialects.v20 import common as mavlink2

from bridge.config import DEFAULT_SAFETY_CONFIG, EkfConfig
from bridge.ekf import PositionVelocityEkf, TelemetryFusion
from bridge.mission_log import read_policy_log
from bridge.safety import StateTrip, Watchdog
from sim.autopilot.stack import Autopilot
from sim.errors import UserInputError
from sim.vehicle.faults import Fault, FaultKind, FaultSchedule, parse_fault
from sim.world.frames import mission_to_ned
from sim.world.mission import parse_mission

HOVER_MISSION_YAML = """\
name: estimator_fault_hover
container: {length_m: 40.0, width_m: 20.0, height_m: 12.0}
route: {start: [10.0, 0.0, 3.0], goal: [30.0, 0.0, 3.0], goal_radius_m: 1.0}
obstacles: []
"""
FAULT_AT_S = 6.0           # simulated seconds; the hovering vehicle starts at 1 s (reset_airborne)
JUMP_M = 50.0
GPS_LOSS_S = 5.0
BIAS_MPS2 = 0.5


# ---------------------------------------------------------------------------------------------------
# 1. The fault syntax
# ---------------------------------------------------------------------------------------------------


def test_fault_specs_parse() -> None:
    assert parse_fault("gps_jump@20s:50m") == Fault(FaultKind.GPS_JUMP, 20.0, math.inf, 50.0, 0)
    assert parse_fault("gps_jump@20+3s:-7.5m:e") == Fault(FaultKind.GPS_JUMP, 20.0, 3.0, -7.5, 1)
    assert parse_fault("GPS_LOSS@12.5s+5s") == Fault(FaultKind.GPS_LOSS, 12.5, 5.0)
    assert parse_fault("imu_bias@20s:0.5mps2:z") == Fault(FaultKind.IMU_BIAS, 20.0, math.inf, 0.5, 2)
    assert "50 m along n" in parse_fault("gps_jump@20s:50m").describe()


@pytest.mark.parametrize("spec, needle", [
    ("gps_jmp@20s:50m", "unknown fault 'gps_jmp'"),
    ("gps_jump:50m", "KIND@START"),
    ("gps_jump@-1s:50m", "start '-1s'"),
    ("gps_jump@20s", "needs a magnitude"),
    ("gps_jump@20s:fiftym", "magnitude 'fiftym'"),
    ("gps_jump@20s:nanm", "magnitude 'nanm'"),
    ("gps_jump@20s:50m:x", "axis 'x'"),
    ("gps_loss@20s:5m", "takes no magnitude"),
    ("imu_bias@20s+0s:1mps2", "duration 0 s"),
])
def test_bad_fault_specs_are_clear_errors(spec: str, needle: str) -> None:
    with pytest.raises(UserInputError, match="--fault") as info:
        parse_fault(spec)
    assert needle in str(info.value)


def test_sitl_refuses_a_bad_fault_before_starting() -> None:
    proc = subprocess.run([sys.executable, "-m", "sim.sitl", "--fault", "gps_jump@20s:far"], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "magnitude 'far'" in proc.stderr, proc.stderr


def test_schedule_windows_and_bias_steps() -> None:
    schedule = FaultSchedule.parse(["gps_jump@2s+1s:5m:e", "gps_jump@2.5s:1m:d", "gps_loss@4s+1s",
                                    "imu_bias@1s+2s:0.25mps2:y"])
    assert schedule.gps_offset_ned_m(1.9) == (0.0, 0.0, 0.0)
    assert schedule.gps_offset_ned_m(2.6) == (0.0, 5.0, 1.0)
    assert schedule.gps_offset_ned_m(3.0) == (0.0, 0.0, 1.0)
    assert not schedule.gps_lost(3.99) and schedule.gps_lost(4.0) and not schedule.gps_lost(5.0)
    assert schedule.accel_bias_changes(0.5) == []
    assert schedule.accel_bias_changes(1.0) == [(1, 0.25)]
    assert schedule.accel_bias_changes(2.0) == []
    assert schedule.accel_bias_changes(3.5) == [(1, -0.25)]
    assert schedule.accel_bias_changes(10.0) == []


# ---------------------------------------------------------------------------------------------------
# 2. The autopilot's estimate
# ---------------------------------------------------------------------------------------------------


def _hovering(faults: list[str], seed: int = 3) -> Autopilot:
    mission = parse_mission(HOVER_MISSION_YAML, source="<test>")
    ap = Autopilot(mission, seed=seed)
    ap.reset_airborne(mission_to_ned(mission.route.start), 0.0, seed=seed)
    ap.sensors.set_faults(FaultSchedule.parse(faults))
    return ap


def _estimate_error_m(ap: Autopilot) -> float:
    return float(np.linalg.norm(np.array(ap.estimator.pos) - ap.truth.position_ned_m))


def test_vehicle_estimate_rejects_a_50m_jump_then_resets_to_gps_as_ekf2() -> None:
    ap = _hovering([f"gps_jump@{FAULT_AT_S}s:{JUMP_M}m"])
    ap.run_for(FAULT_AT_S - ap.time_s)
    worst = 0.0
    while ap.time_s < FAULT_AT_S + 6.9:  # EKF2's reset_timeout_max is 7 s
        ap.run_for(0.1)
        worst = max(worst, _estimate_error_m(ap))
        assert ap.estimator.position_valid  # GPS velocity still aids it
    e = ap.estimator
    assert e.rejected["pos_h"] >= 65 and e.rejected["vel"] == 0 and e.rejected["pos_v"] == 0
    assert e.test_ratios["pos_h"] > 50.0
    assert worst < 1.0, worst
    assert e.resets == 0
    ap.run_for(0.5)
    assert e.resets == 1  # gave up on the estimate and took the (jumped) GPS, as EKF2 does
    assert abs(_estimate_error_m(ap) - JUMP_M) < 1.0


def test_vehicle_estimate_fuses_again_after_a_glitch() -> None:
    ap = _hovering([f"gps_jump@{FAULT_AT_S}s+3s:{JUMP_M}m:e"])
    ap.run_for(FAULT_AT_S + 3.0 - ap.time_s)
    rejected = ap.estimator.rejected["pos_h"]
    assert rejected >= 29
    ap.run_for(2.0)
    assert ap.estimator.rejected["pos_h"] == rejected  # every fix after the glitch fused again
    assert ap.estimator.resets == 0 and _estimate_error_m(ap) < 0.5


def test_vehicle_dead_reckons_through_a_5s_gps_loss_with_growing_uncertainty() -> None:
    ap = _hovering([f"gps_loss@{FAULT_AT_S}s+{GPS_LOSS_S}s"])
    ap.run_for(FAULT_AT_S - ap.time_s)
    eph_before = ap.estimate.eph_m
    ephs = []
    while ap.time_s < FAULT_AT_S + GPS_LOSS_S - 0.1:
        ap.run_for(0.25)
        assert ap.estimator.position_valid, ap.time_s  # valid for EKF2_NOAID_TOUT = 5 s
        assert ap.gps is not None and not ap.gps.has_3d_fix
        ephs.append(ap.estimate.eph_m)
    assert np.all(np.diff(ephs) > 0) and ephs[-1] > 2.0 and eph_before < 0.35
    assert _estimate_error_m(ap) < 1.5
    assert ap.estimator.no_fix_reports >= 45
    ap.run_for(1.0)
    assert ap.estimate.eph_m < 0.35 and _estimate_error_m(ap) < 0.3


def test_vehicle_position_invalid_after_5s_without_gps() -> None:
    ap = _hovering([f"gps_loss@{FAULT_AT_S}s"])
    ap.run_for(FAULT_AT_S + 4.9 - ap.time_s)
    assert ap.estimator.position_valid
    ap.run_for(0.3)
    assert not ap.estimator.position_valid


def test_imu_bias_step_keeps_the_gps_aided_estimate_bounded() -> None:
    ap = _hovering([f"imu_bias@{FAULT_AT_S}s:{BIAS_MPS2}mps2:x"])
    ap.run_for(FAULT_AT_S - 0.01 - ap.time_s)
    before = ap.sensors.accel_bias[0]
    ap.run_for(0.02)
    assert ap.sensors.accel_bias[0] - before == pytest.approx(BIAS_MPS2, abs=1e-3)
    worst = 0.0
    while ap.time_s < FAULT_AT_S + 10.0:
        ap.run_for(0.1)
        worst = max(worst, _estimate_error_m(ap))
    assert worst < 0.5, worst
    assert sum(ap.estimator.rejected.values()) == 0


# ---------------------------------------------------------------------------------------------------
# 3. The bridge's EKF on the vehicle's telemetry
# ---------------------------------------------------------------------------------------------------

M = mavlink2
IMU_EVERY_STEPS = 5        # 50 Hz at the 250 Hz physics step, as the bridge asks for
LOCAL_EVERY_STEPS = 8      # 31 Hz (the bridge asks for 30)


def _telemetry(ap: Autopilot, until_s: float) -> Iterator[mavlink2.MAVLink_message]:
    """The messages the SITL would send while `ap` flies to `until_s`, in MAVLink units (sim/mavlink/telemetry.py)."""
    step = 0
    while ap.time_s < until_s:
        ap.step()
        step += 1
        t_ms = round(ap.time_s * 1000.0)
        t_us = round(ap.time_s * 1e6)
        est = ap.estimate
        if step % IMU_EVERY_STEPS == 0:
            q = est.quaternion_wxyz.tolist()
            yield M.MAVLink_attitude_quaternion_message(t_ms, *q, 0.0, 0.0, 0.0, [0.0] * 4)
            a = ap.imu.accel_frd_mps2.tolist()
            yield M.MAVLink_highres_imu_message(t_us, *a, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0x1FF, 0)
        if step % LOCAL_EVERY_STEPS == 0 and est.position_valid:
            p, v = est.position_ned_m.tolist(), est.velocity_ned_mps.tolist()
            yield M.MAVLink_local_position_ned_message(t_ms, *p, *v)
        if ap.sensors.gps_updated:
            g = ap.gps
            speed = math.hypot(g.velocity_ned_mps[0], g.velocity_ned_mps[1])
            cog = round(math.degrees(math.atan2(g.velocity_ned_mps[1], g.velocity_ned_mps[0])) % 360.0 * 100.0)
            yield M.MAVLink_gps_raw_int_message(
                round(g.time_s * 1e6), g.fix_type, round(g.lat_deg * 1e7), round(g.lon_deg * 1e7),
                round(g.alt_m * 1000.0), min(round(g.eph_m * 100.0), 0xFFFE), min(round(g.epv_m * 100.0), 0xFFFE),
                round(speed * 100.0), cog if speed > 0.05 else 0xFFFF, g.satellites_visible,
                round(g.alt_m * 1000.0), round(g.eph_m * 1000.0), round(g.epv_m * 1000.0), 0, 0, 0)


@dataclass
class BridgeRun:
    """What the bridge's EKF and watchdog made of one telemetry stream."""

    fusion: TelemetryFusion
    gps_gates: list[tuple[float, float, bool]]      # (time, test ratio, accepted) of every gps.pos_h decision
    local_gates: list[tuple[float, float, bool]]    # the same for local_position.pos_h
    sigma_m: list[tuple[float, float]]              # (time, largest position sigma of the EKF)
    first_trip: tuple[float, StateTrip | None, str] | None
    max_error_m: float


def _run_bridge_ekf(ap: Autopilot, until_s: float, *, from_s: float = 0.0) -> BridgeRun:
    fusion = TelemetryFusion(PositionVelocityEkf(EkfConfig()), home=ap.home)
    watchdog = Watchdog(DEFAULT_SAFETY_CONFIG)
    gps, local, sigma = [], [], []
    trip = None
    worst = 0.0
    for msg in _telemetry(ap, until_s):
        fusion.handle(msg)
        ekf = fusion.ekf
        for r in ekf.pop_innovations():
            if r.group == "pos_h":
                (gps if r.sensor == "gps" else local).append((r.time_s, r.test_ratio, r.accepted))
        if not ekf.initialized or msg.get_msgId() != M.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            continue
        t = ekf.time_s
        health = ekf.health(t)
        sigma.append((t, math.sqrt(health.max_position_variance_m2)))
        watchdog.note_fused(t)  # the stream has no gaps: the state is never stale
        reason = watchdog.check_state(t, health)
        if t >= from_s:
            worst = max(worst, float(np.linalg.norm(ekf.state.position_ned_m - ap.truth.position_ned_m)))
            if reason is not None and trip is None:
                trip = (t, watchdog.last_state_trip, reason)
    return BridgeRun(fusion, gps, local, sigma, trip, worst)


def test_bridge_ekf_gates_a_50m_jump_and_shows_it_in_its_test_ratios() -> None:
    ap = _hovering([f"gps_jump@{FAULT_AT_S}s+2s:{JUMP_M}m"])
    run = _run_bridge_ekf(ap, FAULT_AT_S + 4.0, from_s=2.0)
    during = [g for g in run.gps_gates if FAULT_AT_S + 0.05 <= g[0] < FAULT_AT_S + 2.0]
    assert len(during) >= 19 and not any(ok for _, _, ok in during)
    assert min(ratio for _, ratio, _ in during) > 100.0  # (50 m / (5 * ~0.5 m))^2 ~ 400
    before = [g for g in run.gps_gates if 2.0 <= g[0] < FAULT_AT_S]
    after = [g for g in run.gps_gates if g[0] >= FAULT_AT_S + 2.1]
    assert before and all(ok and ratio < 0.2 for _, ratio, ok in before)
    assert after and all(ok for _, _, ok in after)
    # The vehicle's own estimate gated the jump as well: its local position stays fused and right.
    assert all(ok for t, _, ok in run.local_gates if t >= 2.0)
    assert run.max_error_m < 0.5
    assert run.first_trip is None  # 2 s is too short to worry the watchdog (it needs 3.2 s)
    assert max(s for t, s in run.sigma_m if t >= 2.0) < DEFAULT_SAFETY_CONFIG.max_position_sigma_m


def test_bridge_holds_when_a_lasting_jump_leaves_the_vehicle_dead_reckoning() -> None:
    """GPS 50 m off and staying: rejected by both filters; the bridge's sigma passes 1 m and it holds."""
    ap = _hovering([f"gps_jump@{FAULT_AT_S}s:{JUMP_M}m"])
    run = _run_bridge_ekf(ap, FAULT_AT_S + 5.0)
    assert run.first_trip is not None
    t, kind, reason = run.first_trip
    assert kind is StateTrip.POSITION_UNCERTAIN and "position uncertain" in reason
    assert 2.8 <= t - FAULT_AT_S <= 3.6, t - FAULT_AT_S
    assert run.max_error_m < 1.0


def test_bridge_holds_within_a_5s_gps_loss_and_recovers_after_it() -> None:
    ap = _hovering([f"gps_loss@{FAULT_AT_S}s+{GPS_LOSS_S}s"])
    run = _run_bridge_ekf(ap, FAULT_AT_S + GPS_LOSS_S + 1.5, from_s=2.0)
    assert run.fusion.skipped["gps_no_3d_fix"] >= 45  # NO_FIX reports are not fused
    assert run.first_trip is not None
    t, kind, _ = run.first_trip
    # sigma = sqrt(0.1^2 + (0.2 t^2 / 2)^2) = 1 m at t = 3.15 s after the last accepted fix.
    assert kind is StateTrip.POSITION_UNCERTAIN and 2.9 <= t - FAULT_AT_S <= 3.4, (kind, t - FAULT_AT_S)
    sigmas = [s for tt, s in run.sigma_m if FAULT_AT_S + 0.6 <= tt < FAULT_AT_S + GPS_LOSS_S]
    assert np.all(np.diff(sigmas) >= -1e-9) and sigmas[-1] > 2.0  # grows all through the outage
    assert max(s for tt, s in run.sigma_m if tt >= FAULT_AT_S + GPS_LOSS_S + 1.0) < 0.3  # and recovers
    assert run.max_error_m < 1.5


def test_bridge_ekf_learns_an_imu_bias_step() -> None:
    """The bias state follows the step (slowly: the vehicle's own estimate, which it fuses, absorbs part of
    the bias as a velocity offset): more than half of it 12 s after the step, in the right axis only."""
    ap = _hovering([f"imu_bias@{FAULT_AT_S}s:{BIAS_MPS2}mps2:x"])
    fusion_run = _run_bridge_ekf(ap, FAULT_AT_S + 12.0, from_s=2.0)
    bias = fusion_run.fusion.ekf.state.accel_bias_frd_mps2
    assert ap.sensors.accel_bias[0] > BIAS_MPS2 - 0.05
    assert bias[0] > 0.5 * BIAS_MPS2, bias
    assert abs(bias[1]) < 0.05 and abs(bias[2]) < 0.05, bias
    ratios = [r for t, r, _ in fusion_run.local_gates if t > FAULT_AT_S]
    assert max(ratios) > 10 * float(np.median([r for t, r, _ in fusion_run.local_gates if 2.0 < t < FAULT_AT_S]))
    assert all(ok for t, _, ok in fusion_run.local_gates if t > 2.0)  # seen in the ratios, never rejected
    assert fusion_run.first_trip is None and fusion_run.max_error_m < 0.5


# ---------------------------------------------------------------------------------------------------
# 4. Whole flights with a fault injected in the SITL
# ---------------------------------------------------------------------------------------------------

OPEN_MISSION_YAML = """\
name: estimator_fault_open
description: Obstacle-free container for the estimator-fault flights.
container: {length_m: 30.0, width_m: 12.0, height_m: 10.0}
route: {start: [2.0, 0.0, 3.0], goal: [13.0, 0.0, 3.0], goal_radius_m: 1.0}
obstacles: []
trials: {count: 1, time_limit_s: 40.0}
"""


FLIGHT_FAULT_AT_S = 13.0
"""Simulated time of the flights' faults: the actor takes over at about 11.4 s (after PX4's take-off, with its
spool-up and ramp, and the way to the start) and arrives at about 18.5 s."""


@pytest.fixture(scope="module")
def open_mission(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("missions") / "estimator_fault_open.yaml"
    path.write_text(OPEN_MISSION_YAML, encoding="utf-8")
    return path


@pytest.fixture(scope="module")
def forward_bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_constant_bundle(tmp_path_factory.mktemp("bundles") / "forward.snakefly", (0.75, 0.0))


def _fly_with_fault(tmp_path: Path, mission: Path, bundle: Path, fault: str) -> tuple[dict, Path]:
    """Lockstep SITL with `--fault`, the bridge as a process; (JSON summary, bridge log dir)."""
    port = free_udp_port()
    log_dir = tmp_path / "bridge"
    proc = bridge_process(f"udpin:127.0.0.1:{port}", mission, bundle, log_dir)  # bound before the SITL starts
    sitl = start_sitl(mission, tmp_path / "sitl", remote_port=port, speed="max", lockstep=True, faults=(fault,))
    try:
        summary = finish_bridge(proc)
    finally:
        sitl.stop()
    return summary, log_dir


def test_flight_through_a_gps_glitch_gates_it_in_the_policy_log(tmp_path: Path, open_mission: Path,
                                                                  forward_bundle: Path) -> None:
    t0 = FLIGHT_FAULT_AT_S
    summary, log_dir = _fly_with_fault(tmp_path, open_mission, forward_bundle, f"gps_jump@{t0}s+2s:{JUMP_M}m:e")
    b = summary["bridge"]
    assert b["outcome"] == "arrived", b
    assert b["route_start_vehicle_s"] < t0 and t0 + 2.0 < b["route_end_vehicle_s"], b  # in the actor phase
    gates = [g for s in read_policy_log(log_dir).steps for g in s["ekf"]["gates"]]
    gps_h = [(t, ratio, ok) for sensor, group, t, ratio, ok in gates if sensor == "gps" and group == "pos_h"]
    during = [g for g in gps_h if t0 + 0.05 <= g[0] < t0 + 2.0]
    assert len(during) >= 15 and not any(ok for *_, ok in during) and min(r for _, r, _ in during) > 100.0
    assert all(ok for t, _, ok in gps_h if t < t0 or t >= t0 + 2.1)
    local_h = [ok for sensor, group, t, _, ok in gates if sensor == "local_position" and group == "pos_h"]
    assert all(local_h)
    truth = truth_log_of(tmp_path / "sitl")
    assert reached_goal(truth, open_mission) and truth.collision_time_s is None


def test_flight_with_a_5s_gps_loss_holds_on_position_uncertainty_and_lands(tmp_path: Path, open_mission: Path,
                                                                         forward_bundle: Path) -> None:
    t0 = FLIGHT_FAULT_AT_S
    summary, log_dir = _fly_with_fault(tmp_path, open_mission, forward_bundle, f"gps_loss@{t0}s+{GPS_LOSS_S}s")
    b = summary["bridge"]
    assert b["outcome"] == "stopped" and "position uncertain" in b["reason"], b
    assert b["route_start_vehicle_s"] < t0, b
    plog = read_policy_log(log_dir)
    # The trip comes from the watchdog's check between actor steps or in one; either way HOLD follows at once.
    end = next(e for e in plog.events if e["event"] == "route_end")
    hold = next(e for e in plog.events if e["event"] == "hold_commanded")
    assert "position uncertain" in end["reason"]
    time_to_hold_s = hold["t_vehicle_s"] - t0
    assert 2.9 <= time_to_hold_s <= 3.5, time_to_hold_s
    steps = plog.steps
    assert not [s for s in steps if s["t_vehicle_s"] > hold["t_vehicle_s"] and s["setpoint"]["kind"] == "actor"]
    sigma = [max(s["ekf"]["covariance_diagonal"][k] for k in ("north_m", "east_m", "down_m")) ** 0.5
             for s in steps if t0 + 0.6 <= s["t_vehicle_s"] <= hold["t_vehicle_s"]]
    assert len(sigma) > 20 and np.all(np.diff(sigma) >= -1e-9) and sigma[-1] > 0.8, sigma[-5:]
    print(f"GPS loss at {t0} s: HOLD {time_to_hold_s:.2f} s later; EKF position sigma {sigma[0]:.2f} -> "
          f"{sigma[-1]:.2f} m over the last actor steps")
    assert b["landed"] and b["disarmed"]
    assert truth_log_of(tmp_path / "sitl").collision_time_s is None
