"""Exact geometry of a mission's scene: signed distance, nearest point, collision and ray casting.

`Scene.from_mission(mission)` compiles the obstacles of a mission into flat arrays of primitives (mission
frame, metres):

* hexagonal prisms -> convex 6-gon prisms over [0, height];
* boxes -> convex 4-gon prisms over [z - size_z/2, z + size_z/2];
* doors -> up to four 4-gon prisms around the opening (their union is the door), plus the panel and the
  opening box, which give the exact signed distance inside the door;
* cylinders -> vertical cylinders over [0, height]; spheres -> spheres;
* the container -> an axis-aligned box whose inside is free space: its walls, floor and ceiling are
  obstacles.

All answers are closed-form (exact convex-polygon distance and extrusion, slab / quadratic ray hits), not
sampled. The kernels are in `sim.world._raycast` (numba); the depth renderer (`sim.world.render`) uses the same arrays.

Sign convention of distances: positive in free space, zero on a surface, negative inside an obstacle or
outside the container. In free space the distance is exact. Inside an obstacle it is minus the depth
below that obstacle's own surface (obstacles that overlap or stand on the floor are not merged).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from sim.world import _raycast as rk
from sim.world.mission_model import Box, Cylinder, Door, HexPrism, Mission, Sphere

CONTAINER_INDEX = rk.CONTAINER_INDEX
MAX_POLYGON_SIDES = rk.MAX_POLYGON_SIDES
# Door parts thinner than this (an opening flush with the panel's edge, sill or top) are left out.
MIN_PART_SIZE_M = 1e-9


def _rectangle(cx: float, cy: float, x0: float, x1: float, y0: float, y1: float, yaw_rad: float) -> np.ndarray:
    """CCW corners of the local rectangle [x0, x1] x [y0, y1], rotated by yaw about (cx, cy)."""
    local = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
    return _place(local, cx, cy, yaw_rad)


def _place(local: np.ndarray, cx: float, cy: float, yaw_rad: float) -> np.ndarray:
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    rot = np.array([[c, -s], [s, c]])
    return local @ rot.T + np.array([cx, cy])


def _hexagon(cx: float, cy: float, diameter_m: float, yaw_rad: float) -> np.ndarray:
    """CCW corners of a regular hexagon, across-corners diameter; yaw 0 puts a corner on +x."""
    angles = np.arange(6) * (math.pi / 3.0)
    local = 0.5 * diameter_m * np.stack([np.cos(angles), np.sin(angles)], axis=1)
    return _place(local, cx, cy, yaw_rad)


def _edge_planes(verts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Outward unit normals and offsets (n . p <= offset inside) of a CCW convex polygon's edges."""
    edges = np.roll(verts, -1, axis=0) - verts
    normals = np.stack([edges[:, 1], -edges[:, 0]], axis=1)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    offsets = np.einsum("ij,ij->i", normals, verts)
    return normals, offsets


