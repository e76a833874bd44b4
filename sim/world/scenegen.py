"""Procedurally generated training scenes: many varied layouts, so a policy learns to generalise.

A policy trained on a single scene learns that scene by heart. `generate_mission(rng, config)` draws a new
container (width, height and the route's length), the route's altitude in it, and obstacles along the route --
hexagonal prisms, boxes (standing pillars and cubes at route height), cylinders, spheres at route height and
sometimes a door whose opening is off the route (every shape of `sim.world.mission`). The obstacle count
follows the floor area along the route, so long and wide containers hold more; obstacle sizes, flank offsets
and door openings follow the drawn width, so narrow corridors stay passable. Most obstacles stand on the
straight route (at least `min_blocking_obstacles` always do), the rest flank it where a detour would go.

Every scene is built through the pydantic `Mission` model (validated like a file) and checked for
flyability before it is returned: on a grid at route altitude, the exact distance field (`Scene.distances`)
marks the cells with at least `clearance_m` to every surface (vehicle radius plus the hard margin) and
`wall_clearance_m` to the side walls, and 4-connected component labelling (a breadth-first flood fill) must
join the start, the whole start-jitter span and the goal. When a scene fails, its obstacles are drawn again
in the same container (so containers follow their ranges exactly). The result depends only on the rng's state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import ndimage

from sim.vehicle.quadrotor import VehicleConfig
from sim.world.geofence import GEOFENCE_MARGIN_M, ROUTE_FENCE_CLEARANCE_M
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

    width_range_m: tuple[float, float] = (7.0, 20.0)
    """Container width (y), drawn uniformly: from narrow corridors of 7 m, where the geofence 1 m inside the
    walls leaves a 5 m band and `wall_clearance_m` a 4 m one to fly in, to 20 m halls with room for detours
    on either side."""
    height_range_m: tuple[float, float] = (6.0, 20.0)
    """Container height (z), drawn uniformly: from low rooms, where the ceiling is 2.5 m above the route and
    in the depth image's upper rows a few metres ahead, to tall halls where it is out of sight."""
    route_altitude_range_m: tuple[float, float] = (2.5, 8.0)
    """Route altitude above the floor, drawn uniformly between these, the upper end lowered to the height less
    `ceiling_clearance_m`: at least 2.5 m, so that a cube, a sphere or a door's sill below the route stays
    above the floor; at most 8 m, an indoor flight's altitude (a taller hall moves its ceiling, not the route)."""
    ceiling_clearance_m: float = 2.5
    """Least room between the route and the ceiling: the geofence's ceiling is 1 m below it and the start
    (with its z jitter) keeps 0.5 m from the fence; the rest keeps cubes and spheres at route height below it."""
    route_length_range_m: tuple[float, float] = (15.0, 60.0)
    """Straight-line route length, drawn uniformly: from short hops past one or two obstacles to long flights
    past many; the container is this plus twice `route_end_offset_m` long."""
    route_end_offset_m: float = 2.0
    """Distance of the route start from the start wall (x = 0) and of the goal from the end wall."""
    goal_radius_m: float = 1.0
    """Arrival radius around the goal."""
    start_jitter_m: tuple[float, float, float] = (0.0, 1.0, 0.3)
    """Trials' start jitter (+- x, y, z), as in the bundled missions; the flyability check covers its y span."""
    time_limit_base_s: float = 50.0
    """Trials' time limit at zero route length; plus `time_limit_per_route_m_s` per metre (15 m: 87.5 s)."""
    time_limit_per_route_m_s: float = 2.5
    """Trials' time limit added per metre of route, 0.4 m/s on average with detours (60 m: 200 s)."""
    obstacles_per_100_m2_range: tuple[float, float] = (1.2, 2.6)
    """Obstacle density, drawn uniformly: obstacles per 100 m^2 of floor along the route (route length times
    container width), so a long container holds more obstacles and a wide one more flanking ones."""
    obstacle_count_range: tuple[int, int] = (2, 20)
    """The obstacle count is clipped to this range (a 15 m route in a 7 m corridor gets 2-3, a 60 m route in a
    20 m hall 14-20; placement may leave a crowded draw with fewer)."""
    shape_probabilities: tuple[float, float, float, float, float] = (0.45, 0.20, 0.15, 0.10, 0.10)
    """Probabilities of hex_prism, box, cylinder, sphere, door per obstacle (at most `max_doors` doors): prisms
    the commonest, every shape often enough to be learnt."""
    max_doors: int = 1
    """Doors per scene at most: a door spans the container, two would leave little room between them."""
    cube_probability: float = 0.5
    """Share of boxes that are cubes floating at route height; the others are standing pillars."""
    size_range_m: tuple[float, float] = (1.0, 3.5)
    """Obstacle size, drawn uniformly (prism corner-to-corner diameter, box edge, cylinder and sphere
    diameter): from 1 m poles to 3.5 m blocks; a narrow container caps it (`passage_margin_m`)."""
    passage_margin_m: float = 0.2
    """An obstacle's bounding radius is at most the half-width of the band `wall_clearance_m` leaves, less
    `clearance_m` and this: a detour past an obstacle on the route always fits beside it, even at 7 m."""
    blocking_probability: float = 0.75
    """Chance that an obstacle stands on the straight route (the rest flank it)."""
    min_blocking_obstacles: int = 1
    """At least this many obstacles block the straight route (the first ones drawn are forced to)."""
    blocking_offset_fraction: float = 0.8
    """A blocker's centre is at most this fraction of its inscribed radius off the route: the route hits it."""
    flank_offset_fraction_range: tuple[float, float] = (0.25, 0.7)
    """|y| of a flanking obstacle's centre (either side), as a fraction of the container's half-width, drawn
    uniformly: beside the route to near the wall, where it narrows the detours in any width."""
    min_gap_m: float = 0.4
    """Least gap between two obstacles' bounding circles: they never overlap (the flyability check does the rest)."""
    end_clearance_m: float = 2.0
    """Least gap between an obstacle's bounding circle and the route start or goal (room to react)."""
    door_gap_m: float = 1.5
    """Least x gap between a door panel and another obstacle's bounding circle: short enough that a detour may
    end just before a door whose opening is off the route (under a second at cruise speed to turn towards
    it); the flyability check keeps it passable."""
    door_thickness_m: float = 0.3
    """Door panel thickness: a thin wall, much thinner than any other obstacle."""
    door_opening_width_range_m: tuple[float, float] = (2.5, 4.0)
    """Door opening width, drawn uniformly: from a tight 2.5 m, which leaves 0.3 m each side beyond
    `clearance_m`, to 4 m; capped at the band `wall_clearance_m` leaves, so it fits in a narrow container."""
    door_opening_height_range_m: tuple[float, float] = (3.0, 4.0)
    """Door opening height, drawn uniformly: more than twice `clearance_m` plus `vertical_jitter_m`, so the
    route altitude is inside the opening with the clearance to sill and lintel; at most 4 m, so that the
    opening fits between the floor and the ceiling at the lowest route and ceiling clearances."""
    door_opening_min_offset_m: float = 0.3
    """Least |y| of the opening's edge nearest the route: the opening is off the route, on either side; its
    edge is drawn uniformly between this and where the opening's far edge meets the band
    `wall_clearance_m` leaves (in a corridor too narrow for that, the far edge is at the band's edge and the
    near edge crosses the route: the door narrows the corridor)."""
    screened_door_probability: float = 0.0
    """Chance that a scene starts with a screened door: a door with a blocking prism, cylinder or pillar
    standing just before it, so that half the time the detour leaves the vehicle on the far side of the
    opening and it must cross behind the screen to reach it; 0: never."""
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
        for name in ("width_range_m", "height_range_m", "route_altitude_range_m", "route_length_range_m",
                     "obstacles_per_100_m2_range", "obstacle_count_range", "size_range_m",
                     "flank_offset_fraction_range", "door_opening_width_range_m", "door_opening_height_range_m",
                     "screen_extra_gap_range_m"):
            a, b = getattr(self, name)
            if not 0 <= a <= b:
                raise ValueError(f"SceneGenConfig.{name} = {(a, b)!r}: give (min, max) with 0 <= min <= max")
        if not self.route_length_range_m[0] > self.goal_radius_m:
            raise ValueError(f"SceneGenConfig.route_length_range_m = {self.route_length_range_m!r}: the shortest "
                             f"route must be longer than goal_radius_m = {self.goal_radius_m}")
        fence_m = GEOFENCE_MARGIN_M + ROUTE_FENCE_CLEARANCE_M  # the route's least distance to a wall or ceiling
        jx, jy, jz = self.start_jitter_m
        if self.route_end_offset_m - jx < fence_m:
            raise ValueError(f"SceneGenConfig.route_end_offset_m = {self.route_end_offset_m!r}: the start (less "
                             f"its x jitter) must keep {fence_m} m from the start wall, inside the geofence")
        room_m = self.width_range_m[0] / 2 - jy  # from the widest jittered start to the wall
        if room_m < fence_m or room_m <= max(self.wall_clearance_m, self.clearance_m):
            raise ValueError(f"SceneGenConfig.width_range_m = {self.width_range_m!r}: the narrowest container "
                             f"leaves no room beside the jittered start inside the geofence and wall_clearance_m")
        if _max_bounding_radius_m(self, self.width_range_m[0]) < self.size_range_m[0] / 2:
            raise ValueError(f"SceneGenConfig.width_range_m = {self.width_range_m!r}: in the narrowest container "
                             f"an obstacle of the smallest size leaves no detour (passage_margin_m, clearance_m)")
        if self.ceiling_clearance_m - jz < fence_m:
            raise ValueError(f"SceneGenConfig.ceiling_clearance_m = {self.ceiling_clearance_m!r}: the start (with "
                             f"its z jitter) must keep {fence_m} m below the ceiling, inside the geofence")
        if not 0.0 < self.route_altitude_range_m[0] <= self.height_range_m[0] - self.ceiling_clearance_m:
            raise ValueError(f"SceneGenConfig.route_altitude_range_m = {self.route_altitude_range_m!r}: the lowest "
                             f"altitude must be above the floor and at most the lowest height less "
                             f"ceiling_clearance_m ({self.height_range_m[0] - self.ceiling_clearance_m} m)")
        probs = self.shape_probabilities
        if len(probs) != len(_SHAPE_NAMES) or min(probs) < 0 or not math.isclose(sum(probs), 1.0):
            raise ValueError(f"SceneGenConfig.shape_probabilities = {probs!r}: give {len(_SHAPE_NAMES)} numbers "
                             f">= 0 ({', '.join(_SHAPE_NAMES)}) that sum to 1")
        if self.size_range_m[0] <= 0 or self.grid_m <= 0 or self.max_attempts < 1:
            raise ValueError("SceneGenConfig: size_range_m, grid_m and max_attempts must be positive")
        if self.passage_margin_m < 0:
            raise ValueError(f"SceneGenConfig.passage_margin_m = {self.passage_margin_m!r}: must be >= 0 (an "
                             f"obstacle on the route always leaves a detour beside it)")
        reach_m = self.size_range_m[1] / 2 + self.vertical_jitter_m  # a cube or sphere's extent off the route
        if reach_m >= min(self.route_altitude_range_m[0], self.ceiling_clearance_m):
            raise ValueError(f"SceneGenConfig.size_range_m = {self.size_range_m!r}: a cube or sphere at route "
                             f"height (+- vertical_jitter_m) would reach the floor or the ceiling")
        if not 0.0 <= self.screened_door_probability <= 1.0:
            raise ValueError(f"SceneGenConfig.screened_door_probability = {self.screened_door_probability!r}: "
                             f"must be a probability in [0, 1]")
        if self.door_opening_width_range_m[0] <= 2 * self.clearance_m:
            raise ValueError(f"SceneGenConfig.door_opening_width_range_m = {self.door_opening_width_range_m!r}: "
                             f"the narrowest opening must exceed twice clearance_m = {2 * self.clearance_m} m")
        low, high = self.door_opening_height_range_m
        if low <= 2 * (self.clearance_m + self.vertical_jitter_m) or \
                high > 2 * (min(self.route_altitude_range_m[0], self.ceiling_clearance_m) - self.vertical_jitter_m):
            raise ValueError(f"SceneGenConfig.door_opening_height_range_m = {self.door_opening_height_range_m!r}: "
                             f"the lowest opening must exceed twice clearance_m plus vertical_jitter_m, the highest "
                             f"fit between floor and ceiling at the lowest route and ceiling clearances")

    @property
    def max_length_m(self) -> float:
        """Length of the longest container this config draws."""
        return self.route_length_range_m[1] + 2 * self.route_end_offset_m

    @property
    def max_diagonal_m(self) -> float:
        """Diagonal of the largest container this config draws (a fixed bound for distance observations)."""
        return math.hypot(self.max_length_m, self.width_range_m[1], self.height_range_m[1])


