"""The setpoint metrics (snakefly's additions beside the paper's) against known answers."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from sim.world.frames import mission_to_ned
from sim.world.metrics import AGGREGATE_TRIALS, FlightMetrics, Trajectory, compute_metrics, summarize
from sim.world.mission import Mission, Route
from sim.world.setpoint_metrics import (
    SETPOINT_METRICS,
    SetpointSequence,
    lateral_power_above_1hz,
    lateral_setpoint_mps,
    mean_setpoint_change_mps,
    p95_setpoint_change_mps,
    setpoint_changes_mps,
    setpoint_metrics,
)

RATE_HZ = 10.0
ALONG_X = Route(start=(1.0, 0.0, 5.0), goal=(19.0, 0.0, 5.0), goal_radius_m=1.0)
DIAGONAL = Route(start=(1.0, -5.0, 5.0), goal=(13.0, 4.0, 5.0), goal_radius_m=1.0)  # course atan2(9, 12)


def _times(n: int) -> np.ndarray:
    return np.arange(n) / RATE_HZ


def _along_and_lateral(route: Route, along_mps: np.ndarray, lateral_mps: np.ndarray) -> np.ndarray:
    """Mission-frame horizontal setpoints from route-frame components (x along start -> goal, y left)."""
    d = np.asarray(route.goal[:2]) - np.asarray(route.start[:2])
    u = d / np.linalg.norm(d)
    left = np.array([-u[1], u[0]])
    return along_mps[:, None] * u + lateral_mps[:, None] * left


def _sine(route: Route, frequency_hz: float, n: int = 200, amplitude_mps: float = 0.4) -> SetpointSequence:
    t = _times(n)
    lateral = amplitude_mps * np.sin(2.0 * math.pi * frequency_hz * t + 0.3)
    return SetpointSequence(t, _along_and_lateral(route, np.full(n, 1.5), lateral))


def test_a_constant_setpoint_has_no_change_and_no_power_above_1hz():
    sp = SetpointSequence(_times(100), np.tile([1.2, -0.4, 0.3], (100, 1)))
    assert mean_setpoint_change_mps(sp) == 0.0
    assert p95_setpoint_change_mps(sp) == 0.0
    assert lateral_power_above_1hz(sp, ALONG_X) == 0.0
    assert lateral_power_above_1hz(sp, DIAGONAL) == 0.0  # the mean is removed, whatever the lateral part


def test_an_alternating_setpoint_changes_by_the_known_step():
    n = 60
    lateral = np.where(np.arange(n) % 2 == 0, 0.25, -0.25)  # swings 0.5 m/s every step
    sp = SetpointSequence(_times(n), _along_and_lateral(DIAGONAL, np.full(n, 1.5), lateral))
    np.testing.assert_allclose(setpoint_changes_mps(sp), 0.5, atol=1e-12)
    assert mean_setpoint_change_mps(sp) == pytest.approx(0.5, abs=1e-12)
    assert p95_setpoint_change_mps(sp) == pytest.approx(0.5, abs=1e-12)
    assert lateral_power_above_1hz(sp, DIAGONAL) == pytest.approx(1.0, abs=1e-6)  # all of it at 5 Hz


def test_mean_and_p95_of_known_changes():
    # 19 changes of 0.1 m/s and one of 1.0 m/s, along x: mean 0.145; p95 at position 0.95 * 19 = 18.05 of the
    # sorted changes, 0.1 + 0.05 * (1.0 - 0.1) = 0.145 too.
    changes = np.array([0.1] * 10 + [1.0] + [0.1] * 9)
    vx = np.concatenate(([0.0], np.cumsum(changes)))
    sp = SetpointSequence(_times(21), np.column_stack([vx, np.zeros(21)]))
    assert mean_setpoint_change_mps(sp) == pytest.approx(np.mean(changes))
    assert p95_setpoint_change_mps(sp) == pytest.approx(0.1 + 0.05 * 0.9)
    # The change is a vector norm, the same in NED as in the mission frame.
    ned = SetpointSequence.from_ned(sp.t_s, mission_to_ned(np.column_stack([vx, np.zeros(21), np.zeros(21)])))
    assert mean_setpoint_change_mps(ned) == pytest.approx(mean_setpoint_change_mps(sp))


@pytest.mark.parametrize("route", [ALONG_X, DIAGONAL])
def test_a_fast_lateral_sine_is_above_1hz_and_a_slow_one_below(route: Route):
    assert lateral_power_above_1hz(_sine(route, 2.5), route) > 0.99
    assert lateral_power_above_1hz(_sine(route, 0.2), route) < 0.01


def test_only_the_lateral_component_counts():
    n = 200
    t = _times(n)
    along = 1.5 + 0.4 * np.sin(2.0 * math.pi * 2.5 * t)  # chatter along the route: not lateral
    lateral = 0.4 * np.sin(2.0 * math.pi * 0.2 * t)
    sp = SetpointSequence(t, _along_and_lateral(DIAGONAL, along, lateral))
    np.testing.assert_allclose(lateral_setpoint_mps(sp, DIAGONAL), lateral, atol=1e-12)
    assert lateral_power_above_1hz(sp, DIAGONAL) < 0.01
    assert mean_setpoint_change_mps(sp) > 0.3  # but the change sees it


def test_too_few_steps_give_nan():
    for n in (0, 1):
        sp = SetpointSequence(_times(n), np.zeros((n, 2)))
        assert sp.steps == n
        assert all(math.isnan(v) for v in setpoint_metrics(sp, ALONG_X).values())
    short = _sine(ALONG_X, 2.5, n=39)  # 3.9 s: under the spectrum's 4 s
    assert math.isnan(lateral_power_above_1hz(short, ALONG_X))
    assert mean_setpoint_change_mps(short) > 0.0  # the changes need only two setpoints
    assert not math.isnan(lateral_power_above_1hz(_sine(ALONG_X, 2.5, n=40), ALONG_X))
    assert all(math.isnan(v) for v in setpoint_metrics(None, ALONG_X).values())


def test_until_keeps_the_setpoints_of_the_segment():
    sp = _sine(ALONG_X, 0.2, n=50)
    cut = sp.until(2.0)
    assert cut.steps == 21 and cut.t_s[-1] == pytest.approx(2.0)
    np.testing.assert_array_equal(cut.velocity_mps, sp.velocity_mps[:21])


@pytest.mark.parametrize(("t", "v", "match"), [
    ([0.0, 0.1, 0.1], np.zeros((3, 2)), r"strictly increasing, but t_s\[1\] = 0.1 and t_s\[2\] = 0.1"),
    ([0.0, 0.1], np.zeros((3, 2)), r"velocity_mps must have shape \(2, 2\) or \(2, 3\)"),
    ([0.0, 0.1], np.zeros((2, 4)), r"velocity_mps must have shape"),
    ([[0.0, 0.1]], np.zeros((2, 2)), r"t_s must be a 1-D array"),
    ([0.0, 0.1], [[0.0, 0.0], [math.nan, 0.0]], r"step 1 .* is not finite"),
])
def test_bad_setpoints_are_refused_with_the_reason(t, v, match):
    with pytest.raises(ValueError, match=match):
        SetpointSequence(t, v)


def test_compute_metrics_fills_the_setpoint_fields_and_summarize_uses_every_trial():
    mission = Mission.model_validate({
        "name": "setpoint_test", "container": {"length_m": 20.0, "width_m": 15.0, "height_m": 15.0},
        "route": {"start": list(ALONG_X.start), "goal": list(ALONG_X.goal), "goal_radius_m": 1.0},
        "trials": {"count": 2, "time_limit_s": 90.0}})
    t = np.arange(0.0, 9.0 + 1e-9, 0.1)
    traj = Trajectory(t, np.asarray(ALONG_X.start) + 2.0 * t[:, None] * np.array([1.0, 0.0, 0.0]))
    sp = _sine(ALONG_X, 2.5, n=len(t))
    m = compute_metrics(traj, mission, setpoints=sp)
    assert m.mean_setpoint_change_mps == pytest.approx(mean_setpoint_change_mps(sp))
    assert m.lateral_power_above_1hz > 0.99
    without = compute_metrics(traj, mission).as_dict()
    assert all(without[k] is None for k in SETPOINT_METRICS)
    assert {k: v for k, v in without.items() if k not in SETPOINT_METRICS} == \
        {k: v for k, v in m.as_dict().items() if k not in SETPOINT_METRICS}  # the paper's metrics unchanged
    assert all(AGGREGATE_TRIALS[k] == "all" for k in SETPOINT_METRICS)
    failed = FlightMetrics(success=False, collided=True, arrival_time_s=math.nan, avg_acceleration_mps2=1.0,
                           avg_curvature_per_m=0.1, cac_percent=40.0, path_length_m=5.0, min_clearance_m=0.0,
                           mean_route_deviation_m=0.1, max_route_deviation_m=0.2, duration_s=3.0,
                           mean_setpoint_change_mps=0.9, p95_setpoint_change_mps=1.5,
                           lateral_power_above_1hz=math.nan)
    s = summarize([m, failed])
    assert s.means["mean_setpoint_change_mps"].n == 2
    assert s.means["mean_setpoint_change_mps"].mean == pytest.approx((m.mean_setpoint_change_mps + 0.9) / 2)
    assert s.means["lateral_power_above_1hz"].n == 1  # the short failed flight has no spectrum
    json.dumps(s.as_dict())
