"""The depth camera: one pinhole depth renderer for training, the SITL and the bridge alike.

Camera frame: x along the optical axis, y to the image's right, z to its bottom -- with the default
mount (no offset, no rotation) these are the body's FRD axes, so the camera looks forward, image columns
run to the body's right and rows downwards. Pixel (row r, column c) looks through the image-plane point
((c + 0.5 - W/2) / f, (r + 0.5 - H/2) / f) at unit distance, f = (W/2) / tan(hfov/2) pixels, square
pixels.

Depth is either *planar* (distance along the optical axis, like AirSim's DepthPlanar) or *range*
(distance along the pixel's ray). Every pixel reads the depth of the first surface on its ray, clipped at
`max_range_m` (a pixel whose depth would exceed it reads `max_range_m`). Ray hits are exact for every
shape and the container (see `sim.world.geometry`); the kernel is `sim.world._raycast.render_depth`.

`shallow_depth` truncates a depth image at a distance (the paper's "shallow depth", Fig. 1);
`depth_to_uint8` / `uint8_to_depth` store depth in 8 bits; `write_depth_png` draws deep and shallow side
by side for `snakefly scene render`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from sim.validation import require_positive, require_whole_number
from sim.world import _raycast as rk
from sim.world.frames import mission_to_ned, ned_to_mission, yaw_mission_to_ned
from sim.world.geometry import Scene
from sim.world.mission import Mission

DepthKind = Literal["planar", "range"]
DEPTH_KINDS = ("planar", "range")


@dataclass(frozen=True)
class CameraConfig:
    """A pinhole depth camera and its mounting on the body (FRD). Training's camera is `policy.env.TRAINING_CAMERA`."""

    width_px: int = 64
    """Depth camera width, pixels (the network's input width)."""
    height_px: int = 48
    """Depth camera height, pixels (the network's input height)."""
    hfov_deg: float = 90.0
    """Depth camera horizontal field of view, degrees (the vertical one follows from the square pixels)."""
    mount_offset_frd_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Camera position in the body frame (forward, right, down), metres."""
    mount_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Camera orientation on the body, roll, pitch, yaw in degrees (applied as yaw, then pitch, then roll, the
    aerospace convention); 0,0,0 looks along the body's x axis."""
    max_range_m: float = 20.0
    """Depth beyond this reads max_range_m, metres."""
    depth_kind: DepthKind = "planar"
    """planar (depth along the optical axis) or range (along the pixel's ray)."""

    def __post_init__(self) -> None:
        for name in ("width_px", "height_px"):
            require_whole_number("CameraConfig", name, getattr(self, name), minimum=1, unit="pixels")
        if not (_is_number(self.hfov_deg) and 0.0 < self.hfov_deg < 180.0):
            raise ValueError(f"CameraConfig.hfov_deg = {self.hfov_deg!r}: must be a number of degrees in "
                             f"(0, 180); a pinhole camera cannot see 180 degrees or more")
        require_positive("CameraConfig", "max_range_m", self.max_range_m, unit="metres")
        for name in ("mount_offset_frd_m", "mount_rpy_deg"):
            value = getattr(self, name)
            if len(tuple(value)) != 3 or not all(_is_number(v) for v in value):
                raise ValueError(f"CameraConfig.{name} = {value!r}: must be three finite numbers")
        if self.depth_kind not in DEPTH_KINDS:
            raise ValueError(f"CameraConfig.depth_kind = {self.depth_kind!r}: use one of {', '.join(DEPTH_KINDS)}")

    @property
    def focal_px(self) -> float:
        """Focal length in pixels (square pixels)."""
        return 0.5 * self.width_px / math.tan(math.radians(self.hfov_deg) / 2.0)

    @property
    def vfov_deg(self) -> float:
        """Vertical field of view implied by the resolution and hfov_deg."""
        return math.degrees(2.0 * math.atan(0.5 * self.height_px / self.focal_px))


def _is_number(value: object) -> bool:
    return isinstance(value, int | float | np.floating | np.integer) and not isinstance(value, bool) \
        and math.isfinite(float(value))


