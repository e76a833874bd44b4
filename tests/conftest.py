"""Test-session set-up shared by every test file."""

import pytest


@pytest.fixture(scope="session", autouse=True)
def warm_numba_cache() -> None:
    """Compile the numba kernels once, here, before any test starts a SITL or bridge process.

    On a fresh clone (CI) numba's cache is empty, and every child process would compile the same kernels
    for tens of seconds on a 2-core machine, while tests that fly in real time count wall-clock seconds.
    Compiled here, the children load them from the cache in `sim/__pycache__`.
    """
    from sim.warmup import warm_up_flight_kernels
    from sim.world.geometry import Scene
    from sim.world.mission import load_mission
    from sim.world.render import DepthRenderer

    mission = load_mission("train")
    scene = Scene.from_mission(mission)
    start = mission.route.start
    scene.distance(start)
    scene.collides(start, 0.3)
    scene.nearest_point(start)
    scene.raycast([start], [(1.0, 0.0, 0.0)], 20.0)
    DepthRenderer(scene).render_mission(start, 0.0)
    warm_up_flight_kernels()
