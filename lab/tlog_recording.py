"""A MAVLink telemetry log (`.tlog`) alone as a Rerun recording: what the log has, on the vehicle's clock.

`record_tlog(path, out_path, view, mission, replay)` (`snakefly replay --tlog FILE --mission M --record/--view`)
reads every message of a tlog (pymavlink's, MAVProxy's, QGroundControl's, the bridge's own `flight.tlog`;
lab.replay_inputs decodes them) and logs, on lab/recording.py's `vehicle_time` timeline (the autopilot's boot
clock: its messages' stamps; a message without a stamp, e.g. a HEARTBEAT or one the ground sent, sits at the
latest stamp before it), in the mission frame (metres, z up):

* the mission's static geometry, when the mission is given (`lab.recording.log_mission`);
* `world/tlog/vehicle`: the vehicle's own pose (its LOCAL_POSITION_NED, else GLOBAL_POSITION_INT around the
  HOME_POSITION or the mission's home; the attitude of the newest ATTITUDE_QUATERNION or ATTITUDE), per position
  message; `world/tlog/position` (a point), `world/tlog/path` (the path so far), `world/tlog/trail` (static);
  `tlog/position_m` and `tlog/velocity_mps` (x, y, z scalars) per position message; `tlog/attitude_deg` (roll,
  pitch, yaw of ATTITUDE, degrees, NED) per ATTITUDE;
* `setpoint/velocity_mps` and the arrow `world/setpoint` (a SET_POSITION_TARGET_LOCAL_NED sent to the vehicle
  whose velocity is not masked out), `setpoint/position_m` and the point `world/setpoint_position` (whose
  position is not masked out);
* `events`: the vehicle's mode and arming changes (HEARTBEAT: PX4's custom mode by name, else the numbers) and
  its system state when it turns critical, its STATUSTEXTs (warnings and worse as warnings / errors), the
  commands sent to it (COMMAND_LONG) and its answers (COMMAND_ACK);
* with `replay` (lab.replay.replay_tlog with a bundle): what the actor would have commanded along the flight,
  `would_be/velocity_mps`, `would_be/action` and the depth frame it would have seen, `would_be/depth`.

The vehicle's events (modes, arming, state, status texts) are lab/vehicle_status.py's, which lab/recording.py adds
to a flight's recording too.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import rerun as rr
from numpy.typing import NDArray
from pymavlink.dialects.v20 import common as mavlink2
from scipy.spatial.transform import Rotation

from lab.recording import (
    ENTITY_EVENTS,
    ENTITY_SETPOINT,
    ENTITY_SETPOINT_ARROW,
    ESTIMATE_COLOR,
    SETPOINT_COLOR,
    TIMELINE,
    GrowingPath,
    body_quaternion_mission_xyzw,
    close_stream,
    flight_blueprint,
    log_mission,
    open_stream,
)
from lab.replay_inputs import ReceivedMessage, message_source, read_received_messages
from lab.vehicle_status import VehicleStatus, enum_name
from sim.world.frames import GeodeticPoint, geodetic_to_ned, ned_to_mission
from sim.world.mission_model import Mission
from sim.world.render import uint8_to_depth

if TYPE_CHECKING:
    from lab.replay import TlogReplay
    from lab.viewer import ViewTarget

M = mavlink2
ENTITY_TLOG_VEHICLE = "world/tlog/vehicle"
ENTITY_TLOG_POSITION = "world/tlog/position"
ENTITY_TLOG_PATH = "world/tlog/path"
ENTITY_TLOG_TRAIL = "world/tlog/trail"
ENTITY_TLOG_POSITION_SCALARS = "tlog/position_m"
ENTITY_TLOG_VELOCITY = "tlog/velocity_mps"
ENTITY_TLOG_ATTITUDE = "tlog/attitude_deg"
ENTITY_SETPOINT_POSITION = "setpoint/position_m"
ENTITY_SETPOINT_POSITION_POINT = "world/setpoint_position"
ENTITY_WOULD_BE_VELOCITY = "would_be/velocity_mps"
ENTITY_WOULD_BE_ACTION = "would_be/action"
ENTITY_WOULD_BE_DEPTH = "would_be/depth"

_POSITION_MASK = M.POSITION_TARGET_TYPEMASK_X_IGNORE | M.POSITION_TARGET_TYPEMASK_Y_IGNORE \
    | M.POSITION_TARGET_TYPEMASK_Z_IGNORE
_VELOCITY_MASK = M.POSITION_TARGET_TYPEMASK_VX_IGNORE | M.POSITION_TARGET_TYPEMASK_VY_IGNORE \
    | M.POSITION_TARGET_TYPEMASK_VZ_IGNORE
_TRAIL_COLOR = (0, 170, 170, 80)
_VEHICLE_COLOR = (0, 170, 170, 255)


@dataclass(frozen=True)
class TlogRecordingSummary:
    """What `record_tlog` wrote."""

    out_path: Path | None
    messages: int
    positions: int
    """Position messages recorded (rows of tlog/position_m)."""
    position_source: str
    setpoints: int
    events: int
    would_be_steps: int

    def line(self) -> str:
        """The one line `snakefly replay --tlog` prints about it."""
        counts = (f"{self.messages} messages, {self.positions} positions ({self.position_source}), {self.setpoints} "
                  f"setpoints, {self.events} events")
        if self.out_path is None:
            return f"viewer: streamed the tlog ({counts})"
        return f"recording: {self.out_path} ({counts}); open it with snakefly view {self.out_path}"


def tlog_recording_id(path: Path) -> str:
    """The recording id of a tlog's recording."""
    return f"tlog:{Path(path).resolve()}"


