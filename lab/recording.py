"""A flight's logs as a Rerun recording (`.rrd`): the mission, the true and estimated flight, the camera and
what the actor saw and did, on the vehicle's clock.

`record_flight(log_dir, out_path)` reads what a log directory of `snakefly fly` / `snakefly bridge` holds
(bridge/mission_log.py: `policy.jsonl`, `policy_depth.u8`; for `fly` also the SITL's truth log `*.csv`) and
writes one recording. Everything timed is on the timeline `vehicle_time` (seconds, the vehicle's boot clock,
which is the SITL's simulated time: the truth log and the policy log's `t_vehicle_s` share it). Positions are
in the mission frame (metres, x along the container, z up; docs/conventions.md), converted from the logs' NED
once, with `sim.world.frames`. Entity paths (docs/viewer.md):

* `world`: the mission frame (static view coordinates: right-handed, z up).
* `world/mission/container` (static): the container, a wireframe box.
* `world/mission/obstacles/<index>_<shape>` (static): each obstacle as its true shape: hexagonal prisms,
  boxes and the solid parts of doors as meshes (the exact polygons of `sim.world.geometry.Scene`), cylinders as
  `Cylinders3D`, spheres as `Ellipsoids3D`.
* `world/mission/route` (static): the route segment, a line strip; `world/mission/goal` (static): the goal ball.
* `world/truth/vehicle`: the true pose per truth-log row (`Transform3D`: translation, and the body's
  orientation as x forward, y left, z up); `world/truth/position`: the true position as a point per row;
  `world/truth/trail` (static): the whole true path, one line strip. `truth/position_m`: the true position as
  three float64 scalars (x, y, z) per row. Absent when the directory has no truth log (a real flight).
* `world/estimate/vehicle`, `world/estimate/position`: the EKF's position (and the logged attitude) per policy
  step; `world/estimate/trail` (static): the estimated path.
* `world/camera`: the depth camera at the estimated pose per step (`Transform3D` + `Pinhole`, camera axes
  forward, right, down); `world/camera/depth`: the newest frame of the stack the actor saw, a depth image in
  metres (uint8 code * full scale / 255, the bundle manifest's `uint8_full_scale_m`), per step with a stack.
* `world/setpoint`: the velocity setpoint sent, an arrow from the estimated position (mission frame, m/s).
* `actor/action`: the actor's raw output (two scalars, vx and vy, in [-1, 1]; NaN when there was none);
  `setpoint/velocity_mps`: the setpoint sent (x, y, z, mission frame); `ekf/velocity_mps`: the velocity flown
  as the EKF saw it (x, y, z, mission frame). One row per policy step each.
* `events`: the policy log's events (checklist phases, commands, guard trips, arrival) and the truth log's
  (collision, crash) as text log entries; events logged before the vehicle's clock was known sit at time 0.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from bridge.mission_log import PolicyLog, read_policy_log
from lab.local_flight import SITL_OUTPUT_NAME
from lab.replay_inputs import ReplayError, camera_from_meta, mission_from_meta
from lab.truth import truth_log_from_output
from sim.world.frames import ned_to_mission
from sim.world.geometry import Scene
from sim.world.mission_model import Mission
from sim.world.render import CameraConfig, DepthRenderer, uint8_to_depth
from sim.world.truth_log import TruthLog, read_truth_log

APPLICATION_ID = "snakefly_flight"
TIMELINE = "vehicle_time"
"""The one timeline: the vehicle's clock in seconds (duration)."""

ENTITY_CONTAINER = "world/mission/container"
ENTITY_OBSTACLES = "world/mission/obstacles"
ENTITY_ROUTE = "world/mission/route"
ENTITY_GOAL = "world/mission/goal"
ENTITY_TRUTH_VEHICLE = "world/truth/vehicle"
ENTITY_TRUTH_POSITION = "world/truth/position"
ENTITY_TRUTH_TRAIL = "world/truth/trail"
ENTITY_TRUTH_SCALARS = "truth/position_m"
ENTITY_ESTIMATE_VEHICLE = "world/estimate/vehicle"
ENTITY_ESTIMATE_POSITION = "world/estimate/position"
ENTITY_ESTIMATE_TRAIL = "world/estimate/trail"
ENTITY_CAMERA = "world/camera"
ENTITY_DEPTH = "world/camera/depth"
ENTITY_SETPOINT_ARROW = "world/setpoint"
ENTITY_ACTION = "actor/action"
ENTITY_SETPOINT = "setpoint/velocity_mps"
ENTITY_EKF_VELOCITY = "ekf/velocity_mps"
ENTITY_EVENTS = "events"

# Body FRD <-> FLU and NED <-> mission frame are both the 180 degree turn about x (sim.world.frames).
_FLIP_X = Rotation.from_quat([1.0, 0.0, 0.0, 0.0])  # scipy: (x, y, z, w)
_WARN_EVENTS = ("trip", "abort", "collision", "crash", "lost", "reject", "timeout", "fail")

