"""Test-session set-up shared by every test file."""

import pytest


@pytest.fixture(scope="session", autouse=True)
def warm_numba_cache() -> None:
    """Compile the numba kernels once, here, before any test starts a SITL or bridge process.

    On a fresh clone (CI) numba's cache is empty, and every child process would compile the same kernels
    for tens of seconds on a 2-core machine, while tests that fly in real time count wall-clock seconds.
    Compiled here, the children load them from the cache in `sim/__pycache__`.
    """
    from sim.autopilot import Autopilot
    from sim.frames import mission_to_ned
    from sim.geometry import Scene
    from sim.mission import load_mission
    from sim.render import DepthRenderer

    mission = load_mission("train")
    scene = Scene.from_mission(mission)
    start = mission.route.start
    scene.distance(start)
    scene.collides(start, 0.3)
    scene.nearest_point(start)
    scene.raycast([start], [(1.0, 0.0, 0.0)], 20.0)
    DepthRenderer(scene).render_mission(start, 0.0)
    autopilot = Autopilot(mission)
    autopilot.run_for(0.2)
    autopilot.reset_airborne(mission_to_ned(start), 0.0, seed=0)
    autopilot.run_for(0.2)
