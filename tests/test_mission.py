"""Mission files: the format of the issue, bundled names, and the exact error for each bad file."""

import subprocess
import sys
from pathlib import Path

import pytest

from sim.world.mission import MissionError, load_mission, parse_mission

BAD = Path(__file__).parent / "data" / "bad_missions"

# Each bad file in tests/data/bad_missions and the exact message it must give ({path} is the file).
EXPECTED_ERRORS = {
    "door_opening_above_panel.yaml": (
        "{path}: 1 problem(s) in the mission:\n{path}:5: obstacles[0]: opening top (bottom_m + "
        "height_m = 16.0 m) is above the panel height 15.0 m; lower the opening or raise the panel"
    ),
    "start_on_geofence.yaml": (
        "{path}:3: route.start = [1.0, 0.0, 5.0] leaves 0.00 m to the vehicle's geofence, which is the container "
        "less 1 m on the walls and ceiling (x in [1, 19], y in [-6.5, 6.5], z <= 14 m); 0.5 m are needed to arm, "
        "take off and hover there: keep it at least 1.5 m from every wall and the ceiling"
    ),
    "start_jitter_beyond_geofence.yaml": (
        "{path}:3: route.start = [2.0, 1.8, 5.0] leaves 0.20 m to the vehicle's geofence (counting "
        "trials.start_jitter_m), which is the container less 1 m on the walls and ceiling (x in [1, 19], y in "
        "[-3, 3], z <= 14 m); 0.5 m are needed to arm, take off and hover there: keep it at least 1.5 m from every "
        "wall and the ceiling with the jitter added"
    ),
    "goal_outside_container.yaml": (
        "{path}:3: route.goal = [25.0, 0.0, 5.0] is outside the container (x in 0..20.0, y in "
        "-7.5..7.5, z in 0..15.0); move it inside"
    ),
    "goal_radius_too_small.yaml": (
        "{path}: 1 problem(s) in the mission:\n{path}:3: route.goal_radius_m = 0.05: must be at "
        "least 0.2 m so that arrival can be detected"
    ),
    "missing_radius.yaml": (
        "{path}: 1 problem(s) in the mission:\n{path}:5: obstacles[0].radius_m: required field is "
        "missing; add it (see docs/missions.md)"
    ),
    "missing_route.yaml": (
        "{path}: 1 problem(s) in the mission:\n{path}:1: route: required field is missing; add it "
        "(see docs/missions.md)"
    ),
    "negative_container.yaml": (
        "{path}: 1 problem(s) in the mission:\n{path}:2: container.width_m = -15.0: must be a "
        "positive length of at least 0.001 m; give a positive value"
    ),
    "negative_diameter.yaml": (
        "{path}: 1 problem(s) in the mission:\n{path}:5: obstacles[0].diameter_m = -2.55: must be a "
        "positive length of at least 0.001 m; give a positive value"
    ),
    "not_a_mapping.yaml": (
        "{path}: a mission file must be a YAML mapping with keys name, container, route, obstacles;"
        " found list"
    ),
    "start_inside_obstacle.yaml": (
        "{path}:3: route.start = [1.0, 0.0, 5.0] is inside obstacles[0] (hex_prism); move it out of"
        " the obstacle"
    ),
    "start_two_coordinates.yaml": (
        "{path}: 1 problem(s) in the mission:\n{path}:3: route.start: too few values; give all "
        "coordinates (x, y for prisms, cylinders and doors; x, y, z for points, boxes and spheres)"
    ),
    "unknown_key_in_obstacle.yaml": (
        "{path}: 2 problem(s) in the mission:\n{path}:5: obstacles[0].radius_m: required field is "
        "missing; add it (see docs/missions.md)\n{path}:5: obstacles[0].radius: unknown key; remove "
        "it or check its spelling (docs/missions.md lists the fields)"
    ),
    "unknown_shape.yaml": (
        "{path}: 1 problem(s) in the mission:\n{path}:5: obstacles[0].shape: unknown shape "
        "'pyramid'; use one of hex_prism, box, cylinder, sphere, door"
    ),
    "unknown_top_level_key.yaml": (
        "{path}: 1 problem(s) in the mission:\n{path}:4: wind_mps: unknown key; remove it or check "
        "its spelling (docs/missions.md lists the fields)"
    ),
    "yaml_syntax.yaml": (
        "{path}:4:1: YAML syntax error: expected ',' or '}', but got '<scalar>' (while parsing a "
        "flow mapping that starts at line 3); fix the YAML at that place"
    ),
    "zero_trials.yaml": (
        "{path}: 1 problem(s) in the mission:\n{path}:4: trials.count = 0: Input should be greater "
        "than 0; give a positive value"
    ),
}

