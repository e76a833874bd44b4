"""Generated training scenes: valid missions, flyable, varied, deterministic, mostly blocking the straight route;
and the env that draws one per reset. Timing is not tested here."""

from __future__ import annotations

import math
import warnings
from dataclasses import replace

import gymnasium
import numpy as np
import pytest
import yaml
from free_space import route_connected
from gymnasium.utils.env_checker import check_env

from policy.env import EnvConfig, NavEnv
from sim.world.geofence import ROUTE_FENCE_CLEARANCE_M, Geofence, start_box_corners
from sim.world.geometry import Scene
from sim.world.mission import SHAPES, Mission, load_mission, parse_mission
from sim.world.scenegen import SceneGenConfig, SceneGenError, clearance_mask, generate_mission, is_flyable

CONFIG = SceneGenConfig()
SCENES = 60
VEHICLE_RADIUS_M = 0.342


@pytest.fixture(scope="module")
def scenes() -> list[Mission]:
    rng = np.random.default_rng(1234)
    return [generate_mission(rng, CONFIG) for _ in range(SCENES)]


@pytest.fixture(scope="module")
def many_containers() -> list[Mission]:
    """Scenes of short routes with few obstacles: quick to draw, for the container ranges over many seeds."""
    cfg = replace(CONFIG, route_length_range_m=(15.0, 15.0), obstacle_count_range=(2, 2))
    return [generate_mission(np.random.default_rng(seed), cfg) for seed in range(150)]


def test_generated_missions_validate_like_files(scenes: list[Mission]) -> None:
    for mission in scenes:
        text = yaml.safe_dump(mission.model_dump(mode="json"), sort_keys=False)
        assert parse_mission(text, source="generated") == mission  # with the geofence and placement checks
        c, route = mission.container, mission.route
        assert CONFIG.width_range_m[0] <= c.width_m <= CONFIG.width_range_m[1]
        assert CONFIG.height_range_m[0] <= c.height_m <= CONFIG.height_range_m[1]
        assert CONFIG.route_length_range_m[0] <= route.length_m <= CONFIG.route_length_range_m[1] + 1e-9
        assert c.length_m == pytest.approx(route.length_m + 2 * CONFIG.route_end_offset_m)
        z = route.start[2]
        assert CONFIG.route_altitude_range_m[0] <= z <= min(CONFIG.route_altitude_range_m[1], c.height_m - 2.5)
        assert route.start == (2.0, 0.0, z)
        assert route.goal == (c.length_m - 2.0, 0.0, z)
        assert mission.trials.time_limit_s == pytest.approx(50.0 + 2.5 * route.length_m)
        assert math.hypot(c.length_m, c.width_m, c.height_m) <= CONFIG.max_diagonal_m


def test_containers_cover_their_ranges_over_many_seeds(many_containers: list[Mission],
                                                        scenes: list[Mission]) -> None:
    widths = np.array([m.container.width_m for m in many_containers])
    heights = np.array([m.container.height_m for m in many_containers])
    altitudes = np.array([m.route.start[2] for m in many_containers])
    assert widths.min() < 7.5 and widths.max() > 19.5 and (widths < 9.0).sum() >= 10
    assert heights.min() < 6.5 and heights.max() > 19.5
    assert altitudes.min() < 3.0 and altitudes.max() > 7.5
    # Uniform in width although narrow containers fail the flyability check more often: obstacles are redrawn,
    # the container is not.
    assert abs(np.median(widths) - 13.5) < 1.5
    lengths = np.array([m.route.length_m for m in scenes])
    assert lengths.min() < 20.0 and lengths.max() > 55.0
    assert CONFIG.max_diagonal_m == pytest.approx(math.hypot(64.0, 20.0, 20.0))


def test_obstacle_count_grows_with_the_floor_along_the_route(scenes: list[Mission]) -> None:
    counts = np.array([len(m.obstacles) for m in scenes])
    area = np.array([m.route.length_m * m.container.width_m for m in scenes])
    assert counts.min() >= CONFIG.obstacle_count_range[0] and counts.max() <= CONFIG.obstacle_count_range[1]
    assert counts.max() > 9
    small, large = area < np.quantile(area, 0.3), area > np.quantile(area, 0.7)
    assert counts[large].mean() > 2 * counts[small].mean()


