"""Numba kernels behind `sim.world.geometry.Scene`: exact signed distances, closest points and ray hits.

The scene is a flat set of primitives in the mission frame (see `sim.world.geometry` for how obstacles are
compiled into them), held in numpy record arrays with the dtypes below:

* convex vertical prisms (`PRISM_DTYPE`): a convex polygon (CCW vertices, outward unit edge normals,
  offsets so that ``n . p <= offset`` inside) extruded over [z0, z1] -- hexagonal prisms, boxes, door parts;
* vertical cylinders over [z0, z1] (`CYLINDER_DTYPE`); spheres (`SPHERE_DTYPE`);
* doors (`DOOR_DTYPE`): which prisms are a door's parts, panel and opening;
* the container, an axis-aligned box ``[[x0, y0, z0], [x1, y1, z1]]`` whose *inside* is free space.

Every formula here is exact (closed form), not sampled. All kernels are compiled with ``cache=True`` so
that a test run pays the JIT cost once per machine.

Why the kernels stay in one module of about 700 lines: numba's on-disk cache judges a compiled function
by its own source file only, so a kernel calling a kernel of another file would keep running a stale copy
of it after that file changed. The shapes' distance and ray formulas call each other (the renderer's kernel
calls all of them), so they share one file and one cache.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# A convex prism in the scene has at most this many sides (hexagons).
MAX_POLYGON_SIDES = 6

# Roles of a prism in the prism table. Door parts are raycast (their union is the door) but a door's
# signed distance inside its material comes from its panel and opening boxes, which are never raycast.
ROLE_SOLID = 0
ROLE_DOOR_PART = 1
ROLE_DOOR_PANEL = 2
ROLE_DOOR_OPENING = 3

# Obstacle index reported for the container's walls, floor and ceiling.
CONTAINER_INDEX = -1

PRISM_DTYPE = np.dtype(
    [
        ("verts", np.float64, (MAX_POLYGON_SIDES, 2)),
        ("normals", np.float64, (MAX_POLYGON_SIDES, 2)),
        ("offsets", np.float64, (MAX_POLYGON_SIDES,)),
        ("nfaces", np.int64),
        ("z0", np.float64),
        ("z1", np.float64),
        ("obstacle", np.int64),
        ("role", np.int64),
    ],
    align=True,
)
CYLINDER_DTYPE = np.dtype(
    [("cx", np.float64), ("cy", np.float64), ("radius", np.float64), ("z0", np.float64), ("z1", np.float64),
     ("obstacle", np.int64)],
    align=True,
)
SPHERE_DTYPE = np.dtype(
    [("cx", np.float64), ("cy", np.float64), ("cz", np.float64), ("radius", np.float64), ("obstacle", np.int64)],
    align=True,
)
DOOR_DTYPE = np.dtype(
    [("panel", np.int64), ("opening", np.int64), ("first_part", np.int64), ("part_count", np.int64),
     ("obstacle", np.int64)],
    align=True,
)

_INF = np.inf

# Kernels that divide use numpy's error model (x / 0 is inf, not ZeroDivisionError): the ray formulas rely on
# IEEE infinities, and a division that can raise blocks LLVM's vectorisation.
_fast = njit(cache=True, error_model="numpy")


# ----------------------------------------------------------------------------------------------------------
# Signed distance and closest point of single primitives. Each returns (sd, qx, qy, qz): the signed distance
# (negative inside) and the closest point on the primitive's surface.
# ----------------------------------------------------------------------------------------------------------


@njit(cache=True, inline="always")
def _extrude(px, py, pz, sd2, qx, qy, z0, z1):
    """Combine a 2D signed distance (closest boundary point qx, qy) with a z range into the 3D answer."""
    below = z0 - pz
    above = pz - z1
    dz = below if below > above else above
    zc = z0 if below > above else z1  # nearest cap
    if sd2 > 0.0 and dz > 0.0:
        return math.sqrt(sd2 * sd2 + dz * dz), qx, qy, zc
    if sd2 > 0.0:
        return sd2, qx, qy, pz
    if dz > 0.0:
        return dz, px, py, zc
    # Inside: the nearest face is the nearer of the side walls and the caps.
    if sd2 > dz:
        return sd2, qx, qy, pz
    return dz, px, py, zc


@njit(cache=True)
def sd_prism(px, py, pz, prism):
    """Signed distance and closest surface point of a convex vertical prism (a `PRISM_DTYPE` record)."""
    verts = prism.verts
    normals = prism.normals
    offsets = prism.offsets
    nfaces = prism.nfaces
    # Largest signed distance to a supporting line: for a convex polygon this is exact inside.
    smax = -_INF
    kmax = 0
    for k in range(nfaces):
        s = normals[k, 0] * px + normals[k, 1] * py - offsets[k]
        if s > smax:
            smax = s
            kmax = k
    if smax <= 0.0:
        qx = px - smax * normals[kmax, 0]
        qy = py - smax * normals[kmax, 1]
        return _extrude(px, py, pz, smax, qx, qy, prism.z0, prism.z1)
    # Outside: distance to the nearest edge segment.
    best2 = _INF
    qx = px
    qy = py
    for k in range(nfaces):
        ax = verts[k, 0]
        ay = verts[k, 1]
        k1 = k + 1 if k + 1 < nfaces else 0
        ex = verts[k1, 0] - ax
        ey = verts[k1, 1] - ay
        u = ((px - ax) * ex + (py - ay) * ey) / (ex * ex + ey * ey)
        u = 0.0 if u < 0.0 else (1.0 if u > 1.0 else u)
        cx = ax + u * ex
        cy = ay + u * ey
        d2 = (px - cx) * (px - cx) + (py - cy) * (py - cy)
        if d2 < best2:
            best2 = d2
            qx = cx
            qy = cy
    return _extrude(px, py, pz, math.sqrt(best2), qx, qy, prism.z0, prism.z1)


@njit(cache=True)
def sd_cylinder(px, py, pz, cyl):
    """Signed distance and closest surface point of a vertical cylinder (a `CYLINDER_DTYPE` record)."""
    wx = px - cyl.cx
    wy = py - cyl.cy
    rho = math.sqrt(wx * wx + wy * wy)
    r = cyl.radius
    if rho > 0.0:
        qx = cyl.cx + r * wx / rho
        qy = cyl.cy + r * wy / rho
    else:  # on the axis every side point is nearest; pick +x
        qx = cyl.cx + r
        qy = cyl.cy
    return _extrude(px, py, pz, rho - r, qx, qy, cyl.z0, cyl.z1)


@njit(cache=True)
def sd_sphere(px, py, pz, sph):
    """Signed distance and closest surface point of a sphere (a `SPHERE_DTYPE` record)."""
    wx = px - sph.cx
    wy = py - sph.cy
    wz = pz - sph.cz
    rho = math.sqrt(wx * wx + wy * wy + wz * wz)
    r = sph.radius
    if rho > 0.0:
        s = r / rho
        return rho - r, sph.cx + s * wx, sph.cy + s * wy, sph.cz + s * wz
    return -r, sph.cx + r, sph.cy, sph.cz


@njit(cache=True)
def sd_container(px, py, pz, box):
    """Signed distance to the container's walls: positive inside the box (free space), negative outside."""
    p = (px, py, pz)
    inside = True
    for a in range(3):
        if p[a] < box[0, a] or p[a] > box[1, a]:
            inside = False
    if inside:
        best = _INF
        axis = 0
        face = 0.0
        for a in range(3):
            dl = p[a] - box[0, a]
            dh = box[1, a] - p[a]
            if dl < best:
                best, axis, face = dl, a, box[0, a]
            if dh < best:
                best, axis, face = dh, a, box[1, a]
        return best, face if axis == 0 else px, face if axis == 1 else py, face if axis == 2 else pz
    qx = min(max(px, box[0, 0]), box[1, 0])
    qy = min(max(py, box[0, 1]), box[1, 1])
    qz = min(max(pz, box[0, 2]), box[1, 2])
    return -math.sqrt((px - qx) ** 2 + (py - qy) ** 2 + (pz - qz) ** 2), qx, qy, qz


