"""The single mission <-> NED conversion and PX4's geodetic projection."""

import math

import numpy as np
import pytest

from sim.world.frames import (
    PX4_SITL_HOME,
    GeodeticPoint,
    geodetic_to_ned,
    mission_to_ned,
    ned_to_geodetic,
    ned_to_mission,
    yaw_mission_to_ned,
    yaw_ned_to_mission,
)


def test_mission_axes_map_to_ned() -> None:
    # +x along the container is North, +y (left) is West, +z (up) is Up.
    np.testing.assert_array_equal(mission_to_ned([1.0, 0.0, 0.0]), [1.0, 0.0, 0.0])
    np.testing.assert_array_equal(mission_to_ned([0.0, 1.0, 0.0]), [0.0, -1.0, 0.0])
    np.testing.assert_array_equal(mission_to_ned([0.0, 0.0, 1.0]), [0.0, 0.0, -1.0])


def test_conversion_is_its_own_inverse_on_arrays() -> None:
    pts = np.random.default_rng(0).normal(size=(10, 3))
    np.testing.assert_array_equal(ned_to_mission(mission_to_ned(pts)), pts)


@pytest.mark.parametrize("yaw_deg", [0.0, 30.0, 90.0, -135.0, 179.0])
def test_yaw_maps_with_its_direction_vector(yaw_deg: float) -> None:
    yaw = math.radians(yaw_deg)
    heading_mission = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    yaw_ned = yaw_mission_to_ned(yaw)
    heading_ned = np.array([math.cos(yaw_ned), math.sin(yaw_ned), 0.0])
    np.testing.assert_allclose(mission_to_ned(heading_mission), heading_ned, atol=1e-12)
    assert yaw_ned_to_mission(yaw_ned) == pytest.approx(math.atan2(math.sin(yaw), math.cos(yaw)))


def test_geodetic_round_trip_and_scale() -> None:
    ned = np.array([120.0, -45.0, -7.5])
    geo = ned_to_geodetic(ned, PX4_SITL_HOME)
    np.testing.assert_allclose(geodetic_to_ned(geo, PX4_SITL_HOME), ned, atol=1e-6)
    # 1 m north is 1/R radians of latitude.
    north = ned_to_geodetic([1.0, 0.0, 0.0], PX4_SITL_HOME)
    assert north.lat_deg - PX4_SITL_HOME.lat_deg == pytest.approx(math.degrees(1.0 / 6_378_137.0), rel=1e-6)
    assert geo.alt_m == pytest.approx(PX4_SITL_HOME.alt_m + 7.5)


def test_home_maps_to_origin() -> None:
    home = GeodeticPoint(-33.9, 151.2, 10.0)
    np.testing.assert_allclose(geodetic_to_ned(home, home), [0.0, 0.0, 0.0], atol=1e-9)
