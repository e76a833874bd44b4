"""Mission files: the loader with clear errors, and the checks that need the scene's geometry.

A mission is named by a bundled name (`train`, `ts1`, ...) or by a path to a YAML file. All
coordinates are in the mission frame (metres, z up; see `sim.world.frames` and docs/conventions.md).
The format is documented field by field in docs/missions.md; the model itself (the pydantic classes,
re-exported here) is `sim.world.mission_model`, which the geometry is built from.
"""

from __future__ import annotations

from pathlib import Path

import yaml
from pydantic import ValidationError

from sim.errors import UserInputError
from sim.world.mission_model import (
    MAX_EXTENT_M,
    MIN_GOAL_RADIUS_M,
    MIN_SIZE_M,
    SHAPES,
    Box,
    Container,
    Cylinder,
    Door,
    DoorOpening,
    Finite,
    HexPrism,
    Home,
    Mission,
    NonNegativeLength,
    Obstacle,
    Point2,
    Point3,
    PositiveLength,
    Route,
    Sphere,
    Trials,
)

__all__ = [
    "BUNDLED_DIR", "MAX_EXTENT_M", "MAX_FILE_BYTES", "MAX_NESTING", "MIN_GOAL_RADIUS_M", "MIN_SIZE_M", "SHAPES", "Box",
    "Container", "Cylinder", "Door", "DoorOpening", "Finite", "HexPrism", "Home", "Mission", "MissionError",
    "NonNegativeLength", "Obstacle", "Point2", "Point3", "PositiveLength", "Route", "Sphere", "Trials",
    "bundled_names", "load_mission", "parse_mission", "resolve_mission_path",
]

# A mission file is a page of YAML; anything far larger is not one (and would make the parser slow).
MAX_FILE_BYTES = 1_000_000
MAX_NESTING = 32


class MissionError(UserInputError):
    """A mission file or name that cannot be used; the message names file, field, value and fix."""


BUNDLED_DIR = Path(__file__).resolve().parents[2] / "missions"


def bundled_names() -> list[str]:
    """Names of the missions shipped with snakefly."""
    return sorted(p.stem for p in BUNDLED_DIR.glob("*.yaml"))


def resolve_mission_path(name_or_path: str | Path) -> Path:
    """Path of a bundled mission name, or the given path if it names a file."""
    text = str(name_or_path)
    if text in bundled_names():
        return BUNDLED_DIR / f"{text}.yaml"
    path = Path(text)
    if path.suffix.lower() in (".yaml", ".yml") or path.exists() or "/" in text:
        if not path.is_file():
            raise MissionError(f"{path}: no such mission file. Give a path to a YAML file, or one of the "
                               f"bundled names: {', '.join(bundled_names())}")
        return path
    raise MissionError(f"unknown mission {text!r}: give a path to a YAML file, or one of the bundled names: "
                       f"{', '.join(bundled_names())}")


def load_mission(name_or_path: str | Path) -> Mission:
    """Load and validate a mission by bundled name or file path; raise `MissionError` if it is unusable."""
    path = resolve_mission_path(name_or_path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise MissionError(f"{path}: cannot read the file ({exc})") from None
    return parse_mission(text, source=str(path))


def parse_mission(text: str, source: str = "<string>") -> Mission:
    """Validate mission YAML text; `source` names it in error messages."""
    _refuse_unreasonable_yaml(text, source)
    try:
        data = yaml.safe_load(text)
    except (RecursionError, ValueError) as exc:
        # PyYAML recursion on absurd nesting, or Python's limit on integer literals (4300 digits).
        raise MissionError(f"{source}: cannot read the YAML ({type(exc).__name__}: {str(exc)[:120]}); a mission "
                           f"file holds short numbers and shallow mappings, see docs/missions.md") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"{mark.line + 1}:{mark.column + 1}:" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc)
        context, context_mark = getattr(exc, "context", None), getattr(exc, "context_mark", None)
        if context and context_mark is not None:
            problem += f" ({context} that starts at line {context_mark.line + 1})"
        raise MissionError(f"{source}:{where} YAML syntax error: {problem}; fix the YAML at that place") \
            from None
    if not isinstance(data, dict):
        raise MissionError(f"{source}: a mission file must be a YAML mapping with keys name, container, "
                           f"route, obstacles; found {type(data).__name__}")
    try:
        mission = Mission.model_validate(data)
    except ValidationError as exc:
        raise MissionError(_format_validation_error(source, text, data, exc)) from None
    problems = _placement_problems(mission)
    if problems:
        lines_of = _yaml_lines(text)
        raise MissionError("\n".join(f"{source}:{lines_of.get(field, 1)}: {field_path} {message}"
                                     for field, field_path, message in problems))
    return mission