@njit(cache=True)
def sd_door(px, py, pz, door, prisms):
    """Exact signed distance and closest point of a door (a `DOOR_DTYPE` record): a panel with a hole.

    Outside the door, the distance to the union of its parts (boxes) is the minimum over the parts.
    Inside it, the distance to free space is the nearer of the panel's outside and the hole:
    sd = max(sd_panel, -sd_opening), which is exact, unlike the minimum over the parts near their seams.
    """
    sp, pqx, pqy, pqz = sd_prism(px, py, pz, prisms[door.panel])
    so, oqx, oqy, oqz = sd_prism(px, py, pz, prisms[door.opening])
    if sp < 0.0 and so > 0.0:  # inside the material
        if sp > -so:
            return sp, pqx, pqy, pqz
        return -so, oqx, oqy, oqz
    best = _INF
    qx = px
    qy = py
    qz = pz
    for i in range(door.first_part, door.first_part + door.part_count):
        d, cx, cy, cz = sd_prism(px, py, pz, prisms[i])
        if d < best:
            best, qx, qy, qz = d, cx, cy, cz
    return best, qx, qy, qz


@njit(cache=True)
def point_query(px, py, pz, box, prisms, doors, cylinders, spheres):
    """Signed distance to the nearest obstacle or wall, its obstacle index and the closest surface point.

    The minimum over obstacles of their own exact signed distances: exact in free space; inside an
    obstacle it is minus the depth below that obstacle's own surface. Returns (sd, index, qx, qy, qz).
    """
    best, qx, qy, qz = sd_container(px, py, pz, box)
    obstacle = CONTAINER_INDEX
    for i in range(prisms.shape[0]):
        if prisms[i].role != ROLE_SOLID:
            continue
        d, cx, cy, cz = sd_prism(px, py, pz, prisms[i])
        if d < best:
            best, qx, qy, qz, obstacle = d, cx, cy, cz, prisms[i].obstacle
    for j in range(doors.shape[0]):
        d, cx, cy, cz = sd_door(px, py, pz, doors[j], prisms)
        if d < best:
            best, qx, qy, qz, obstacle = d, cx, cy, cz, doors[j].obstacle
    for j in range(cylinders.shape[0]):
        d, cx, cy, cz = sd_cylinder(px, py, pz, cylinders[j])
        if d < best:
            best, qx, qy, qz, obstacle = d, cx, cy, cz, cylinders[j].obstacle
    for j in range(spheres.shape[0]):
        d, cx, cy, cz = sd_sphere(px, py, pz, spheres[j])
        if d < best:
            best, qx, qy, qz, obstacle = d, cx, cy, cz, spheres[j].obstacle
    return best, obstacle, qx, qy, qz


