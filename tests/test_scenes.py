"""The bundled scenes are what the paper describes: the straight route is blocked, smooth detours exist."""

from collections import deque

import numpy as np
import pytest

from sim.world.geometry import Scene
from sim.world.margins import DEFAULT_MARGINS
from sim.world.mission import HexPrism, load_mission

# A ~1 kg quadrotor's footprint (0.23 m arms plus propellers), as a sphere.
VEHICLE_RADIUS_M = 0.35
GRID_M = 0.1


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
    mission = load_mission(name)
    scene = Scene.from_mission(mission)
    c = mission.container
    z = mission.route.start[2]
    xs = np.arange(0.0, c.length_m, GRID_M)
    ys = np.arange(-c.width_m / 2, c.width_m / 2, GRID_M)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    clearance = scene.distances(np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, z)])).reshape(gx.shape)
    free = clearance > VEHICLE_RADIUS_M + DEFAULT_MARGINS.d_hard_m

    def cell(p: tuple[float, ...]) -> tuple[int, int]:
        return round(p[0] / GRID_M), round((p[1] + c.width_m / 2) / GRID_M)

    start, goal = cell(mission.route.start), cell(mission.route.goal)
    assert free[start] and free[goal]
    seen = np.zeros_like(free)
    seen[start] = True
    queue = deque([start])
    while queue:
        i, j = queue.popleft()
        if (i, j) == goal:
            return
        for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            n = (i + di, j + dj)
            if 0 <= n[0] < free.shape[0] and 0 <= n[1] < free.shape[1] and free[n] and not seen[n]:
                seen[n] = True
                queue.append(n)
    pytest.fail(f"{name}: no path from start to goal keeps {VEHICLE_RADIUS_M + DEFAULT_MARGINS.d_hard_m} m clear")