def tlog_blueprint(would_be: bool, mission: Mission | None = None) -> Any:
    """The default layout of a tlog's recording: the 3D scene, the vehicle's series, the setpoints, the events."""
    series = [("position (mission frame, m)", [ENTITY_TLOG_POSITION_SCALARS]),
              ("velocity and setpoint (mission frame, m/s)", [ENTITY_TLOG_VELOCITY, ENTITY_SETPOINT]),
              ("attitude (deg, NED)", [ENTITY_TLOG_ATTITUDE])]
    if would_be:
        series.append(("would-be commands", [ENTITY_WOULD_BE_VELOCITY, ENTITY_WOULD_BE_ACTION]))
    return flight_blueprint(series, depth_origin=ENTITY_WOULD_BE_DEPTH if would_be else None, metrics=False,
                            mission=mission)


def _quaternion_wxyz_from_euler(roll: float, pitch: float, yaw: float) -> NDArray[np.float64]:
    x, y, z, w = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_quat()
    return np.array([w, x, y, z])


def record_tlog(path: Path, out_path: Path | None = None, view: ViewTarget | None = None,
                mission: Mission | None = None, replay: TlogReplay | None = None) -> TlogRecordingSummary:
    """Write a tlog as a Rerun recording to `out_path` and/or stream it to `view` (module docstring: what)."""
    path = Path(path)
    messages = read_received_messages(path).messages
    would_be = list(replay.would_be) if replay is not None else []
    rec = open_stream(tlog_recording_id(path), None if out_path is None else Path(out_path), view,
                      tlog_blueprint(bool(would_be), mission))
    try:
        if mission is not None:
            log_mission(rec, mission)
        counts = _log_messages(rec, messages, mission)
        full_scale_m = _full_scale_m(replay)
        for step in would_be:
            rec.set_time(TIMELINE, duration=float(step.t_vehicle_s))
            rec.log(ENTITY_WOULD_BE_VELOCITY, rr.Scalars(ned_to_mission(step.command_ned_mps)))
            rec.log(ENTITY_WOULD_BE_ACTION, rr.Scalars(
                [math.nan, math.nan] if step.action is None else np.asarray(step.action, dtype=np.float64)))
            if step.newest_frame is not None and full_scale_m is not None:
                rec.log(ENTITY_WOULD_BE_DEPTH, rr.DepthImage(uint8_to_depth(step.newest_frame, full_scale_m),
                                                             meter=1.0, depth_range=(0.0, full_scale_m)))
    finally:
        close_stream(rec)
    return TlogRecordingSummary(out_path=None if out_path is None else Path(out_path), messages=len(messages),
                                would_be_steps=len(would_be), **counts)


def _full_scale_m(replay: TlogReplay | None) -> float | None:
    if replay is None or not replay.would_be or replay.bundle_source is None:
        return None
    from policy.bundle import ActorBundle

    return ActorBundle.load(replay.bundle_source).depth_full_scale_m