def test_narrow_containers_are_flyable_inside_the_geofence() -> None:
    cfg = replace(CONFIG, width_range_m=(7.0, 7.0), route_length_range_m=(15.0, 30.0),
                  shape_probabilities=(0.3, 0.2, 0.15, 0.1, 0.25))
    rng = np.random.default_rng(3)
    doors = 0
    for _ in range(12):
        mission = generate_mission(rng, cfg)
        assert mission.container.width_m == 7.0
        assert is_flyable(mission, cfg) and route_connected(mission, cfg.clearance_m), mission.description
        fence = Geofence.of_container(mission.container)
        corners = start_box_corners(mission.route.start, mission.trials.start_jitter_m)
        assert min(fence.inside_distance_m(p) for p in corners) >= ROUTE_FENCE_CLEARANCE_M
        assert fence.inside_distance_m(mission.route.goal) >= ROUTE_FENCE_CLEARANCE_M
        # The whole start-jitter span lies in the band the detours keep (wall_clearance_m from the walls).
        assert mission.trials.start_jitter_m[1] < mission.container.width_m / 2 - cfg.wall_clearance_m
        for o in mission.obstacles:
            if o.shape == "door":
                doors += 1
                band = mission.container.width_m / 2 - cfg.wall_clearance_m
                assert abs(o.opening.offset_m) + o.opening.width_m / 2 <= band + 1e-9
        parse_mission(yaml.safe_dump(mission.model_dump(mode="json")), source="narrow")
    assert doors >= 2


def test_generated_missions_are_flyable_by_an_independent_search(scenes: list[Mission]) -> None:
    for mission in scenes:
        assert is_flyable(mission, CONFIG)
        assert route_connected(mission, CONFIG.clearance_m), mission.description
    assert CONFIG.clearance_m == pytest.approx(VEHICLE_RADIUS_M + 0.6)


@pytest.mark.parametrize("name", ["generated", "ts1", "ts2", "ts3"])
def test_coarse_to_fine_clearance_mask_equals_querying_every_cell(name: str, scenes: list[Mission]) -> None:
    missions = scenes[:8] if name == "generated" else [load_mission(name)]
    for mission in missions:
        scene, c, z = Scene.from_mission(mission), mission.container, mission.route.start[2]
        xs = np.arange(0.1, c.length_m, 0.2)
        ys = np.arange(-c.width_m / 2 + 0.1, c.width_m / 2, 0.2)
        gx, gy = np.meshgrid(xs, ys, indexing="ij")
        every = scene.distances(np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, z)])).reshape(gx.shape)
        assert np.array_equal(clearance_mask(scene, xs, ys, z, CONFIG.clearance_m), every > CONFIG.clearance_m)


def test_bundled_scenes_are_flyable_by_the_same_check() -> None:
    for name in ("train", "ts1", "ts2", "ts3"):
        assert is_flyable(load_mission(name), CONFIG), name


def test_flyability_check_rejects_a_walled_off_route() -> None:
    walled = Mission.model_validate({
        "name": "walled", "container": {"length_m": 20.0, "width_m": 15.0, "height_m": 15.0},
        "route": {"start": (2.0, 0.0, 5.0), "goal": (18.0, 0.0, 5.0)},
        "obstacles": [{"shape": "box", "center": (10.0, 0.0, 7.5), "size_m": (0.5, 15.0, 15.0)}]})
    assert not is_flyable(walled, CONFIG)
    # A door whose opening is too narrow for the clearance is walled off too; a wide one is not.
    door = {"shape": "door", "center": (10.0, 0.0), "width_m": 15.0, "height_m": 15.0, "thickness_m": 0.3}
    narrow, wide = ({**door, "opening": {"width_m": w, "height_m": 3.0, "bottom_m": 3.5, "offset_m": 2.0}}
                    for w in (1.5, 3.0))
    base = walled.model_dump()
    assert not is_flyable(Mission.model_validate({**base, "obstacles": [narrow]}), CONFIG)
    assert is_flyable(Mission.model_validate({**base, "obstacles": [wide]}), CONFIG)


def test_straight_route_is_blocked_in_most_scenes(scenes: list[Mission]) -> None:
    s = np.linspace(0.0, 1.0, 2000)[:, None]
    blocked = 0
    for mission in scenes:
        points = np.asarray(mission.route.start) + s * (np.asarray(mission.route.goal) - mission.route.start)
        blocked += Scene.from_mission(mission).distances(points).min() < VEHICLE_RADIUS_M
    assert blocked >= 0.9 * len(scenes)