@njit(cache=True)
def point_distance(px, py, pz, box, prisms, doors, cylinders, spheres):
    """Signed distance only (see `point_query`)."""
    return point_query(px, py, pz, box, prisms, doors, cylinders, spheres)[0]


@njit(cache=True)
def batch_query(points, box, prisms, doors, cylinders, spheres, out_d, out_obstacle, out_closest):
    """`point_query` for each row of points (N, 3), written into the output arrays."""
    for n in range(points.shape[0]):
        d, i, qx, qy, qz = point_query(points[n, 0], points[n, 1], points[n, 2], box, prisms, doors,
                                       cylinders, spheres)
        out_d[n] = d
        out_obstacle[n] = i
        out_closest[n, 0] = qx
        out_closest[n, 1] = qy
        out_closest[n, 2] = qz


# ----------------------------------------------------------------------------------------------------------
# Ray hits. Each returns the smallest t in [0, tmax] with o + t d on the primitive (0 if o is inside it),
# or inf if there is none. `d` need not be unit length: t is then in units of |d|.
# ----------------------------------------------------------------------------------------------------------


@njit(cache=True, error_model="numpy", inline="always")
def _slab(o, d, lo, hi, tn, tf):
    """Clip the parameter interval [tn, tf] to lo <= o + t d <= hi."""
    if d != 0.0:
        t0 = (lo - o) / d
        t1 = (hi - o) / d
        if t0 > t1:
            t0, t1 = t1, t0
        tn = tn if tn > t0 else t0
        tf = tf if tf < t1 else t1
    elif o < lo or o > hi:
        tf = -_INF
    return tn, tf