_FIXES = {
    "greater_than": "give a positive value",
    "greater_than_equal": "give a larger value",
    "less_than_equal": "give a smaller value (scenes are at most 100 km across)",
    "finite_number": "give a finite number",
    "float_parsing": "give a number",
    "float_type": "give a number",
    "int_parsing": "give a whole number",
    "int_from_float": "give a whole number",
    "string_type": "give a text value",
    "tuple_type": "give a list like [x, y] or [x, y, z]",
    "list_type": "give a list (YAML '- item' lines or [a, b])",
    "model_type": "give a mapping of fields (key: value)",
    "too_long": "remove the extra values",
    "literal_error": "use one of the allowed values",
}


def _refuse_unreasonable_yaml(text: str, source: str) -> None:
    """Refuse input no mission file looks like before PyYAML spends time or memory on it."""
    if len(text) > MAX_FILE_BYTES:
        raise MissionError(f"{source}: {len(text)} characters is too large for a mission file (at most "
                           f"{MAX_FILE_BYTES}); give the scene's YAML, see docs/missions.md")
    depth = deepest = 0
    for ch in text:
        if ch in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif ch in "]}":
            depth -= 1
    if deepest > MAX_NESTING:
        raise MissionError(f"{source}: brackets nest {deepest} deep (at most {MAX_NESTING}); a mission file "
                           f"needs only a few levels, see docs/missions.md")
    try:
        for token in yaml.scan(text):
            if isinstance(token, yaml.AliasToken | yaml.AnchorToken):
                mark = token.start_mark
                raise MissionError(f"{source}:{mark.line + 1}:{mark.column + 1}: YAML anchors and aliases "
                                   f"(&name, *name) are not supported in mission files; write the values out")
    except yaml.YAMLError:
        return  # the parser reports syntax errors with their position
    except RecursionError:
        raise MissionError(f"{source}: the YAML nests too deeply to read; see docs/missions.md") from None


def _format_validation_error(source: str, text: str, data: dict, exc: ValidationError) -> str:
    lines_of = _yaml_lines(text)
    out = [f"{source}: {exc.error_count()} problem(s) in the mission:"]
    for err in exc.errors():
        loc = tuple(k for k in err["loc"] if not (isinstance(k, str) and k in SHAPES))
        path = _field_path(loc)
        line = lines_of.get(loc) or lines_of.get(loc[:-1])
        where = f"{source}:{line}: " if line else "  "
        kind = err["type"]
        value = err.get("input")
        if kind == "extra_forbidden":
            out.append(f"{where}{path}: unknown key; remove it or check its spelling (docs/missions.md lists "
                       f"the fields)")
        elif kind == "missing" and loc and isinstance(loc[-1], int):
            parent = _field_path(loc[:-1])
            out.append(f"{where}{parent}: too few values; give all coordinates (x, y for prisms, "
                       f"cylinders and doors; x, y, z for points, boxes and spheres)")
        elif kind == "missing":
            out.append(f"{where}{path}: required field is missing; add it (see docs/missions.md)")
        elif kind in ("union_tag_invalid", "union_tag_not_found"):
            shape = value.get("shape") if isinstance(value, dict) else value
            out.append(f"{where}{path}.shape: unknown shape {shape!r}; use one of {', '.join(SHAPES)}")
        else:
            msg = err["msg"].removeprefix("Value error, ")
            fix = _FIXES.get(kind)
            if kind == "greater_than_equal" and err.get("ctx", {}).get("ge") == MIN_SIZE_M:
                msg, fix = f"must be a positive length of at least {MIN_SIZE_M} m", "give a positive value"
            shown = "" if isinstance(value, dict | list) else f" = {_short(repr(value))}"
            out.append(f"{where}{path}{shown}: {msg}" + (f"; {fix}" if fix else ""))
    return "\n".join(out)


