"""The simulated PX4 commander on the real JSBSim vehicle: arming, modes, offboard rules, failsafes, crash."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from sim.autopilot.params import ParameterStore
from sim.autopilot.setpoints import AttitudeSetpoint, TrajectorySetpoint
from sim.autopilot.stack import Autopilot, CommandResult, LandedState, NavState, Severity
from sim.autopilot.takeoff import TakeoffState
from sim.mavlink.setpoints import receive_attitude_target, receive_position_target
from sim.vehicle.sensors import SensorNoise
from sim.world.frames import ned_to_mission
from sim.world.mission import parse_mission
from sim.world.truth_log import TruthLogWriter, read_truth_log

VELOCITY_ONLY = 3527          # ignore position, acceleration, yaw, yaw rate
MAVSDK_VELOCITY_NED = 2503    # ignore position, acceleration, yaw rate (MAVSDK's set_velocity_ned)
POSITION_ONLY = 3576          # ignore velocity, acceleration, yaw, yaw rate

OPEN = parse_mission("""
name: open_test
container: {length_m: 60.0, width_m: 30.0, height_m: 15.0}
route: {start: [5.0, 0.0, 2.0], goal: [55.0, 0.0, 2.0]}
obstacles: []
""")

PILLAR = parse_mission("""
name: pillar_test
container: {length_m: 30.0, width_m: 20.0, height_m: 10.0}
route: {start: [2.0, 0.0, 2.0], goal: [28.0, 0.0, 2.0]}
obstacles:
  - {shape: cylinder, center: [8.0, 0.0], radius_m: 1.0, height_m: 10.0}
""")

SHORT = parse_mission("""
name: short_test
container: {length_m: 10.0, width_m: 10.0, height_m: 10.0}
route: {start: [2.0, 0.0, 2.0], goal: [8.0, 0.0, 2.0]}
obstacles: []
""")


def _send_velocity(ap: Autopilot, v_ned, duration_s: float, mask: int = VELOCITY_ONLY, every: int = 5) -> None:
    for k in range(round(duration_s / ap.dt_s)):
        if k % every == 0:
            assert receive_position_target(ap, mask, (0, 0, 0), v_ned, (0, 0, 0), 0.0, 0.0)
        ap.step()


TAKEOFF_S = 8.0
"""Arm, take-off command, and complete (Hold) at MIS_TAKEOFF_ALT - NAV_MC_ALT_RAD: about 6.5 s, as PX4's."""


def _airborne(mission=OPEN, seed: int = 0, noise: SensorNoise | None = None, **kw) -> Autopilot:
    ap = Autopilot(mission, seed=seed, noise=noise, **kw)
    ap.run_for(1.2)
    assert ap.arm() == CommandResult.ACCEPTED
    assert ap.takeoff() == CommandResult.ACCEPTED
    ap.run_for(TAKEOFF_S)
    assert ap.nav_state == NavState.AUTO_LOITER and ap.landed_state == LandedState.IN_AIR
    return ap


def _start_offboard(ap: Autopilot, v_ned=(0.0, 0.0, 0.0)) -> None:
    assert receive_position_target(ap, VELOCITY_ONLY, (0, 0, 0), v_ned, (0, 0, 0), 0.0, 0.0)
    assert ap.set_px4_mode(6) == CommandResult.ACCEPTED
    assert ap.nav_state == NavState.OFFBOARD


def test_sits_still_disarmed_and_refuses_to_arm_without_position():
    ap = Autopilot(OPEN, seed=0)
    assert ap.arm() == CommandResult.DENIED  # no GPS fix yet
    start = ap.truth.position_ned_m.copy()
    ap.run_for(5.0)
    assert not ap.armed and ap.landed_state == LandedState.ON_GROUND
    assert np.linalg.norm(ap.truth.position_ned_m - start) < 1e-5
    assert ap.truth.rotor_commands.tolist() == [0.0, 0.0, 0.0, 0.0]
    assert ap.estimate.position_valid
    # Start below the route start, on the floor; the estimate is near it but is not the truth.
    assert ned_to_mission(start)[:2] == pytest.approx(OPEN.route.start[:2])
    assert not np.array_equal(ap.estimate.position_ned_m, ap.truth.position_ned_m)