@_fast
def ray_prism(ox, oy, oz, dx, dy, dz, prism, tmax):
    """First hit of a ray with a convex vertical prism (slabs over its supporting planes)."""
    tn, tf = _slab(oz, dz, prism.z0, prism.z1, 0.0, tmax)
    normals = prism.normals
    offsets = prism.offsets
    for k in range(prism.nfaces):
        nx = normals[k, 0]
        ny = normals[k, 1]
        den = nx * dx + ny * dy
        num = offsets[k] - (nx * ox + ny * oy)
        if den > 0.0:  # leaving the half-plane
            t = num / den
            tf = tf if tf < t else t
        elif den < 0.0:  # entering it
            t = num / den
            tn = tn if tn > t else t
        elif num < 0.0:  # parallel and outside
            return _INF
    if tn <= tf:
        return tn
    return _INF


@_fast
def ray_cylinder(ox, oy, oz, dx, dy, dz, cyl, tmax):
    """First hit of a ray with a vertical cylinder (side quadratic plus cap slab)."""
    tn, tf = _slab(oz, dz, cyl.z0, cyl.z1, 0.0, tmax)
    if tn > tf:
        return _INF
    wx = ox - cyl.cx
    wy = oy - cyl.cy
    a = dx * dx + dy * dy
    c = wx * wx + wy * wy - cyl.radius * cyl.radius
    if a == 0.0:  # vertical ray: inside the circle or never
        if c > 0.0:
            return _INF
    else:
        b = wx * dx + wy * dy
        disc = b * b - a * c
        if disc < 0.0:
            return _INF
        s = math.sqrt(disc)
        t0 = (-b - s) / a
        t1 = (-b + s) / a
        tn = tn if tn > t0 else t0
        tf = tf if tf < t1 else t1
    if tn <= tf:
        return tn
    return _INF


@_fast
def ray_sphere(ox, oy, oz, dx, dy, dz, sph, tmax):
    """First hit of a ray with a sphere."""
    wx = ox - sph.cx
    wy = oy - sph.cy
    wz = oz - sph.cz
    a = dx * dx + dy * dy + dz * dz
    b = wx * dx + wy * dy + wz * dz
    c = wx * wx + wy * wy + wz * wz - sph.radius * sph.radius
    if c <= 0.0:
        return 0.0
    disc = b * b - a * c
    if disc < 0.0 or b >= 0.0:
        return _INF
    # The smaller root, in the form that does not cancel: c / (-b + sqrt(disc)).
    t = c / (-b + math.sqrt(disc))
    if t <= tmax:
        return t
    return _INF


@_fast
def ray_container(ox, oy, oz, dx, dy, dz, box, tmax):
    """Where a ray from inside the container leaves it (0 if it starts outside or on a wall)."""
    o = (ox, oy, oz)
    d = (dx, dy, dz)
    t = _INF
    for a in range(3):
        if o[a] <= box[0, a] or o[a] >= box[1, a]:
            return 0.0
        if d[a] > 0.0:
            ta = (box[1, a] - o[a]) / d[a]
            t = t if t < ta else ta
        elif d[a] < 0.0:
            ta = (box[0, a] - o[a]) / d[a]
            t = t if t < ta else ta
    if t <= tmax:
        return t
    return _INF