_CONTAINER_COLOR = (160, 160, 160, 255)
_OBSTACLE_COLOR = (200, 120, 60, 255)
_ROUTE_COLOR = (80, 160, 255, 255)
_GOAL_COLOR = (60, 200, 90, 255)
TRUTH_COLOR = (240, 240, 240, 255)
_ESTIMATE_COLOR = (255, 200, 0, 255)
SETPOINT_COLOR = (255, 60, 200, 255)


@dataclass(frozen=True)
class RecordingSummary:
    """What `record_flight` wrote."""

    out_path: Path
    mission: str
    steps: int
    """Policy steps recorded (rows of actor/action, setpoint/velocity_mps, ekf/velocity_mps)."""
    depth_frames: int
    """Steps with a depth image."""
    truth_rows: int
    """Truth-log rows recorded (0 without a truth log)."""
    events: int
    """Text log entries (policy log and truth log events)."""
    truth_log: Path | None


def find_truth_log(log_dir: Path) -> Path | None:
    """The SITL truth log of a log directory: the one the SITL announced, else the newest `*.csv`; None if none."""
    output = log_dir / SITL_OUTPUT_NAME
    lines = output.read_text(encoding="utf-8", errors="replace").splitlines() if output.is_file() else []
    path = truth_log_from_output(lines, log_dir)
    if path is not None and not path.is_file():
        # The log directory was moved after the flight: the announced path is stale, its file is here.
        path = log_dir / path.name if (log_dir / path.name).is_file() else None
    return path


def record_flight(log_dir: Path, out_path: Path) -> RecordingSummary:
    """Write the flight in `log_dir` as a Rerun recording to `out_path` (see the module docstring for what).

    Raises ReplayError (a user's mistake, exit code 2) when the directory holds no readable policy log.
    """
    log_dir = Path(log_dir)
    out_path = Path(out_path)
    if not log_dir.is_dir():
        raise ReplayError(f"{log_dir}: no such log directory; give the --log-dir of snakefly fly / snakefly bridge")
    try:
        plog = read_policy_log(log_dir)
    except ValueError as exc:  # LogError: names the file and what is wrong
        raise ReplayError(str(exc)) from None
    mission = mission_from_meta(plog.meta, str(log_dir))
    camera = camera_from_meta(plog.meta)
    truth_path = find_truth_log(log_dir)
    truth = read_truth_log(truth_path) if truth_path is not None else None
    if out_path.parent and not out_path.parent.exists():
        out_path.parent.mkdir(parents=True, exist_ok=True)

    rec = rr.RecordingStream(APPLICATION_ID, recording_id=f"{mission.name}:{log_dir.resolve()}")
    rec.save(out_path)  # a file sink before the first log call, so that nothing is buffered for a viewer
    try:
        log_mission(rec, mission)
        truth_rows = _log_truth(rec, truth) if truth is not None else 0
        depth_frames = _log_steps(rec, plog, mission, camera)
        events = _log_events(rec, plog.events, truth)
    finally:
        rec.flush()
        rec.disconnect()
    return RecordingSummary(out_path=out_path, mission=mission.name, steps=len(plog.steps),
                            depth_frames=depth_frames, truth_rows=truth_rows, events=events, truth_log=truth_path)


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


def _log_truth(rec: rr.RecordingStream, truth: TruthLog) -> int:
    positions = ned_to_mission(truth.position_ned_m)
    for t_s, position, q in zip(truth.t_s, positions, truth.quaternion_wxyz, strict=True):
        rec.set_time(TIMELINE, duration=float(t_s))
        quat = body_quaternion_mission_xyzw(q) if np.all(np.isfinite(q)) and float(q @ q) > 1e-12 else None
        rec.log(ENTITY_TRUTH_VEHICLE, rr.Transform3D(translation=position,
                                                     quaternion=None if quat is None else rr.Quaternion(xyzw=quat)))
        rec.log(ENTITY_TRUTH_POSITION, rr.Points3D([position], colors=[TRUTH_COLOR], radii=[0.08]))
        rec.log(ENTITY_TRUTH_SCALARS, rr.Scalars(position))
    if len(positions) >= 2:
        rec.log(ENTITY_TRUTH_TRAIL, rr.LineStrips3D([positions], colors=[TRUTH_COLOR], radii=[0.02]), static=True)
    return len(positions)


def _vector(record: Mapping[str, Any] | None, key: str, size: int) -> NDArray[np.float64]:
    """record[key] as a float vector; NaN where the step did not log it (so every step keeps its row)."""
    value = None if record is None else record.get(key)
    if value is None or len(value) != size:
        return np.full(size, math.nan)
    return np.array([math.nan if v is None else float(v) for v in value], dtype=np.float64)


