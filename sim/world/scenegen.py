"""Procedurally generated training scenes: many layouts like the paper's, so a policy learns to generalise.

A policy trained on the single `train` scene learns that scene by heart. `generate_mission(rng, config)`
draws a new container length and a row of obstacles along the route -- mostly the paper's hexagonal
prisms, also boxes (standing pillars and cubes at route height), cylinders, spheres at route height and
sometimes a door whose opening is off the route (the shapes of `sim.world.mission`). Most obstacles stand on the
straight route (at least `min_blocking_obstacles` always do), the rest flank it where a detour would go.

Every scene is built through the pydantic `Mission` model (validated like a file) and checked for
flyability before it is returned: on a grid at route altitude, the exact distance field (`Scene.distances`)
marks the cells with at least `clearance_m` to every surface (vehicle radius plus the hard margin), and
4-connected component labelling (a breadth-first flood fill) must join the start, the whole start-jitter
span and the goal. Scenes that fail are drawn again. The result depends only on the rng's state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import ndimage

from sim.vehicle.quadrotor import VehicleConfig
from sim.world.geometry import Scene
from sim.world.margins import DEFAULT_MARGINS
from sim.world.mission import Mission

GENERATED_MISSION_NAME = "generated"

_SHAPE_NAMES = ("hex_prism", "box", "cylinder", "sphere", "door")
# Across-flats over across-corners of a regular hexagon: the radius of its inscribed circle is D * this / 2.
_HEX_INNER_RATIO = math.sqrt(3.0) / 2.0
# Cells per side of a coarse block of the flyability grid (odd, so the block's centre is one of its cells).
_BLOCK = 5


@dataclass(frozen=True)
class SceneGenConfig:
    """How generated scenes are drawn (mission frame, metres; see the module docstring)."""

    length_range_m: tuple[float, float] = (16.0, 45.0)
    """Container length, drawn uniformly (the paper's scenes are 20 m and 45 m long)."""
    width_m: float = 15.0
    """Container width (y), as in all the paper's scenes."""
    height_m: float = 15.0
    """Container height (z), as in all the paper's scenes."""
    route_altitude_m: float = 5.0
    """Height of the straight route above the floor."""
    route_end_offset_m: float = 2.0
    """Distance of the route start from the start wall (x = 0) and of the goal from the end wall."""
    goal_radius_m: float = 1.0
    """Arrival radius around the goal."""
    start_jitter_m: tuple[float, float, float] = (0.0, 1.0, 0.3)
    """Trials' start jitter (+- x, y, z), as in the bundled missions; the flyability check covers its y span."""
    time_limit_base_s: float = 50.0
    """Trials' time limit at zero route length; plus `time_limit_per_route_m_s` per metre (16 m: 90 s)."""
    time_limit_per_route_m_s: float = 2.5
    """Trials' time limit added per metre of route (41 m: 152.5 s, like ts2's 150 s)."""
    obstacles_per_route_m_range: tuple[float, float] = (0.2, 0.4)
    """Obstacle density along the route, drawn uniformly; times the route length gives the count."""
    obstacle_count_range: tuple[int, int] = (3, 9)
    """The obstacle count is clipped to this range (a 16 m scene gets 3-5, a 45 m one 8-9)."""
    shape_probabilities: tuple[float, float, float, float, float] = (0.55, 0.15, 0.12, 0.08, 0.10)
    """Probabilities of hex_prism, box, cylinder, sphere, door per obstacle (at most `max_doors` doors)."""
    max_doors: int = 1
    """Doors per scene at most: a door spans the container, two would leave little room between them."""
    cube_probability: float = 0.5
    """Share of boxes that are cubes floating at route height; the others are standing pillars."""
    size_range_m: tuple[float, float] = (1.5, 3.5)
    """Obstacle size (prism corner-to-corner diameter, box edge, cylinder and sphere diameter); paper: 2.55 m."""
    blocking_probability: float = 0.75
    """Chance that an obstacle stands on the straight route (the rest flank it)."""
    min_blocking_obstacles: int = 1
    """At least this many obstacles block the straight route (the first ones drawn are forced to)."""
    blocking_offset_fraction: float = 0.8
    """A blocker's centre is at most this fraction of its inscribed radius off the route: the route hits it."""
    flank_offset_range_m: tuple[float, float] = (2.0, 5.0)
    """|y| of a flanking obstacle's centre (either side): it narrows the detours, as in ts1."""
    min_gap_m: float = 0.4
    """Least gap between two obstacles' bounding circles: they never overlap (the flyability check does the rest)."""
    end_clearance_m: float = 2.0
    """Least gap between an obstacle's bounding circle and the route start or goal (room to react)."""
    door_gap_m: float = 1.5
    """Least x gap between a door panel and another obstacle's bounding circle (ts3: 2.05 m before its door, so
    the earlier 2.5 m never drew a layout that tight); the flyability check keeps it passable."""
    door_thickness_m: float = 0.3
    """Door panel thickness (ts3: 0.3 m)."""
    door_opening_size_range_m: tuple[float, float] = (2.8, 4.0)
    """Door opening width and height, drawn separately (ts3: 3 m); larger than twice `clearance_m`."""
    door_opening_offset_range_m: tuple[float, float] = (0.3, 4.5)
    """|y| of the opening's edge nearest the route: it is always off the route (ts3: 0.5 m), either side."""
    screened_door_probability: float = 0.0
    """Chance that a scene starts with a screened door: a door with a blocking prism, cylinder or pillar
    standing just before it, so that half the time the detour leaves the vehicle on the far side of the
    opening and it must cross behind the screen to reach it (ts3's cylinder before its door); 0: never."""
    screen_extra_gap_range_m: tuple[float, float] = (0.0, 1.5)
    """A screen's bounding circle stands door_gap_m plus this (drawn uniformly) before the door panel."""
    vertical_jitter_m: float = 0.5
    """Cubes, spheres and door openings are centred this much (+-) around the route altitude."""
    clearance_m: float = VehicleConfig().collision_radius_m + DEFAULT_MARGINS.d_hard_m
    """A flyable detour keeps at least this far from every surface: vehicle radius plus the hard margin."""
    wall_clearance_m: float = 1.5
    """The detour also keeps this far from the side walls (the geofence is 1 m inside them, and predictive)."""
    grid_m: float = 0.2
    """Cell size of the flyability grid."""
    max_attempts: int = 200
    """Draws before giving up with an error (a sane config needs a handful at most)."""

    def __post_init__(self) -> None:
        lo, hi = self.length_range_m
        if not 2 * self.route_end_offset_m + self.goal_radius_m < lo <= hi:
            raise ValueError(f"SceneGenConfig.length_range_m = {self.length_range_m!r}: give (min, max) with "
                             f"min <= max and min > twice route_end_offset_m plus goal_radius_m")
        if not 0.0 < self.route_altitude_m < self.height_m:
            raise ValueError(f"SceneGenConfig.route_altitude_m = {self.route_altitude_m!r}: must lie between the "
                             f"floor and the ceiling (0 < z < height_m = {self.height_m})")
        probs = self.shape_probabilities
        if len(probs) != len(_SHAPE_NAMES) or min(probs) < 0 or not math.isclose(sum(probs), 1.0):
            raise ValueError(f"SceneGenConfig.shape_probabilities = {probs!r}: give {len(_SHAPE_NAMES)} numbers "
                             f">= 0 ({', '.join(_SHAPE_NAMES)}) that sum to 1")
        for name in ("obstacles_per_route_m_range", "obstacle_count_range", "size_range_m",
                     "flank_offset_range_m", "door_opening_size_range_m", "door_opening_offset_range_m",
                     "screen_extra_gap_range_m"):
            a, b = getattr(self, name)
            if not 0 <= a <= b:
                raise ValueError(f"SceneGenConfig.{name} = {(a, b)!r}: give (min, max) with 0 <= min <= max")
        if self.size_range_m[0] <= 0 or self.grid_m <= 0 or self.max_attempts < 1:
            raise ValueError("SceneGenConfig: size_range_m, grid_m and max_attempts must be positive")
        if not 0.0 <= self.screened_door_probability <= 1.0:
            raise ValueError(f"SceneGenConfig.screened_door_probability = {self.screened_door_probability!r}: "
                             f"must be a probability in [0, 1]")
        if self.door_opening_size_range_m[0] <= 2 * self.clearance_m:
            raise ValueError(f"SceneGenConfig.door_opening_size_range_m = {self.door_opening_size_range_m!r}: "
                             f"the smallest opening must exceed twice clearance_m = {2 * self.clearance_m} m")

    @property
    def max_diagonal_m(self) -> float:
        """Diagonal of the largest container this config draws (a fixed bound for distance observations)."""
        return math.hypot(self.length_range_m[1], self.width_m, self.height_m)


class SceneGenError(RuntimeError):
    """No flyable scene came out of `max_attempts` draws: the config asks for more than fits."""


def generate_mission(rng: np.random.Generator, config: SceneGenConfig | None = None) -> Mission:
    """Draw a validated, flyable mission from `rng` (see the module docstring); deterministic under its state.

    Raises `SceneGenError` if `config.max_attempts` draws all fail the flyability check.
    """
    config = config if config is not None else SceneGenConfig()
    for _ in range(config.max_attempts):
        mission = Mission.model_validate(_draw_mission_data(rng, config))
        if is_flyable(mission, config):
            return mission
    raise SceneGenError(f"generate_mission: no flyable scene in {config.max_attempts} draws; lower "
                        f"obstacles_per_route_m_range or size_range_m, or widen the container")


def is_flyable(mission: Mission, config: SceneGenConfig | None = None) -> bool:
    """Do the route start (over its y jitter) and the goal connect at route altitude with `clearance_m`?"""
    config = config if config is not None else SceneGenConfig()
    c = mission.container
    z = mission.route.start[2]
    step = config.grid_m
    xs = np.arange(step / 2, c.length_m, step)
    ys = np.arange(-c.width_m / 2 + step / 2, c.width_m / 2, step)
    free = clearance_mask(Scene.from_mission(mission), xs, ys, z, config.clearance_m)
    free &= (np.abs(ys) < c.width_m / 2 - config.wall_clearance_m)[None, :]
    labels, _ = ndimage.label(free)  # 4-connected: a path never squeezes diagonally between two cells

    def label_at(x_m: float, y_m: float) -> int:
        i = min(max(round((x_m - step / 2) / step), 0), len(xs) - 1)
        j = min(max(round((y_m + c.width_m / 2 - step / 2) / step), 0), len(ys) - 1)
        return int(labels[i, j])

    sx, sy, _ = mission.route.start
    jitter_y = mission.trials.start_jitter_m[1]
    ends = [label_at(sx, sy + dy) for dy in np.linspace(-jitter_y, jitter_y, 5)]
    ends.append(label_at(*mission.route.goal[:2]))
    return ends[0] != 0 and all(e == ends[0] for e in ends)


def clearance_mask(scene: Scene, xs: np.ndarray, ys: np.ndarray, z_m: float, clearance_m: float) -> np.ndarray:
    """(len(xs), len(ys)) mask of grid points farther than `clearance_m` from every surface, exactly.

    Coarse to fine: the signed distance is 1-Lipschitz, so one query at the centre of a block of
    `_BLOCK` x `_BLOCK` cells settles the whole block unless it lies within the block's half-diagonal of
    `clearance_m`; only the cells of those unsettled blocks (near surfaces) are queried one by one.
    """
    step = float(xs[1] - xs[0]) if len(xs) > 1 else 1.0
    half = _BLOCK // 2
    # Block centres on the grid's lattice; a partial last block's centre may lie beyond the grid (still exact).
    cx = xs[0] + (np.arange(-(-len(xs) // _BLOCK)) * _BLOCK + half) * step
    cy = ys[0] + (np.arange(-(-len(ys) // _BLOCK)) * _BLOCK + half) * step
    gx, gy = np.meshgrid(cx, cy, indexing="ij")
    coarse = scene.distances(np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, z_m)])).reshape(gx.shape)
    reach_m = half * step * math.sqrt(2.0) + 1e-9
    settled_free = coarse - clearance_m > reach_m
    unsettled = np.abs(coarse - clearance_m) <= reach_m
    bi, bj = np.arange(len(xs)) // _BLOCK, np.arange(len(ys)) // _BLOCK
    free = settled_free[bi[:, None], bj[None, :]]
    todo = unsettled[bi[:, None], bj[None, :]]
    ii, jj = np.nonzero(todo)
    fine = scene.distances(np.column_stack([xs[ii], ys[jj], np.full(ii.size, z_m)]))
    free[ii, jj] = fine > clearance_m
    return free


# ----------------------------------------------------------------------------------------------------------
def _draw_mission_data(rng: np.random.Generator, cfg: SceneGenConfig) -> dict[str, Any]:
    """One draw of the mission's fields (not yet checked for flyability)."""
    length_m = float(rng.uniform(*cfg.length_range_m))
    z = cfg.route_altitude_m
    start = (cfg.route_end_offset_m, 0.0, z)
    goal = (length_m - cfg.route_end_offset_m, 0.0, z)
    route_length_m = goal[0] - start[0]
    density = rng.uniform(*cfg.obstacles_per_route_m_range)
    lo, hi = cfg.obstacle_count_range
    count = int(np.clip(round(density * route_length_m), lo, hi))

    placed: list[tuple[float, float, float, bool]] = []  # x, y, bounding radius, is_door
    obstacles: list[dict[str, Any]] = []
    doors = 0
    # Drawn only when on, so that scenes of the default config keep their seeds' layouts.
    if cfg.screened_door_probability > 0 and rng.random() < cfg.screened_door_probability:
        doors = _place_screened_door(rng, cfg, start, goal, placed, obstacles)
    # Placement by rejection: a few tries per obstacle; a crowded draw simply ends with fewer obstacles.
    for n in range(len(obstacles), count):
        for _ in range(20):
            shape = _SHAPE_NAMES[int(rng.choice(len(_SHAPE_NAMES), p=cfg.shape_probabilities))]
            if shape == "door" and doors >= cfg.max_doors:
                shape = "hex_prism"
            x = float(rng.uniform(start[0], goal[0]))
            if shape == "door":
                candidate = _door(rng, cfg, x)
                fits = _door_fits(cfg, x, placed, start[0], goal[0])
                item = (x, 0.0, 0.0, True)
            else:
                blocking = n < cfg.min_blocking_obstacles or rng.random() < cfg.blocking_probability
                candidate, y, radius = _solid(rng, cfg, shape, x, blocking)
                fits = _solid_fits(cfg, x, y, radius, placed, start, goal)
                item = (x, y, radius, False)
            if fits:
                placed.append(item)
                obstacles.append(candidate)
                doors += shape == "door"
                break

    kinds = ", ".join(f"{sum(o['shape'] == s for o in obstacles)} {s}" for s in _SHAPE_NAMES
                      if any(o["shape"] == s for o in obstacles))
    return {
        "name": GENERATED_MISSION_NAME,
        "description": f"Generated scene - {length_m:.1f} m container, {len(obstacles)} obstacles ({kinds}).",
        "container": {"length_m": length_m, "width_m": cfg.width_m, "height_m": cfg.height_m},
        "route": {"start": start, "goal": goal, "goal_radius_m": cfg.goal_radius_m},
        "obstacles": obstacles,
        "trials": {"start_jitter_m": cfg.start_jitter_m,
                   "time_limit_s": cfg.time_limit_base_s + cfg.time_limit_per_route_m_s * route_length_m},
    }


def _solid(rng: np.random.Generator, cfg: SceneGenConfig, shape: str, x: float, blocking: bool) \
        -> tuple[dict[str, Any], float, float]:
    """A prism, box, cylinder or sphere at x: its fields, its centre's y and its bounding-circle radius."""
    size = float(rng.uniform(*cfg.size_range_m))
    z = cfg.route_altitude_m
    yaw = float(rng.uniform(0.0, 90.0))
    if shape == "hex_prism":
        inner, outer = size * _HEX_INNER_RATIO / 2, size / 2
    elif shape == "box":
        inner, outer = size / 2, size / math.sqrt(2.0)
    else:
        inner = outer = size / 2
    if blocking:
        y = float(rng.uniform(-1.0, 1.0)) * cfg.blocking_offset_fraction * inner
    else:
        y = float(rng.choice((-1.0, 1.0)) * rng.uniform(*cfg.flank_offset_range_m))
    dz = float(rng.uniform(-cfg.vertical_jitter_m, cfg.vertical_jitter_m))
    if shape == "hex_prism":
        fields = {"center": (x, y), "diameter_m": size, "height_m": cfg.height_m, "yaw_deg": yaw % 60.0}
    elif shape == "box" and rng.random() < cfg.cube_probability:
        fields = {"center": (x, y, z + dz), "size_m": (size, size, size), "yaw_deg": yaw}
    elif shape == "box":
        depth = float(rng.uniform(*cfg.size_range_m))
        outer = math.hypot(size, depth) / 2
        fields = {"center": (x, y, cfg.height_m / 2), "size_m": (depth, size, cfg.height_m), "yaw_deg": yaw}
    elif shape == "cylinder":
        fields = {"center": (x, y), "radius_m": size / 2, "height_m": cfg.height_m}
    else:
        fields = {"center": (x, y, z + dz), "radius_m": size / 2}
    return {"shape": shape, **fields}, y, outer


def _door(rng: np.random.Generator, cfg: SceneGenConfig, x: float) -> dict[str, Any]:
    """A panel across the container at x whose opening, at route altitude, lies beside the route."""
    width, height = (float(v) for v in rng.uniform(*cfg.door_opening_size_range_m, size=2))
    edge = float(rng.uniform(*cfg.door_opening_offset_range_m))
    half_room = cfg.width_m / 2 - cfg.wall_clearance_m
    centre = min(edge + width / 2, half_room - width / 2)  # the opening stays reachable inside the fence
    offset = float(rng.choice((-1.0, 1.0))) * max(centre, width / 2)
    dz = float(rng.uniform(-cfg.vertical_jitter_m, cfg.vertical_jitter_m))
    bottom = cfg.route_altitude_m + dz - height / 2
    return {"shape": "door", "center": (x, 0.0), "yaw_deg": 0.0, "width_m": cfg.width_m,
            "height_m": cfg.height_m, "thickness_m": cfg.door_thickness_m,
            "opening": {"width_m": width, "height_m": height, "bottom_m": bottom, "offset_m": offset}}


def _place_screened_door(rng: np.random.Generator, cfg: SceneGenConfig, start: tuple[float, ...],
                         goal: tuple[float, ...], placed: list[tuple[float, float, float, bool]],
                         obstacles: list[dict[str, Any]]) -> int:
    """Place a door and a blocking solid just before it (appended to placed and obstacles); the doors placed."""
    half_t = cfg.door_thickness_m / 2
    for _ in range(20):
        door_x = float(rng.uniform(start[0], goal[0]))
        if not _door_fits(cfg, door_x, placed, start[0], goal[0]):
            continue
        shape = ("hex_prism", "cylinder", "box")[int(rng.integers(3))]
        screen, y, radius = _solid(rng, cfg, shape, 0.0, blocking=True)
        if shape == "box" and screen["size_m"][2] < cfg.height_m:
            continue  # a floating cube can be flown under or over; a screen stands floor to ceiling
        x = door_x - half_t - cfg.door_gap_m - radius - float(rng.uniform(*cfg.screen_extra_gap_range_m))
        if not _solid_fits(cfg, x, y, radius, placed, start, goal):
            continue
        screen["center"] = (x, *screen["center"][1:])
        obstacles += [screen, _door(rng, cfg, door_x)]
        placed += [(x, y, radius, False), (door_x, 0.0, 0.0, True)]
        return 1
    return 0


def _solid_fits(cfg: SceneGenConfig, x: float, y: float, radius: float,
                placed: list[tuple[float, float, float, bool]], start: tuple[float, ...],
                goal: tuple[float, ...]) -> bool:
    for end in (start, goal):
        if math.hypot(x - end[0], y - end[1]) < radius + cfg.end_clearance_m + cfg.goal_radius_m:
            return False
    for px, py, pr, is_door in placed:
        if is_door:
            if abs(x - px) < radius + cfg.door_thickness_m / 2 + cfg.door_gap_m:
                return False
        elif math.hypot(x - px, y - py) < radius + pr + cfg.min_gap_m:
            return False
    return True


def _door_fits(cfg: SceneGenConfig, x: float, placed: list[tuple[float, float, float, bool]],
               start_x: float, goal_x: float) -> bool:
    half_t = cfg.door_thickness_m / 2
    if min(x - start_x, goal_x - x) < half_t + cfg.door_gap_m + cfg.goal_radius_m:
        return False
    return all(abs(x - px) >= pr + half_t + cfg.door_gap_m for px, _, pr, _ in placed)