class Scene:
    """A mission's obstacles and container as exact primitives; see the module docstring.

    Build with `Scene.from_mission`. The record arrays (`prisms`, `doors`, `cylinders`, `spheres`; dtypes
    in `sim.world._raycast`) and `container_box` are read-only; the depth renderer reads them too.
    """

    def __init__(self, mission: Mission) -> None:
        self.mission = mission
        c = mission.container
        self.container_box = np.array([[0.0, -c.width_m / 2, 0.0], [c.length_m, c.width_m / 2, c.height_m]])
        prisms: list[tuple[np.ndarray, float, float, int, int]] = []  # verts, z0, z1, obstacle, role
        cylinders: list[tuple[float, float, float, float, float, int]] = []
        spheres: list[tuple[float, float, float, float, int]] = []
        doors: list[tuple[int, int, int, int, int]] = []
        for index, ob in enumerate(mission.obstacles):
            if isinstance(ob, HexPrism):
                verts = _hexagon(ob.center[0], ob.center[1], ob.diameter_m, math.radians(ob.yaw_deg))
                prisms.append((verts, 0.0, ob.height_m, index, rk.ROLE_SOLID))
            elif isinstance(ob, Box):
                sx, sy, sz = ob.size_m
                verts = _rectangle(ob.center[0], ob.center[1], -sx / 2, sx / 2, -sy / 2, sy / 2,
                                   math.radians(ob.yaw_deg))
                prisms.append((verts, ob.center[2] - sz / 2, ob.center[2] + sz / 2, index, rk.ROLE_SOLID))
            elif isinstance(ob, Cylinder):
                cylinders.append((ob.center[0], ob.center[1], ob.radius_m, 0.0, ob.height_m, index))
            elif isinstance(ob, Sphere):
                spheres.append((*ob.center, ob.radius_m, index))
            elif isinstance(ob, Door):
                doors.append(_add_door(prisms, ob, index))
            else:  # pragma: no cover - the mission model admits only the shapes above
                raise TypeError(f"obstacles[{index}]: shape {type(ob).__name__} is not supported by Scene")

        self.prisms = np.zeros(len(prisms), dtype=rk.PRISM_DTYPE)
        for i, (verts, z0, z1, obstacle, role) in enumerate(prisms):
            normals, offsets = _edge_planes(verts)
            k = len(verts)
            rec = self.prisms[i]
            rec["verts"][:k] = verts
            rec["normals"][:k] = normals
            rec["offsets"][:k] = offsets
            rec["nfaces"] = k
            rec["z0"], rec["z1"] = z0, z1
            rec["obstacle"], rec["role"] = obstacle, role
        self.doors = np.array(doors, dtype=rk.DOOR_DTYPE)
        self.cylinders = np.array(cylinders, dtype=rk.CYLINDER_DTYPE)
        self.spheres = np.array(spheres, dtype=rk.SPHERE_DTYPE)
        for array in (self.container_box, self.prisms, self.doors, self.cylinders, self.spheres):
            array.setflags(write=False)

    @classmethod
    def from_mission(cls, mission: Mission) -> Scene:
        """Compile a validated mission's container and obstacles into exact primitives."""
        return cls(mission)

    # ------------------------------------------------------------------------------------------------------
    # Queries (mission frame, metres)
    # ------------------------------------------------------------------------------------------------------

    def _point_query(self, point: ArrayLike) -> tuple[float, int, float, float, float]:
        px, py, pz = _as_point(point)
        return rk.point_query(px, py, pz, self.container_box, self.prisms, self.doors, self.cylinders,
                              self.spheres)

    def distance(self, point: ArrayLike) -> float:
        """Exact signed distance from `point` (x, y, z) to the nearest obstacle surface or wall.

        Positive in free space, negative inside an obstacle or outside the container.
        """
        px, py, pz = _as_point(point)
        return rk.point_distance(px, py, pz, self.container_box, self.prisms, self.doors, self.cylinders,
                                 self.spheres)

    def distance_and_obstacle(self, point: ArrayLike) -> tuple[float, int]:
        """Signed distance and the index into `mission.obstacles` of the nearest one (-1: the container)."""
        d, index, _, _, _ = self._point_query(point)
        return d, index

    def nearest_point(self, point: ArrayLike) -> NDArray[np.float64]:
        """The closest surface point (3,) of the nearest obstacle or wall; it lies `abs(distance)` away."""
        _, _, qx, qy, qz = self._point_query(point)
        return np.array([qx, qy, qz])

    def collides(self, point: ArrayLike, radius_m: float) -> bool:
        """Does a sphere of `radius_m` centred at `point` touch or cross any obstacle or wall?"""
        if not (math.isfinite(radius_m) and radius_m >= 0.0):
            raise ValueError(f"collides: radius_m = {radius_m!r} must be a finite number >= 0 (metres)")
        return self.distance(point) <= radius_m

    def query(self, points: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.float64]]:
        """Batched query of points (N, 3): signed distances (N,), obstacle indices (N,; -1 = container) and
        closest surface points (N, 3)."""
        pts = _as_points(points, "points")
        n = pts.shape[0]
        out_d = np.empty(n)
        out_i = np.empty(n, dtype=np.int64)
        out_q = np.empty((n, 3))
        rk.batch_query(pts, self.container_box, self.prisms, self.doors, self.cylinders, self.spheres, out_d,
                       out_i, out_q)
        return out_d, out_i, out_q

    def distances(self, points: ArrayLike) -> NDArray[np.float64]:
        """Signed distances (N,) of points (N, 3); see `distance`."""
        return self.query(points)[0]

    def raycast(self, origins: ArrayLike, directions: ArrayLike, max_range_m: float) -> NDArray[np.float64]:
        """Distance along each unit direction to the first obstacle or wall surface.

        `origins`, `directions`: (N, 3) or (3,), mission frame; directions must be unit vectors. Returns
        (N,) distances in metres: `inf` where nothing is hit within `max_range_m`, 0 for a ray that starts
        inside an obstacle or outside the container.
        """
        o = _as_points(origins, "origins")
        d = _as_points(directions, "directions")
        if o.shape != d.shape:
            raise ValueError(f"raycast: origins {o.shape} and directions {d.shape} must have the same shape")
        norms = np.linalg.norm(d, axis=1)
        if norms.size and not np.allclose(norms, 1.0, rtol=0.0, atol=1e-6):
            bad = int(np.argmax(np.abs(norms - 1.0)))
            raise ValueError(f"raycast: directions[{bad}] has length {norms[bad]:.6g}; give unit vectors")
        if not (math.isfinite(max_range_m) and max_range_m > 0.0):
            raise ValueError(f"raycast: max_range_m = {max_range_m!r} must be a finite number > 0 (metres)")
        out = np.empty(o.shape[0])
        rk.batch_raycast(o, d, float(max_range_m), self.container_box, self.prisms, self.cylinders,
                         self.spheres, out)
        return out