@_fast
def ray_scene(ox, oy, oz, dx, dy, dz, tmax, box, prisms, cylinders, spheres):
    """First hit along one ray with any obstacle or wall; inf where none is within tmax."""
    best = ray_container(ox, oy, oz, dx, dy, dz, box, tmax)
    lim = best if best < tmax else tmax
    for i in range(prisms.shape[0]):
        if prisms[i].role > ROLE_DOOR_PART:
            continue
        t = ray_prism(ox, oy, oz, dx, dy, dz, prisms[i], lim)
        if t < best:
            best = t
            lim = t
    for j in range(cylinders.shape[0]):
        t = ray_cylinder(ox, oy, oz, dx, dy, dz, cylinders[j], lim)
        if t < best:
            best = t
            lim = t
    for j in range(spheres.shape[0]):
        t = ray_sphere(ox, oy, oz, dx, dy, dz, spheres[j], lim)
        if t < best:
            best = t
            lim = t
    return best


@_fast
def batch_raycast(origins, directions, tmax, box, prisms, cylinders, spheres, out_t):
    """`ray_scene` for each row of origins and directions (N, 3)."""
    for n in range(origins.shape[0]):
        out_t[n] = ray_scene(origins[n, 0], origins[n, 1], origins[n, 2], directions[n, 0], directions[n, 1],
                             directions[n, 2], tmax, box, prisms, cylinders, spheres)


# ----------------------------------------------------------------------------------------------------------
# Depth images. A pinhole camera's ray through pixel (row r, column c) is, in the mission frame,
#     D(r, c) = axis + a[c] * right + b[r] * down,
# with a, b the pixel centres on the image plane at unit distance. D has unit component along the optical
# axis, so the ray parameter t of a hit *is* its planar depth, and its range is t * |D|.
# ----------------------------------------------------------------------------------------------------------


@njit(cache=True)
def quaternion_to_matrix(w, x, y, z):
    """Rotation matrix of a Hamilton quaternion (w, x, y, z); it is normalised first."""
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w /= n
    x /= n
    y /= n
    z /= n
    m = np.empty((3, 3))
    m[0, 0] = 1.0 - 2.0 * (y * y + z * z)
    m[0, 1] = 2.0 * (x * y - w * z)
    m[0, 2] = 2.0 * (x * z + w * y)
    m[1, 0] = 2.0 * (x * y + w * z)
    m[1, 1] = 1.0 - 2.0 * (x * x + z * z)
    m[1, 2] = 2.0 * (y * z - w * x)
    m[2, 0] = 2.0 * (x * z - w * y)
    m[2, 1] = 2.0 * (y * z + w * x)
    m[2, 2] = 1.0 - 2.0 * (x * x + y * y)
    return m


@njit(cache=True)
def camera_pose(position_ned, quaternion_wxyz, ned_to_mission, body_to_camera, mount_offset_frd):
    """Camera origin (3,) and orientation (3, 3; columns = optical axis, right, down) in the mission frame."""
    r_ned_body = quaternion_to_matrix(quaternion_wxyz[0], quaternion_wxyz[1], quaternion_wxyz[2],
                                      quaternion_wxyz[3])
    origin = ned_to_mission @ (position_ned + r_ned_body @ mount_offset_frd)
    rot = ned_to_mission @ (r_ned_body @ body_to_camera)
    return origin, rot


@njit(cache=True, inline="always")
def _ray_dir(rot, a, b):
    """Unnormalised mission-frame direction of the ray through image-plane point (a, b)."""
    return (rot[0, 0] + a * rot[0, 1] + b * rot[0, 2],
            rot[1, 0] + a * rot[1, 1] + b * rot[1, 2],
            rot[2, 0] + a * rot[2, 1] + b * rot[2, 2])


# Hull points per obstacle for image-space culling: a hexagonal prism has 12 corners, a cylinder is
# bounded by a circumscribed octagonal prism (16 corners), a sphere by its bounding box (8 corners).
MAX_HULL_POINTS = 16
# Points nearer than this to the camera plane are clipped there before projecting (metres).
_NEAR_PLANE_M = 1e-6