def test_takeoff_reaches_mis_takeoff_alt_then_loiters():
    ap = Autopilot(OPEN, seed=1, params={"MIS_TAKEOFF_ALT": 3.0})
    ap.run_for(1.2)
    assert ap.arm() == CommandResult.ACCEPTED
    assert ap.takeoff() == CommandResult.ACCEPTED
    assert ap.nav_state == NavState.AUTO_TAKEOFF
    assert (ap.nav_state.px4_main_mode, ap.nav_state.px4_sub_mode) == (4, 2)
    for _ in range(round(TAKEOFF_S / ap.dt_s)):
        ap.step()
        if ap.nav_state == NavState.AUTO_LOITER:
            break
    assert ap.nav_state == NavState.AUTO_LOITER
    assert -ap.estimator.pos[2] == pytest.approx(3.0 - ap.params.get("NAV_MC_ALT_RAD"), abs=0.05)
    ap.run_for(4.0)
    assert -ap.truth.position_ned_m[2] == pytest.approx(3.0, abs=0.25)
    assert (ap.nav_state.px4_main_mode, ap.nav_state.px4_sub_mode) == (4, 3)
    texts = [t for _, t in ap.pop_status_texts()]
    assert "Takeoff complete" in texts


def _takeoff_times(params: dict[str, float] | None = None, seed: int = 5) -> tuple[Autopilot, dict[str, float]]:
    """Arm and take off at once (MIS_TAKEOFF_ALT 2.5 m); seconds from the command to each stage."""
    ap = Autopilot(OPEN, seed=seed, params=params)
    ap.run_for(1.2)
    assert ap.arm() == CommandResult.ACCEPTED and ap.takeoff() == CommandResult.ACCEPTED
    t0, z0 = ap.time_s, ap.estimator.pos[2]
    idle = ap.config.idle_thrust
    times: dict[str, float] = {}
    while ap.time_s < t0 + 12.0 and "rise_s" not in times:
        ap.step()
        t, alt = ap.time_s - t0, z0 - ap.estimator.pos[2]
        if "ramp_s" not in times:
            if ap.takeoff_handling.state == TakeoffState.RAMPUP:
                times["ramp_s"] = t
            else:  # spool-up: the motors at idle, the vehicle on the floor
                assert ap.truth.rotor_commands.tolist() == [idle] * 4, t
                assert ap.landed_state == LandedState.ON_GROUND, t
        if "liftoff_s" not in times and alt >= 0.2:
            times["liftoff_s"] = t
        if "complete_s" not in times and ap.nav_state == NavState.AUTO_LOITER:
            times["complete_s"] = t
        if alt >= 0.9 * ap.params.get("MIS_TAKEOFF_ALT"):
            times["rise_s"] = t
    return ap, times


def test_takeoff_spools_up_and_ramps_as_px4():
    """COM_SPOOLUP_TIME of idle motors after arming, then MPC_TKO_RAMP_T's ramp and the gentle climb of PX4's
    take-off: PX4 v1.16.1 leaves 0.2 m 4.5-4.6 s after the command and reaches 90 % of 2.5 m after 8.3-9.0 s
    (docs/px4.md); without spool-up and ramp the vehicle is off the floor within a second."""
    ap, px4_like = _takeoff_times()
    assert px4_like["ramp_s"] == pytest.approx(ap.params.get("COM_SPOOLUP_TIME"), abs=0.03)
    assert 4.0 <= px4_like["liftoff_s"] <= 5.2, px4_like
    assert 5.5 <= px4_like["complete_s"] <= 7.5, px4_like
    assert 7.3 <= px4_like["rise_s"] <= 9.5, px4_like
    assert ap.takeoff_handling.state == TakeoffState.FLIGHT
    _, quick = _takeoff_times({"COM_SPOOLUP_TIME": 0.0, "MPC_TKO_RAMP_T": 0.0})
    assert quick["ramp_s"] <= 0.03 and quick["liftoff_s"] < 1.5, quick
    assert quick["rise_s"] < px4_like["rise_s"] - 2.0, (quick, px4_like)