def _add_door(prisms: list, door: Door, index: int) -> tuple[int, int, int, int, int]:
    """Append a door's parts (contiguous), then its panel and opening boxes; return its `DOOR_DTYPE` row."""
    cx, cy = door.center
    yaw = math.radians(door.yaw_deg)
    half_t = door.thickness_m / 2
    half_w = door.width_m / 2
    o = door.opening
    u0 = o.offset_m - o.width_m / 2  # the opening's extent along the panel (local +y)
    u1 = o.offset_m + o.width_m / 2
    z0 = o.bottom_m
    z1 = o.bottom_m + o.height_m
    # (u range, z range) of each part: beside the opening at full height, below it and above it.
    parts = [((-half_w, u0), (0.0, door.height_m)), ((u1, half_w), (0.0, door.height_m)),
             ((u0, u1), (0.0, z0)), ((u0, u1), (z1, door.height_m))]
    first = len(prisms)
    for (a, b), (za, zb) in parts:
        if b - a > MIN_PART_SIZE_M and zb - za > MIN_PART_SIZE_M:
            prisms.append((_rectangle(cx, cy, -half_t, half_t, a, b, yaw), za, zb, index, rk.ROLE_DOOR_PART))
    count = len(prisms) - first
    prisms.append((_rectangle(cx, cy, -half_t, half_t, -half_w, half_w, yaw), 0.0, door.height_m, index,
                   rk.ROLE_DOOR_PANEL))
    prisms.append((_rectangle(cx, cy, -half_t, half_t, u0, u1, yaw), z0, z1, index, rk.ROLE_DOOR_OPENING))
    return len(prisms) - 2, len(prisms) - 1, first, count, index


def _as_point(point: ArrayLike) -> tuple[float, float, float]:
    try:
        px, py, pz = (float(c) for c in np.asarray(point, dtype=np.float64).reshape(3))
    except (TypeError, ValueError):
        raise ValueError(f"point: expected 3 numbers (x, y, z), got {point!r}") from None
    if not (math.isfinite(px) and math.isfinite(py) and math.isfinite(pz)):
        raise ValueError(f"point: {point!r} contains NaN or infinite values")
    return px, py, pz


def _as_points(values: ArrayLike, name: str) -> NDArray[np.float64]:
    a = np.asarray(values, dtype=np.float64)
    if a.ndim == 1:
        a = a[None, :]
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name}: expected shape (3,) or (N, 3), got {np.shape(values)}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: contains NaN or infinite values")
    return np.ascontiguousarray(a)