class SceneGenError(RuntimeError):
    """No flyable scene came out of `max_attempts` draws: the config asks for more than fits."""


def generate_mission(rng: np.random.Generator, config: SceneGenConfig | None = None) -> Mission:
    """Draw a validated, flyable mission from `rng` (see the module docstring); deterministic under its state.

    The container and route altitude are drawn once; the obstacles are drawn again until the scene is flyable.
    Raises `SceneGenError` if `config.max_attempts` draws all fail the flyability check.
    """
    config = config if config is not None else SceneGenConfig()
    box = _draw_box(rng, config)  # kept over the attempts: the containers follow their ranges exactly
    for _ in range(config.max_attempts):
        mission = Mission.model_validate(_draw_mission_data(rng, config, box))
        if is_flyable(mission, config):
            return mission
    raise SceneGenError(f"generate_mission: no flyable scene in {config.max_attempts} draws of obstacles in a "
                        f"{box.length_m:.1f} x {box.width_m:.1f} x {box.height_m:.1f} m container; lower "
                        f"obstacles_per_100_m2_range or size_range_m, or widen width_range_m")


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
@dataclass(frozen=True)
class _Box:
    """The drawn container and route altitude of one draw."""

    length_m: float
    width_m: float
    height_m: float
    z_m: float


def _max_bounding_radius_m(cfg: SceneGenConfig, width_m: float) -> float:
    """The largest bounding radius of an obstacle in a container this wide: a detour beside it still fits."""
    return width_m / 2 - cfg.wall_clearance_m - cfg.clearance_m - cfg.passage_margin_m


