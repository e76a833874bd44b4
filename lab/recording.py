"""A flight's logs as a Rerun recording (`.rrd`, or streamed to a viewer): the mission, the true and estimated
flight, the camera and what the actor saw and did, the vehicle's modes, the flight's metrics, on the vehicle's
clock.

`record_flight(log_dir, out_path, view)` reads what a log directory of `snakefly fly` / `snakefly bridge` holds
(bridge/mission_log.py: `policy.jsonl`, `policy_depth.u8`, `flight.tlog`; for `fly` also the SITL's truth log
`*.csv`) and writes one recording to a file, to a viewer (lab/viewer.py) or both. The logging itself is
`FlightRecorder`'s, fed record by record: `record_flight` feeds it the whole directory at once,
lab/live_recording.py feeds it as the flight writes its logs (`fly --view`). Everything timed is on the timeline
`vehicle_time` (seconds, the vehicle's boot clock, which is the SITL's simulated time: the truth log, the policy
log's `t_vehicle_s` and the tlog's message stamps share it). Positions are in the mission frame (metres, x along
the container, z up; docs/conventions.md), converted from the logs' NED once, with `sim.world.frames`. Entity
paths (docs/viewer.md):

* `world`: the mission frame (static view coordinates: right-handed, z up).
* `world/mission/container` (static): the container, a wireframe box.
* `world/mission/obstacles/<index>_<shape>` (static): each obstacle as its true shape: hexagonal prisms,
  boxes and the solid parts of doors as meshes (the exact polygons of `sim.world.geometry.Scene`), cylinders as
  `Cylinders3D`, spheres as `Ellipsoids3D`.
* `world/mission/route` (static): the route segment, a line strip; `world/mission/goal` (static): the goal ball.
* `world/truth/vehicle`: the true pose per truth-log row (`Transform3D`: translation, and the body's
  orientation as x forward, y left, z up); `world/truth/position`: the true position as a point per row;
  `world/truth/path`: the true path so far, a line strip, every PATH_PERIOD_S of vehicle time;
  `world/truth/trail` (static): the whole true path, faint. `truth/position_m`: the true position as three
  float64 scalars (x, y, z) per row. Absent when the directory has no truth log (a real flight).
* `world/estimate/vehicle`, `world/estimate/position`: the EKF's position (and the logged attitude) per policy
  step; `world/estimate/path`: the estimated path so far, per step; `world/estimate/trail` (static): all of it.
* `world/camera`: the depth camera at the estimated pose per step (`Transform3D` + `Pinhole`, camera axes
  forward, right, down); `world/camera/depth`: the newest frame of the stack the actor saw, a depth image in
  metres (uint8 code * full scale / 255, the contract's `depth_full_scale_m`), per step with a stack;
  `actor/depth_stack`: the whole stack the actor read at that step, its k frames side by side, oldest left.
* `world/setpoint`: the velocity setpoint sent, an arrow from the estimated position (mission frame, m/s).
* `actor/action`: the actor's raw output (two scalars, vx and vy, in [-1, 1]; NaN when there was none);
  `setpoint/velocity_mps`: the setpoint sent (x, y, z, mission frame); `ekf/velocity_mps`: the velocity flown
  as the EKF saw it (x, y, z, mission frame). One row per policy step each.
* `metrics/<name>` (series over the measured segment: `speed_mps`, `acceleration_mps2`, `curvature_per_m`,
  `clearance_m` on the metrics' smoothed grid, `route_deviation_m` per sample, `setpoint_change_mps` and
  `lateral_setpoint_mps` per step), `metrics/flight/<field>` (each number of `sim.world.metrics.FlightMetrics`,
  one row at the segment's end; success and collided as 1/0) and `metrics/summary` (static, a markdown table):
  the flight's metrics, measured as `snakefly fly` / `bridge` measure them (`flight_metrics`).
* `events`: the policy log's events (checklist phases, commands, guard trips, arrival), the vehicle's mode and
  arming changes and its status texts (from the tlog's HEARTBEAT and STATUSTEXT), the truth log's events
  (collision, crash) and the metrics line, as text log entries; events logged before the vehicle's clock was
  known sit at time 0.

A default blueprint (`flight_blueprint`: the 3D scene beside the depth image, the time series and the events)
goes with every recording.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from bridge.cli import logged_setpoints
from bridge.flight_result import FlightResult
from bridge.mission_log import TLOG_NAME, PolicyLog, read_policy_log
from lab.local_flight import SITL_OUTPUT_NAME
from lab.replay_inputs import ReplayError, camera_from_meta, mission_from_meta
from lab.truth import truth_log_from_output, truth_segment
from lab.vehicle_status import read_vehicle_status
from sim.world.frames import ned_to_mission
from sim.world.geometry import Scene
from sim.world.metrics import FlightMetrics, Trajectory, compute_metrics
from sim.world.mission_model import Mission
from sim.world.render import CameraConfig, DepthRenderer, uint8_to_depth
from sim.world.setpoint_metrics import SetpointSequence, lateral_setpoint_mps, setpoint_changes_mps
from sim.world.truth_log import TruthLog, read_truth_log

if TYPE_CHECKING:
    from lab.viewer import ViewTarget

APPLICATION_ID = "snakefly_flight"
TIMELINE = "vehicle_time"
"""The one timeline: the vehicle's clock in seconds (duration)."""