def test_hold_after_takeoff_climbs_the_rest_on_px4s_jerk_limited_trajectory():
    """Take-off complete NAV_MC_ALT_RAD below its height: Hold flies the rest as PX4's FlightTaskAuto does, on a
    jerk-limited trajectory from the take-off's state (velocity and acceleration feed-forward, MPC_JERK_AUTO,
    ACC_UP_MAX_MPS2), slowing to the target without overshooting it; then an ordinary hold."""
    from sim.autopilot.takeoff import ACC_UP_MAX_MPS2, HoldApproach

    params = ParameterStore()
    jerk, dt = params.get("MPC_JERK_AUTO"), 0.02
    approach = HoldApproach(params, -1.7, -0.78, 0.1, -2.5)
    z_prev, a_prev, steps = -1.7, 0.1, 0
    while not approach.arrived and steps < 2000:
        z, v, a = approach.step(dt)
        assert z <= z_prev + 1e-12 and z >= -2.5 - 1e-9, (steps, z)  # climbs, never past the target
        assert abs(a - a_prev) <= jerk * dt + 1e-9 and abs(a) <= ACC_UP_MAX_MPS2 + 1e-9
        assert -params.get("MPC_Z_VEL_MAX_UP") <= v <= 1e-9
        z_prev, a_prev, steps = z, a, steps + 1
    assert approach.arrived and 3.0 < steps * dt < 15.0, steps * dt

    ap = Autopilot(OPEN, seed=6)
    ap.run_for(1.2)
    assert ap.arm() == CommandResult.ACCEPTED and ap.takeoff() == CommandResult.ACCEPTED
    while ap.nav_state == NavState.AUTO_TAKEOFF and ap.time_s < 12.0:
        ap.step()
    assert ap.nav_state == NavState.AUTO_LOITER and ap.navigator.approach is not None
    target_z = ap.navigator.takeoff_target_z_m
    peak, traj = 0.0, []
    for _ in range(round(12.0 / ap.dt_s)):
        ap.step()
        peak = max(peak, -ap.truth.position_ned_m[2])
        a = ap.navigator.approach
        sp = ap.position_target
        if a is not None and sp is not None:  # the setpoint flies the trajectory's height
            traj.append((a.z_m, a.velocity_mps))
            assert sp.position_ned_m[2] == a.z_m
    assert ap.navigator.approach is None and ap.nav_state == NavState.AUTO_LOITER  # arrived: an ordinary hold
    assert ap.position_target.position_ned_m[2] == target_z
    assert traj[0][1] < -0.2 and all(-1.5 < v <= 0.0 for _, v in traj), traj[:5]  # climbs on, slowing
    assert all(b[0] <= a[0] for a, b in itertools.pairwise(traj)) and traj[-1][0] >= target_z
    assert peak < -target_z + 0.1 and -ap.truth.position_ned_m[2] == pytest.approx(-target_z, abs=0.1)


def test_offboard_velocity_and_mavsdk_mask_track():
    ap = _airborne(seed=2)
    _start_offboard(ap)
    _send_velocity(ap, (0.0, 1.5, 0.0), 5.0, mask=MAVSDK_VELOCITY_NED)
    assert ap.truth.velocity_ned_mps == pytest.approx([0.0, 1.5, 0.0], abs=0.15)
    _send_velocity(ap, (0.0, 0.0, -0.8), 3.0)
    assert ap.truth.velocity_ned_mps[2] == pytest.approx(-0.8, abs=0.15)