def _draw_box(rng: np.random.Generator, cfg: SceneGenConfig) -> _Box:
    """The container (its length from the route's) and the route altitude in it."""
    width_m = float(rng.uniform(*cfg.width_range_m))
    height_m = float(rng.uniform(*cfg.height_range_m))
    z_low, z_high = cfg.route_altitude_range_m
    z = float(rng.uniform(z_low, max(z_low, min(z_high, height_m - cfg.ceiling_clearance_m))))
    route_length_m = float(rng.uniform(*cfg.route_length_range_m))
    return _Box(route_length_m + 2 * cfg.route_end_offset_m, width_m, height_m, z)


def _draw_mission_data(rng: np.random.Generator, cfg: SceneGenConfig, box: _Box) -> dict[str, Any]:
    """One draw of the mission's obstacles in `box`, with its fields (not yet checked for flyability)."""
    length_m, width_m, height_m, z = box.length_m, box.width_m, box.height_m, box.z_m
    start = (cfg.route_end_offset_m, 0.0, z)
    goal = (length_m - cfg.route_end_offset_m, 0.0, z)
    route_length_m = goal[0] - start[0]
    density = rng.uniform(*cfg.obstacles_per_100_m2_range)
    lo, hi = cfg.obstacle_count_range
    count = int(np.clip(round(density * route_length_m * width_m / 100.0), lo, hi))

    placed: list[tuple[float, float, float, bool]] = []  # x, y, bounding radius, is_door
    obstacles: list[dict[str, Any]] = []
    doors = 0
    # Drawn only when on, so that scenes of the default config keep their seeds' layouts.
    if cfg.screened_door_probability > 0 and rng.random() < cfg.screened_door_probability:
        doors = _place_screened_door(rng, cfg, box, start, goal, placed, obstacles)
    # Placement by rejection: a few tries per obstacle; a crowded draw simply ends with fewer obstacles.
    for n in range(len(obstacles), count):
        for _ in range(20):
            shape = _SHAPE_NAMES[int(rng.choice(len(_SHAPE_NAMES), p=cfg.shape_probabilities))]
            if shape == "door" and doors >= cfg.max_doors:
                shape = "hex_prism"
            x = float(rng.uniform(start[0], goal[0]))
            if shape == "door":
                candidate = _door(rng, cfg, box, x)
                fits = _door_fits(cfg, x, placed, start[0], goal[0])
                item = (x, 0.0, 0.0, True)
            else:
                blocking = n < cfg.min_blocking_obstacles or rng.random() < cfg.blocking_probability
                candidate, y, radius = _solid(rng, cfg, box, shape, x, blocking)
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
        "description": f"Generated scene - {length_m:.1f} x {width_m:.1f} x {height_m:.1f} m container, "
                       f"{route_length_m:.1f} m route at {z:.1f} m, {len(obstacles)} obstacles ({kinds}).",
        "container": {"length_m": length_m, "width_m": width_m, "height_m": height_m},
        "route": {"start": start, "goal": goal, "goal_radius_m": cfg.goal_radius_m},
        "obstacles": obstacles,
        "trials": {"start_jitter_m": cfg.start_jitter_m,
                   "time_limit_s": cfg.time_limit_base_s + cfg.time_limit_per_route_m_s * route_length_m},
    }