ENTITY_CONTAINER = "world/mission/container"
ENTITY_OBSTACLES = "world/mission/obstacles"
ENTITY_ROUTE = "world/mission/route"
ENTITY_GOAL = "world/mission/goal"
ENTITY_TRUTH_VEHICLE = "world/truth/vehicle"
ENTITY_TRUTH_POSITION = "world/truth/position"
ENTITY_TRUTH_PATH = "world/truth/path"
ENTITY_TRUTH_TRAIL = "world/truth/trail"
ENTITY_TRUTH_SCALARS = "truth/position_m"
ENTITY_ESTIMATE_VEHICLE = "world/estimate/vehicle"
ENTITY_ESTIMATE_POSITION = "world/estimate/position"
ENTITY_ESTIMATE_PATH = "world/estimate/path"
ENTITY_ESTIMATE_TRAIL = "world/estimate/trail"
ENTITY_CAMERA = "world/camera"
ENTITY_DEPTH = "world/camera/depth"
ENTITY_DEPTH_STACK = "actor/depth_stack"
ENTITY_SETPOINT_ARROW = "world/setpoint"
ENTITY_ACTION = "actor/action"
ENTITY_SETPOINT = "setpoint/velocity_mps"
ENTITY_EKF_VELOCITY = "ekf/velocity_mps"
ENTITY_METRICS = "metrics"
"""`metrics/<series>` per sample or step, `metrics/flight/<field>` once, `metrics/summary` (static)."""
ENTITY_METRICS_FLIGHT = "metrics/flight"
ENTITY_METRICS_SUMMARY = "metrics/summary"
ENTITY_EVENTS = "events"
PATH_SERIES = ("speed_mps", "acceleration_mps2", "curvature_per_m", "clearance_m", "route_deviation_m")
"""The metrics' series of the flown path (`metrics/<name>`)."""
SETPOINT_SERIES = ("setpoint_change_mps", "lateral_setpoint_mps")
"""The metrics' series of the commanded setpoints (`metrics/<name>`)."""

PATH_PERIOD_S = 0.1
"""The growing paths (`world/*/path`) are logged at most this often, in vehicle seconds."""
PATH_MAX_POINTS = 1000
"""A growing path longer than this is thinned to about this many points (every k-th, and the newest)."""
SERIES_RATE_HZ = 50.0
"""The metrics' series on the smoothed grid (200 Hz) are logged at about this rate."""

# Body FRD <-> FLU and NED <-> mission frame are both the 180 degree turn about x (sim.world.frames).
_FLIP_X = Rotation.from_quat([1.0, 0.0, 0.0, 0.0])  # scipy: (x, y, z, w)
_WARN_WORDS = ("trip", "abort", "collision", "crash", "lost", "loss", "reject", "timeout", "fail", "stalled")

# Colours that read on the viewer's dark and light themes alike.
_CONTAINER_COLOR = (150, 150, 150, 255)
_OBSTACLE_COLOR = (200, 120, 60, 255)
_ROUTE_COLOR = (120, 120, 120, 255)
_GOAL_COLOR = (60, 200, 90, 140)
TRUTH_COLOR = (0, 150, 255, 255)
TRUTH_TRAIL_COLOR = (0, 150, 255, 80)
ESTIMATE_COLOR = (160, 90, 230, 255)
_ESTIMATE_TRAIL_COLOR = (160, 90, 230, 80)
SETPOINT_COLOR = (235, 40, 40, 255)


@dataclass(frozen=True)
class RecordingSummary:
    """What `record_flight` wrote."""

    out_path: Path | None
    """The file (None when it only streamed to a viewer)."""
    mission: str
    steps: int
    """Policy steps recorded (rows of actor/action, setpoint/velocity_mps, ekf/velocity_mps)."""
    depth_frames: int
    """Steps with a depth image."""
    truth_rows: int
    """Truth-log rows recorded (0 without a truth log)."""
    events: int
    """Text log entries (policy log, tlog and truth log events, the metrics line)."""
    truth_log: Path | None
    metrics: FlightMetrics | None = None
    """The flight's metrics (None when the measured segment has fewer than two samples)."""
    metrics_source: str = ""

    def line(self, what: str = "") -> str:
        """The one line a command prints about it."""
        where = [] if self.out_path is None else [f"recording: {self.out_path}"]
        counts = f"{what}{self.steps} steps, {self.truth_rows} truth rows"
        if self.out_path is None:
            return f"viewer: streamed the flight ({counts})"
        return f"{where[0]} ({counts}); open it with snakefly view {self.out_path}"