class DepthRenderer:
    """Renders depth images of a scene from a camera mounted on a vehicle.

    Build once per scene and camera (it precomputes the camera's ray table and a convex hull around each
    obstacle for culling); each `render` is one numba call. Not for concurrent use from several threads
    (it reuses a scratch buffer; the kernel holds the GIL).
    """

    def __init__(self, scene: Scene, camera: CameraConfig | None = None) -> None:
        self.scene = scene
        self.camera = camera if camera is not None else CameraConfig()
        cam = self.camera
        f = cam.focal_px
        self._ray_a = (np.arange(cam.width_px) + 0.5 - 0.5 * cam.width_px) / f
        self._ray_b = (np.arange(cam.height_px) + 0.5 - 0.5 * cam.height_px) / f
        self._ray_norm = np.sqrt(1.0 + self._ray_a[None, :] ** 2 + self._ray_b[:, None] ** 2)
        self._range_depth = cam.depth_kind == "range"
        self._focal_px = f
        self._max_range_m = float(cam.max_range_m)
        # Columns: the NED basis vectors written in the mission frame (sim.world.frames owns the convention).
        self._ned_to_mission = np.ascontiguousarray(ned_to_mission(np.eye(3)).T)
        self._body_to_camera = Rotation.from_euler("ZYX", cam.mount_rpy_deg[::-1], degrees=True).as_matrix()
        self._mount_offset_frd = np.asarray(cam.mount_offset_frd_m, dtype=np.float64)
        self._hull_points, self._hull_count = _hull_table(scene)
        self._scratch_t = np.empty((cam.height_px, cam.width_px))

    @property
    def shape(self) -> tuple[int, int]:
        """Image shape (height, width)."""
        return self.camera.height_px, self.camera.width_px

    def camera_pose_mission(self, position_ned_m: ArrayLike, quaternion_wxyz: ArrayLike) \
            -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The camera's origin (3,) and orientation (3, 3; columns: optical axis, right, down), mission frame."""
        p, q = self._pose_arrays(position_ned_m, quaternion_wxyz)
        return rk.camera_pose(p, q, self._ned_to_mission, self._body_to_camera, self._mount_offset_frd)

    def render(self, position_ned_m: ArrayLike, quaternion_wxyz: ArrayLike,
               out: NDArray[np.float32] | None = None) -> NDArray[np.float32]:
        """Depth image (H, W) float32, metres, of the vehicle at a local NED position and attitude.

        quaternion_wxyz: the body (FRD) -> NED attitude, as PX4 publishes it (normalised here).
        out: optional preallocated (H, W) float32 array to write into (returned).
        """
        p, q = self._pose_arrays(position_ned_m, quaternion_wxyz)
        if out is None:
            out = np.empty(self.shape, dtype=np.float32)
        elif out.shape != self.shape or out.dtype != np.float32:
            raise ValueError(f"render: out must be a float32 array of shape {self.shape}, got {out.dtype} "
                             f"{out.shape}")
        s = self.scene
        rk.render_depth(p, q, self._ned_to_mission, self._body_to_camera, self._mount_offset_frd, self._ray_a,
                        self._ray_b, self._ray_norm, self._focal_px, self._range_depth, self._max_range_m,
                        s.container_box, s.prisms, s.cylinders, s.spheres, self._hull_points, self._hull_count,
                        self._scratch_t, out)
        return out

    def render_mission(self, position_mission_m: ArrayLike, yaw_mission_rad: float) -> NDArray[np.float32]:
        """Depth image of a level vehicle at a mission-frame position, heading yaw (CCW from +x)."""
        yaw_ned = yaw_mission_to_ned(float(yaw_mission_rad))
        q = np.array([math.cos(yaw_ned / 2.0), 0.0, 0.0, math.sin(yaw_ned / 2.0)])
        return self.render(mission_to_ned(position_mission_m), q)

    @staticmethod
    def _pose_arrays(position_ned_m: ArrayLike, quaternion_wxyz: ArrayLike) \
            -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        # Contiguous float64, so that numba compiles one specialisation only.
        p = np.ascontiguousarray(position_ned_m, dtype=np.float64)
        q = np.ascontiguousarray(quaternion_wxyz, dtype=np.float64)
        if p.shape != (3,) or q.shape != (4,):
            raise ValueError(f"render: position_ned_m must have shape (3,) and quaternion_wxyz (4,), got "
                             f"{p.shape} and {q.shape}")
        norm2 = float(q @ q)
        if not (math.isfinite(norm2) and norm2 > 1e-12 and math.isfinite(float(p.sum()))):
            raise ValueError(f"render: position {p} and quaternion {q} must be finite and the quaternion "
                             f"non-zero")
        return p, q


def _hull_table(scene: Scene) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Corners of a convex hull around each raycast primitive, in the kernel's order (see render_depth)."""
    hulls: list[np.ndarray] = []
    for p in scene.prisms:
        if p["role"] > rk.ROLE_DOOR_PART:
            continue
        verts = p["verts"][: p["nfaces"]]
        hulls.append(_extrude_polygon(verts, p["z0"], p["z1"]))
    # A regular octagon around a circle of radius r has its corners at r / cos(22.5 deg).
    octagon = np.exp(1j * (np.arange(8) * np.pi / 4.0)) / math.cos(math.pi / 8.0)
    for c in scene.cylinders:
        ring = np.stack([c["cx"] + c["radius"] * octagon.real, c["cy"] + c["radius"] * octagon.imag], axis=1)
        hulls.append(_extrude_polygon(ring, c["z0"], c["z1"]))
    for s in scene.spheres:
        center = np.array([s["cx"], s["cy"], s["cz"]])
        corners = np.array([[(k >> a) & 1 for a in range(3)] for k in range(8)], dtype=np.float64) * 2.0 - 1.0
        hulls.append(center + s["radius"] * corners)
    table = np.zeros((len(hulls), rk.MAX_HULL_POINTS, 3))
    count = np.zeros(len(hulls), dtype=np.int64)
    for i, h in enumerate(hulls):
        table[i, : len(h)] = h
        count[i] = len(h)
    return table, count