def _solid(rng: np.random.Generator, cfg: SceneGenConfig, box: _Box, shape: str, x: float, blocking: bool) \
        -> tuple[dict[str, Any], float, float]:
    """A prism, box, cylinder or sphere at x: its fields, its centre's y and its bounding-circle radius.

    Its size is scaled down, if need be, to `_max_bounding_radius_m` of the container's width.
    """
    size = float(rng.uniform(*cfg.size_range_m))
    yaw = float(rng.uniform(0.0, 90.0))
    cube = shape == "box" and rng.random() < cfg.cube_probability
    depth = float(rng.uniform(*cfg.size_range_m)) if shape == "box" and not cube else size
    if shape == "hex_prism":
        inner, outer = size * _HEX_INNER_RATIO / 2, size / 2
    elif shape == "box":
        inner, outer = min(size, depth) / 2, math.hypot(size, depth) / 2
    else:
        inner = outer = size / 2
    scale = min(1.0, _max_bounding_radius_m(cfg, box.width_m) / outer)
    size, depth, inner, outer = size * scale, depth * scale, inner * scale, outer * scale
    if blocking:
        y = float(rng.uniform(-1.0, 1.0)) * cfg.blocking_offset_fraction * inner
    else:
        y = float(rng.choice((-1.0, 1.0)) * rng.uniform(*cfg.flank_offset_fraction_range) * box.width_m / 2)
    dz = float(rng.uniform(-cfg.vertical_jitter_m, cfg.vertical_jitter_m))
    if shape == "hex_prism":
        fields = {"center": (x, y), "diameter_m": size, "height_m": box.height_m, "yaw_deg": yaw % 60.0}
    elif cube:
        fields = {"center": (x, y, box.z_m + dz), "size_m": (size, size, size), "yaw_deg": yaw}
    elif shape == "box":
        fields = {"center": (x, y, box.height_m / 2), "size_m": (depth, size, box.height_m), "yaw_deg": yaw}
    elif shape == "cylinder":
        fields = {"center": (x, y), "radius_m": size / 2, "height_m": box.height_m}
    else:
        fields = {"center": (x, y, box.z_m + dz), "radius_m": size / 2}
    return {"shape": shape, **fields}, y, outer