def find_truth_log(log_dir: Path) -> Path | None:
    """The SITL truth log of a log directory: the one the SITL announced, else the newest `*.csv`; None if none."""
    output = log_dir / SITL_OUTPUT_NAME
    lines = output.read_text(encoding="utf-8", errors="replace").splitlines() if output.is_file() else []
    path = truth_log_from_output(lines, log_dir)
    if path is not None and not path.is_file():
        # The log directory was moved after the flight: the announced path is stale, its file is here.
        path = log_dir / path.name if (log_dir / path.name).is_file() else None
    return path


def flight_recording_id(log_dir: Path) -> str:
    """The recording id of a log directory's flight (the same for a file and a live stream of it)."""
    return f"flight:{Path(log_dir).resolve()}"


def open_stream(recording_id: str, out_path: Path | None, view: ViewTarget | None,
                blueprint: rrb.Blueprint) -> rr.RecordingStream:
    """A recording stream writing to `out_path` and/or streaming to `view`, with its default blueprint sent."""
    if out_path is None and view is None:
        raise ValueError("open_stream: give a file, a viewer or both")
    if out_path is not None and out_path.parent and not out_path.parent.exists():
        out_path.parent.mkdir(parents=True, exist_ok=True)
    if view is not None:
        rec = view.recording(APPLICATION_ID, recording_id, out_path)
    else:
        rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
        rec.save(out_path)  # a file sink before the first log call, so that nothing is buffered for a viewer
    rec.send_blueprint(blueprint)
    return rec


def close_stream(rec: rr.RecordingStream) -> None:
    """Flush everything to the sinks and let them go."""
    rec.flush()
    rec.disconnect()


def record_flight(log_dir: Path, out_path: Path | None = None, view: ViewTarget | None = None) -> RecordingSummary:
    """Write the flight in `log_dir` as a Rerun recording to `out_path` and/or stream it to `view`.

    Raises ReplayError (a user's mistake, exit code 2) when the directory holds no readable policy log.
    """
    log_dir = Path(log_dir)
    out_path = None if out_path is None else Path(out_path)
    if not log_dir.is_dir():
        raise ReplayError(f"{log_dir}: no such log directory; give the --log-dir of snakefly fly / snakefly bridge")
    try:
        plog = read_policy_log(log_dir)
    except ValueError as exc:  # LogError: names the file and what is wrong
        raise ReplayError(str(exc)) from None
    truth_path = find_truth_log(log_dir)
    truth = read_truth_log(truth_path) if truth_path is not None else None
    mission = mission_from_meta(plog.meta, str(log_dir))
    rec = open_stream(flight_recording_id(log_dir), out_path, view, flight_blueprint(mission=mission))
    try:
        recorder = FlightRecorder(rec, plog.meta, str(log_dir))
        if truth is not None:
            recorder.add_truth(truth)
        for step in plog.steps:
            recorder.add_step(step, plog.depth_of(step))
        for event in plog.events:
            recorder.add_event(event)
        tlog = log_dir / plog.meta.get("tlog_file", TLOG_NAME)
        if tlog.is_file():
            for t_s, text, level in read_vehicle_status(tlog, exclude_source=_bridge_ids(plog.meta)):
                recorder.add_status(t_s, text, level)
        recorder.finish(log_dir, truth_path)
    finally:
        close_stream(rec)
    return recorder.summary(out_path, truth_path)


def _bridge_ids(meta: Mapping[str, Any]) -> tuple[int, int]:
    ids = meta.get("bridge_ids", (1, 191))
    return int(ids[0]), int(ids[1])


# ---------------------------------------------------------------------------------------------------
# The default layout
# ---------------------------------------------------------------------------------------------------


def scene_eye(mission: Mission) -> rrb.EyeControls3D:
    """A 3D view of the whole route from high above, behind its start and to its right, looking at its middle."""
    start, goal = np.asarray(mission.route.start, dtype=np.float64), np.asarray(mission.route.goal, dtype=np.float64)
    along = goal - start
    length = max(float(np.linalg.norm(along)), 1.0)
    right = np.array([along[1], -along[0], 0.0]) / max(float(np.hypot(along[0], along[1])), 1e-9)
    middle = 0.5 * (start + goal)
    position = middle - 0.2 * along + 0.45 * length * right + np.array([0.0, 0.0, 1.4 * length])
    return rrb.EyeControls3D(position=position, look_target=middle, eye_up=(0.0, 0.0, 1.0))