def test_offboard_position_setpoint_flies_there():
    ap = _airborne(seed=3)
    target = ap.estimate.position_ned_m + np.array([3.0, -2.0, -1.0])
    for k in range(round(10.0 / ap.dt_s)):
        if k % 5 == 0:
            assert receive_position_target(ap, POSITION_ONLY, target, (0, 0, 0), (0, 0, 0), 0.0, 0.0)
        if k == 0:
            assert ap.set_px4_mode(6) == CommandResult.ACCEPTED
        ap.step()
    assert np.linalg.norm(ap.truth.position_ned_m - target) < 0.3


def test_offboard_entry_needs_a_fresh_setpoint():
    ap = _airborne(seed=4)
    assert ap.set_px4_mode(6) == CommandResult.TEMPORARILY_REJECTED  # never sent one
    assert receive_position_target(ap, VELOCITY_ONLY, (0, 0, 0), (0, 0, 0), (0, 0, 0), 0.0, 0.0)
    ap.run_for(ap.params.get("COM_OF_LOSS_T") + 0.1)
    assert ap.set_px4_mode(6) == CommandResult.TEMPORARILY_REJECTED  # too old
    assert ap.nav_state == NavState.AUTO_LOITER
    # A single fresh setpoint is enough (MAVSDK sends one before start()).
    assert receive_position_target(ap, VELOCITY_ONLY, (0, 0, 0), (0, 0, 0), (0, 0, 0), 0.0, 0.0)
    assert ap.set_px4_mode(6) == CommandResult.ACCEPTED


@pytest.mark.parametrize(("action", "mode"), [(None, NavState.POSCTL), (5, NavState.AUTO_LOITER)])
def test_setpoint_loss_triggers_its_mode_in_time_and_holds(action, mode):
    """COM_OBL_RC_ACT: PX4's default 0 is Position mode, which without stick input holds the vehicle where it
    stops, as Hold (5) does."""
    ap = _airborne(seed=5, params=None if action is None else {"COM_OBL_RC_ACT": action})
    _start_offboard(ap)
    _send_velocity(ap, (1.0, 0.0, 0.0), 3.0)
    t_last = ap.time_s
    loss_t = ap.params.get("COM_OF_LOSS_T")
    while ap.nav_state == NavState.OFFBOARD and ap.time_s < t_last + 3.0:
        ap.step()
    assert ap.nav_state == mode and ap.failsafe
    assert ap.time_s - t_last <= loss_t + 0.2
    assert any(s == Severity.CRITICAL and "offboard" in t for s, t in ap.pop_status_texts())
    p0 = ap.truth.position_ned_m.copy()
    drift = 0.0
    for _ in range(round(5.0 / ap.dt_s)):
        ap.step()
        drift = max(drift, float(np.linalg.norm(ap.truth.position_ned_m - p0)))
    assert drift < 0.5


def test_setpoint_loss_with_land_action_lands():
    ap = _airborne(seed=6, params={"COM_OBL_RC_ACT": 4})
    _start_offboard(ap)
    _send_velocity(ap, (0.0, 0.0, 0.0), 1.0)
    ap.run_for(1.5)
    assert ap.nav_state == NavState.AUTO_LAND


def test_land_detects_touchdown_and_disarms():
    ap = _airborne(seed=7)
    assert ap.land() == CommandResult.ACCEPTED
    assert (ap.nav_state.px4_main_mode, ap.nav_state.px4_sub_mode) == (4, 6)
    t_land = None
    for _ in range(round(15.0 / ap.dt_s)):
        ap.step()
        if t_land is None and ap.landed_state == LandedState.ON_GROUND:
            t_land = ap.time_s
        if not ap.armed:
            break
    assert t_land is not None and not ap.armed and not ap.crashed
    assert ap.time_s - t_land == pytest.approx(ap.params.get("COM_DISARM_LAND"), abs=0.1)
    assert ap.truth.on_ground
    assert "Disarmed by landing" in [t for _, t in ap.pop_status_texts()]


