"""Metrics against known answers: straight lines, circles, collisions at known progress, polylines."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from sim.world.frames import mission_to_ned
from sim.world.metrics import (
    FlightMetrics,
    MetricsConfig,
    Trajectory,
    arrival_time_s,
    average_acceleration_mps2,
    average_curvature_per_m,
    cac_percent,
    compute_metrics,
    mean_interval,
    min_clearance_m,
    path_length_m,
    route_deviation_m,
    smooth,
    success,
    success_rate,
    summarize,
    wilson_interval,
)
from sim.world.mission import Mission, Route

ROUTE = Route(start=(1.0, 0.0, 5.0), goal=(19.0, 0.0, 5.0), goal_radius_m=1.0)  # L = 18 m


def _mission(time_limit_s: float = 90.0) -> Mission:
    # Built with the model, not the loader: no placement checks (and no geometry) are needed here.
    return Mission.model_validate({
        "name": "metrics_test",
        "container": {"length_m": 20.0, "width_m": 15.0, "height_m": 15.0},
        "route": {"start": list(ROUTE.start), "goal": list(ROUTE.goal), "goal_radius_m": ROUTE.goal_radius_m},
        "trials": {"count": 10, "time_limit_s": time_limit_s},
    })


def _straight(speed_mps: float = 2.0, rate_hz: float = 50.0, start=(1.0, 0.0, 5.0),
              direction=(1.0, 0.0, 0.0), duration_s: float = 8.0, collision_time_s=None) -> Trajectory:
    t = np.arange(0.0, duration_s + 1e-9, 1.0 / rate_hz)
    d = np.asarray(direction) / np.linalg.norm(direction)
    return Trajectory(t, np.asarray(start) + speed_mps * t[:, None] * d, collision_time_s)


def _circle(radius_m: float, speed_mps: float, rate_hz: float, duration_s: float = 12.0) -> Trajectory:
    t = np.arange(0.0, duration_s + 1e-9, 1.0 / rate_hz)
    w = speed_mps / radius_m
    # A tilted circle, so no axis is special.
    u = np.array([1.0, 0.0, 0.0])
    v = np.array([0.0, math.cos(0.4), math.sin(0.4)])
    centre = np.array([10.0, 0.0, 7.0])
    p = centre + radius_m * (np.cos(w * t)[:, None] * u + np.sin(w * t)[:, None] * v)
    return Trajectory(t, p)


# --- smoothness metrics ----------------------------------------------------------------------------


@pytest.mark.parametrize("rate_hz", [30.0, 100.0, 250.0])
def test_straight_constant_speed_has_zero_acceleration_and_curvature(rate_hz):
    traj = _straight(speed_mps=1.7, rate_hz=rate_hz, direction=(1.0, 0.3, -0.2))
    assert average_acceleration_mps2(traj) == pytest.approx(0.0, abs=1e-9)
    assert average_curvature_per_m(traj) == pytest.approx(0.0, abs=1e-9)


def test_straight_line_with_irregular_timestamps_has_zero_acceleration():
    # Logs come with jittered stamps; constant velocity is still constant velocity.
    rng = np.random.default_rng(3)
    t = np.cumsum(rng.uniform(0.004, 0.04, 400))
    p = np.array([1.0, 0.0, 5.0]) + np.outer(t, [1.5, -0.5, 0.1])
    traj = Trajectory(t, p)
    assert average_acceleration_mps2(traj) == pytest.approx(0.0, abs=1e-9)
    assert average_curvature_per_m(traj) == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize(("radius_m", "speed_mps", "rate_hz"),
                         [(1.0, 1.0, 30.0), (2.0, 2.0, 100.0), (5.0, 2.0, 250.0), (12.0, 3.0, 50.0),
                          (1.5, 3.0, 100.0)])
def test_circle_gives_curvature_one_over_r_and_centripetal_acceleration(radius_m, speed_mps, rate_hz):
    traj = _circle(radius_m, speed_mps, rate_hz)
    assert average_curvature_per_m(traj) == pytest.approx(1.0 / radius_m, rel=0.01)
    assert average_acceleration_mps2(traj) == pytest.approx(speed_mps**2 / radius_m, rel=0.01)


def test_acceleration_along_a_line_is_the_applied_one():
    # x = a t^2 / 2 along the route: |a| everywhere, curvature still zero (velocity parallel to it).
    t = np.arange(0.0, 4.0, 1.0 / 100.0)
    p = np.array([1.0, 0.0, 5.0]) + np.outer(0.5 * 0.8 * t**2 + 0.1 * t, [1.0, 0.0, 0.0])
    traj = Trajectory(t, p)
    assert average_acceleration_mps2(traj) == pytest.approx(0.8, rel=1e-6)
    assert average_curvature_per_m(traj) == pytest.approx(0.0, abs=1e-9)


def test_curvature_ignores_hover_below_the_speed_floor():
    # Hover with 5 mm jitter for 3 s at the start of a 4 m radius arc flown at 2 m/s: only the arc counts.
    rng = np.random.default_rng(1)
    rate = 100.0
    arc = _circle(4.0, 2.0, rate, duration_s=10.0)
    t_hover = np.arange(0.0, 3.0, 1.0 / rate)
    hover = arc.position_m[0] + rng.normal(0.0, 0.005, (t_hover.size, 3))
    traj = Trajectory(np.concatenate([t_hover, 3.0 + arc.t_s]), np.concatenate([hover, arc.position_m]))
    # What is left is the arc plus the smoothed start, whose direction is already the arc's.
    assert average_curvature_per_m(traj) == pytest.approx(0.25, rel=0.02)
    # Counted, the jitter would dominate: this is what the floor is for.
    assert average_curvature_per_m(traj, MetricsConfig(min_speed_mps=1e-6)) > 1.0


def test_smoothing_keeps_position_noise_small():
    # 2 mm white noise at 250 Hz on a straight 2 m/s line: the noise floor stays well below the
    # paper's values (0.03 m/s^2, 0.05 1/m); see docs/metrics.md for the floor at other noise levels.
    rng = np.random.default_rng(7)
    clean = _straight(speed_mps=2.0, rate_hz=250.0)
    noisy = Trajectory(clean.t_s, clean.position_m + rng.normal(0.0, 0.002, clean.position_m.shape))
    assert average_acceleration_mps2(noisy) < 0.03
    assert average_curvature_per_m(noisy) < 0.01


def test_too_short_trajectory_gives_nan_not_a_number_made_up():
    traj = Trajectory([0.0, 0.01], [[1.0, 0.0, 5.0], [1.02, 0.0, 5.0]])
    assert math.isnan(average_acceleration_mps2(traj))
    assert math.isnan(average_curvature_per_m(traj))


def test_hover_only_has_no_curvature():
    t = np.arange(0.0, 5.0, 0.01)
    traj = Trajectory(t, np.tile([1.0, 0.0, 5.0], (t.size, 1)))
    assert math.isnan(average_curvature_per_m(traj))
    assert average_acceleration_mps2(traj) == pytest.approx(0.0, abs=1e-12)


# --- success and CAC -------------------------------------------------------------------------------


def test_success_when_arriving_in_time():
    traj = _straight(speed_mps=2.0, duration_s=9.0)  # reaches x = 18 (goal ball) at t = 8.5 s
    assert arrival_time_s(traj, ROUTE) == pytest.approx(8.5, abs=1e-9)
    assert success(traj, ROUTE, time_limit_s=90.0)


def test_arriving_too_late_is_a_failure():
    traj = _straight(speed_mps=2.0, duration_s=9.0)
    assert not success(traj, ROUTE, time_limit_s=8.4)
    assert success(traj, ROUTE, time_limit_s=8.6)


def test_collision_before_arrival_is_a_failure_and_after_it_is_not():
    before = _straight(speed_mps=2.0, duration_s=9.0, collision_time_s=8.0)
    assert not success(before, ROUTE, time_limit_s=90.0)
    after = _straight(speed_mps=2.0, duration_s=9.0, collision_time_s=8.9)
    assert success(after, ROUTE, time_limit_s=90.0)


def test_never_arriving_is_a_failure():
    traj = _straight(speed_mps=2.0, duration_s=9.0, direction=(0.0, 1.0, 0.0))
    assert arrival_time_s(traj, ROUTE) is None
    assert not success(traj, ROUTE, time_limit_s=90.0)


def test_arrival_between_samples_is_detected():
    # Two samples that jump across the goal ball: the segment passes through it.
    traj = Trajectory([0.0, 1.0], [[16.0, 0.0, 5.0], [22.0, 0.0, 5.0]])
    assert arrival_time_s(traj, ROUTE) == pytest.approx(2.0 / 6.0)


def test_collision_at_40_percent_of_the_route_gives_cac_40():
    # 40 % of 18 m is 7.2 m past the start; at 2 m/s that is t = 3.6 s, where the flight ends.
    traj = _straight(speed_mps=2.0, duration_s=3.6, collision_time_s=3.6)
    assert cac_percent(traj, ROUTE) == pytest.approx(40.0, abs=1e-9)


def test_cac_uses_the_furthest_progress_before_the_collision():
    # Out to 50 %, back to 30 %, collision there; the samples after the collision do not count.
    t = np.array([0.0, 1.0, 2.0, 3.0, 4.0])
    x = ROUTE.start[0] + 18.0 * np.array([0.0, 0.5, 0.3, 0.9, 1.0])
    traj = Trajectory(t, np.column_stack([x, np.full(5, 3.0), np.full(5, 5.0)]), collision_time_s=2.0)
    assert cac_percent(traj, ROUTE) == pytest.approx(50.0)
    # Collision half-way between samples: the interpolated point counts too.
    mid = Trajectory(t, traj.position_m, collision_time_s=0.5)
    assert cac_percent(mid, ROUTE) == pytest.approx(25.0)


def test_cac_is_100_without_collision_or_after_arrival():
    assert cac_percent(_straight(duration_s=3.6), ROUTE) == 100.0
    assert cac_percent(_straight(duration_s=9.0, collision_time_s=8.9), ROUTE) == 100.0


def test_progress_behind_the_start_is_clipped_to_zero():
    traj = _straight(speed_mps=1.0, duration_s=1.0, direction=(-1.0, 0.0, 0.0), collision_time_s=1.0)
    assert cac_percent(traj, ROUTE) == 0.0


# --- path length, deviation, clearance -------------------------------------------------------------


def test_path_length_of_a_known_polyline():
    p = np.array([[1.0, 0.0, 5.0], [4.0, 4.0, 5.0], [4.0, 4.0, 17.0], [1.0, 0.0, 5.0]])
    traj = Trajectory([0.0, 1.0, 3.0, 3.5], p)
    assert path_length_m(traj) == pytest.approx(5.0 + 12.0 + 13.0)


def test_smoothed_path_length_resists_noise_that_inflates_the_raw_one():
    rng = np.random.default_rng(7)
    clean = _straight(speed_mps=2.0, rate_hz=250.0, duration_s=20.0)  # 40 m
    noisy = Trajectory(clean.t_s, clean.position_m + rng.normal(0.0, 0.005, clean.position_m.shape))
    assert path_length_m(noisy) > 50.0  # 5 mm of noise at 250 Hz: raw chords add more than 10 m
    assert path_length_m(smooth(noisy).as_trajectory()) == pytest.approx(40.0, rel=1e-3)
    circle = _circle(3.0, 2.0, 100.0)  # 12 s at 2 m/s
    assert path_length_m(smooth(circle).as_trajectory()) == pytest.approx(24.0, rel=1e-5)


def test_deviation_of_a_path_offset_by_half_a_metre():
    # Parallel to the route, 0.5 m off diagonally in y and z, within the route's extent.
    off = np.array([0.0, 0.3, 0.4])
    traj = _straight(speed_mps=2.0, duration_s=8.0, start=np.array(ROUTE.start) + off)
    mean, worst = route_deviation_m(traj, ROUTE)
    assert mean == pytest.approx(0.5, abs=1e-12)
    assert worst == pytest.approx(0.5, abs=1e-12)


def test_deviation_beyond_the_goal_is_to_the_segment_end():
    traj = Trajectory([0.0, 1.0], [[19.0, 0.0, 5.0], [22.0, 0.0, 9.0]])  # ends 5 m from the goal
    mean, worst = route_deviation_m(traj, ROUTE)
    assert worst == pytest.approx(5.0)
    assert mean == pytest.approx(2.5)


def test_min_clearance_from_values_and_from_a_distance_function():
    traj = _straight(speed_mps=2.0, duration_s=8.0)
    # A sphere of radius 1 centred 2 m beside the route at x = 10.33: closest approach 1 m, at a
    # point that lies between samples (which are 4 cm apart) and between clearance_step_m points.
    centre = np.array([10.33, 2.0, 5.0])

    def distance(q: np.ndarray) -> float:
        return float(np.linalg.norm(q - centre)) - 1.0

    cfg = MetricsConfig()
    got = min_clearance_m(traj, distance, cfg)
    assert 1.0 <= got <= 1.0 + cfg.clearance_step_m / 2
    values = np.array([distance(q) for q in traj.position_m])
    assert min_clearance_m(traj, values) == pytest.approx(float(values.min()))
    with pytest.raises(ValueError, match=r"clearance values must have shape"):
        min_clearance_m(traj, values[:-1])


def test_min_clearance_with_the_scene_distance_of_a_bundled_mission():
    # The real exact geometry, imported here so that the rest of this file does not depend on it.
    from sim.world.geometry import Scene
    from sim.world.mission import load_mission

    mission = load_mission("train")
    scene = Scene.from_mission(mission)
    start, goal = np.array(mission.route.start), np.array(mission.route.goal)
    t = np.arange(0.0, 10.0 + 1e-9, 1.0 / 30.0)
    traj = Trajectory(t, start + np.outer(t / 10.0, goal - start) + [0.0, 0.7, 0.0])
    cfg = MetricsConfig()
    got = min_clearance_m(traj, scene.distance, cfg)
    dense = scene.distances(start + np.outer(np.linspace(0.0, 1.0, 20001), goal - start) + [0.0, 0.7, 0.0])
    assert float(dense.min()) - 1e-3 <= got <= float(dense.min()) + cfg.clearance_step_m / 2


# --- the whole set ---------------------------------------------------------------------------------


def test_compute_metrics_collects_everything_with_units_in_keys():
    traj = _straight(speed_mps=2.0, duration_s=9.0)
    m = compute_metrics(traj, _mission(), distance_fn=lambda q: 7.5 - abs(float(q[1])))
    d = m.as_dict()
    assert set(d) == {"success", "collided", "arrival_time_s", "avg_acceleration_mps2", "avg_curvature_per_m",
                      "cac_percent", "path_length_m", "min_clearance_m", "mean_route_deviation_m",
                      "max_route_deviation_m", "duration_s", "mean_setpoint_change_mps", "p95_setpoint_change_mps",
                      "lateral_power_above_1hz"}
    assert d["success"] is True and d["collided"] is False
    assert d["path_length_m"] == pytest.approx(18.0)
    assert d["duration_s"] == pytest.approx(9.0)
    assert d["min_clearance_m"] == pytest.approx(7.5)
    assert d["cac_percent"] == 100.0
    json.dumps(d)  # plain types only


def test_compute_metrics_time_limit_comes_from_the_mission_and_nan_becomes_none():
    m = compute_metrics(_straight(speed_mps=2.0, duration_s=9.0), _mission(time_limit_s=5.0))
    assert m.success is False
    assert m.as_dict()["min_clearance_m"] is None


def test_from_ned_uses_the_frame_conversion():
    traj = _straight(speed_mps=2.0, duration_s=9.0, direction=(1.0, 0.2, 0.1))
    again = Trajectory.from_ned(traj.t_s, mission_to_ned(traj.position_m))
    np.testing.assert_allclose(again.position_m, traj.position_m, atol=0.0)
    assert Trajectory.from_ned([0.0, 1.0], [[1.0, 2.0, -3.0], [1.0, 2.0, -3.0]]).position_m[0].tolist() \
        == [1.0, -2.0, 3.0]


# --- bad input ---------------------------------------------------------------------------------------


@pytest.mark.parametrize(("t", "p", "match"), [
    ([0.0, 1.0, 1.0], np.zeros((3, 3)), r"strictly increasing, but t_s\[1\] = 1.0 and t_s\[2\] = 1.0"),
    ([0.0, 2.0, 1.0], np.zeros((3, 3)), r"strictly increasing"),
    ([0.0, 1.0, 2.0], np.zeros((3, 2)), r"position_m must have shape \(3, 3\).*got \(3, 2\)"),
    ([0.0, 1.0], np.zeros((3, 3)), r"position_m must have shape \(2, 3\)"),
    ([[0.0, 1.0]], np.zeros((2, 3)), r"t_s must be a 1-D array"),
    ([0.0], np.zeros((1, 3)), r"at least 2"),
    ([0.0, math.nan], np.zeros((2, 3)), r"t_s\[1\] = nan is not finite"),
    ([0.0, 1.0], [[0.0, 0.0, 0.0], [0.0, math.inf, 0.0]], r"position_m\[1\] .* is not finite"),
])
def test_bad_trajectories_are_refused_with_the_reason(t, p, match):
    with pytest.raises(ValueError, match=match):
        Trajectory(t, p)


def test_collision_time_outside_the_samples_is_refused():
    with pytest.raises(ValueError, match=r"collision_time_s = 5.0 lies outside the sampled span \[0.0, 1.0\]"):
        Trajectory([0.0, 1.0], np.zeros((2, 3)), collision_time_s=5.0)


def test_trajectory_arrays_are_read_only_copies():
    p = np.zeros((2, 3))
    traj = Trajectory([0.0, 1.0], p)
    p[0, 0] = 9.0
    assert traj.position_m[0, 0] == 0.0
    with pytest.raises(ValueError):
        traj.position_m[0, 0] = 1.0


def test_bad_config_is_refused():
    with pytest.raises(ValueError, match=r"resample_rate_hz = -1"):
        MetricsConfig(resample_rate_hz=-1.0)
    with pytest.raises(ValueError, match=r"smoothing_polyorder = 1"):
        MetricsConfig(smoothing_polyorder=1)
    with pytest.raises(ValueError, match=r"smoothing_window_s = 0.01"):
        MetricsConfig(smoothing_window_s=0.01)


# --- aggregates --------------------------------------------------------------------------------------


@pytest.mark.parametrize(("k", "n", "low", "high"), [
    (9, 10, 0.596, 0.982),
    (0, 10, 0.0, 0.2775),
    (10, 10, 0.7225, 1.0),
    (5, 10, 0.2366, 0.7634),
    (191, 300, 0.5808, 0.6891),  # 63.67 % of 300, the paper's best SR in Table II
])
def test_wilson_interval_matches_known_values(k, n, low, high):
    got_low, got_high = wilson_interval(k, n)
    assert got_low == pytest.approx(low, abs=6e-4)
    assert got_high == pytest.approx(high, abs=6e-4)


def test_wilson_interval_refuses_impossible_counts():
    with pytest.raises(ValueError, match=r"at least one trial"):
        wilson_interval(0, 0)
    with pytest.raises(ValueError, match=r"successes = 11 must lie in 0..n = 10"):
        wilson_interval(11, 10)


def test_mean_interval_is_student_t():
    est = mean_interval([1.0, 2.0, 3.0, 4.0, 5.0, math.nan])
    assert est.n == 5 and est.mean == pytest.approx(3.0)
    half = 2.7764451051977987 * math.sqrt(2.5) / math.sqrt(5)  # t_{0.975, 4} s / sqrt(n)
    assert (est.ci_low, est.ci_high) == pytest.approx((3.0 - half, 3.0 + half))
    assert math.isnan(mean_interval([]).mean)
    one = mean_interval([2.0])
    assert one.mean == 2.0 and math.isnan(one.ci_low)


def _fm(ok: bool, acc: float, cac: float) -> FlightMetrics:
    return FlightMetrics(success=ok, collided=not ok, arrival_time_s=20.0 if ok else math.nan,
                         avg_acceleration_mps2=acc, avg_curvature_per_m=0.05, cac_percent=cac,
                         path_length_m=19.0, min_clearance_m=0.8, mean_route_deviation_m=0.6,
                         max_route_deviation_m=1.9, duration_s=21.0)


def test_summary_uses_successful_trials_for_smoothness_and_all_for_cac():
    trials = [_fm(True, 0.03, 100.0), _fm(True, 0.05, 100.0), _fm(False, 9.0, 40.0), _fm(False, 9.0, 20.0)]
    s = summarize(trials)
    assert s.success.rate == 0.5 and s.success.n == 4
    assert s.means["avg_acceleration_mps2"].mean == pytest.approx(0.04)  # the 9.0s of failures left out
    assert s.means["avg_acceleration_mps2"].n == 2
    assert s.means["cac_percent"].mean == pytest.approx(65.0) and s.means["cac_percent"].n == 4
    json.dumps(s.as_dict())


def test_summary_reports_na_when_nothing_succeeded():
    s = summarize([_fm(False, 1.0, 30.0)] * 3)
    assert s.success.rate == 0.0 and s.success.ci_high == pytest.approx(0.5615, abs=6e-4)
    assert math.isnan(s.means["avg_acceleration_mps2"].mean)
    assert s.as_dict()["avg_acceleration_mps2"] is None  # the paper's "NA"
    with pytest.raises(ValueError, match=r"at least one trial"):
        success_rate([])