def flight_blueprint(series: Sequence[tuple[str, Sequence[str]]] | None = None, *,
                     depth_origin: str | None = ENTITY_CAMERA, metrics: bool = True,
                     mission: Mission | None = None) -> rrb.Blueprint:
    """The viewer's default layout: the 3D scene on the left (seen as `scene_eye` shows the mission, if given);
    on the right the depth image the actor saw (the 2D view of `depth_origin`; None: none), the time series
    (`series`: (title, entity paths); default: the actor's output and the setpoint beside the EKF velocity), the
    metrics' series in tabs, and the events beside the metrics summary."""
    if series is None:
        series = [("actor output (route frame, -1..1)", [ENTITY_ACTION]),
                  ("setpoint and EKF velocity (m/s)", [ENTITY_SETPOINT, ENTITY_EKF_VELOCITY])]
    right: list[Any] = []
    shares: list[float] = []
    if depth_origin is not None:
        right.append(rrb.Spatial2DView(origin=depth_origin, name="depth the actor saw (m)"))
        shares.append(2.0)
    for title, paths in series:
        right.append(rrb.TimeSeriesView(origin="/", contents=list(paths), name=title))
        shares.append(1.0)
    if metrics:
        right.append(rrb.Tabs(
            rrb.TimeSeriesView(origin="/", contents=[f"{ENTITY_METRICS}/{n}" for n in PATH_SERIES],
                               name="path metrics"),
            rrb.TimeSeriesView(origin="/", contents=[f"{ENTITY_METRICS}/{n}" for n in SETPOINT_SERIES],
                               name="setpoint metrics")))
        shares.append(1.0)
    bottom: list[Any] = [rrb.TextLogView(origin=ENTITY_EVENTS, name="events")]
    if metrics:
        bottom.append(rrb.TextDocumentView(origin=ENTITY_METRICS_SUMMARY, name="metrics"))
    right.append(rrb.Tabs(*bottom))
    shares.append(1.2)
    return rrb.Blueprint(
        rrb.Horizontal(rrb.Spatial3DView(origin="world", name="scene (mission frame)",
                                         eye_controls=None if mission is None else scene_eye(mission)),
                       rrb.Vertical(*right, row_shares=shares), column_shares=[3.0, 2.0]),
        rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="expanded", timeline=TIMELINE))


# ---------------------------------------------------------------------------------------------------
# The mission (static)
# ---------------------------------------------------------------------------------------------------


def log_mission(rec: rr.RecordingStream, mission: Mission) -> None:
    """Log the mission's static geometry: the `world` view coordinates, container, obstacles, route and goal."""
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    scene = Scene.from_mission(mission)
    lo, hi = scene.container_box
    rec.log(ENTITY_CONTAINER, rr.Boxes3D(mins=[lo], sizes=[hi - lo], colors=[_CONTAINER_COLOR],
                                         fill_mode=rr.components.FillMode.MajorWireframe), static=True)
    shapes = [ob.shape for ob in mission.obstacles]
    # Solid prisms and the parts of doors around their openings; a door's panel and opening records only serve
    # the distance queries inside it (Scene's `doors` names them).
    helpers = {int(i) for d in scene.doors for i in (d["panel"], d["opening"])}
    solid = [p for i, p in enumerate(scene.prisms) if i not in helpers]
    for index in sorted({int(p["obstacle"]) for p in solid}):
        vertices, triangles = _prism_mesh([p for p in solid if int(p["obstacle"]) == index])
        rec.log(f"{ENTITY_OBSTACLES}/{index}_{shapes[index]}",
                rr.Mesh3D(vertex_positions=vertices, triangle_indices=triangles, albedo_factor=_OBSTACLE_COLOR),
                static=True)
    for c in scene.cylinders:
        rec.log(f"{ENTITY_OBSTACLES}/{int(c['obstacle'])}_cylinder",
                rr.Cylinders3D(centers=[[c["cx"], c["cy"], 0.5 * (c["z0"] + c["z1"])]], lengths=[c["z1"] - c["z0"]],
                               radii=[c["radius"]], colors=[_OBSTACLE_COLOR], fill_mode="solid"), static=True)
    for s in scene.spheres:
        rec.log(f"{ENTITY_OBSTACLES}/{int(s['obstacle'])}_sphere",
                rr.Ellipsoids3D(centers=[[s["cx"], s["cy"], s["cz"]]], radii=[s["radius"]], colors=[_OBSTACLE_COLOR],
                                fill_mode="solid"), static=True)
    route = mission.route
    rec.log(ENTITY_ROUTE, rr.LineStrips3D([[route.start, route.goal]], colors=[_ROUTE_COLOR], radii=[0.03]),
            static=True)
    rec.log(ENTITY_GOAL, rr.Ellipsoids3D(centers=[route.goal], radii=[route.goal_radius_m], colors=[_GOAL_COLOR]),
            static=True)


