"""Route frame and the one action -> velocity setpoint mapping shared by env and bridge."""

import math

import numpy as np
import pytest

from policy.action import ActionConfig, action_to_setpoint
from sim.world.frames import mission_to_ned
from sim.world.mission import Route
from sim.world.route import RouteFrame

DIAGONAL = Route(start=(0.0, 0.0, 5.0), goal=(10.0, 10.0, 5.0), goal_radius_m=1.0)


def test_route_frame_axes_of_a_diagonal_route() -> None:
    frame = RouteFrame.from_route(DIAGONAL)
    assert frame.heading_rad == pytest.approx(math.pi / 4)
    along = frame.route_to_mission([1.0, 0.0, 0.0])
    np.testing.assert_allclose(along, [math.sqrt(0.5), math.sqrt(0.5), 0.0], atol=1e-12)
    left = frame.route_to_mission([0.0, 1.0, 0.0])
    np.testing.assert_allclose(left, [-math.sqrt(0.5), math.sqrt(0.5), 0.0], atol=1e-12)
    np.testing.assert_allclose(frame.mission_to_route(along), [1.0, 0.0, 0.0], atol=1e-12)


def test_progress_and_deviation() -> None:
    frame = RouteFrame.from_route(DIAGONAL)
    assert frame.progress_m([5.0, 5.0, 5.0]) == pytest.approx(math.sqrt(50))
    assert frame.progress_m([-3.0, -3.0, 5.0]) == 0.0
    assert frame.deviation_m([0.0, 2.0, 5.0]) == pytest.approx(math.sqrt(2.0))


def test_full_forward_action_flies_along_the_route_at_the_speed_limit() -> None:
    frame = RouteFrame.from_route(DIAGONAL)
    cfg = ActionConfig(speed_limit_mps=2.0)
    sp = action_to_setpoint([1.0, 0.0], mission_to_ned([1.0, 1.0, 5.0]), frame, cfg)
    expected = mission_to_ned([math.sqrt(2.0), math.sqrt(2.0), 0.0])
    np.testing.assert_allclose(sp.velocity_ned_mps, expected, atol=1e-12)
    # Yaw along the route: 45 degrees left of North in the mission frame is North-West in NED.
    assert sp.yaw_ned_rad == pytest.approx(-math.pi / 4)


def test_diagonal_action_is_clipped_to_the_speed_limit() -> None:
    frame = RouteFrame.from_route(DIAGONAL)
    sp = action_to_setpoint([1.0, 1.0], mission_to_ned([1.0, 1.0, 5.0]), frame, ActionConfig(speed_limit_mps=2.0))
    assert np.linalg.norm(sp.velocity_ned_mps[:2]) == pytest.approx(2.0)


def test_altitude_hold_climbs_towards_the_route_and_saturates() -> None:
    frame = RouteFrame.from_route(DIAGONAL)
    cfg = ActionConfig(altitude_gain_per_s=1.0, climb_rate_limit_mps=1.0)
    low = action_to_setpoint([0.0, 0.0], mission_to_ned([1.0, 1.0, 4.7]), frame, cfg)
    assert low.velocity_ned_mps[2] == pytest.approx(-0.3)  # NED: negative down-velocity climbs
    far_below = action_to_setpoint([0.0, 0.0], mission_to_ned([1.0, 1.0, 1.0]), frame, cfg)
    assert far_below.velocity_ned_mps[2] == pytest.approx(-1.0)


@pytest.mark.parametrize("bad", [[math.nan, 0.0], [0.0, math.inf], [1.5, 0.0], [0.0]])
def test_untrustworthy_actions_are_refused(bad: list[float]) -> None:
    frame = RouteFrame.from_route(DIAGONAL)
    with pytest.raises(ValueError, match="not two finite numbers"):
        action_to_setpoint(bad, [0.0, 0.0, -5.0], frame, ActionConfig())