@_fast
def project_hull(points, npoints, origin, rot, focal_px, width, height, max_range, cam):
    """Pixel rectangle (r0, r1, c0, c1, inclusive) holding the image of the convex hull of `points`,
    and the smallest planar depth of that hull.

    The hull is clipped to the half-space in front of the camera (corners in front, plus where the
    segments from those to the corners behind cross the near plane); the image of the clipped hull is
    the convex hull of the images of those points, so their bounding rectangle, widened by a pixel, is
    conservative. r0 > r1 when the hull is wholly behind the camera or beyond max_range.
    `cam` is scratch space (MAX_HULL_POINTS, 3).
    """
    xmin = _INF
    xmax = -_INF
    for i in range(npoints):
        px = points[i, 0] - origin[0]
        py = points[i, 1] - origin[1]
        pz = points[i, 2] - origin[2]
        cam[i, 0] = rot[0, 0] * px + rot[1, 0] * py + rot[2, 0] * pz
        cam[i, 1] = rot[0, 1] * px + rot[1, 1] * py + rot[2, 1] * pz
        cam[i, 2] = rot[0, 2] * px + rot[1, 2] * py + rot[2, 2] * pz
        xmin = min(xmin, cam[i, 0])
        xmax = max(xmax, cam[i, 0])
    if xmax <= _NEAR_PLANE_M or xmin > max_range:
        return 1, 0, 1, 0, xmin
    umin = _INF
    umax = -_INF
    vmin = _INF
    vmax = -_INF
    for i in range(npoints):
        xi = cam[i, 0]
        if xi < _NEAR_PLANE_M:
            continue
        umin = min(umin, cam[i, 1] / xi)
        umax = max(umax, cam[i, 1] / xi)
        vmin = min(vmin, cam[i, 2] / xi)
        vmax = max(vmax, cam[i, 2] / xi)
        for j in range(npoints):
            xj = cam[j, 0]
            if xj >= _NEAR_PLANE_M:
                continue
            s = (xi - _NEAR_PLANE_M) / (xi - xj)
            u = (cam[i, 1] + s * (cam[j, 1] - cam[i, 1])) / _NEAR_PLANE_M
            v = (cam[i, 2] + s * (cam[j, 2] - cam[i, 2])) / _NEAR_PLANE_M
            umin = min(umin, u)
            umax = max(umax, u)
            vmin = min(vmin, v)
            vmax = max(vmax, v)
    # Pixel c's centre sits at u = (c + 0.5 - width / 2) / focal_px; clamp before converting to int.
    lim = 4.0 * (width + height)
    c0 = max(math.floor(min(max(umin * focal_px + 0.5 * width - 0.5, -lim), lim)) - 1, 0)
    c1 = min(math.ceil(min(max(umax * focal_px + 0.5 * width - 0.5, -lim), lim)) + 1, width - 1)
    r0 = max(math.floor(min(max(vmin * focal_px + 0.5 * height - 0.5, -lim), lim)) - 1, 0)
    r1 = min(math.ceil(min(max(vmax * focal_px + 0.5 * height - 0.5, -lim), lim)) + 1, height - 1)
    return r0, r1, c0, c1, max(xmin, 0.0)


@_fast
def _render_container(origin, rot, ray_a, ray_b, box, t_buf):
    """Where each pixel's ray leaves the container, or 0 everywhere if the camera is not inside it."""
    inside = True
    for k in range(3):
        if origin[k] <= box[0, k] or origin[k] >= box[1, k]:
            inside = False
    if not inside:
        t_buf[:, :] = 0.0
        return
    # Distances from the origin to the walls below (lo) and above (hi) along each axis, all > 0.
    lx, ly, lz = origin[0] - box[0, 0], origin[1] - box[0, 1], origin[2] - box[0, 2]
    hx, hy, hz = box[1, 0] - origin[0], box[1, 1] - origin[1], box[1, 2] - origin[2]
    for r in range(ray_b.shape[0]):
        b = ray_b[r]
        bx = rot[0, 0] + b * rot[0, 2]
        by = rot[1, 0] + b * rot[1, 2]
        bz = rot[2, 0] + b * rot[2, 2]
        row = t_buf[r]
        for c in range(ray_a.shape[0]):
            a = ray_a[c]
            dx = bx + a * rot[0, 1]
            dy = by + a * rot[1, 1]
            dz = bz + a * rot[2, 1]
            # A zero component divides a positive wall distance by +0 and gives +inf, as it should.
            tx = (hx if dx >= 0.0 else lx) / abs(dx)
            ty = (hy if dy >= 0.0 else ly) / abs(dy)
            tz = (hz if dz >= 0.0 else lz) / abs(dz)
            row[c] = min(tx, min(ty, tz))


