"""Exact geometry (sim.world.geometry): signed distances, nearest points, collisions and ray hits against
answers worked out by hand, and property tests that tie raycast and distance together."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from sim.world.geometry import CONTAINER_INDEX, Scene
from sim.world.mission import Mission, load_mission

SQRT3 = math.sqrt(3.0)
CONTAINER = {"length_m": 20.0, "width_m": 15.0, "height_m": 15.0}
ROUTE = {"start": [1.0, 0.0, 5.0], "goal": [19.0, 0.0, 5.0], "goal_radius_m": 1.0}

# The example obstacles, one of each shape.
HEX = {"shape": "hex_prism", "center": [6.0, 0.5], "diameter_m": 2.55, "height_m": 10.0, "yaw_deg": 0.0}
BOX = {"shape": "box", "center": [10.0, -4.0, 5.0], "size_m": [2.0, 1.0, 3.0], "yaw_deg": 30.0}
CYL = {"shape": "cylinder", "center": [14.0, 4.0], "radius_m": 0.8, "height_m": 6.0}
SPH = {"shape": "sphere", "center": [16.0, -4.0, 5.0], "radius_m": 1.0}
DOOR = {"shape": "door", "center": [12.0, 0.0], "yaw_deg": 0.0, "width_m": 15.0, "height_m": 15.0,
        "thickness_m": 0.3, "opening": {"width_m": 3.0, "height_m": 3.0, "bottom_m": 3.5, "offset_m": 2.0}}


def scene_of(*obstacles: dict) -> Scene:
    return Scene.from_mission(Mission.model_validate(
        {"name": "t", "container": CONTAINER, "route": ROUTE, "obstacles": list(obstacles)}))


def all_shapes_scene() -> Scene:
    return scene_of(HEX, BOX, CYL, SPH, DOOR)


# ---------------------------------------------------------------------------------------------------------
# Signed distance, shape by shape
# ---------------------------------------------------------------------------------------------------------

def test_container_walls_floor_ceiling() -> None:
    s = scene_of()
    assert s.distance_and_obstacle([10.0, 0.0, 5.0]) == pytest.approx((5.0, CONTAINER_INDEX))
    assert s.distance([0.5, 0.0, 7.0]) == pytest.approx(0.5)      # start wall
    assert s.distance([10.0, 7.0, 7.0]) == pytest.approx(0.5)     # side wall y = +7.5
    assert s.distance([10.0, 0.0, 0.25]) == pytest.approx(0.25)   # floor
    assert s.distance([10.0, 0.0, 14.0]) == pytest.approx(1.0)    # ceiling
    # Outside the container the distance is negative: minus the distance to the box.
    assert s.distance([-1.0, 0.0, 5.0]) == pytest.approx(-1.0)
    assert s.distance([-3.0, 11.5, 5.0]) == pytest.approx(-5.0)   # beyond an edge: hypot(3, 4)
    np.testing.assert_allclose(s.nearest_point([-3.0, 11.5, 5.0]), [0.0, 7.5, 5.0])


def test_hex_prism_inside_outside_corner_edge_above() -> None:
    s = scene_of(HEX)
    r = 2.55 / 2
    apothem = r * SQRT3 / 2
    cx, cy = 6.0, 0.5
    # Yaw 0: corners at +-x, flat faces at y = cy +- apothem.
    assert s.distance_and_obstacle([cx, cy, 5.0]) == pytest.approx((-apothem, 0))
    assert s.distance([cx, cy + apothem + 0.7, 5.0]) == pytest.approx(0.7)              # facing a flat face
    assert s.distance([cx + r + 0.9, cy, 5.0]) == pytest.approx(0.9)                    # beyond a corner
    # Beyond the corner at 60 degrees, in the corner's outward direction: distance to the vertical edge.
    corner = np.array([cx + r / 2, cy + r * SQRT3 / 2])
    p = corner + 0.6 * np.array([0.5, SQRT3 / 2])
    assert s.distance([p[0], p[1], 5.0]) == pytest.approx(0.6)
    assert s.distance([cx, cy, 10.4]) == pytest.approx(0.4)                             # above the top
    assert s.distance([cx + r + 0.3, cy, 10.4]) == pytest.approx(0.5)                   # above a corner
    assert s.distance([cx, cy + apothem - 0.2, 9.9]) == pytest.approx(-0.1)             # inside, near the top
    np.testing.assert_allclose(s.nearest_point([cx, cy + apothem - 0.2, 9.9]), [cx, cy + apothem - 0.2, 10.0])


def test_yawed_box() -> None:
    s = scene_of(BOX)
    c = np.array([10.0, -4.0, 5.0])
    yaw = math.radians(30.0)
    ex = np.array([math.cos(yaw), math.sin(yaw), 0.0])     # box's own x axis (size 2.0)
    ey = np.array([-math.sin(yaw), math.cos(yaw), 0.0])    # own y axis (size 1.0)
    ez = np.array([0.0, 0.0, 1.0])                         # size 3.0
    assert s.distance(c) == pytest.approx(-0.5)                                          # half the thinnest
    assert s.distance(c + (1.0 + 0.4) * ex) == pytest.approx(0.4)
    assert s.distance(c + (0.5 + 0.25) * ey) == pytest.approx(0.25)
    assert s.distance(c + 1.5 * ez + 0.3 * ez) == pytest.approx(0.3)
    corner = c + 1.0 * ex + 0.5 * ey + 1.5 * ez
    assert s.distance(corner + np.array([0.3, 0.4, 1.2]) @ np.stack([ex, ey, ez])) == pytest.approx(1.3)
    np.testing.assert_allclose(s.nearest_point(corner + 0.2 * (ex + ey + ez)), corner, atol=1e-12)


def test_cylinder() -> None:
    s = scene_of(CYL)
    assert s.distance_and_obstacle([14.0, 4.0, 3.0]) == pytest.approx((-0.8, 0))        # on the axis
    assert s.distance([14.0 + 0.8 + 0.5, 4.0, 3.0]) == pytest.approx(0.5)
    assert s.distance([14.0, 4.0 - 0.3, 5.9]) == pytest.approx(-0.1)                    # near the top cap
    # Above and outside the rim: hypot(0.3, 0.4).
    p = np.array([14.0, 4.0]) + (0.8 + 0.3) * np.array([math.cos(1.0), math.sin(1.0)])
    assert s.distance([p[0], p[1], 6.4]) == pytest.approx(0.5)


def test_sphere() -> None:
    s = scene_of(SPH)
    assert s.distance_and_obstacle([16.0, -4.0, 5.0]) == pytest.approx((-1.0, 0))
    d = np.array([1.0, 2.0, -2.0]) / 3.0
    assert s.distance(np.array([16.0, -4.0, 5.0]) + 2.5 * d) == pytest.approx(1.5)
    np.testing.assert_allclose(s.nearest_point(np.array([16.0, -4.0, 5.0]) + 2.5 * d),
                               np.array([16.0, -4.0, 5.0]) + d)


def test_door_opening_panel_and_seams() -> None:
    s = scene_of(DOOR)
    # The opening spans y in [0.5, 3.5], z in [3.5, 6.5] in the plane x = 12 (panel x in [11.85, 12.15]).
    assert s.distance_and_obstacle([12.0, 2.0, 5.0]) == pytest.approx((1.5, 0))
    assert s.distance([12.0, 2.0, 4.0]) == pytest.approx(0.5)                  # above the sill
    assert s.distance([11.0, 2.0, 5.0]) == pytest.approx(math.hypot(0.85, 1.5))  # to the opening's rim
    assert s.distance([11.0, -3.0, 5.0]) == pytest.approx(0.85)                # in front of the panel
    assert s.distance([12.0, -3.0, 5.0]) == pytest.approx(-0.15)               # inside the panel
    # Inside the material next to a seam between two parts (beside / below the opening), the exact
    # distance is still half the thickness; a minimum over the parts would give -0.01 here.
    assert s.distance([12.0, 0.49, 1.0]) == pytest.approx(-0.15)
    assert s.distance([12.0, 2.0, 3.45]) == pytest.approx(-0.05)               # just below the sill
    np.testing.assert_allclose(s.nearest_point([12.0, 2.0, 3.45]), [12.0, 2.0, 3.5])
    # Outside, near the opening's corner edge on the front face: distance to that edge.
    assert s.distance([11.85 - 0.3, 0.5 + 0.4, 3.5 + 0.0]) == pytest.approx(0.3)
    assert s.distance([12.0, 0.5 + 0.3, 3.5 + 0.4]) == pytest.approx(0.3)      # inside the hole near a corner
    assert s.distance([12.0, 0.5 + 0.3, 3.5 + 0.2]) == pytest.approx(0.2)


def test_door_with_opening_at_the_floor_and_yawed() -> None:
    door = {**DOOR, "yaw_deg": 90.0, "center": [10.0, 0.0], "width_m": 20.0,
            "opening": {"width_m": 2.0, "height_m": 3.0, "bottom_m": 0.0, "offset_m": -4.0}}
    s = scene_of(door)
    # Yaw 90: the panel spans x (its +y goes to mission -x), thickness along y. Opening centre x = 14.
    assert s.distance([14.0, 0.0, 1.5]) == pytest.approx(1.0)
    assert s.distance([14.0, 0.0, 3.2]) == pytest.approx(-0.15)
    assert s.distance([5.0, 0.0, 1.5]) == pytest.approx(-0.15)
    assert s.distance([5.0, 1.0, 1.5]) == pytest.approx(0.85)


def test_nearest_obstacle_index() -> None:
    s = all_shapes_scene()
    assert s.distance_and_obstacle([6.0, 2.0, 5.0])[1] == 0
    assert s.distance_and_obstacle([10.0, -5.0, 5.0])[1] == 1
    assert s.distance_and_obstacle([14.0, 5.2, 3.0])[1] == 2
    assert s.distance_and_obstacle([16.0, -4.0, 6.5])[1] == 3
    assert s.distance_and_obstacle([12.5, -1.0, 5.0])[1] == 4
    assert s.distance_and_obstacle([3.0, 0.0, 14.5])[1] == CONTAINER_INDEX


def test_collides_at_the_boundary() -> None:
    s = scene_of(SPH)
    p = [16.0, -4.0, 5.0 + 1.0 + 0.5]            # 0.5 m above the sphere
    assert s.collides(p, 0.5)                      # touching counts
    assert not s.collides(p, 0.5 - 1e-9)
    assert s.collides([16.0, -4.0, 5.0], 0.0)      # inside
    assert s.collides([0.2, 0.0, 5.0], 0.2)        # touching the start wall
    assert not s.collides([0.2, 0.0, 5.0], 0.19)
    with pytest.raises(ValueError, match="radius_m"):
        s.collides(p, -1.0)


def test_batched_distances_match_single_calls() -> None:
    s = all_shapes_scene()
    rng = np.random.default_rng(3)
    pts = rng.uniform([-1, -8, -1], [21, 8, 16], size=(200, 3))
    d = s.distances(pts)
    assert d.shape == (200,)
    assert d == pytest.approx([s.distance(p) for p in pts])


def test_bad_points_are_refused() -> None:
    s = scene_of()
    with pytest.raises(ValueError, match="NaN"):
        s.distance([1.0, math.nan, 2.0])
    with pytest.raises(ValueError, match="3 numbers"):
        s.distance([1.0, 2.0])
    with pytest.raises(ValueError, match="unit vectors"):
        s.raycast([[1.0, 0.0, 5.0]], [[2.0, 0.0, 0.0]], 10.0)


# ---------------------------------------------------------------------------------------------------------
# Ray casting against analytic answers
# ---------------------------------------------------------------------------------------------------------

def test_raycast_each_shape() -> None:
    s = all_shapes_scene()
    x = [1.0, 0.0, 0.0]
    apothem = 1.275 * SQRT3 / 2
    cases = [
        ([1.0, 0.5, 5.0], x, 6.0 - 1.275 - 1.0),                        # hex corner on -x
        ([6.0, -5.0, 5.0], [0.0, 1.0, 0.0], 5.5 - apothem),               # hex flat face
        ([6.0, 0.5, 12.0], [0.0, 0.0, -1.0], 2.0),                       # hex top
        ([14.0, 4.0, 10.0], [0.0, 0.0, -1.0], 4.0),                      # cylinder top cap
        ([12.5, 4.0, 3.0], x, 14.0 - 0.8 - 12.5),                        # cylinder side
        ([16.0, -4.0, 9.0], [0.0, 0.0, -1.0], 3.0),                      # sphere from above
        ([9.0, -2.5, 5.0], x, 12.0 - 0.15 - 9.0),                        # door panel
        ([9.0, 2.0, 5.0], x, 11.0),                                      # through the opening to the end wall
        ([9.0, 2.0, 3.0], x, 12.0 - 0.15 - 9.0),                         # below the sill
        ([1.0, 0.0, 5.0], [0.0, 0.0, 1.0], 10.0),                        # ceiling
        ([1.0, 0.0, 5.0], [-1.0, 0.0, 0.0], 1.0),                        # start wall
    ]
    o = np.array([c[0] for c in cases], dtype=float)
    d = np.array([c[1] for c in cases], dtype=float)
    t = s.raycast(o, d, 100.0)
    np.testing.assert_allclose(t, [c[2] for c in cases], atol=1e-12)


def test_raycast_yawed_box_and_sphere_off_centre() -> None:
    s = scene_of(BOX, SPH)
    yaw = math.radians(30.0)
    ex = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    c = np.array([10.0, -4.0, 5.0])
    t = s.raycast(c - 5.0 * ex + [0.0, 0.0, 1.2], ex, 100.0)
    assert t[0] == pytest.approx(4.0)
    # A ray 0.6 m beside the sphere's centre meets it 0.8 m before the centre's foot point.
    t = s.raycast([16.0, -4.6, 1.0], [0.0, 0.0, 1.0], 100.0)
    assert t[0] == pytest.approx(4.0 - 0.8)


def test_raycast_miss_start_inside_and_max_range() -> None:
    s = scene_of(HEX)
    t = s.raycast([[1.0, 0.5, 5.0], [6.0, 0.5, 5.0], [1.0, 0.5, 5.0], [-1.0, 0.0, 5.0]],
                  [[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]], 4.0)
    assert t[0] == pytest.approx(6.0 - 1.275 - 1.0)
    assert t[1] == 0.0                      # starts inside the prism
    assert t[2] == math.inf                 # the side wall is 7 m away, beyond max_range_m
    assert t[3] == 0.0                      # starts outside the container


def test_grazing_and_axis_parallel_rays() -> None:
    s = scene_of(HEX)
    apothem = 1.275 * SQRT3 / 2
    # Parallel to the flat face y = 0.5 + apothem, just outside it and just inside it.
    t = s.raycast([[1.0, 0.5 + apothem + 1e-9, 5.0], [1.0, 0.5 + apothem - 1e-3, 5.0]],
                  [[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]], 100.0)
    assert t[0] == pytest.approx(19.0)
    assert 4.0 < t[1] < 5.0


# ---------------------------------------------------------------------------------------------------------
# Properties: raycast agrees with distance; nearest points lie on the surface
# ---------------------------------------------------------------------------------------------------------

SCENE = all_shapes_scene()
coord = st.tuples(st.floats(0.1, 19.9), st.floats(-7.4, 7.4), st.floats(0.1, 14.9))
direction = st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)).filter(
    lambda v: math.sqrt(v[0] ** 2 + v[1] ** 2 + v[2] ** 2) > 0.1)


@settings(max_examples=300, deadline=None)
@given(coord, direction)
def test_raycast_hit_is_on_a_surface_and_the_segment_before_is_free(origin, raw_dir) -> None:
    o = np.array(origin)
    assume(SCENE.distance(o) > 1e-6)  # rays from inside are test_raycast_miss_start_inside_and_max_range's
    d = np.array(raw_dir) / np.linalg.norm(raw_dir)
    t = SCENE.raycast(o, d, 100.0)[0]
    assert math.isfinite(t) and t > 0.0        # the container is closed
    assert abs(SCENE.distance(o + t * d)) < 1e-9
    # The segment before the hit is free: distance >= 0, and 0 only where the ray grazes a face (such as
    # a ray in the plane of a door opening's side, which hypothesis likes to find).
    before = o + np.linspace(0.0, 0.999, 400)[:, None] * t * d
    assert np.all(SCENE.distances(before) >= 0.0)


@settings(max_examples=60, deadline=None)
@given(coord, direction)
def test_raycast_agrees_with_sphere_tracing(origin, raw_dir) -> None:
    o = np.array(origin)
    assume(SCENE.distance(o) > 1e-3)
    d = np.array(raw_dir) / np.linalg.norm(raw_dir)
    t_ray = SCENE.raycast(o, d, 100.0)[0]
    # Sphere tracing with the exact distance never steps past the first surface.
    t = 0.0
    for _ in range(20000):
        step = SCENE.distance(o + t * d)
        if step < 1e-10:
            break
        t += step
        assert t <= t_ray + 1e-9
    else:
        # A ray grazing a surface converges slowly; it must still not have passed the hit.
        assert t <= t_ray + 1e-9
        return
    assert t == pytest.approx(t_ray, abs=1e-7)


@settings(max_examples=300, deadline=None)
@given(st.tuples(st.floats(-2, 22), st.floats(-9, 9), st.floats(-2, 17)))
def test_nearest_point_is_on_the_surface_at_the_distance(point) -> None:
    p = np.array(point)
    d = SCENE.distance(p)
    q = SCENE.nearest_point(p)
    assert np.linalg.norm(p - q) == pytest.approx(abs(d), abs=1e-9)
    assert abs(SCENE.distance(q)) < 1e-9


@pytest.mark.parametrize("name", ["train", "ts1", "ts2", "ts3"])
def test_bundled_scenes_compile_and_route_ends_are_free(name: str) -> None:
    mission = load_mission(name)
    s = Scene.from_mission(mission)
    assert s.distance(mission.route.start) > 0.0
    assert s.distance(mission.route.goal) > 0.0