def test_takeoff_below_the_minimum_altitude_climbs_to_it_as_px4_does():
    """PX4's navigator raises a take-off altitude below MIS_TAKEOFF_ALT to it and says so (MAVProxy's `takeoff 3`
    asks for 3 m AMSL, hundreds of metres below home); an infinite one takes MIS_TAKEOFF_ALT too."""
    for asked_m in (-485.0, math.inf):
        ap = Autopilot(OPEN, seed=2)
        ap.run_for(1.2)
        assert ap.arm() == CommandResult.ACCEPTED
        assert ap.takeoff(asked_m) == CommandResult.ACCEPTED
        ap.run_for(TAKEOFF_S + 2.0)
        assert ap.nav_state == NavState.AUTO_LOITER
        assert -ap.estimator.pos[2] == pytest.approx(ap.params.get("MIS_TAKEOFF_ALT"), abs=0.3)
        texts = [t for _, t in ap.pop_status_texts()]
        assert ("Using minimum takeoff altitude: 2.50 m" in texts) == math.isfinite(asked_m), texts


def test_land_before_lift_off_disarms_as_after_a_landing():
    """A take-off stopped on the floor (hold, then land, before the vehicle left it) still ends disarmed."""
    ap = Autopilot(OPEN, seed=3)
    ap.run_for(1.2)
    assert ap.arm() == CommandResult.ACCEPTED and ap.takeoff() == CommandResult.ACCEPTED
    ap.run_for(ap.params.get("COM_SPOOLUP_TIME") + 0.05)
    assert ap.landed_state == LandedState.TAKEOFF
    assert ap.hold() == CommandResult.ACCEPTED
    ap.run_for(1.0)
    assert ap.land() == CommandResult.ACCEPTED
    for _ in range(round(10.0 / ap.dt_s)):
        ap.step()
        if not ap.armed:
            break
    assert not ap.armed and not ap.crashed and ap.landed_state == LandedState.ON_GROUND
    assert "Disarmed by landing" in [t for _, t in ap.pop_status_texts()]


def test_arming_outside_the_geofence_is_denied_with_the_reason():
    """PX4's pre-arm geofence check: a vehicle placed outside the fence may not arm, and says why."""
    ap = Autopilot(OPEN, seed=4, start_ned_m=(0.5, 0.0, -0.055))  # 0.5 m from the start wall: fence at 1 m
    ap.run_for(1.2)
    assert ap.arm() == CommandResult.DENIED and not ap.armed
    assert "Arming denied: vehicle outside geofence" in [t for _, t in ap.pop_status_texts()]


def test_geofence_exit_triggers_hold():
    ap = _airborne(SHORT, seed=8)
    _start_offboard(ap)
    for k in range(round(8.0 / ap.dt_s)):
        if ap.nav_state != NavState.OFFBOARD:
            break
        if k % 5 == 0:
            receive_position_target(ap, VELOCITY_ONLY, (0, 0, 0), (2.0, 0, 0), (0, 0, 0), 0.0, 0.0)
        ap.step()
    assert ap.nav_state == NavState.AUTO_LOITER
    assert "Geofence violated" in [t for _, t in ap.pop_status_texts()]
    ap.run_for(3.0)
    x_mission = ned_to_mission(ap.truth.position_ned_m)[0]
    assert x_mission < SHORT.container.length_m - ap.vehicle.config.collision_radius_m
    assert not ap.crashed


def test_flying_into_an_obstacle_crashes_disarms_and_logs(tmp_path):
    log_path = tmp_path / "truth.csv"
    with TruthLogWriter(log_path) as log:
        ap = _airborne(PILLAR, seed=9, truth_log=log)
        _start_offboard(ap)
        for k in range(round(8.0 / ap.dt_s)):
            if ap.crashed:
                break
            if k % 5 == 0:
                receive_position_target(ap, VELOCITY_ONLY, (0, 0, 0), (2.0, 0, 0), (0, 0, 0), 0.0, 0.0)
            ap.step()
        assert ap.crashed and not ap.armed
        assert (int(Severity.CRITICAL), "Crash detected") in ap.pop_status_texts()
        assert ap.arm() == CommandResult.DENIED
        x_mission = ned_to_mission(ap.truth.position_ned_m)[0]
        assert x_mission == pytest.approx(8.0 - 1.0 - ap.vehicle.config.collision_radius_m, abs=0.05)
        ap.run_for(1.0)
    trail = read_truth_log(log_path)
    assert trail.collision_time_s is not None
    assert trail.crashed[-1] and not trail.armed[-1]
    assert np.all(np.diff(trail.t_s) >= 0)