@_fast
def _prism_planes(prism, origin, rot, planes):
    """The prism's bounding planes n . x <= offset as per-frame ray coefficients, front-facing first.

    For the ray through (a, b), n . D = planes[k, 0] + a planes[k, 1] + b planes[k, 2] and the ray meets
    plane k at t = planes[k, 3] / (n . D). A plane is front-facing when the camera is outside it
    (planes[k, 3] < 0): a ray can only enter the prism through front-facing planes. Returns
    (number of front-facing planes, number of planes).
    """
    nf = prism.nfaces
    nplanes = nf + 2
    nfront = 0
    nback = 0
    for k in range(nplanes):
        if k < nf:
            nx = prism.normals[k, 0]
            ny = prism.normals[k, 1]
            ca = nx * rot[0, 0] + ny * rot[1, 0]
            cr = nx * rot[0, 1] + ny * rot[1, 1]
            cd = nx * rot[0, 2] + ny * rot[1, 2]
            num = prism.offsets[k] - (nx * origin[0] + ny * origin[1])
        elif k == nf:  # top, n = +z
            ca, cr, cd, num = rot[2, 0], rot[2, 1], rot[2, 2], prism.z1 - origin[2]
        else:  # bottom, n = -z
            ca, cr, cd, num = -rot[2, 0], -rot[2, 1], -rot[2, 2], origin[2] - prism.z0
        if num < 0.0:
            slot = nfront
            nfront += 1
        else:
            slot = nplanes - 1 - nback
            nback += 1
        planes[slot, 0] = ca
        planes[slot, 1] = cr
        planes[slot, 2] = cd
        planes[slot, 3] = num
    return nfront, nplanes


@_fast
def _convex_row(planes, nfront, nplanes, b, a_row, t_row, tn):
    """Nearer hits of one row of rays with a convex polyhedron (planes from `_prism_planes`).

    The entry parameter is the largest crossing of a front-facing plane (a ray that does not approach
    one of them misses); the ray hits if that entry point is inside every back-facing plane. Branch-free
    over the row, so LLVM vectorises it; one division per front-facing plane and pixel.
    """
    n = a_row.shape[0]
    for j in range(n):
        tn[j] = 0.0
    for k in range(nfront):
        base = planes[k, 0] + b * planes[k, 2]
        slope = planes[k, 1]
        num = planes[k, 3]
        for j in range(n):
            den = base + a_row[j] * slope
            t = num / den
            t = t if den < 0.0 else _INF
            tn[j] = t if t > tn[j] else tn[j]
    for k in range(nfront, nplanes):
        base = planes[k, 0] + b * planes[k, 2]
        slope = planes[k, 1]
        num = planes[k, 3]
        for j in range(n):
            den = base + a_row[j] * slope
            # NaN (inf * 0) compares false and keeps the miss.
            tn[j] = tn[j] if num - tn[j] * den >= 0.0 else _INF
    for j in range(n):
        t_row[j] = tn[j] if tn[j] < t_row[j] else t_row[j]


@_fast
def _trim_occluded(t_row, c0, c1, depth_min):
    """Shrink the column span [c0, c1] past pixels already nearer than depth_min at its ends."""
    while c0 <= c1 and t_row[c0] <= depth_min:
        c0 += 1
    while c1 >= c0 and t_row[c1] <= depth_min:
        c1 -= 1
    return c0, c1