def _log_messages(rec: rr.RecordingStream, messages: Sequence[ReceivedMessage], mission: Mission | None) \
        -> dict[str, Any]:
    status = VehicleStatus()
    has_local = any(r.message.get_msgId() == M.MAVLINK_MSG_ID_LOCAL_POSITION_NED for r in messages)
    home: GeodeticPoint | None = mission.home.geodetic() if mission is not None else None
    path = GrowingPath(ENTITY_TLOG_PATH, _VEHICLE_COLOR)
    attitude_wxyz: NDArray[np.float64] | None = None
    position: NDArray[np.float64] | None = None
    positions = setpoints = events = 0
    for received in messages:
        msg = received.message
        for t_s, text, level in status.feed(msg):
            rec.set_time(TIMELINE, duration=t_s)
            rec.log(ENTITY_EVENTS, rr.TextLog(text, level=level))
            events += 1
        t_now = 0.0 if status.time_s is None else status.time_s
        msg_id = msg.get_msgId()
        from_vehicle = status.autopilot is not None and message_source(msg) == status.autopilot
        if from_vehicle:
            if msg_id == M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
                attitude_wxyz = np.array([msg.q1, msg.q2, msg.q3, msg.q4], dtype=np.float64)
            elif msg_id == M.MAVLINK_MSG_ID_ATTITUDE:
                rec.set_time(TIMELINE, duration=t_now)
                rec.log(ENTITY_TLOG_ATTITUDE, rr.Scalars(np.degrees([msg.roll, msg.pitch, msg.yaw])))
                attitude_wxyz = _quaternion_wxyz_from_euler(msg.roll, msg.pitch, msg.yaw)
            elif msg_id == M.MAVLINK_MSG_ID_HOME_POSITION:
                home = GeodeticPoint(msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)
            ned = None
            if msg_id == M.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
                ned = (np.array([msg.x, msg.y, msg.z]), np.array([msg.vx, msg.vy, msg.vz]))
            elif msg_id == M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT and not has_local:
                fix = GeodeticPoint(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3)
                home = fix if home is None else home
                ned = (geodetic_to_ned(fix, home), np.array([msg.vx, msg.vy, msg.vz]) * 0.01)
            if ned is not None:
                rec.set_time(TIMELINE, duration=t_now)
                position = ned_to_mission(ned[0])
                quat = body_quaternion_mission_xyzw(attitude_wxyz) if attitude_wxyz is not None \
                    and float(attitude_wxyz @ attitude_wxyz) > 1e-12 else None
                rec.log(ENTITY_TLOG_VEHICLE, rr.Transform3D(
                    translation=position, quaternion=None if quat is None else rr.Quaternion(xyzw=quat)))
                rec.log(ENTITY_TLOG_POSITION, rr.Points3D([position], colors=[_VEHICLE_COLOR], radii=[0.08]))
                rec.log(ENTITY_TLOG_POSITION_SCALARS, rr.Scalars(position))
                rec.log(ENTITY_TLOG_VELOCITY, rr.Scalars(ned_to_mission(ned[1])))
                path.add(rec, t_now, position)
                positions += 1
            elif msg_id == M.MAVLINK_MSG_ID_COMMAND_ACK:
                result = int(msg.result)
                level = rr.TextLogLevel.INFO if result in (M.MAV_RESULT_ACCEPTED, M.MAV_RESULT_IN_PROGRESS) \
                    else rr.TextLogLevel.WARN
                rec.set_time(TIMELINE, duration=t_now)
                rec.log(ENTITY_EVENTS, rr.TextLog(f"command answered: {enum_name('MAV_CMD', msg.command)} "
                                                  f"{enum_name('MAV_RESULT', result)}", level=level))
                events += 1
        elif msg_id == M.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED:
            rec.set_time(TIMELINE, duration=t_now)
            mask = int(msg.type_mask)
            if not mask & _VELOCITY_MASK:
                velocity = ned_to_mission(np.array([msg.vx, msg.vy, msg.vz]))
                rec.log(ENTITY_SETPOINT, rr.Scalars(velocity))
                if position is not None:
                    rec.log(ENTITY_SETPOINT_ARROW, rr.Arrows3D(vectors=[velocity], origins=[position],
                                                               colors=[SETPOINT_COLOR]))
            if not mask & _POSITION_MASK:
                target = ned_to_mission(np.array([msg.x, msg.y, msg.z]))
                rec.log(ENTITY_SETPOINT_POSITION, rr.Scalars(target))
                rec.log(ENTITY_SETPOINT_POSITION_POINT, rr.Points3D([target], colors=[ESTIMATE_COLOR], radii=[0.1]))
            setpoints += 1
        elif msg_id == M.MAVLINK_MSG_ID_COMMAND_LONG:
            rec.set_time(TIMELINE, duration=t_now)
            params = ", ".join(f"{getattr(msg, f'param{i}'):g}" for i in range(1, 8))
            rec.log(ENTITY_EVENTS, rr.TextLog(f"command sent: {enum_name('MAV_CMD', msg.command)} ({params})",
                                              level=rr.TextLogLevel.INFO))
            events += 1
    path.log(rec)
    if len(path.points) >= 2:
        rec.log(ENTITY_TLOG_TRAIL, rr.LineStrips3D([np.asarray(path.points)], colors=[_TRAIL_COLOR], radii=[0.015]),
                static=True)
    source = "LOCAL_POSITION_NED" if has_local else "GLOBAL_POSITION_INT" if positions else "none"
    return {"positions": positions, "position_source": source, "setpoints": setpoints, "events": events}