def _prism_mesh(prisms: Sequence[Any]) -> tuple[NDArray[np.float64], NDArray[np.uint32]]:
    """One triangle mesh of convex polygon prisms (Scene's PRISM_DTYPE records): caps fanned, sides as quads."""
    vertices: list[NDArray[np.float64]] = []
    triangles: list[list[int]] = []
    base = 0
    for p in prisms:
        k = int(p["nfaces"])
        ring = np.asarray(p["verts"][:k], dtype=np.float64)  # counter-clockwise seen from above
        vertices.append(np.column_stack([ring, np.full(k, p["z0"])]))
        vertices.append(np.column_stack([ring, np.full(k, p["z1"])]))
        bottom, top = base, base + k
        for i in range(1, k - 1):
            triangles.append([bottom, bottom + i + 1, bottom + i])  # facing down
            triangles.append([top, top + i, top + i + 1])  # facing up
        for i in range(k):
            j = (i + 1) % k
            triangles.append([bottom + i, bottom + j, top + j])
            triangles.append([bottom + i, top + j, top + i])
        base += 2 * k
    return np.concatenate(vertices), np.asarray(triangles, dtype=np.uint32)


# ---------------------------------------------------------------------------------------------------
# The flight
# ---------------------------------------------------------------------------------------------------


def body_quaternion_mission_xyzw(quaternion_wxyz_ned: Sequence[float]) -> NDArray[np.float64]:
    """The attitude (body FRD -> NED, w x y z) as the rotation of the body's FLU axes into the mission frame.

    Both frames differ from theirs by the same 180 degree turn about x, so the rotation is F R F (F: that turn).
    Returns Rerun's order (x, y, z, w).
    """
    w, x, y, z = (float(v) for v in quaternion_wxyz_ned)
    attitude = Rotation.from_quat([x, y, z, w])
    return (_FLIP_X * attitude * _FLIP_X).as_quat()


def thinned(points: Sequence[NDArray[np.float64]], max_points: int = PATH_MAX_POINTS) -> NDArray[np.float64]:
    """The points of a path, every k-th when there are more than `max_points` (the newest always kept)."""
    array = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(array) <= max_points:
        return array
    k = math.ceil(len(array) / max_points)
    keep = array[::k]
    return keep if (len(array) - 1) % k == 0 else np.vstack([keep, array[-1:]])


class GrowingPath:
    """A path logged as it grows: every PATH_PERIOD_S of vehicle time, the line strip of the points so far."""

    def __init__(self, entity: str, color: tuple[int, int, int, int], period_s: float = PATH_PERIOD_S) -> None:
        self.entity = entity
        self.color = color
        self.period_s = period_s
        self.points: list[NDArray[np.float64]] = []
        self._last_s = 0.0
        self._logged_s = -math.inf
        self._logged_count = 0

    def add(self, rec: rr.RecordingStream, t_s: float, point: NDArray[np.float64]) -> None:
        """Append the point of vehicle time `t_s` and log the path when its period has passed."""
        self.points.append(np.asarray(point, dtype=np.float64))
        self._last_s = t_s
        if t_s - self._logged_s >= self.period_s - 1e-9:
            self.log(rec)

    def log(self, rec: rr.RecordingStream) -> None:
        """Log the path so far at its newest point's time (nothing new, or fewer than two points: nothing)."""
        if len(self.points) >= 2 and len(self.points) != self._logged_count:
            rec.set_time(TIMELINE, duration=self._last_s)
            rec.log(self.entity, rr.LineStrips3D([thinned(self.points)], colors=[self.color], radii=[0.05]))
            self._logged_count = len(self.points)
            self._logged_s = self._last_s


def _vector(record: Mapping[str, Any] | None, key: str, size: int) -> NDArray[np.float64]:
    """record[key] as a float vector; NaN where the step did not log it (so every step keeps its row)."""
    value = None if record is None else record.get(key)
    if value is None or len(value) != size:
        return np.full(size, math.nan)
    return np.array([math.nan if v is None else float(v) for v in value], dtype=np.float64)


def _depth_full_scale_m(meta: Mapping[str, Any]) -> float:
    """Metres of uint8 code 255: the observation spec's, else the bundle manifest's (the same number; a format-2
    manifest keeps it in its contract, a format-1 one in its depth section)."""
    manifest = meta.get("bundle_manifest", {})
    value = meta.get("observation_spec", {}).get("depth_full_scale_m")
    if value is None:
        value = manifest.get("contract", {}).get("depth_full_scale_m")
    if value is None:
        value = manifest.get("depth", {}).get("uint8_full_scale_m")
    if value is None:
        raise ReplayError("the policy log's meta record gives no depth full scale (observation_spec."
                          "depth_full_scale_m)")
    return float(value)


def _event_text(event: Mapping[str, Any]) -> str:
    skip = {"kind", "event", "t_vehicle_s", "t_local_s", "unix_us", "rx_count"}
    details = ", ".join(f"{k}={v}" for k, v in event.items() if k not in skip)
    return f"{event.get('event', '?')}" + (f": {details}" if details else "")


def _event_level(event: Mapping[str, Any]) -> str:
    """WARN for guard trips, aborts, lost links and the like, and for an outcome other than arrival."""
    name = str(event.get("event", "")).lower()
    outcome = str(event.get("outcome", "arrived")).lower()
    warn = any(w in name for w in _WARN_WORDS) or outcome not in ("arrived", "none", "")
    return rr.TextLogLevel.WARN if warn else rr.TextLogLevel.INFO


