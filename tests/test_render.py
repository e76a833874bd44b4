"""The depth renderer (sim.world.render) against analytic pinhole answers, and against the scalar raycast."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sim.world.frames import mission_to_ned
from sim.world.geometry import Scene
from sim.world.mission import Mission, load_mission
from sim.world.render import (
    CameraConfig,
    DepthRenderer,
    depth_to_uint8,
    shallow_depth,
    uint8_to_depth,
    write_depth_png,
)

W, H = 64, 48
F = 0.5 * W / math.tan(math.radians(90.0) / 2)   # focal length of the default camera, pixels
A = (np.arange(W) + 0.5 - W / 2) / F               # image-plane coordinate of each column's centre
B = (np.arange(H) + 0.5 - H / 2) / F               # ... and of each row's centre
RAY_LENGTH = np.sqrt(1.0 + A[None, :] ** 2 + B[:, None] ** 2)   # |(1, a, b)|: range / planar depth

ROUTE = {"start": [1.0, 0.0, 5.0], "goal": [19.0, 0.0, 5.0], "goal_radius_m": 1.0}
LEVEL_NORTH = np.array([1.0, 0.0, 0.0, 0.0])


def scene_of(*obstacles: dict, container: tuple[float, float, float] = (20.0, 15.0, 15.0)) -> Scene:
    length, width, height = container
    return Scene.from_mission(Mission.model_validate(
        {"name": "t", "container": {"length_m": length, "width_m": width, "height_m": height},
         "route": ROUTE, "obstacles": list(obstacles)}))


def quaternion_wxyz(roll_deg: float, pitch_deg: float, yaw_deg: float) -> np.ndarray:
    """Body FRD -> NED attitude from Euler angles (ZYX), by scipy, in PX4's w, x, y, z order."""
    x, y, z, w = Rotation.from_euler("ZYX", [yaw_deg, pitch_deg, roll_deg], degrees=True).as_quat()
    return np.array([w, x, y, z])


def test_wall_three_metres_ahead_planar_and_range() -> None:
    scene = scene_of()
    planar = DepthRenderer(scene, CameraConfig()).render(mission_to_ned([17.0, 0.0, 5.0]), LEVEL_NORTH)
    assert planar.shape == (H, W) and planar.dtype == np.float32
    np.testing.assert_allclose(planar, 3.0, rtol=0.0, atol=1e-6)
    ranged = DepthRenderer(scene, CameraConfig(depth_kind="range")).render_mission([17.0, 0.0, 5.0], 0.0)
    # Range along a ray at angle alpha off the optical axis: 3 / cos(alpha) = 3 |(1, a, b)|.
    np.testing.assert_allclose(ranged, 3.0 * RAY_LENGTH, rtol=0.0, atol=2e-6)


def test_mission_yaw_is_counter_clockwise() -> None:
    # Yaw +90 degrees in the mission frame faces +y, where the side wall is at y = 7.5.
    depth = DepthRenderer(scene_of()).render_mission([10.0, 4.5, 5.0], math.radians(90.0))
    np.testing.assert_allclose(depth, 3.0, rtol=0.0, atol=1e-6)
    depth = DepthRenderer(scene_of()).render(mission_to_ned([10.0, -4.5, 5.0]), quaternion_wxyz(0, 0, 90))
    np.testing.assert_allclose(depth, 3.0, rtol=0.0, atol=1e-6)   # NED yaw +90 (East) is mission -y


