"""The bridge's arrival rule (bridge.step.GoalAcceptance): acceptance radius and "passed the goal".

Pure geometry, no vehicle: the flight and its replay call the same rule from PolicyStep. It is the
estimate-side counterpart of the truth rule (sim.world.trials, tests/test_trials.py): the same ball test on
the acceptance radius, and the truth's own goal ball for the capture.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from bridge.config import FlightConfig
from bridge.step import ARRIVAL_ACCEPTANCE_RADIUS, ARRIVAL_PASSED_GOAL, ArrivalRuleError, GoalAcceptance
from sim.errors import UserInputError
from sim.world.trials import in_goal_ball

START = (2.0, 0.0, 5.0)
GOAL = (18.0, 0.0, 5.0)  # ts1's route, goal radius 1 m
FLIGHT = FlightConfig(arrival_margin_m=0.15)


def ts1_rule() -> GoalAcceptance:
    return GoalAcceptance.for_route(START, GOAL, 1.0, FLIGHT)


def at(dx: float, dy: float, dz: float = 0.0) -> tuple[float, float, float]:
    """A mission-frame position relative to the goal."""
    return (GOAL[0] + dx, GOAL[1] + dy, GOAL[2] + dz)


def test_acceptance_radius_is_the_goal_radius_less_the_margin() -> None:
    rule = ts1_rule()
    assert rule.acceptance_radius_m == pytest.approx(0.85)
    assert rule.check(at(-0.84, 0.0)) == ARRIVAL_ACCEPTANCE_RADIUS
    assert rule.check(at(-0.5, 0.5, 0.3)) == ARRIVAL_ACCEPTANCE_RADIUS  # 0.77 m in 3D
    assert rule.check(at(0.0, 0.0)) == ARRIVAL_ACCEPTANCE_RADIUS
    # Inside the goal ball but outside the acceptance radius: the estimate's error could put the truth outside.
    assert rule.check(at(-0.9, 0.0)) is None
    assert rule.check(at(-0.6, 0.0, -0.65)) is None  # 0.88 m: the vertical offset counts (the ball is 3D)


def test_passing_the_goal_between_two_steps_within_the_acceptance_radius_arrives() -> None:
    rule = ts1_rule()
    # A fast pass 0.8 m beside the goal: neither step is within 0.85 m, the crossing of the goal's plane is.
    before, after = at(-0.4, 0.8), at(0.4, 0.8)
    assert rule.check(before) is None and rule.check(after) is None
    assert rule.check(after, previous_m=before) == ARRIVAL_PASSED_GOAL
    # The crossing is interpolated between the steps: here it lies at y = 0.9, outside.
    assert rule.check(at(0.3, 1.0), previous_m=at(-0.3, 0.8)) is None
    # Half way, y = 0.84: inside.
    assert rule.check(at(0.3, 0.88), previous_m=at(-0.3, 0.8)) == ARRIVAL_PASSED_GOAL


@pytest.mark.parametrize(("previous", "current", "why"), [
    ((-0.4, 0.9), (0.4, 0.9), "passes 0.9 m beside the goal"),
    ((0.4, 0.8), (-0.4, 0.8), "crosses the goal's plane backwards"),
    ((2.0, 0.5), (1.0, 0.5), "beyond the goal, laterally within the radius, but never passed it"),
    ((0.0, 0.9), (0.5, 0.9), "starts on the plane outside the radius and moves on"),
    ((-3.0, 0.3), (-2.0, 0.3), "on the route line, short of the goal"),
])
def test_not_arrived(previous: tuple[float, float], current: tuple[float, float], why: str) -> None:
    assert ts1_rule().check(at(*current), previous_m=at(*previous)) is None, why


def test_passing_without_a_previous_step_needs_the_acceptance_radius() -> None:
    """The first step of an actor phase has no previous estimate: only the acceptance radius can end it."""
    assert ts1_rule().check(at(0.4, 0.8), previous_m=None) is None


def test_passing_is_along_the_leg_of_a_diagonal_climbing_route() -> None:
    start, goal = (0.0, 0.0, 2.0), (10.0, 10.0, 6.0)
    rule = GoalAcceptance.for_route(start, goal, 1.0, FLIGHT)
    leg = np.subtract(goal, start) / np.linalg.norm(np.subtract(goal, start))
    side = np.cross(leg, (0.0, 0.0, 1.0))
    side /= np.linalg.norm(side)
    before = np.asarray(goal) - 0.5 * leg + 0.8 * side
    after = np.asarray(goal) + 0.5 * leg + 0.8 * side
    assert rule.check(before) is None and rule.check(after) is None
    assert rule.check(after, previous_m=before) == ARRIVAL_PASSED_GOAL
    # The same offsets along mission +x (not the leg) do not cross the goal's plane at 0.8 m.
    g = np.asarray(goal)
    assert rule.check(g + np.array([0.5, -0.5, 0.9]), previous_m=g + np.array([-0.5, 0.5, 0.9])) is None


def test_margin_as_large_as_the_goal_radius_is_a_user_error_naming_both() -> None:
    with pytest.raises(ArrivalRuleError) as err:
        GoalAcceptance.for_route(START, GOAL, 0.2, FlightConfig(arrival_margin_m=0.2))
    assert isinstance(err.value, UserInputError)
    text = str(err.value)
    assert "route.goal_radius_m = 0.2" in text and "FlightConfig.arrival_margin_m = 0.2" in text
    assert "larger goal radius" in text


@pytest.mark.parametrize("margin", [-0.1, math.inf, math.nan, True, "0.1"])
def test_bad_arrival_margin_is_refused(margin: object) -> None:
    with pytest.raises(ValueError, match=r"FlightConfig\.arrival_margin_m"):
        FlightConfig(arrival_margin_m=margin)  # type: ignore[arg-type]


def test_zero_margin_is_the_goal_ball_itself() -> None:
    rule = GoalAcceptance.for_route(START, GOAL, 1.0, FlightConfig(arrival_margin_m=0.0))
    assert rule.check(at(-1.0, 0.0)) == ARRIVAL_ACCEPTANCE_RADIUS
    assert rule.check(at(-1.001, 0.0)) is None


def test_capture_goes_straight_at_the_goal_inside_the_ball_only() -> None:
    rule = GoalAcceptance.for_route(START, GOAL, 1.0, FlightConfig())
    assert rule.capture_velocity_mps(at(-1.01, 0.0), 0.5, 0.1) is None  # outside the goal ball: the actor flies
    v = rule.capture_velocity_mps(at(-0.6, -0.6, 0.2), 0.5, 0.1)  # 0.87 m off, outside the 0.7 m acceptance
    assert v is not None and rule.check(at(-0.6, -0.6, 0.2)) is None
    np.testing.assert_allclose(v, [0.5 / math.sqrt(2), 0.5 / math.sqrt(2), 0.0])  # horizontal, at the goal
    near = rule.capture_velocity_mps(at(0.0, 0.02, 0.9), 0.5, 0.1)  # right above it: no faster than one step
    assert near is not None and np.allclose(near, [0.0, -0.2, 0.0])


def test_the_ball_tests_are_the_truth_rules_on_the_acceptance_radius_and_the_goal_ball() -> None:
    """Same ball test as sim.world.trials: acceptance = |p^ - g| <= r_a, capture zone = the truth's goal ball."""
    rule = GoalAcceptance.for_route(START, GOAL, 1.0, FlightConfig(arrival_margin_m=0.3))
    rng = np.random.default_rng(0)
    points = np.asarray(GOAL) + rng.uniform(-1.2, 1.2, size=(2000, 3))
    points[:10] = [at(-0.7, 0.0), at(0.0, 0.7), at(0.0, 0.0, -0.7), at(-1.0, 0.0), at(0.0, -1.0),  # on the radii
                   at(0.0, 0.0, 1.0), at(-0.7000001, 0.0), at(-1.0000001, 0.0), at(0.6, 0.0, 0.8), at(0.0, 0.0)]
    for p in points:
        assert (rule.check(p) == ARRIVAL_ACCEPTANCE_RADIUS) == in_goal_ball(p, GOAL, rule.acceptance_radius_m)
        assert (rule.capture_velocity_mps(p, 0.5, 0.1) is not None) == in_goal_ball(p, GOAL, 1.0)
    assert rule.check(at(-0.7, 0.0)) == ARRIVAL_ACCEPTANCE_RADIUS  # on the acceptance radius: accepted