@_fast
def render_depth(position_ned, quaternion_wxyz, ned_to_mission, body_to_camera, mount_offset_frd, ray_a,
                 ray_b, ray_norm, focal_px, range_depth, max_range, box, prisms, cylinders, spheres,
                 hull_points, hull_count, scratch_t, out):
    """Depth image (H, W) float32 into `out`: planar depth, or range along the ray if `range_depth`.

    Each pixel reads the depth of the first surface along its ray, clipped at `max_range`. Obstacles are
    visited front to back, each only on the pixels of its projected hull rectangle, skipping row ends
    already nearer than the obstacle can be. `hull_points` (M, MAX_HULL_POINTS, 3) and `hull_count` (M,)
    hold the raycast primitives' hull corners in the order prisms (roles solid and door part), cylinders,
    spheres. `scratch_t` is (H, W) float64 work space.
    """
    origin, rot = camera_pose(position_ned, quaternion_wxyz, ned_to_mission, body_to_camera, mount_offset_frd)
    height = ray_b.shape[0]
    width = ray_a.shape[0]
    t_buf = scratch_t
    _render_container(origin, rot, ray_a, ray_b, box, t_buf)

    # Which primitives are in view, where, and how near they can be.
    nobj = hull_count.shape[0]
    rects = np.empty((nobj, 4), dtype=np.int64)
    depth_min = np.empty(nobj)
    cam = np.empty((MAX_HULL_POINTS, 3))
    for m in range(nobj):
        r0, r1, c0, c1, dmin = project_hull(hull_points[m], hull_count[m], origin, rot, focal_px, width, height,
                                            max_range, cam)
        rects[m, 0], rects[m, 1], rects[m, 2], rects[m, 3] = r0, r1, c0, c1
        depth_min[m] = dmin if (r0 <= r1 and c0 <= c1) else _INF
    order = np.argsort(depth_min)

    solid = np.empty(prisms.shape[0], dtype=np.int64)  # prism index of each raycast prism
    nprism = 0
    for i in range(prisms.shape[0]):
        if prisms[i].role <= ROLE_DOOR_PART:
            solid[nprism] = i
            nprism += 1
    ncyl = cylinders.shape[0]
    planes = np.empty((MAX_POLYGON_SIDES + 2, 4))
    tn = np.empty(width)
    ox, oy, oz = origin[0], origin[1], origin[2]
    for m in order:
        dmin = depth_min[m]
        if dmin == _INF:
            break
        r0, r1, c0, c1 = rects[m, 0], rects[m, 1], rects[m, 2], rects[m, 3]
        if m < nprism:
            nfront, nplanes = _prism_planes(prisms[solid[m]], origin, rot, planes)
            for r in range(r0, r1 + 1):
                row = t_buf[r]
                a0, a1 = _trim_occluded(row, c0, c1, dmin)
                if a0 <= a1:
                    _convex_row(planes, nfront, nplanes, ray_b[r], ray_a[a0:a1 + 1], row[a0:a1 + 1], tn)
        elif m < nprism + ncyl:
            cyl = cylinders[m - nprism]
            for r in range(r0, r1 + 1):
                row = t_buf[r]
                a0, a1 = _trim_occluded(row, c0, c1, dmin)
                for c in range(a0, a1 + 1):
                    dx, dy, dz = _ray_dir(rot, ray_a[c], ray_b[r])
                    t = ray_cylinder(ox, oy, oz, dx, dy, dz, cyl, row[c])
                    row[c] = t if t < row[c] else row[c]
        else:
            sph = spheres[m - nprism - ncyl]
            for r in range(r0, r1 + 1):
                row = t_buf[r]
                a0, a1 = _trim_occluded(row, c0, c1, dmin)
                for c in range(a0, a1 + 1):
                    dx, dy, dz = _ray_dir(rot, ray_a[c], ray_b[r])
                    t = ray_sphere(ox, oy, oz, dx, dy, dz, sph, row[c])
                    row[c] = t if t < row[c] else row[c]
    for r in range(height):
        for c in range(width):
            t = t_buf[r, c] * ray_norm[r, c] if range_depth else t_buf[r, c]
            out[r, c] = t if t < max_range else max_range