def test_nan_and_out_of_range_setpoints_are_rejected_counted_and_not_applied():
    ap = _airborne(seed=10)
    _start_offboard(ap)
    _send_velocity(ap, (0.0, 0.0, 0.0), 1.0)
    before = ap.rejected_setpoints
    nan = math.nan
    assert not receive_position_target(ap, VELOCITY_ONLY, (0, 0, 0), (nan, 0, 0), (0, 0, 0), 0.0, 0.0)
    assert not receive_position_target(ap, VELOCITY_ONLY, (0, 0, 0), (1e6, 0, 0), (0, 0, 0), 0.0, 0.0)
    assert not receive_position_target(ap, POSITION_ONLY, (nan, 0, -3), (0, 0, 0), (0, 0, 0), 0.0, 0.0)
    assert not receive_position_target(ap, 0xFFF, (0, 0, 0), (0, 0, 0), (0, 0, 0), 0.0, 0.0)  # all ignored
    assert not receive_position_target(ap, VELOCITY_ONLY, (0, 0, 0), (1, 0, 0), (0, 0, 0), 0.0, 0.0, frame=3)
    assert not receive_attitude_target(ap, 0, (nan, 0, 0, 0), (0, 0, 0), 0.5)
    assert not receive_attitude_target(ap, 0, (1, 0, 0, 0), (0, 0, 0), 2.0)
    assert ap.rejected_setpoints == before + 7
    # The last good setpoint (hover) stays in force; the stream has not been refreshed by the bad ones.
    p0 = ap.truth.position_ned_m.copy()
    ap.run_for(0.5)
    assert np.linalg.norm(ap.truth.position_ned_m - p0) < 0.1
    ap.run_for(1.0)
    assert ap.nav_state == NavState.POSCTL  # the offboard-loss failsafe: refused setpoints are no stream


def test_typed_setpoints_are_checked_counted_and_flown():
    """The autopilot's own input is typed (NaN = not controlled, as PX4's trajectory_setpoint): an infinite or
    out-of-range component, or a setpoint that controls nothing, is refused and counted like a MAVLink one."""
    ap = _airborne(seed=13)
    ap.pop_status_texts()
    before = ap.rejected_setpoints
    nan, inf = math.nan, math.inf
    assert not ap.set_trajectory_setpoint(TrajectorySetpoint())  # nothing controlled
    assert not ap.set_trajectory_setpoint(TrajectorySetpoint(velocity_ned_mps=(inf, 0.0, 0.0)))
    assert not ap.set_trajectory_setpoint(TrajectorySetpoint(position_ned_m=(1e6, nan, nan)))
    assert not ap.set_trajectory_setpoint(TrajectorySetpoint(velocity_ned_mps=(0.0, 0.0, 0.0), yaw_rad=100.0))
    assert not ap.set_attitude_setpoint(AttitudeSetpoint((1.0, 0.0, 0.0, 0.0), 1.5))
    assert not ap.set_attitude_setpoint(AttitudeSetpoint((2.0, 0.0, 0.0, 0.0), 0.5))
    assert ap.rejected_setpoints == before + 6
    texts = [t for _, t in ap.pop_status_texts()]
    assert texts[1] == "Offboard setpoint rejected (2): velocity component inf is NaN or beyond 50.0", texts
    assert ap.set_px4_mode(6) == CommandResult.TEMPORARILY_REJECTED  # none of them was taken
    # A velocity setpoint with the position free flies as the MAVLink one does.
    for k in range(round(4.0 / ap.dt_s)):
        if k % 5 == 0:
            assert ap.set_trajectory_setpoint(TrajectorySetpoint(velocity_ned_mps=(1.0, 0.0, 0.0), yaw_rad=0.0))
        if k == 0:
            assert ap.set_px4_mode(6) == CommandResult.ACCEPTED
        ap.step()
    assert ap.truth.velocity_ned_mps == pytest.approx([1.0, 0.0, 0.0], abs=0.15)


