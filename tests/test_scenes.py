"""The bundled scenes are what the paper describes: the straight route is blocked, smooth detours exist."""


import numpy as np
import pytest
from free_space import route_connected

from sim.world.geometry import Scene
from sim.world.margins import DEFAULT_MARGINS
from sim.world.mission import HexPrism, load_mission

# A ~1 kg quadrotor's footprint (0.23 m arms plus propellers), as a sphere.
VEHICLE_RADIUS_M = 0.35


def test_bundled_names() -> None:
    from sim.world.mission import bundled_names

    assert bundled_names() == ["train", "ts1", "ts2", "ts3"]


@pytest.mark.parametrize(
    ("name", "length_m", "prisms"), [("train", 20.0, 4), ("ts1", 20.0, 6), ("ts2", 45.0, 8)]
)
def test_paper_prism_scenes(name: str, length_m: float, prisms: int) -> None:
    mission = load_mission(name)
    c = mission.container
    assert (c.length_m, c.width_m, c.height_m) == (length_m, 15.0, 15.0)
    assert len(mission.obstacles) == prisms
    assert all(isinstance(o, HexPrism) and o.diameter_m == 2.55 for o in mission.obstacles)


def test_ts3_has_unseen_shapes() -> None:
    shapes = {o.shape for o in load_mission("ts3").obstacles}
    assert {"box", "door"} <= shapes and len(shapes - {"hex_prism"}) >= 3


@pytest.mark.parametrize("name", ["train", "ts1", "ts2", "ts3"])
def test_straight_route_is_blocked(name: str) -> None:
    mission = load_mission(name)
    scene = Scene.from_mission(mission)
    s = np.linspace(0.0, 1.0, 2000)[:, None]
    points = np.asarray(mission.route.start) + s * (np.asarray(mission.route.goal) - mission.route.start)
    assert scene.distances(points).min() < VEHICLE_RADIUS_M


@pytest.mark.parametrize("name", ["train", "ts1", "ts2", "ts3"])
def test_a_detour_with_clearance_exists(name: str) -> None:
    """Breadth-first search on a grid at route height: start and goal connect through free space whose
    clearance keeps the vehicle out of the hard margin zone."""
    clearance_m = VEHICLE_RADIUS_M + DEFAULT_MARGINS.d_hard_m
    if not route_connected(load_mission(name), clearance_m):
        pytest.fail(f"{name}: no path from start to goal keeps {clearance_m} m clear")