class FlightRecorder:
    """Logs one flight's records to a recording stream, in any order of arrival (module docstring: entities).

    `add_truth` (truth-log rows, in order), `add_step` (a policy step and its depth stack), `add_event` (a policy
    log event) and `add_status` (a vehicle mode / arming / status text event) log as they are called; `finish`
    logs the static trails and the flight's metrics, once the logs are complete.
    """

    def __init__(self, rec: rr.RecordingStream, meta: Mapping[str, Any], source: str) -> None:
        self.rec = rec
        self.mission = mission_from_meta(meta, source)
        self.camera: CameraConfig = camera_from_meta(meta)
        self.full_scale_m = _depth_full_scale_m(meta)
        self.renderer = DepthRenderer(Scene.from_mission(self.mission), self.camera)
        self.steps = self.depth_frames = self.truth_rows = self.events = 0
        self.truth_path = GrowingPath(ENTITY_TRUTH_PATH, TRUTH_COLOR)
        self.estimate_path = GrowingPath(ENTITY_ESTIMATE_PATH, ESTIMATE_COLOR, period_s=0.0)
        self.metrics: FlightMetrics | None = None
        self.metrics_source = ""
        log_mission(rec, self.mission)
        camera = self.camera
        rec.log(ENTITY_CAMERA, rr.Pinhole(focal_length=camera.focal_px, width=camera.width_px, height=camera.height_px,
                                          camera_xyz=rr.ViewCoordinates.FRD, image_plane_distance=0.5), static=True)

    def add_truth(self, truth: TruthLog) -> None:
        """Truth-log rows (the next ones in the file): the true pose, position, path so far and their events."""
        rec = self.rec
        positions = ned_to_mission(truth.position_ned_m)
        for t_s, position, q in zip(truth.t_s, positions, truth.quaternion_wxyz, strict=True):
            rec.set_time(TIMELINE, duration=float(t_s))
            quat = body_quaternion_mission_xyzw(q) if np.all(np.isfinite(q)) and float(q @ q) > 1e-12 else None
            rec.log(ENTITY_TRUTH_VEHICLE, rr.Transform3D(
                translation=position, quaternion=None if quat is None else rr.Quaternion(xyzw=quat)))
            rec.log(ENTITY_TRUTH_POSITION, rr.Points3D([position], colors=[TRUTH_COLOR], radii=[0.08]))
            rec.log(ENTITY_TRUTH_SCALARS, rr.Scalars(position))
            self.truth_path.add(rec, float(t_s), position)
        for t_s, text in truth.events:
            rec.set_time(TIMELINE, duration=float(t_s))
            rec.log(ENTITY_EVENTS, rr.TextLog(f"truth: {text}", level=rr.TextLogLevel.ERROR))
            self.events += 1
        self.truth_rows += len(positions)

    def add_step(self, step: Mapping[str, Any], stack: NDArray[np.uint8] | None) -> None:
        """One policy step record with the depth stack it points to (None: none, or not in the file)."""
        rec = self.rec
        t_s = float(step["t_vehicle_s"])
        rec.set_time(TIMELINE, duration=t_s)
        ekf = step.get("ekf")
        position_ned = _vector(ekf, "position_ned_m", 3)
        velocity = ned_to_mission(_vector(ekf, "velocity_ned_mps", 3))
        quaternion = step.get("quaternion_wxyz")
        position = ned_to_mission(position_ned)
        has_pose = bool(np.all(np.isfinite(position_ned)))
        has_attitude = quaternion is not None and len(quaternion) == 4 and all(v is not None for v in quaternion)
        if has_pose:
            quat = body_quaternion_mission_xyzw(quaternion) if has_attitude else None
            rec.log(ENTITY_ESTIMATE_VEHICLE, rr.Transform3D(
                translation=position, quaternion=None if quat is None else rr.Quaternion(xyzw=quat)))
            rec.log(ENTITY_ESTIMATE_POSITION, rr.Points3D([position], colors=[ESTIMATE_COLOR], radii=[0.08]))
            self.estimate_path.add(rec, t_s, position)
            if has_attitude:
                origin, axes = self.renderer.camera_pose_mission(position_ned, np.asarray(quaternion, dtype=np.float64))
                # axes' columns: optical axis, right, down (mission frame): the pinhole's FRD camera axes.
                rec.log(ENTITY_CAMERA, rr.Transform3D(translation=origin, mat3x3=axes))
        if stack is not None:
            newest = stack[-1]  # the stack is oldest first, newest last (bundle manifest)
            rec.log(ENTITY_DEPTH, rr.DepthImage(uint8_to_depth(newest, self.full_scale_m), meter=1.0,
                                                depth_range=(0.0, self.full_scale_m)))
            # The whole stack the actor read, its k frames side by side, oldest on the left.
            rec.log(ENTITY_DEPTH_STACK, rr.DepthImage(uint8_to_depth(np.hstack(list(stack)), self.full_scale_m),
                                                      meter=1.0, depth_range=(0.0, self.full_scale_m)))
            self.depth_frames += 1
        setpoint_velocity = ned_to_mission(_vector(step.get("setpoint"), "velocity_ned_mps", 3))
        rec.log(ENTITY_ACTION, rr.Scalars(_vector(step.get("actor"), "action", 2)))
        rec.log(ENTITY_SETPOINT, rr.Scalars(setpoint_velocity))
        rec.log(ENTITY_EKF_VELOCITY, rr.Scalars(velocity))
        if has_pose and np.all(np.isfinite(setpoint_velocity)):
            rec.log(ENTITY_SETPOINT_ARROW, rr.Arrows3D(vectors=[setpoint_velocity], origins=[position],
                                                       colors=[SETPOINT_COLOR]))
        self.steps += 1

    def add_event(self, event: Mapping[str, Any]) -> None:
        """A policy-log event, at its vehicle time (0 when the vehicle's clock was not known yet)."""
        t_s = event.get("t_vehicle_s")
        self.add_status(0.0 if t_s is None else float(t_s), _event_text(event), _event_level(event))

    def add_status(self, t_s: float, text: str, level: str = rr.TextLogLevel.INFO) -> None:
        """A text event at vehicle time `t_s` (the vehicle's mode changes and status texts: lab.vehicle_status)."""
        self.rec.set_time(TIMELINE, duration=float(t_s))
        self.rec.log(ENTITY_EVENTS, rr.TextLog(text, level=level))
        self.events += 1

    def finish(self, log_dir: Path, truth_path: Path | None) -> None:
        """Once the logs are complete: the paths' last points, the static trails and the flight's metrics."""
        rec = self.rec
        truth_points, estimate_points = self.truth_path.points, self.estimate_path.points
        self.truth_path.log(rec)  # up to the last row, at its time
        if len(truth_points) >= 2:
            rec.log(ENTITY_TRUTH_TRAIL, rr.LineStrips3D([np.asarray(truth_points)], colors=[TRUTH_TRAIL_COLOR],
                                                        radii=[0.015]), static=True)
        if len(estimate_points) >= 2:
            rec.log(ENTITY_ESTIMATE_TRAIL, rr.LineStrips3D([np.asarray(estimate_points)],
                                                           colors=[_ESTIMATE_TRAIL_COLOR], radii=[0.015]),
                    static=True)
        plog = read_policy_log(log_dir)
        metrics, trajectory, setpoints, source = flight_metrics(log_dir, plog, self.mission, truth_path)
        self.metrics, self.metrics_source = metrics, source
        if metrics is not None and trajectory is not None:
            self.events += log_metrics(rec, metrics, trajectory, setpoints, self.mission, source)

    def summary(self, out_path: Path | None, truth_path: Path | None) -> RecordingSummary:
        """What was recorded."""
        return RecordingSummary(out_path=out_path, mission=self.mission.name, steps=self.steps,
                                depth_frames=self.depth_frames, truth_rows=self.truth_rows, events=self.events,
                                truth_log=truth_path, metrics=self.metrics, metrics_source=self.metrics_source)