def _log_steps(rec: rr.RecordingStream, plog: PolicyLog, mission: Mission, camera: CameraConfig) -> int:
    renderer = DepthRenderer(Scene.from_mission(mission), camera)
    full_scale_m = _depth_full_scale_m(plog.meta)
    rec.log(ENTITY_CAMERA, rr.Pinhole(focal_length=camera.focal_px, width=camera.width_px, height=camera.height_px,
                                      camera_xyz=rr.ViewCoordinates.FRD, image_plane_distance=0.5), static=True)
    trail = []
    depth_frames = 0
    for step in plog.steps:
        rec.set_time(TIMELINE, duration=float(step["t_vehicle_s"]))
        ekf = step.get("ekf")
        position_ned = _vector(ekf, "position_ned_m", 3)
        velocity = ned_to_mission(_vector(ekf, "velocity_ned_mps", 3))
        quaternion = step.get("quaternion_wxyz")
        position = ned_to_mission(position_ned)
        has_pose = bool(np.all(np.isfinite(position_ned)))
        has_attitude = quaternion is not None and len(quaternion) == 4 and all(v is not None for v in quaternion)
        if has_pose:
            trail.append(position)
            quat = body_quaternion_mission_xyzw(quaternion) if has_attitude else None
            rec.log(ENTITY_ESTIMATE_VEHICLE, rr.Transform3D(
                translation=position, quaternion=None if quat is None else rr.Quaternion(xyzw=quat)))
            rec.log(ENTITY_ESTIMATE_POSITION, rr.Points3D([position], colors=[_ESTIMATE_COLOR], radii=[0.08]))
            if has_attitude:
                origin, axes = renderer.camera_pose_mission(position_ned, np.asarray(quaternion, dtype=np.float64))
                # axes' columns: optical axis, right, down (mission frame): the pinhole's FRD camera axes.
                rec.log(ENTITY_CAMERA, rr.Transform3D(translation=origin, mat3x3=axes))
        stack = plog.depth_of(step)
        if stack is not None:
            newest = stack[-1]  # the stack is oldest first, newest last (bundle manifest)
            rec.log(ENTITY_DEPTH, rr.DepthImage(uint8_to_depth(newest, full_scale_m), meter=1.0,
                                                depth_range=(0.0, full_scale_m)))
            depth_frames += 1
        setpoint = step.get("setpoint")
        setpoint_velocity = ned_to_mission(_vector(setpoint, "velocity_ned_mps", 3))
        rec.log(ENTITY_ACTION, rr.Scalars(_vector(step.get("actor"), "action", 2)))
        rec.log(ENTITY_SETPOINT, rr.Scalars(setpoint_velocity))
        rec.log(ENTITY_EKF_VELOCITY, rr.Scalars(velocity))
        if has_pose and np.all(np.isfinite(setpoint_velocity)):
            rec.log(ENTITY_SETPOINT_ARROW, rr.Arrows3D(vectors=[setpoint_velocity], origins=[position],
                                                       colors=[SETPOINT_COLOR]))
    if len(trail) >= 2:
        rec.log(ENTITY_ESTIMATE_TRAIL, rr.LineStrips3D([np.asarray(trail)], colors=[_ESTIMATE_COLOR], radii=[0.02]),
                static=True)
    return depth_frames


def _depth_full_scale_m(meta: Mapping[str, Any]) -> float:
    """Metres of uint8 code 255: the bundle manifest's, else the observation spec's (the same number)."""
    manifest_depth = meta.get("bundle_manifest", {}).get("depth", {})
    value = manifest_depth.get("uint8_full_scale_m")
    if value is None:
        value = meta.get("observation_spec", {}).get("depth_full_scale_m")
    if value is None:
        raise ReplayError("the policy log's meta record gives no depth full scale (bundle_manifest.depth."
                          "uint8_full_scale_m)")
    return float(value)


def _event_text(event: Mapping[str, Any]) -> str:
    skip = {"kind", "event", "t_vehicle_s", "t_local_s", "unix_us", "rx_count"}
    details = ", ".join(f"{k}={v}" for k, v in event.items() if k not in skip)
    return f"{event.get('event', '?')}" + (f": {details}" if details else "")


def _log_events(rec: rr.RecordingStream, events: Sequence[Mapping[str, Any]], truth: TruthLog | None) -> int:
    count = 0
    for event in events:
        t_s = event.get("t_vehicle_s")
        rec.set_time(TIMELINE, duration=0.0 if t_s is None else float(t_s))
        name = str(event.get("event", ""))
        level = rr.TextLogLevel.WARN if any(w in name for w in _WARN_EVENTS) else rr.TextLogLevel.INFO
        rec.log(ENTITY_EVENTS, rr.TextLog(_event_text(event), level=level))
        count += 1
    for t_s, text in truth.events if truth is not None else ():
        rec.set_time(TIMELINE, duration=float(t_s))
        rec.log(ENTITY_EVENTS, rr.TextLog(f"truth: {text}", level=rr.TextLogLevel.ERROR))
        count += 1
    return count