def _short(text: str, limit: int = 80) -> str:
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _field_path(loc: tuple) -> str:
    parts: list[str] = []
    for key in loc:
        if isinstance(key, int):
            parts.append(f"[{key}]")
        else:
            parts.append(f".{key}" if parts else str(key))
    return "".join(parts) or "(top level)"


def _yaml_lines(text: str) -> dict[tuple, int]:
    """1-based line of every node of the YAML document, keyed by its field path."""
    try:
        root = yaml.compose(text)
    except yaml.YAMLError:
        return {}
    lines: dict[tuple, int] = {}

    def walk(node: yaml.Node, path: tuple) -> None:
        lines[path] = node.start_mark.line + 1
        if isinstance(node, yaml.MappingNode):
            for key_node, value_node in node.value:
                lines[(*path, key_node.value)] = key_node.start_mark.line + 1
                walk(value_node, (*path, key_node.value))
                lines[(*path, key_node.value)] = key_node.start_mark.line + 1
        elif isinstance(node, yaml.SequenceNode):
            for i, item in enumerate(node.value):
                walk(item, (*path, i))

    if root is not None:
        walk(root, ())
    return lines


def _placement_problems(mission: Mission) -> list[tuple[tuple, str, str]]:
    """Start and goal must lie inside the container, outside every obstacle and well inside the geofence.

    Returns (field location, field path, message) for each problem.
    """
    from sim.world.geometry import Scene  # late: the geometry's numba kernels load only when a mission is checked

    scene = Scene.from_mission(mission)
    c = mission.container
    problems = []
    for key, point in (("start", mission.route.start), ("goal", mission.route.goal)):
        field = ("route", key)
        shown = f"= {list(point)}"
        x, y, z = point
        if not (0.0 < x < c.length_m and -c.width_m / 2 < y < c.width_m / 2 and 0.0 < z < c.height_m):
            problems.append((field, f"route.{key}", f"{shown} is outside the container (x in 0..{c.length_m}, "
                             f"y in {-c.width_m / 2}..{c.width_m / 2}, z in 0..{c.height_m}); move it inside"))
            continue
        d, index = scene.distance_and_obstacle(point)
        if d <= 0.0 and index >= 0:
            problems.append((field, f"route.{key}", f"{shown} is inside obstacles[{index}] "
                             f"({mission.obstacles[index].shape}); move it out of the obstacle"))
            continue
        problems.extend(_fence_problems(mission, key, point))
    return problems


def _fence_problems(mission: Mission, key: str, point: tuple[float, float, float]) -> list[tuple[tuple, str, str]]:
    """The route's `key` point (the start: every start its trials may draw) must keep ROUTE_FENCE_CLEARANCE_M
    inside the vehicle's geofence, or the vehicle cannot arm, take off or hover there (sim.world.geofence)."""
    from sim.world.geofence import GEOFENCE_MARGIN_M, ROUTE_FENCE_CLEARANCE_M, Geofence, start_box_corners

    fence = Geofence.of_container(mission.container)
    jitter = mission.trials.start_jitter_m if key == "start" else (0.0, 0.0, 0.0)
    room_m = min(fence.inside_distance_m(p) for p in start_box_corners(point, jitter))
    if room_m >= ROUTE_FENCE_CLEARANCE_M:
        return []
    need_m = GEOFENCE_MARGIN_M + ROUTE_FENCE_CLEARANCE_M
    with_jitter = " (counting trials.start_jitter_m)" if any(jitter) else ""
    return [(("route", key), f"route.{key}",
             f"= {list(point)} leaves {max(room_m, 0.0):.2f} m to the vehicle's geofence{with_jitter}, which is "
             f"the container less {GEOFENCE_MARGIN_M:g} m on the walls and ceiling ({fence.describe()}); "
             f"{ROUTE_FENCE_CLEARANCE_M:g} m are needed to arm, take off and hover there: keep it at least "
             f"{need_m:g} m from every wall and the ceiling{' with the jitter added' if any(jitter) else ''}")]