# ---------------------------------------------------------------------------------------------------
# The flight's metrics
# ---------------------------------------------------------------------------------------------------


def route_segment_times(plog: PolicyLog) -> tuple[float | None, float | None, str]:
    """(start, end, outcome) of the route-following segment: the actor's first step to the route_end event (else
    the last step), and that event's outcome ('unknown' without one)."""
    start = float(plog.steps[0]["t_vehicle_s"]) if plog.steps else None
    end_event = next((e for e in plog.events if e.get("event") == "route_end"), None)
    end: float | None = None
    if end_event is not None and end_event.get("t_vehicle_s") is not None:
        end = float(end_event["t_vehicle_s"])
    elif plog.steps:
        end = float(plog.steps[-1]["t_vehicle_s"])
    outcome = str(end_event.get("outcome")) if end_event is not None else "unknown"
    return start, end, outcome


def flight_metrics(log_dir: Path, plog: PolicyLog, mission: Mission, truth_path: Path | None) \
        -> tuple[FlightMetrics | None, Trajectory | None, SetpointSequence | None, str]:
    """The flight's metrics as `snakefly fly` (truth log) and `snakefly bridge` (the EKF of the policy log) measure
    them, over the route-following segment, with the setpoints the bridge sent: (metrics, trajectory, setpoints,
    source). None for each when the segment has fewer than two samples."""
    start, end, outcome = route_segment_times(plog)
    if start is None:
        return None, None, None, "no policy step"
    trajectory: Trajectory | None
    if truth_path is not None:
        trajectory, _ = truth_segment(truth_path, FlightResult(route_start_vehicle_s=start, route_end_vehicle_s=end),
                                      mission.route)
        source = f"SITL ground truth ({truth_path.name})"
    else:
        kept = [s for s in plog.steps if (s.get("ekf") or {}).get("position_ned_m") is not None
                and start <= float(s["t_vehicle_s"]) <= (end if end is not None else math.inf) + 1e-9]
        t = np.array([float(s["t_vehicle_s"]) for s in kept], dtype=np.float64)
        p = np.array([s["ekf"]["position_ned_m"] for s in kept], dtype=np.float64).reshape(-1, 3)
        t, unique = np.unique(t, return_index=True)
        trajectory = None
        if len(t) >= 2:
            collision = float(t[-1]) if outcome == "collision" else None
            trajectory = Trajectory.from_ned(t, p[unique], collision)
        source = "the bridge's EKF estimate (no truth log)"
    if trajectory is None:
        return None, None, None, source
    setpoints = logged_setpoints(plog.steps, float(trajectory.t_s[-1]))
    metrics = compute_metrics(trajectory, mission, Scene.from_mission(mission).distance, setpoints=setpoints)
    return metrics, trajectory, setpoints, source