def test_prism_silhouette_lands_on_the_predicted_column() -> None:
    r = 2.55 / 2
    # Yaw 30 puts flat faces across x and corners at (0, +-r): from a camera on the axis at distance
    # dist the silhouette is the vertical edge through (0, +-r), at image-plane u = -+r / dist.
    edge_px = 10.25                       # a quarter pixel from the nearest pixel centres
    dist = F * r / edge_px
    scene = scene_of({"shape": "hex_prism", "center": [10.0, 0.0], "diameter_m": 2.55, "height_m": 15.0,
                      "yaw_deg": 30.0})
    depth = DepthRenderer(scene).render_mission([10.0 - dist, 0.0, 5.0], 0.0)
    row = depth[H // 2]
    far_wall = 20.0 - (10.0 - dist)
    first = math.ceil(W / 2 - edge_px - 0.5)     # first column whose centre is inside the silhouette
    last = math.floor(W / 2 + edge_px - 0.5)
    assert (first, last) == (22, 41)
    assert row[first - 1] == pytest.approx(far_wall, abs=1e-5)
    assert row[first] < far_wall - 1.0
    assert row[last] < far_wall - 1.0
    assert row[last + 1] == pytest.approx(far_wall, abs=1e-5)
    assert np.all(row[first:last + 1] < far_wall - 1.0)
    # The flat face across x at 10 - apothem: constant planar depth on the central columns.
    apothem = r * math.sqrt(3.0) / 2
    np.testing.assert_allclose(depth[:, 28:36], dist - apothem, atol=1e-5)


def test_box_top_edge_lands_on_the_predicted_row() -> None:
    # A box whose top is 1.3 m above the camera and whose front face is 4 m ahead.
    scene = scene_of({"shape": "box", "center": [12.0, 0.0, 3.0], "size_m": [2.0, 6.0, 6.0]})
    depth = DepthRenderer(scene).render_mission([7.0, 0.0, 4.7], 0.0)
    edge_px = H / 2 - F * 1.3 / 4.0           # image row coordinate of the top edge (rows go down)
    first = math.ceil(edge_px - 0.5)
    assert first == 14
    col = depth[:, W // 2]
    assert col[first] == pytest.approx(4.0, abs=1e-5)
    assert col[first - 1] > 5.0               # over the box: the far wall or the ceiling


def test_ray_through_the_door_opening_passes_and_the_panel_stops_rays() -> None:
    door = {"shape": "door", "center": [12.0, 0.0], "yaw_deg": 0.0, "width_m": 15.0, "height_m": 15.0,
            "thickness_m": 0.3, "opening": {"width_m": 3.0, "height_m": 3.0, "bottom_m": 3.5, "offset_m": 2.0}}
    depth = DepthRenderer(scene_of(door)).render_mission([9.0, 2.0, 5.0], 0.0)
    assert depth[H // 2, W // 2] == pytest.approx(11.0, abs=1e-5)     # through the opening to the end wall
    assert depth[H // 2, 5] == pytest.approx(2.85, abs=1e-5)           # beside the opening: the panel
    assert depth[2, W // 2] == pytest.approx(2.85, abs=1e-5)           # above it
    assert depth[H - 3, W // 2] == pytest.approx(2.85, abs=1e-5)       # below the sill


def test_pitched_camera_sees_the_floor_analytically() -> None:
    h, theta = 2.0, math.radians(60.0)
    scene = scene_of(container=(100.0, 100.0, 15.0))
    # Nose down by theta (PX4 pitch -theta) about body y: q = (cos(-theta/2), 0, sin(-theta/2), 0).
    q = np.array([math.cos(-theta / 2), 0.0, math.sin(-theta / 2), 0.0])
    depth = DepthRenderer(scene).render(mission_to_ned([50.0, 0.0, h]), q)
    # Ray (1, a, b) in the body has downward NED component sin(theta) + b cos(theta); planar depth is the
    # ray parameter where it has come down h.
    expected = h / (math.sin(theta) + B * math.cos(theta))
    np.testing.assert_allclose(depth, np.repeat(expected[:, None], W, axis=1), rtol=0.0, atol=2e-6)


def test_rolled_and_pitched_camera_sees_the_floor_analytically() -> None:
    h = 3.0
    scene = scene_of(container=(100.0, 100.0, 30.0))
    q = quaternion_wxyz(roll_deg=20.0, pitch_deg=-60.0, yaw_deg=130.0)
    r_ned_body = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()
    down = r_ned_body[2, 0] + A[None, :] * r_ned_body[2, 1] + B[:, None] * r_ned_body[2, 2]
    assert np.all(down > 0.3)      # every ray reaches the floor within 14 m, inside the big container
    depth = DepthRenderer(scene, CameraConfig(depth_kind="range")).render(mission_to_ned([50.0, 0.0, h]), q)
    np.testing.assert_allclose(depth, h / down * RAY_LENGTH, rtol=1e-6)
    # A non-unit quaternion is normalised.
    again = DepthRenderer(scene, CameraConfig(depth_kind="range")).render(mission_to_ned([50.0, 0.0, h]), 2 * q)
    np.testing.assert_allclose(again, depth, rtol=1e-6)


def test_mount_offset_and_orientation() -> None:
    scene = scene_of()
    forward = DepthRenderer(scene, CameraConfig(mount_offset_frd_m=(0.5, 0.0, 0.0)))
    np.testing.assert_allclose(forward.render_mission([17.0, 0.0, 5.0], 0.0), 2.5, atol=1e-6)
    # Looking straight down from 0.1 m below the body, 2 m above the floor: the floor is 1.9 m away.
    down = DepthRenderer(scene, CameraConfig(mount_offset_frd_m=(0.0, 0.0, 0.1), mount_rpy_deg=(0.0, -90.0, 0.0)))
    np.testing.assert_allclose(down.render_mission([10.0, 0.0, 2.0], 0.3), 1.9, atol=1e-6)
    # Yawed 90 degrees right on the body (body +y): a level vehicle facing +x looks at mission -y.
    right = DepthRenderer(scene, CameraConfig(mount_rpy_deg=(0.0, 0.0, 90.0)))
    np.testing.assert_allclose(right.render_mission([10.0, -4.5, 5.0], 0.0), 3.0, atol=1e-6)


def test_depth_beyond_max_range_reads_max_range() -> None:
    # From the middle of a 60 m tall and wide box, every wall is more than 20 m away along the axis.
    scene = scene_of(container=(45.0, 60.0, 60.0))
    for kind in ("planar", "range"):
        depth = DepthRenderer(scene, CameraConfig(max_range_m=20.0, depth_kind=kind)).render_mission(
            [2.0, 0.0, 30.0], 0.0)
        assert np.all(depth == np.float32(20.0))


def test_camera_inside_an_obstacle_or_outside_the_container_reads_zero() -> None:
    scene = scene_of({"shape": "sphere", "center": [10.0, 0.0, 5.0], "radius_m": 1.0})
    renderer = DepthRenderer(scene)
    assert np.all(renderer.render_mission([10.0, 0.0, 5.0], 0.0) == 0.0)
    assert np.all(renderer.render_mission([-1.0, 0.0, 5.0], 0.0) == 0.0)


@pytest.mark.parametrize("name", ["train", "ts1", "ts2", "ts3"])
def test_renderer_matches_the_scalar_raycast_in_bundled_scenes(name: str) -> None:
    mission = load_mission(name)
    scene = Scene.from_mission(mission)
    rng = np.random.default_rng(7)
    length = mission.container.length_m
    for kind, mount in (("planar", (0.0, 0.0, 0.0)), ("range", (5.0, -12.0, 3.0))):
        cam = CameraConfig(depth_kind=kind, mount_rpy_deg=mount, mount_offset_frd_m=(0.1, 0.0, 0.05))
        renderer = DepthRenderer(scene, cam)
        done = 0
        while done < 8:
            p = rng.uniform([0.3, -7.2, 0.3], [length - 0.3, 7.2, 14.7])
            if scene.distance(p) < 0.3:
                continue
            q = quaternion_wxyz(*rng.uniform([-25, -25, -180], [25, 25, 180]))
            depth = renderer.render(mission_to_ned(p), q)
            origin, rot = renderer.camera_pose_mission(mission_to_ned(p), q)
            rays = rot[:, 0] + A[None, :, None] * rot[:, 1] + B[:, None, None] * rot[:, 2]
            length_of = np.linalg.norm(rays, axis=2)
            units = (rays / length_of[..., None]).reshape(-1, 3)
            t = scene.raycast(np.repeat(origin[None], len(units), axis=0), units, 100.0).reshape(H, W)
            expected = np.minimum(t if kind == "range" else t / length_of, cam.max_range_m)
            np.testing.assert_allclose(depth, expected, rtol=0.0, atol=5e-6)
            done += 1


def test_camera_config_validation() -> None:
    CameraConfig(width_px=32, height_px=24, hfov_deg=120.0, max_range_m=5.0, depth_kind="range")
    bad = [({"width_px": 0}, "width_px"), ({"height_px": 2.5}, "height_px"), ({"hfov_deg": 180.0}, "hfov_deg"),
           ({"hfov_deg": -5.0}, "hfov_deg"), ({"max_range_m": 0.0}, "max_range_m"),
           ({"max_range_m": math.inf}, "max_range_m"), ({"depth_kind": "linear"}, "depth_kind"),
           ({"mount_rpy_deg": (0.0, 1.0)}, "mount_rpy_deg"), ({"mount_offset_frd_m": (0, 0, math.nan)},
                                                              "mount_offset_frd_m")]
    for kwargs, field in bad:
        with pytest.raises(ValueError, match=field):
            CameraConfig(**kwargs)


def test_render_refuses_bad_poses() -> None:
    renderer = DepthRenderer(scene_of())
    with pytest.raises(ValueError, match="quaternion"):
        renderer.render([1.0, 0.0, -5.0], [0.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="shape"):
        renderer.render([1.0, 0.0], LEVEL_NORTH)


def test_shallow_depth_and_uint8_storage() -> None:
    depth = np.array([[0.0, 1.0, 2.9], [3.0, 7.5, 20.0]], dtype=np.float32)
    np.testing.assert_array_equal(shallow_depth(depth, 3.0),
                                  np.array([[0.0, 1.0, 2.9], [3.0, 3.0, 3.0]], dtype=np.float32))
    codes = depth_to_uint8(depth, 20.0)
    assert codes.dtype == np.uint8
    assert codes[0, 0] == 0 and codes[1, 2] == 255
    back = uint8_to_depth(codes, 20.0)
    assert np.all(np.abs(back - depth) <= 0.5 * 20.0 / 255 + 1e-6)
    assert depth_to_uint8(np.array([25.0, -1.0]), 20.0).tolist() == [255, 0]
    with pytest.raises(ValueError, match="truncate_m"):
        shallow_depth(depth, 0.0)


def test_write_depth_png(tmp_path) -> None:
    mission = load_mission("ts1")
    out = tmp_path / "depth.png"
    write_depth_png(mission, [2.0, 0.0, 5.0], 0.0, out)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    inside = [mission.obstacles[0].center[0], mission.obstacles[0].center[1], 5.0]
    with pytest.raises(ValueError, match="inside obstacles"):
        write_depth_png(mission, inside, 0.0, tmp_path / "x.png")
    with pytest.raises(ValueError, match="outside the container"):
        write_depth_png(mission, [-1.0, 0.0, 5.0], 0.0, tmp_path / "x.png")