def test_scenes_are_varied(scenes: list[Mission]) -> None:
    lengths = [m.container.length_m for m in scenes]
    counts = {len(m.obstacles) for m in scenes}
    shapes = {o.shape for m in scenes for o in m.obstacles}
    assert max(lengths) - min(lengths) > 30.0
    assert len(counts) >= 8
    assert shapes == set(SHAPES)  # every shape of the mission format
    assert all(p > 0 for p in CONFIG.shape_probabilities)
    prisms = sum(o.shape == "hex_prism" for m in scenes for o in m.obstacles)
    assert prisms > 0.3 * sum(len(m.obstacles) for m in scenes)  # the paper's shape stays the common one
    assert len({m.obstacles[0].center for m in scenes}) == len(scenes)
    boxes = [o for m in scenes for o in m.obstacles if o.shape == "box"]
    assert {b.size_m[2] == b.size_m[0] for b in boxes} == {True, False}  # cubes and standing pillars


def test_generation_is_deterministic_under_the_rng() -> None:
    a = [generate_mission(np.random.default_rng(5), CONFIG) for _ in range(2)]
    assert a[0] == a[1]
    assert generate_mission(np.random.default_rng(6), CONFIG) != a[0]
    rng_a, rng_b = np.random.default_rng(9), np.random.default_rng(9)
    assert [generate_mission(rng_a) for _ in range(3)] == [generate_mission(rng_b) for _ in range(3)]


def test_impossible_config_is_refused_with_a_clear_error() -> None:
    # One door whose opening is narrower than twice the clearance plus a grid cell: in a 7 m container its
    # centre lies 1.05 m off the route, 0.05 m from the nearest cells, none of which keeps the clearance.
    crowded = SceneGenConfig(width_range_m=(7.0, 7.0), obstacle_count_range=(1, 1),
                             shape_probabilities=(0.0, 0.0, 0.0, 0.0, 1.0),
                             door_opening_width_range_m=(1.9, 1.9), max_attempts=3)
    with pytest.raises(SceneGenError, match="no flyable scene"):
        generate_mission(np.random.default_rng(0), crowded)
    with pytest.raises(ValueError, match="shape_probabilities"):
        SceneGenConfig(shape_probabilities=(0.5, 0.5, 0.5, 0.0, 0.0))
    with pytest.raises(ValueError, match="route_length_range_m"):
        SceneGenConfig(route_length_range_m=(30.0, 20.0))
    with pytest.raises(ValueError, match="width_range_m"):
        SceneGenConfig(width_range_m=(4.0, 20.0))  # the jittered start would touch the geofence
    with pytest.raises(ValueError, match="route_altitude_range_m"):
        SceneGenConfig(height_range_m=(4.0, 20.0))  # no room for the lowest route under the ceiling
    with pytest.raises(ValueError, match="ceiling_clearance_m"):
        SceneGenConfig(ceiling_clearance_m=1.5)
    with pytest.raises(ValueError, match="door_opening_height_range_m"):
        SceneGenConfig(door_opening_height_range_m=(2.5, 4.0))


# --------------------------------------------------------------------------------------------------------
def test_env_with_generator_passes_the_env_checker() -> None:
    # Made through the registry, so the checker also tries the rgb_array render mode from the spec.
    env = gymnasium.make("policy.registration:snakefly/Nav-v0", scene_generator=SceneGenConfig())
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    assert [str(w.message) for w in caught] == []


def test_env_changes_scene_every_reset_with_a_fixed_space() -> None:
    env = NavEnv(mission="generated")
    space = env.observation_space
    seen = []
    for seed in (None, None, None):
        obs, info = env.reset(seed=seed)
        assert env.observation_space == space and space.contains(obs)
        assert env.autopilot.mission is env.mission and env.scene.mission is env.mission
        assert env.time_limit_s == env.mission.trials.time_limit_s
        seen.append(env.mission)
        obs, _, _, _, info = env.step(np.zeros(2, dtype=np.float32))
        assert info["distance_to_goal_m"] == pytest.approx(
            float(np.linalg.norm(np.asarray(env.mission.route.goal) - info["true_position_m"])))
    assert len({m.model_dump_json() for m in seen}) == 3