def test_attitude_target_in_offboard_tilts_the_vehicle():
    ap = _airborne(seed=11)
    roll = 0.15
    q = (math.cos(roll / 2), math.sin(roll / 2), 0.0, 0.0)
    thrust = ap.params.get("MPC_THR_HOVER") / math.cos(roll)
    assert receive_attitude_target(ap, 0b111, q, (0, 0, 0), thrust)
    assert ap.set_px4_mode(6) == CommandResult.ACCEPTED
    for k in range(round(1.0 / ap.dt_s)):
        if k % 5 == 0:
            receive_attitude_target(ap, 0b111, q, (0, 0, 0), thrust)
        ap.step()
    assert ap.truth.euler_rad[0] == pytest.approx(roll, abs=0.03)
    assert ap.truth.velocity_ned_mps[1] > 0.5  # rolled right -> accelerating east


def test_same_seed_is_bit_identical_and_another_seed_differs():
    def flight(seed: int) -> tuple[np.ndarray, np.ndarray]:
        ap = Autopilot(OPEN, seed=seed)
        ap.run_for(1.2)
        ap.arm()
        ap.takeoff(2.0)
        truth, accel = [], []
        for _ in range(round(3.0 / ap.dt_s)):
            ap.step()
            truth.append(ap.truth.position_ned_m)
            accel.append(ap.imu.accel_frd_mps2)
        return np.array(truth), np.array(accel)

    a_truth, a_imu = flight(42)
    b_truth, b_imu = flight(42)
    c_truth, c_imu = flight(43)
    assert np.array_equal(a_truth, b_truth) and np.array_equal(a_imu, b_imu)
    assert not np.array_equal(a_imu, c_imu)
    assert not np.array_equal(a_truth, c_truth)


def test_perfect_sensors_at_rest_show_no_earth_rate():
    ap = Autopilot(OPEN, seed=0, noise=SensorNoise.none())
    ap.run_for(2.0)
    assert np.abs(ap.imu.gyro_frd_radps).max() < 1e-9  # Earth's rate would be 7e-5 rad/s
    assert np.abs(ap.estimate.angular_velocity_frd_radps).max() < 1e-9


def test_disarm_in_air_needs_force_and_parameters_are_checked():
    ap = _airborne(seed=12)
    assert ap.disarm() == CommandResult.DENIED and ap.armed
    assert not ap.params.set("MPC_XY_VEL_MAX", 100.0)
    assert not ap.params.set("COM_OBL_RC_ACT", 3)  # Return is not implemented here
    assert ap.params.set("MPC_XY_VEL_MAX", 5.0) and ap.params.get("MPC_XY_VEL_MAX") == 5.0
    assert ap.set_px4_mode(4, 4) == CommandResult.UNSUPPORTED  # AUTO.MISSION
    assert ap.disarm(force=True) == CommandResult.ACCEPTED and not ap.armed
    with pytest.raises(ValueError, match="MPC_XY_VEL_MAX"):
        Autopilot(OPEN, params={"MPC_XY_VEL_MAX": -1.0})


def test_truth_log_survives_a_cut_short_last_line(tmp_path):
    path = tmp_path / "t.csv"
    with TruthLogWriter(path) as log:
        ap = Autopilot(OPEN, seed=0, truth_log=log)
        ap.run_for(1.0)
    assert log.rows_written == 50
    with path.open("a", encoding="utf-8") as f:
        f.write("1.02,0.0,0.0")  # a row interrupted by a crash of the process
    trail = read_truth_log(path)
    assert len(trail.t_s) == 50
    assert trail.t_s[-1] == pytest.approx(1.0)
    assert trail.position_ned_m.shape == (50, 3)
