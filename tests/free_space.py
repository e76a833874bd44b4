"""An independent check that a mission can be flown: breadth-first search on a grid at route height.

Plain numpy and a queue on a 0.1 m grid, deliberately not the scene generator's own flyability test
(`sim.world.scenegen.is_flyable`), so that the two can disagree.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from sim.world.geometry import Scene
from sim.world.mission import Mission

GRID_M = 0.1


def route_connected(mission: Mission, clearance_m: float, grid_m: float = GRID_M) -> bool:
    """Whether start and goal connect through grid cells at route height whose clearance exceeds `clearance_m`."""
    scene = Scene.from_mission(mission)
    c = mission.container
    z = mission.route.start[2]
    xs = np.arange(0.0, c.length_m, grid_m)
    ys = np.arange(-c.width_m / 2, c.width_m / 2, grid_m)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    free = scene.distances(np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, z)])).reshape(gx.shape) \
        > clearance_m

    def cell(p: tuple[float, ...]) -> tuple[int, int]:
        return round(p[0] / grid_m), round((p[1] + c.width_m / 2) / grid_m)

    start, goal = cell(mission.route.start), cell(mission.route.goal)
    if not (free[start] and free[goal]):
        return False
    seen = np.zeros_like(free)
    seen[start] = True
    queue = deque([start])
    while queue:
        i, j = queue.popleft()
        if (i, j) == goal:
            return True
        for n in ((i + 1, j), (i - 1, j), (i, j + 1), (i, j - 1)):
            if 0 <= n[0] < free.shape[0] and 0 <= n[1] < free.shape[1] and free[n] and not seen[n]:
                seen[n] = True
                queue.append(n)
    return False
