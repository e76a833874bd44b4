"""Top view of a mission: container, obstacles, margin zones, route, start and goal (like the paper's Fig. 4)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from sim.world.margins import DEFAULT_MARGINS, MarginZones
from sim.world.mission import Box, Cylinder, Door, HexPrism, Mission, Sphere

# Grid spacing of the distance field that draws the margin zones; fine enough that a 0.6 m hard margin
# shows as a band, coarse enough to draw a 45 m scene in well under a second.
_MARGIN_GRID_M = 0.05


def _rotated(points: np.ndarray, center: Sequence[float], yaw_deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    rot = np.array([[c, -s], [s, c]])
    return points @ rot.T + np.asarray(center[:2], dtype=float)


def obstacle_footprints(mission: Mission) -> list[tuple[int, np.ndarray]]:
    """Top-view outlines (obstacle index, (K, 2) polygon) of every obstacle, in mission x, y."""
    outlines: list[tuple[int, np.ndarray]] = []
    for index, ob in enumerate(mission.obstacles):
        if isinstance(ob, HexPrism):
            angles = np.radians(np.arange(6) * 60.0)
            corners = 0.5 * ob.diameter_m * np.column_stack([np.cos(angles), np.sin(angles)])
            outlines.append((index, _rotated(corners, ob.center, ob.yaw_deg)))
        elif isinstance(ob, Box):
            hx, hy = ob.size_m[0] / 2, ob.size_m[1] / 2
            corners = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
            outlines.append((index, _rotated(corners, ob.center, ob.yaw_deg)))
        elif isinstance(ob, Cylinder | Sphere):
            angles = np.linspace(0.0, 2 * math.pi, 73)
            circle = ob.radius_m * np.column_stack([np.cos(angles), np.sin(angles)])
            outlines.append((index, circle + np.asarray(ob.center[:2])))
        elif isinstance(ob, Door):
            hx, hy = ob.thickness_m / 2, ob.width_m / 2
            corners = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
            outlines.append((index, _rotated(corners, ob.center, ob.yaw_deg)))
    return outlines


def plot_scene(mission: Mission, out_path: str | Path, margins: MarginZones = DEFAULT_MARGINS,
               trajectories: Sequence[np.ndarray] = (), title: str | None = None) -> Path:
    """Draw the top view of `mission` at the route's altitude into a PNG (or any matplotlib format).

    Margin zones are drawn from the exact distance field at the route start's altitude, so they are
    right for every shape (a sphere's zone is its cross-section there). `trajectories` are optional
    (N, 2+) arrays of mission-frame positions to draw on top.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Polygon, Rectangle

    from sim.world.geometry import Scene

    out_path = Path(out_path)
    c = mission.container
    route = mission.route
    altitude_m = route.start[2]
    aspect = c.width_m / c.length_m
    fig, ax = plt.subplots(figsize=(9.0, max(3.5, 9.0 * aspect * 0.9 + 1.6)), dpi=120)

    xs = np.arange(0.0, c.length_m + _MARGIN_GRID_M / 2, _MARGIN_GRID_M)
    ys = np.arange(-c.width_m / 2, c.width_m / 2 + _MARGIN_GRID_M / 2, _MARGIN_GRID_M)
    gx, gy = np.meshgrid(xs, ys)
    points = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, altitude_m)])
    dist = Scene.from_mission(mission).distances(points).reshape(gx.shape)
    ax.contourf(gx, gy, dist, levels=[0.0, margins.d_hard_m], colors=["#f4a582"], alpha=0.8)
    ax.contourf(gx, gy, dist, levels=[margins.d_hard_m, margins.d_soft_m], colors=["#fddbc7"], alpha=0.8)
    ax.contourf(gx, gy, dist, levels=[-1e9, 0.0], colors=["#404040"])

    ax.add_patch(Rectangle((0.0, -c.width_m / 2), c.length_m, c.width_m, fill=False, lw=2.0, ec="black"))
    for index, outline in obstacle_footprints(mission):
        ob = mission.obstacles[index]
        ax.add_patch(Polygon(outline, closed=True, fill=False, ec="black", lw=1.0))
        label_xy = outline.mean(axis=0)
        if isinstance(ob, Door):
            _draw_door_opening(ax, ob)
            label_xy = np.asarray(ob.center) + np.array([0.4, -c.width_m / 2 + 0.8])
        ax.annotate(f"{index}: {ob.shape}", label_xy, ha="center", va="center", fontsize=7, color="white",
                    bbox={"boxstyle": "round,pad=0.15", "fc": "#404040", "ec": "none", "alpha": 0.7})

    ax.plot([route.start[0], route.goal[0]], [route.start[1], route.goal[1]], "r--", lw=1.2,
            label="predefined route")
    ax.plot(route.start[0], route.start[1], "o", color="tab:green", ms=7, label="start")
    ax.add_patch(Circle(route.goal[:2], route.goal_radius_m, color="tab:orange", alpha=0.9, label="goal"))
    for trajectory in trajectories:
        ax.plot(trajectory[:, 0], trajectory[:, 1], color="tab:purple", lw=1.2)

    ax.plot([], [], "s", color="#f4a582", label=f"hard margin ({margins.d_hard_m} m)")
    ax.plot([], [], "s", color="#fddbc7", label=f"soft margin ({margins.d_soft_m} m)")
    ax.set_xlim(-0.5, c.length_m + 0.5)
    ax.set_ylim(-c.width_m / 2 - 0.5, c.width_m / 2 + 0.5)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, along the container)")
    ax.set_ylabel("y (m, left)")
    ax.set_title(title or f"{mission.name}: top view at z = {altitude_m:g} m")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.12), fontsize=7, ncols=4, frameon=False)
    ax.grid(True, lw=0.3, alpha=0.5)
    fig.tight_layout()
    out_path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_path)
    plt.close(fig)
    return out_path


def _draw_door_opening(ax, door: Door) -> None:
    """Mark the door's opening as a dashed gap along the panel (it is a hole, invisible from above)."""
    o = door.opening
    yaw = math.radians(door.yaw_deg)
    along = np.array([-math.sin(yaw), math.cos(yaw)])
    center = np.asarray(door.center) + o.offset_m * along
    a = center - along * o.width_m / 2
    b = center + along * o.width_m / 2
    ax.plot([a[0], b[0]], [a[1], b[1]], color="white", lw=3.0, ls=(0, (2, 1)),
            label=f"door opening (z {o.bottom_m:g}-{o.bottom_m + o.height_m:g} m)")