ISSUE_EXAMPLE = """
name: train
container: {length_m: 20.0, width_m: 15.0, height_m: 15.0}
route: {start: [2.0, 0.0, 5.0], goal: [18.0, 0.0, 5.0], goal_radius_m: 1.0}
obstacles:
  - {shape: hex_prism, center: [6.0, 0.5], diameter_m: 2.55, height_m: 15.0, yaw_deg: 0.0}
  - {shape: box, center: [10.0, -2.0, 5.0], size_m: [2.0, 2.0, 2.0], yaw_deg: 30.0}
  - {shape: cylinder, center: [14.0, 1.0], radius_m: 0.8, height_m: 15.0}
  - {shape: sphere, center: [16.0, -1.0, 5.0], radius_m: 1.0}
  - {shape: door, center: [12.0, 0.0], yaw_deg: 0.0, width_m: 15.0, height_m: 15.0, thickness_m: 0.3,
     opening: {width_m: 3.0, height_m: 3.0, bottom_m: 3.5, offset_m: 2.0}}
trials: {count: 100, start_jitter_m: [0.0, 1.0, 0.3], time_limit_s: 90.0}
"""


def test_bad_files_are_at_least_ten() -> None:
    assert len(EXPECTED_ERRORS) >= 10
    assert sorted(EXPECTED_ERRORS) == sorted(p.name for p in BAD.glob("*.yaml"))


@pytest.mark.parametrize("name", sorted(EXPECTED_ERRORS))
def test_bad_file_gives_its_exact_error(name: str) -> None:
    path = BAD / name
    with pytest.raises(MissionError) as info:
        load_mission(path)
    assert str(info.value) == EXPECTED_ERRORS[name].replace("{path}", str(path))


def test_issue_example_is_accepted() -> None:
    mission = parse_mission(ISSUE_EXAMPLE, source="example.yaml")
    assert [o.shape for o in mission.obstacles] == ["hex_prism", "box", "cylinder", "sphere", "door"]
    assert mission.route.length_m == pytest.approx(16.0)
    assert mission.trials.start_jitter_m == (0.0, 1.0, 0.3)
    door = mission.obstacles[4]
    assert door.opening.offset_m == 2.0 and door.thickness_m == 0.3


def test_bundled_name_and_path_load_the_same_mission(tmp_path: Path) -> None:
    from sim.world.mission import BUNDLED_DIR

    copy = tmp_path / "my_ts1.yaml"
    copy.write_text((BUNDLED_DIR / "ts1.yaml").read_text())
    assert load_mission("ts1") == load_mission(copy) == load_mission(str(copy))


def test_unknown_name_lists_bundled_ones() -> None:
    with pytest.raises(MissionError, match=r"unknown mission 'ts9'.*train, ts1, ts2, ts3"):
        load_mission("ts9")


def test_missing_file_is_named() -> None:
    with pytest.raises(MissionError, match=r"nowhere/scene.yaml: no such mission file"):
        load_mission("nowhere/scene.yaml")


def test_cli_reports_bad_file_with_exit_code_2_and_no_traceback() -> None:
    path = BAD / "unknown_shape.yaml"
    result = subprocess.run([sys.executable, "-m", "snakefly", "scene", "check", str(path)],
                            capture_output=True, text=True)
    assert result.returncode == 2
    assert "Traceback" not in result.stderr
    expected = EXPECTED_ERRORS["unknown_shape.yaml"].replace("{path}", str(path))
    assert result.stderr.strip() == "snakefly: error: " + expected
