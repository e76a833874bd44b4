"""Where the bridge's depth images come from: a small interface and the renderer behind it.

`DepthSource.frame(t_s, position_ned_m, quaternion_wxyz)` returns a `DepthFrame`: a depth image in metres
(H, W) float32, the camera it was taken with, and its time in the vehicle's clock. The bridge asks for
one frame per policy step at the EKF's pose and checks the frame's camera against the policy bundle's.

`RenderedDepthSource` renders the mission's map with `sim.world.render.DepthRenderer` at the given pose: this
is what the SITL flights use, and a real flight over a surveyed scene can use too.

How a real depth camera implements the interface (docs/bridge-ekf.md, "Adding a depth camera"): keep
the newest image from the driver (its own thread or callback) with its capture time mapped to the
vehicle's clock (the link's TIMESYNC offset), convert it to metres as float32 in the camera frame used
here (x forward, image columns to the right, rows downwards; planar or range depth as in
`CameraConfig.depth_kind`), resize or crop to the camera's (height_px, width_px), and clip to
`max_range_m` (invalid pixels -> max_range_m, as the renderer's "nothing seen"). `frame()` ignores the
pose (the camera sees the world, not the map) and returns the newest image with its own capture time,
so that the caller's watchdog sees its age; it must never return an image older than the previous call.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from sim.errors import UserInputError
from sim.world.frames import mission_to_ned
from sim.world.geometry import Scene
from sim.world.mission import Mission
from sim.world.render import CameraConfig, DepthRenderer


class CameraMismatchError(UserInputError):
    """A depth source whose camera differs from the one the policy expects; names every differing field."""


@dataclass(frozen=True)
class DepthFrame:
    """One depth image: metres, (height_px, width_px) float32, taken with `camera` at vehicle time `time_s`."""

    time_s: float
    depth_m: NDArray[np.float32]
    camera: CameraConfig


@runtime_checkable
class DepthSource(Protocol):
    """Anything that gives the bridge depth frames of one fixed camera."""

    @property
    def camera(self) -> CameraConfig:
        """The camera every frame of this source is taken with."""
        ...

    def frame(self, t_s: float, position_ned_m: ArrayLike, quaternion_wxyz: ArrayLike) -> DepthFrame:
        """The depth frame for vehicle time `t_s` at a pose (local NED, body FRD -> NED quaternion)."""
        ...


def camera_differences(actual: CameraConfig, expected: CameraConfig) -> list[str]:
    """"field: actual vs expected" for each CameraConfig field that differs (floats to 1e-9)."""
    out = []
    for f in fields(CameraConfig):
        a, e = getattr(actual, f.name), getattr(expected, f.name)
        if isinstance(a, tuple):
            same = len(a) == len(e) and all(math.isclose(x, y, rel_tol=0.0, abs_tol=1e-9) for x, y in zip(a, e,
                                                                                                           strict=True))
        elif isinstance(a, float) or isinstance(e, float):
            same = math.isclose(float(a), float(e), rel_tol=0.0, abs_tol=1e-9)
        else:
            same = a == e
        if not same:
            out.append(f"{f.name}: {a!r} vs {e!r}")
    return out


def require_camera(source: DepthSource, expected: CameraConfig, expected_from: str) -> None:
    """Raise `CameraMismatchError` unless the source's camera equals `expected` (from `expected_from`)."""
    diffs = camera_differences(source.camera, expected)
    if diffs:
        raise CameraMismatchError(
            f"the depth source's camera does not match the camera of {expected_from}: "
            f"{'; '.join(diffs)} (depth source vs {expected_from}). Fly with the camera the policy was trained "
            f"with, or train/export a policy for this camera")


class RenderedDepthSource:
    """Depth frames rendered from the mission's map at the given pose (`sim.world.render.DepthRenderer`).

    camera: the camera to render; None = `CameraConfig()` (the renderer's default).
    """

    def __init__(self, mission: Mission, camera: CameraConfig | None = None) -> None:
        self._renderer = DepthRenderer(Scene.from_mission(mission), camera)
        self.mission = mission
        # Render once now, as flight renders, before anything is armed: the first render of a fresh installation
        # compiles the numba kernels (seconds), which must never happen mid-flight where the watchdog would see a
        # stall.
        self.frame(0.0, mission_to_ned(mission.route.start), (1.0, 0.0, 0.0, 0.0))

    @property
    def camera(self) -> CameraConfig:
        """The rendered camera."""
        return self._renderer.camera

    def frame(self, t_s: float, position_ned_m: ArrayLike, quaternion_wxyz: ArrayLike) -> DepthFrame:
        """Render the map at a pose; the frame carries `t_s` (the pose's time) as its time."""
        if not math.isfinite(t_s):
            raise ValueError(f"depth frame time {t_s!r} must be a finite number of seconds")
        depth = self._renderer.render(position_ned_m, quaternion_wxyz)
        return DepthFrame(float(t_s), depth, self._renderer.camera)