def _extrude_polygon(verts: np.ndarray, z0: float, z1: float) -> np.ndarray:
    n = len(verts)
    return np.concatenate([np.column_stack([verts, np.full(n, z0)]), np.column_stack([verts, np.full(n, z1)])])


def shallow_depth(depth: ArrayLike, truncate_m: float) -> NDArray[np.float32]:
    """The paper's shallow depth: depth clipped at `truncate_m` (everything further reads truncate_m)."""
    if not (math.isfinite(truncate_m) and truncate_m > 0.0):
        raise ValueError(f"shallow_depth: truncate_m = {truncate_m!r} must be a finite number of metres > 0")
    return np.minimum(np.asarray(depth, dtype=np.float32), np.float32(truncate_m))


def depth_to_uint8(depth: ArrayLike, max_m: float) -> NDArray[np.uint8]:
    """Depth in metres to 8 bits for storage: 0 m -> 0, max_m (and beyond) -> 255, rounded to nearest.

    The quantisation step is max_m / 255; `uint8_to_depth` inverts it to within half a step.
    """
    if not (math.isfinite(max_m) and max_m > 0.0):
        raise ValueError(f"depth_to_uint8: max_m = {max_m!r} must be a finite number of metres > 0")
    d = np.asarray(depth, dtype=np.float64)
    if np.isnan(d).any():
        raise ValueError("depth_to_uint8: depth contains NaN")
    return np.rint(np.clip(d, 0.0, max_m) * (255.0 / max_m)).astype(np.uint8)


def uint8_to_depth(image: ArrayLike, max_m: float) -> NDArray[np.float32]:
    """Inverse of `depth_to_uint8`: 8-bit codes back to metres (float32)."""
    if not (math.isfinite(max_m) and max_m > 0.0):
        raise ValueError(f"uint8_to_depth: max_m = {max_m!r} must be a finite number of metres > 0")
    codes = np.asarray(image)
    if codes.dtype != np.uint8:
        raise ValueError(f"uint8_to_depth: expected a uint8 image, got {codes.dtype}")
    return (codes.astype(np.float32) * np.float32(max_m / 255.0)).astype(np.float32)


def write_depth_png(mission: Mission, at_mission_xyz: ArrayLike, yaw_deg: float, out_path: str | Path,
                    camera: CameraConfig | None = None, truncate_m: float = 3.0) -> None:
    """Write the deep and the shallow depth image of a level camera side by side, with colour bars.

    at_mission_xyz: camera (vehicle) position in the mission frame; yaw_deg: heading, CCW from +x.
    Raises ValueError if the position is outside the container or inside an obstacle.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    scene = Scene.from_mission(mission)
    at = np.asarray(at_mission_xyz, dtype=np.float64)
    if at.shape != (3,) or not np.all(np.isfinite(at)):
        raise ValueError(f"--at {at_mission_xyz!r}: give three finite numbers X,Y,Z in metres")
    if not math.isfinite(yaw_deg):
        raise ValueError(f"--yaw {yaw_deg!r}: give a finite heading in degrees")
    d, index = scene.distance_and_obstacle(at)
    if d <= 0.0:
        where = "outside the container" if index == rk.CONTAINER_INDEX else \
            f"inside obstacles[{index}] ({mission.obstacles[index].shape})"
        c = mission.container
        at_text = ",".join(f"{v:g}" for v in at)
        raise ValueError(f"--at {at_text} is {where}; choose a point in free space (x in 0..{c.length_m:g}, "
                         f"y in {-c.width_m / 2:g}..{c.width_m / 2:g}, z in 0..{c.height_m:g})")
    renderer = DepthRenderer(scene, camera)
    cam = renderer.camera
    deep = renderer.render_mission(at, math.radians(yaw_deg))
    shallow = shallow_depth(deep, truncate_m)

    fig = Figure(figsize=(10.0, 3.6), dpi=120)
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 2)
    panels = ((deep, cam.max_range_m, f"deep depth ({cam.depth_kind}, max {cam.max_range_m:g} m)"),
              (shallow, truncate_m, f"shallow depth (truncated at {truncate_m:g} m)"))
    for ax, (image, vmax, title) in zip(axes, panels, strict=True):
        im = ax.imshow(image, cmap="viridis", vmin=0.0, vmax=vmax, interpolation="nearest")
        ax.set_title(title, fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
        fig.colorbar(im, ax=ax, label="depth (m)", fraction=0.046, pad=0.04)
    fig.suptitle(f"{mission.name}: camera at ({at[0]:g}, {at[1]:g}, {at[2]:g}) m, yaw {yaw_deg:g} deg, "
                 f"{cam.width_px}x{cam.height_px}, hfov {cam.hfov_deg:g} deg", fontsize=10)
    fig.savefig(str(out_path))