def _send_series(rec: rr.RecordingStream, entity: str, t_s: Iterable[float], values: Iterable[float]) -> None:
    t = np.asarray(list(t_s) if not isinstance(t_s, np.ndarray) else t_s, dtype=np.float64)
    v = np.asarray(list(values) if not isinstance(values, np.ndarray) else values, dtype=np.float64)
    if t.size:
        rec.send_columns(entity, indexes=[rr.TimeColumn(TIMELINE, duration=t)], columns=rr.Scalars.columns(scalars=v))


def log_metrics(rec: rr.RecordingStream, metrics: FlightMetrics, trajectory: Trajectory,
                setpoints: SetpointSequence | None, mission: Mission, source: str) -> int:
    """Log a flight's metrics (module docstring: `metrics/...`) and one `events` line; returns the events logged."""
    from lab.report import flight_series

    scene = Scene.from_mission(mission)
    t0, t_end = float(trajectory.t_s[0]), float(trajectory.t_s[-1])
    series = flight_series(trajectory, scene)
    if series:
        k = max(1, round(len(series["t_s"]) / max(trajectory.duration_s * SERIES_RATE_HZ, 1.0)))
        t = series["t_s"][::k] + t0
        for name in ("speed_mps", "acceleration_mps2", "curvature_per_m", "clearance_m"):
            _send_series(rec, f"{ENTITY_METRICS}/{name}", t, series[name][::k])
    route = mission.route
    start, goal = np.asarray(route.start, dtype=np.float64), np.asarray(route.goal, dtype=np.float64)
    axis = (goal - start) / max(float(np.linalg.norm(goal - start)), 1e-12)
    progress = np.clip((trajectory.position_m - start) @ axis, 0.0, float(np.linalg.norm(goal - start)))
    deviation = np.linalg.norm(trajectory.position_m - (start + progress[:, None] * axis), axis=1)
    _send_series(rec, f"{ENTITY_METRICS}/route_deviation_m", trajectory.t_s, deviation)
    if setpoints is not None and setpoints.steps >= 2:
        _send_series(rec, f"{ENTITY_METRICS}/setpoint_change_mps", setpoints.t_s[1:], setpoint_changes_mps(setpoints))
        with contextlib.suppress(ValueError):  # a vertical route has no lateral axis
            _send_series(rec, f"{ENTITY_METRICS}/lateral_setpoint_mps", setpoints.t_s,
                         lateral_setpoint_mps(setpoints, route))
    rec.set_time(TIMELINE, duration=t_end)
    values = metrics_values(metrics)
    for name, value in values.items():
        if math.isfinite(value):
            rec.log(f"{ENTITY_METRICS_FLIGHT}/{name}", rr.Scalars([value]))
    rows = "\n".join(f"| {name} | {'-' if not math.isfinite(v) else f'{v:.4g}'} |" for name, v in values.items())
    rec.log(ENTITY_METRICS_SUMMARY, rr.TextDocument(
        f"### Metrics of the route-following segment\n\nmeasured from {source}, {t0:.2f} s to {t_end:.2f} s "
        f"(vehicle time)\n\n| metric | value |\n|---|---|\n{rows}\n", media_type=rr.MediaType.MARKDOWN), static=True)
    text = ", ".join(f"{name} {'-' if not math.isfinite(v) else f'{v:.4g}'}" for name, v in values.items())
    level = rr.TextLogLevel.INFO if metrics.success else rr.TextLogLevel.WARN
    rec.log(ENTITY_EVENTS, rr.TextLog(f"metrics ({source}): {text}", level=level))
    return 1


def metrics_values(metrics: FlightMetrics) -> dict[str, float]:
    """Every FlightMetrics field as a float (success and collided as 1.0 / 0.0, undefined ones NaN)."""
    out: dict[str, float] = {}
    for f in fields(metrics):
        value = getattr(metrics, f.name)
        out[f.name] = float(value) if value is not None else math.nan
    return out