def test_env_with_generator_is_repeatable_under_a_seed() -> None:
    env = NavEnv(scene_generator=SceneGenConfig())
    runs = []
    for _ in range(2):
        obs, _ = env.reset(seed=11)
        missions = [env.mission]
        trace = [obs["depth"].copy()]
        for _ in range(3):
            obs, reward, *_ = env.step(np.array([0.5, 0.2], dtype=np.float32))
            trace.append((obs["depth"].copy(), reward))
        env.reset()
        missions.append(env.mission)
        runs.append((missions, trace))
    (ma, ta), (mb, tb) = runs
    assert ma == mb and ma[0] != ma[1]
    assert np.array_equal(ta[0], tb[0])
    for (depth_a, reward_a), (depth_b, reward_b) in zip(ta[1:], tb[1:], strict=True):
        assert np.array_equal(depth_a, depth_b) and reward_a == reward_b


def test_generator_with_an_explicit_mission_is_refused() -> None:
    with pytest.raises(ValueError, match="scene_generator"):
        EnvConfig(mission="ts1", scene_generator=SceneGenConfig())
    with pytest.raises(ValueError, match="SceneGenConfig"):
        EnvConfig(scene_generator={"route_length_range_m": (16.0, 20.0)})  # type: ignore[arg-type]
    assert EnvConfig().generator is None


def test_obstacles_stand_close_to_a_door(scenes: list[Mission]) -> None:
    # A generator that never draws an obstacle within 2 m of a door panel never trains the turn towards an
    # off-route opening right after a detour (its earlier door_gap_m, 2.5 m, never did).
    gaps = []
    for mission in scenes:
        doors = [o for o in mission.obstacles if o.shape == "door"]
        others = [o for o in mission.obstacles if o.shape != "door"]
        if not doors or not others:
            continue
        rest = Scene.from_mission(mission.model_copy(update={"obstacles": others}))
        half_room = mission.container.width_m / 2 - 3.0  # the side walls are surfaces too: keep 3 m from them
        if half_room <= 0.0:
            continue
        ys = np.linspace(-half_room, half_room, 301)
        for door in doors:
            for face_x in (door.center[0] - door.thickness_m / 2, door.center[0] + door.thickness_m / 2):
                panel = np.column_stack([np.full_like(ys, face_x), ys, np.full_like(ys, mission.route.start[2])])
                gaps.append(float(rest.distances(panel).min()))
    assert len(gaps) >= 10
    assert min(gaps) >= CONFIG.door_gap_m - 1e-6  # bounding circles keep at least the configured gap
    assert sum(g < 2.0 for g in gaps) >= 3


def test_screened_doors_stand_behind_a_blocking_solid_and_stay_flyable() -> None:
    cfg = SceneGenConfig(screened_door_probability=1.0)
    rng = np.random.default_rng(77)
    screened = 0
    for _ in range(15):
        mission = generate_mission(rng, cfg)
        assert is_flyable(mission, cfg) and route_connected(mission, cfg.clearance_m), mission.description
        door = next(o for o in mission.obstacles if o.shape == "door")
        panel_x = door.center[0] - door.thickness_m / 2
        route_z = mission.route.start[2]
        # The screen: a solid that the straight route hits, within door_gap_m + the extra gap of the panel.
        near = Scene.from_mission(mission.model_copy(update={"obstacles": [
            o for o in mission.obstacles if o.shape != "door" and 0 < panel_x - o.center[0] < 5.0]}))
        ys = np.zeros(50)
        xs = np.linspace(panel_x - cfg.door_gap_m - cfg.screen_extra_gap_range_m[1] - 3.5, panel_x, 50)
        screened += bool((near.distances(np.column_stack([xs, ys, np.full(50, route_z)])) <= 0.0).any())
    assert screened >= 12  # a draw that cannot fit a screen (20 tries) goes on without one
    # Off by default, and the default scenes keep their seeds' layouts.
    assert SceneGenConfig().screened_door_probability == 0.0
    assert generate_mission(np.random.default_rng(5)) == generate_mission(
        np.random.default_rng(5), SceneGenConfig(screened_door_probability=0.0))
    with pytest.raises(ValueError, match="screened_door_probability"):
        SceneGenConfig(screened_door_probability=1.5)