def _door(rng: np.random.Generator, cfg: SceneGenConfig, box: _Box, x: float) -> dict[str, Any]:
    """A panel across the container at x whose opening, at route altitude, lies beside the route."""
    half_room = box.width_m / 2 - cfg.wall_clearance_m  # the opening stays reachable inside the fence
    width = min(float(rng.uniform(*cfg.door_opening_width_range_m)), 2 * half_room)
    height = float(rng.uniform(*cfg.door_opening_height_range_m))
    far_edge = max(cfg.door_opening_min_offset_m, half_room - width)
    edge = float(rng.uniform(cfg.door_opening_min_offset_m, far_edge))
    centre = min(edge + width / 2, half_room - width / 2)  # its far edge at most at the band's edge
    offset = float(rng.choice((-1.0, 1.0))) * centre
    dz = float(rng.uniform(-cfg.vertical_jitter_m, cfg.vertical_jitter_m))
    bottom = box.z_m + dz - height / 2
    return {"shape": "door", "center": (x, 0.0), "yaw_deg": 0.0, "width_m": box.width_m,
            "height_m": box.height_m, "thickness_m": cfg.door_thickness_m,
            "opening": {"width_m": width, "height_m": height, "bottom_m": bottom, "offset_m": offset}}


def _place_screened_door(rng: np.random.Generator, cfg: SceneGenConfig, box: _Box, start: tuple[float, ...],
                         goal: tuple[float, ...], placed: list[tuple[float, float, float, bool]],
                         obstacles: list[dict[str, Any]]) -> int:
    """Place a door and a blocking solid just before it (appended to placed and obstacles); the doors placed."""
    half_t = cfg.door_thickness_m / 2
    for _ in range(20):
        door_x = float(rng.uniform(start[0], goal[0]))
        if not _door_fits(cfg, door_x, placed, start[0], goal[0]):
            continue
        shape = ("hex_prism", "cylinder", "box")[int(rng.integers(3))]
        screen, y, radius = _solid(rng, cfg, box, shape, 0.0, blocking=True)
        if shape == "box" and screen["size_m"][2] < box.height_m:
            continue  # a floating cube can be flown under or over; a screen stands floor to ceiling
        x = door_x - half_t - cfg.door_gap_m - radius - float(rng.uniform(*cfg.screen_extra_gap_range_m))
        if not _solid_fits(cfg, x, y, radius, placed, start, goal):
            continue
        screen["center"] = (x, *screen["center"][1:])
        obstacles += [screen, _door(rng, cfg, box, door_x)]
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
