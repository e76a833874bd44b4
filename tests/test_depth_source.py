"""The bridge's depth source: the rendered source is the renderer at the given pose; cameras are checked.

A real depth camera cannot run here; the interface is exercised with the rendered source only.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from bridge.depth_source import (
    CameraMismatchError,
    DepthFrame,
    DepthSource,
    RenderedDepthSource,
    camera_differences,
    require_camera,
)
from sim.world.frames import mission_to_ned, yaw_mission_to_ned
from sim.world.geometry import Scene
from sim.world.mission import load_mission
from sim.world.render import CameraConfig, DepthRenderer


def yaw_quaternion(yaw_ned_rad: float) -> np.ndarray:
    return np.array([math.cos(yaw_ned_rad / 2.0), 0.0, 0.0, math.sin(yaw_ned_rad / 2.0)])


@pytest.fixture(scope="module")
def ts1():
    return load_mission("ts1")


def test_rendered_source_matches_the_renderer(ts1) -> None:
    camera = CameraConfig(width_px=32, height_px=24, hfov_deg=80.0, max_range_m=15.0)
    source = RenderedDepthSource(ts1, camera)
    renderer = DepthRenderer(Scene.from_mission(ts1), camera)
    assert isinstance(source, DepthSource)
    assert source.camera == camera
    start = np.array(ts1.route.start)
    poses = [
        (mission_to_ned(start), yaw_quaternion(yaw_mission_to_ned(0.0))),            # along the route
        (mission_to_ned(start + np.array([0.0, 2.0, 1.0])), yaw_quaternion(yaw_mission_to_ned(0.6))),
        # banked and pitched: roll 10 deg, pitch -5 deg
        (mission_to_ned(start), np.array([0.9952, 0.0868, -0.0436, 0.0038])),
    ]
    images = []
    for k, (position, quaternion) in enumerate(poses):
        frame = source.frame(12.5 + k, position, quaternion)
        assert isinstance(frame, DepthFrame)
        assert frame.time_s == 12.5 + k and frame.camera == camera
        assert frame.depth_m.dtype == np.float32 and frame.depth_m.shape == (24, 32)
        expected = renderer.render(position, quaternion)
        assert np.array_equal(frame.depth_m, expected)
        images.append(frame.depth_m)
    # The poses see different things (the comparison above is not between constant images).
    assert not np.array_equal(images[0], images[1]) and not np.array_equal(images[0], images[2])
    # Looking along the route from the start, the first prism (centre 2.8 m ahead) is closer than the far wall.
    assert float(images[0].min()) < 3.0 and float(images[0].max()) <= camera.max_range_m


def test_default_camera_is_the_renderers_default(ts1) -> None:
    assert RenderedDepthSource(ts1).camera == CameraConfig()


def test_camera_mismatch_is_a_clear_error(ts1) -> None:
    source = RenderedDepthSource(ts1, CameraConfig(width_px=64, height_px=48, hfov_deg=90.0))
    require_camera(source, CameraConfig(width_px=64, height_px=48, hfov_deg=90.0), "policy bundle w_smooth")
    expected = CameraConfig(width_px=32, height_px=48, hfov_deg=70.0, depth_kind="range")
    with pytest.raises(CameraMismatchError) as info:
        require_camera(source, expected, "policy bundle w_smooth")
    text = str(info.value)
    assert "policy bundle w_smooth" in text
    assert "width_px: 64 vs 32" in text and "hfov_deg: 90.0 vs 70.0" in text
    assert "depth_kind: 'planar' vs 'range'" in text
    assert "height_px" not in text
    assert camera_differences(CameraConfig(mount_rpy_deg=(0.0, -10.0, 0.0)), CameraConfig()) == \
        ["mount_rpy_deg: (0.0, -10.0, 0.0) vs (0.0, 0.0, 0.0)"]


def test_bad_pose_or_time_is_refused(ts1) -> None:
    source = RenderedDepthSource(ts1)
    p = mission_to_ned(ts1.route.start)
    with pytest.raises(ValueError, match="time"):
        source.frame(math.nan, p, [1.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="finite"):
        source.frame(1.0, [math.nan, 0.0, -5.0], [1.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="shape"):
        source.frame(1.0, p, [1.0, 0.0, 0.0])
