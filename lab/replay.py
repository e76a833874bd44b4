"""Replay a flight: re-run the EKF, the depth renderer and the actor on the recorded telemetry.

Two kinds of input (docs/replay.md):

* `replay_log(LOG_DIR)`: a log directory of `snakefly fly` / `snakefly bridge` (bridge/mission_log.py).
  Every message the bridge received is in the tlog, in the order it was handled, and every policy
  step record says how many messages had been handled when it ran (`rx_count`: the step ran on
  message number `rx_count`, right after the EKF took it). The replay feeds the same messages in
  the same order through a fresh `TelemetryFusion`, and at each recorded step predicts the EKF to
  the step's time, renders depth at that pose with the same renderer and camera, runs the same
  bundle (the policy log names it and its ONNX checksum), maps the action with
  `policy.action.action_to_setpoint` (via `PolicyRuntime.setpoint`) and the same `VelocityLimiter`,
  and compares every setpoint with the one the bridge sent. The step is the flight's own code
  (`bridge.step.PolicyStep`, which `MissionFlight` runs too), with the flight's safety and flight
  configurations from the log. The two inputs that come from the companion computer's own clock (the
  state age and the inference time) cannot be recomputed from messages: the replay feeds the logged
  values to the same watchdog checks (`LoggedClockWatchdog`) and says which steps they stopped.
* `replay_tlog(FILE, mission, bundle)`: a `.tlog` of any tool (pymavlink's own logging, MAVProxy,
  QGroundControl, a real PX4 flight). There is nothing to compare with; the replay rebuilds the flight
  from the vehicle's LOCAL_POSITION_NED (else GLOBAL_POSITION_INT around the mission's home) and, with
  a bundle, runs the EKF, renderer and actor along the telemetry at the bundle's rate to show what the
  actor would have commanded.

A tlog that is cut short or ends in garbage replays up to its last readable record; `problems` says
where and why. Reading the inputs (the tlog's messages, the policy log's meta record) is
`lab.replay_inputs`'. Nothing here imports torch or jsbsim.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import common as mavlink2

from bridge.config import DEFAULT_LINK_CONFIG, FlightConfig, SafetyConfig
from bridge.depth_source import RenderedDepthSource
from bridge.ekf import PositionVelocityEkf, TelemetryFusion, vehicle_local_origin
from bridge.link import RestartDetector, message_vehicle_time_s
from bridge.mission_log import LogError, PolicyLog, read_policy_log
from bridge.runtime import PolicyRuntime, bundle_camera
from bridge.safety import ActionGuard, Corridor, VelocityLimiter
from bridge.step import LoggedClockWatchdog, PolicyStep, StepResult, StepSchedule
from lab.replay_inputs import (
    ReceivedMessage,
    ReplayError,
    TlogMessages,
    camera_from_meta,
    ekf_config_from_meta,
    find_bundle,
    flight_config_from_meta,
    is_autopilot_heartbeat,
    message_source,
    mission_from_meta,
    read_received_messages,
    route_start_boundaries,
)
from policy.bundle import ActorBundle
from sim.mavlink.px4 import PX4_MAIN_OFFBOARD, px4_mode_parts
from sim.world.frames import GeodeticPoint, geodetic_to_ned
from sim.world.mission import Mission

M = mavlink2
SETPOINT_TOLERANCE_MPS = 1e-6
"""A replayed setpoint counts as reproduced when no component differs from the recorded one by more."""
LOCAL_CLOCK_TRIPS = ("state stale", "actor inference took")
"""Starts of the watchdog's trip reasons that come from the companion computer's clock (bridge/safety.py)."""


# ---------------------------------------------------------------------------------------------------
# Replaying a snakefly log
# ---------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StepComparison:
    """One policy step: what the bridge sent and what the replay computes from the same messages."""

    step: int
    t_vehicle_s: float
    rx_count: int
    recorded_kind: str
    replayed_kind: str
    recorded_velocity_ned_mps: NDArray[np.float64]
    replayed_velocity_ned_mps: NDArray[np.float64]
    position_diff_m: float
    """Largest component difference of the EKF position (recorded vs replayed)."""
    action_diff: float | None
    """Largest component difference of the actor's action, None when either has none."""
    depth_equal: bool | None
    """Whether the replayed depth stack equals the logged one byte for byte; None if either is missing."""
    from_log: str | None = None
    """A local-clock decision taken from the step record (stale state, slow inference), else None."""

    @property
    def setpoint_diff_mps(self) -> float:
        """Largest component difference of the velocity setpoint."""
        return float(np.max(np.abs(self.recorded_velocity_ned_mps - self.replayed_velocity_ned_mps)))

    @property
    def reproduced(self) -> bool:
        """Same kind of setpoint and every component within SETPOINT_TOLERANCE_MPS."""
        return self.recorded_kind == self.replayed_kind and self.setpoint_diff_mps <= SETPOINT_TOLERANCE_MPS


@dataclass
class Track:
    """A time series of NED positions and velocities (vehicle seconds)."""

    t_s: list[float] = field(default_factory=list)
    position_ned_m: list[NDArray[np.float64]] = field(default_factory=list)
    velocity_ned_mps: list[NDArray[np.float64]] = field(default_factory=list)

    def add(self, t_s: float, position_ned_m: Any, velocity_ned_mps: Any) -> None:
        """Append one sample."""
        self.t_s.append(float(t_s))
        self.position_ned_m.append(np.asarray(position_ned_m, dtype=np.float64).copy())
        self.velocity_ned_mps.append(np.asarray(velocity_ned_mps, dtype=np.float64).copy())

    def shift(self, offset_ned_m: Any) -> None:
        """Move every position by `offset_ned_m` (a vehicle's local frame into the mission's)."""
        offset = np.asarray(offset_ned_m, dtype=np.float64)
        self.position_ned_m = [p + offset for p in self.position_ned_m]

    def arrays(self, t0_s: float = -math.inf, t1_s: float = math.inf) \
            -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """(t, position, velocity) within [t0, t1], strictly increasing in time (repeated times dropped)."""
        t = np.asarray(self.t_s, dtype=np.float64)
        p = np.asarray(self.position_ned_m, dtype=np.float64).reshape(-1, 3)
        v = np.asarray(self.velocity_ned_mps, dtype=np.float64).reshape(-1, 3)
        keep = (t >= t0_s) & (t <= t1_s)
        t, p, v = t[keep], p[keep], v[keep]
        if t.size == 0:
            return t, p, v
        increasing = np.concatenate([[True], t[1:] > np.maximum.accumulate(t)[:-1]])
        return t[increasing], p[increasing], v[increasing]


@dataclass
class LogReplay:
    """The outcome of `replay_log`."""

    log_dir: Path
    mission: Mission
    policy_log: PolicyLog
    bundle_source: str
    steps: list[StepComparison]
    recorded_steps: int
    messages: TlogMessages
    ekf_track: Track
    """The replayed EKF after every LOCAL_POSITION_NED / GPS_RAW_INT once initialised: the whole flight."""
    replayed_stacks: list[NDArray[np.uint8]]
    problems: list[str]

    @property
    def max_setpoint_diff_mps(self) -> float:
        """Largest setpoint component difference over all replayed steps (NaN if none was replayed)."""
        return max((s.setpoint_diff_mps for s in self.steps), default=math.nan)

    @property
    def reproduced(self) -> bool:
        """Every recorded step was replayed and reproduced."""
        return bool(self.steps) and len(self.steps) == self.recorded_steps and all(s.reproduced for s in self.steps)

    @property
    def route_start_vehicle_s(self) -> float | None:
        """Vehicle time of the actor's first step."""
        return self.policy_log.steps[0]["t_vehicle_s"] if self.policy_log.steps else None

    @property
    def route_end_vehicle_s(self) -> float | None:
        """Vehicle time of the route_end event, else of the last step."""
        end = next((e for e in self.policy_log.events if e.get("event") == "route_end"), None)
        if end is not None and end.get("t_vehicle_s") is not None:
            return float(end["t_vehicle_s"])
        return self.policy_log.steps[-1]["t_vehicle_s"] if self.policy_log.steps else None

    @property
    def outcome(self) -> str:
        """The bridge's outcome from the route_end event ('unknown' if the log has none)."""
        end = next((e for e in self.policy_log.events if e.get("event") == "route_end"), None)
        return str(end.get("outcome")) if end is not None else "unknown (no route_end event: the log ends early)"


def _replay_step(runtime: PolicyRuntime, mission: Mission, safety: SafetyConfig, flight: FlightConfig,
                 policy_rate_hz: float) -> tuple[PolicyStep, LoggedClockWatchdog]:
    """The flight's `PolicyStep` (bridge/step.py), with the flight's guards, on the logged local-clock inputs."""
    watchdog = LoggedClockWatchdog(safety)
    step = PolicyStep(runtime, RenderedDepthSource(mission, runtime.camera), watchdog=watchdog,
                      guard=ActionGuard(safety), limiter=VelocityLimiter(safety),
                      corridor=Corridor.for_mission(runtime.route, mission.container, safety),
                      goal_radius_m=mission.route.goal_radius_m, flight=flight, policy_rate_hz=policy_rate_hz)
    runtime.reset()
    return step, watchdog


def _local_clock_decision(trip: str | None) -> str | None:
    """The trip reason when it came from the companion computer's clock (taken from the log), else None."""
    return trip if trip is not None and trip.startswith(LOCAL_CLOCK_TRIPS) else None


def replay_log(log_dir: str | Path, policy: str | Path | None = None) -> LogReplay:
    """Replay a `snakefly fly` / `snakefly bridge` log directory; see the module docstring.

    policy: the bundle file to use instead of the one the log names (its ONNX checksum must match).
    Raises ReplayError when the directory has no policy log or tlog, or the bundle cannot be found.
    """
    log_dir = Path(log_dir)
    if not log_dir.is_dir():
        raise ReplayError(f"{log_dir}: no such log directory; give the --log-dir of a snakefly fly/bridge flight")
    try:
        plog = read_policy_log(log_dir)
    except LogError as exc:
        raise ReplayError(str(exc)) from None
    meta = plog.meta
    source = str(log_dir / "policy.jsonl")
    mission = mission_from_meta(meta, source)
    bundle = find_bundle(meta, log_dir, policy)
    camera = camera_from_meta(meta)
    runtime = PolicyRuntime(bundle, mission, camera)
    problems: list[str] = []
    logged_spec = meta.get("observation_spec")
    if logged_spec is not None:
        from dataclasses import MISSING, asdict, fields

        # Fields the spec gained since a log was written read as their defaults (what those flights flew).
        defaults = {f.name: f.default for f in fields(type(runtime.spec)) if f.default is not MISSING}
        if isinstance(logged_spec, dict) and json.loads(json.dumps(asdict(runtime.spec))) != {**defaults,
                                                                                              **logged_spec}:
            problems.append(f"the observation spec differs from the flight's: {asdict(runtime.spec)} vs {logged_spec}")
    bridge_ids = tuple(meta.get("bridge_ids", (1, 191)))
    messages = read_received_messages(log_dir / meta.get("tlog_file", "flight.tlog"), exclude_source=bridge_ids)
    problems.extend(messages.problems)
    fusion = TelemetryFusion(PositionVelocityEkf(ekf_config_from_meta(meta)), home=mission.home.geodetic())
    step, watchdog = _replay_step(runtime, mission, SafetyConfig(**meta["safety_config"]),
                                  flight_config_from_meta(meta), float(meta["policy_rate_hz"]))
    records = {int(s["rx_count"]): s for s in plog.steps}
    boundaries = set(route_start_boundaries(plog.events, messages.messages))
    restart = RestartDetector(DEFAULT_LINK_CONFIG.time_jump_back_tolerance_s)
    autopilot: tuple[int, int] | None = None
    comparisons: list[StepComparison] = []
    stacks: list[NDArray[np.uint8]] = []
    track = Track()
    if 0 in boundaries:
        step.start(None)
    for received in messages.messages:
        msg = received.message
        if autopilot is None and is_autopilot_heartbeat(msg):
            autopilot = message_source(msg)
        restarted = False
        if autopilot is not None and message_source(msg) == autopilot:
            stamp = message_vehicle_time_s(msg)
            restarted = stamp is not None and restart.observe(msg.get_msgId(), stamp)
            fusion.handle(msg)
            if msg.get_msgId() in (M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_GPS_RAW_INT) \
                    and fusion.ekf.initialized:
                s = fusion.ekf.state
                track.add(s.time_s, s.position_ned_m, s.velocity_ned_mps)
        record = records.get(received.index)
        if record is not None:
            watchdog.use_record(record)
            replayed = step.run(fusion, float(record["t_vehicle_s"]), float(record.get("t_local_s") or 0.0))
            comparisons.append(_compare(record, replayed, plog, stacks))
        if received.index in boundaries:
            step.start(fusion.ekf.state.velocity_ned_mps if fusion.ekf.initialized else None)
        if restarted:
            fusion.reset()  # the bridge resets after the loop turn that saw the restart (one message per turn)
    missing = len(plog.steps) - len(comparisons)
    if missing:
        problems.append(f"{missing} of {len(plog.steps)} recorded steps point past the readable tlog "
                        f"(message numbers up to {max(records, default=0)}, tlog has {len(messages.messages)}): "
                        f"replayed the first {len(comparisons)}")
    return LogReplay(log_dir, mission, plog, bundle.source, comparisons, len(plog.steps), messages, track, stacks,
                     problems)


def _compare(record: Mapping[str, Any], replayed: StepResult, plog: PolicyLog,
             stacks: list[NDArray[np.uint8]]) -> StepComparison:
    recorded_velocity = np.asarray(record["setpoint"]["velocity_ned_mps"], dtype=np.float64)
    recorded_action = (record.get("actor") or {}).get("action")
    action_diff = None
    if recorded_action is not None and replayed.action is not None:
        action_diff = float(np.max(np.abs(np.asarray(recorded_action, dtype=np.float64)
                                          - np.asarray(replayed.action, dtype=np.float64))))
    logged_stack = plog.depth_of(record)
    depth_equal = None
    if replayed.depth_stack is not None:
        stacks.append(np.asarray(replayed.depth_stack))
        if logged_stack is not None:
            depth_equal = bool(np.array_equal(logged_stack, replayed.depth_stack))
    position_diff = float(np.max(np.abs(np.asarray(record["ekf"]["position_ned_m"], dtype=np.float64)
                                        - replayed.position_ned_m)))
    return StepComparison(int(record["step"]), float(record["t_vehicle_s"]), int(record["rx_count"]),
                          str(record["setpoint"]["kind"]), replayed.kind, recorded_velocity,
                          np.asarray(replayed.velocity_ned_mps, dtype=np.float64), position_diff, action_diff,
                          depth_equal, _local_clock_decision(replayed.trip))


# ---------------------------------------------------------------------------------------------------
# Replaying a tlog of another tool
# ---------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class WouldBeStep:
    """What the actor would have commanded at one step along a foreign flight."""

    t_vehicle_s: float
    position_ned_m: NDArray[np.float64]
    estimated_velocity_ned_mps: NDArray[np.float64]
    command_ned_mps: NDArray[np.float64]
    """The setpoint the bridge would have sent (after the velocity limiter; zero for a rejected action)."""
    action: NDArray[np.float32] | None
    newest_frame: NDArray[np.uint8] | None


@dataclass
class TlogReplay:
    """The outcome of `replay_tlog`."""

    path: Path
    mission: Mission
    messages: TlogMessages
    autopilot: tuple[int, int] | None
    position_source: str
    """'LOCAL_POSITION_NED', 'GLOBAL_POSITION_INT' or 'none'."""
    vehicle_track: Track
    ekf_track: Track
    segment_s: tuple[float, float] | None
    segment_kind: str
    """How the measured segment was chosen: 'OFFBOARD', 'armed' or 'whole log'."""
    collision_time_s: float | None
    would_be: list[WouldBeStep]
    bundle_source: str | None
    problems: list[str]


def _segment(spans: list[tuple[float, float]], kind: str) -> tuple[tuple[float, float] | None, str]:
    return (spans[0], kind) if spans else (None, kind)


def replay_tlog(path: str | Path, mission: Mission, bundle: ActorBundle | None = None) -> TlogReplay:
    """Rebuild a flight from a tlog of any tool; with a bundle, what its actor would have commanded.

    The measured segment is the first OFFBOARD period if the vehicle was ever in OFFBOARD (PX4
    custom_mode of its HEARTBEAT), else the first armed period, else the whole log. LOCAL_POSITION_NED is moved
    into the mission frame through the vehicle's local origin (HOME_POSITION, GPS_GLOBAL_ORIGIN: real PX4 puts it
    at its first GPS fix), GLOBAL_POSITION_INT is mapped around the mission's home. The actor runs at
    its rate over that segment, on messages of the vehicle as the bridge would have seen them: EKF
    (`TelemetryFusion`, in the mission's frame), depth rendered from the mission's map
    at the EKF pose, `action_to_setpoint`, the velocity limiter.
    """
    path = Path(path)
    messages = read_received_messages(path)
    problems = list(messages.problems)
    if messages.undecodable_records:
        problems.append(f"{messages.undecodable_records} records did not decode (bad CRC or a message outside the "
                        f"common dialect) and were skipped")
    autopilot = next((message_source(m.message) for m in messages.messages if is_autopilot_heartbeat(m.message)), None)
    if autopilot is None:
        problems.append("no autopilot HEARTBEAT in the log: nothing to replay")
    home = mission.home.geodetic()
    origin: GeodeticPoint | None = None  # the vehicle's local origin (real PX4: its first GPS fix), once told
    local, global_ = Track(), Track()
    mode_samples: list[tuple[float, bool, bool]] = []  # (vehicle time, in OFFBOARD, armed)
    collision_time_s = None
    latest_s: float | None = None
    for received in messages.messages:
        msg = received.message
        if autopilot is None or message_source(msg) != autopilot:
            continue
        msg_id = msg.get_msgId()
        stamp = message_vehicle_time_s(msg)
        if stamp is not None:
            latest_s = stamp if latest_s is None else max(latest_s, stamp)
        if msg_id == M.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            local.add(stamp, (msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz))
        elif msg_id == M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            pos = geodetic_to_ned(GeodeticPoint(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3), home)
            global_.add(stamp, pos, (msg.vx * 0.01, msg.vy * 0.01, msg.vz * 0.01))
        elif msg_id in (M.MAVLINK_MSG_ID_HOME_POSITION, M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN):
            origin = vehicle_local_origin(msg) or origin
        elif msg_id == M.MAVLINK_MSG_ID_HEARTBEAT and latest_s is not None:
            offboard = px4_mode_parts(int(msg.custom_mode))[0] == PX4_MAIN_OFFBOARD
            mode_samples.append((latest_s, offboard, bool(int(msg.base_mode) & M.MAV_MODE_FLAG_SAFETY_ARMED)))
        elif msg_id == M.MAVLINK_MSG_ID_STATUSTEXT and collision_time_s is None and latest_s is not None \
                and "crash" in str(msg.text).lower():
            collision_time_s = latest_s
    if local.t_s and origin is not None:  # the vehicle's local frame into the mission's (bridge.ekf)
        local.shift(geodetic_to_ned(origin, mission.home.geodetic()))
    if local.t_s:
        track, position_source = local, "LOCAL_POSITION_NED"
    elif global_.t_s:
        track, position_source = global_, "GLOBAL_POSITION_INT"
        problems.append("no LOCAL_POSITION_NED in the log: positions from GLOBAL_POSITION_INT around the home")
    else:
        track, position_source = Track(), "none"
        problems.append("no LOCAL_POSITION_NED or GLOBAL_POSITION_INT in the log: no trajectory")
    segment, kind = _segment(_spans([(t, off) for t, off, _ in mode_samples]), "OFFBOARD")
    if segment is None:
        segment, kind = _segment(_spans([(t, armed) for t, _, armed in mode_samples]), "armed")
    if segment is None and track.t_s:
        segment, kind = (track.t_s[0], track.t_s[-1]), "whole log"
    ekf_track = Track()
    would_be: list[WouldBeStep] = []
    if autopilot is not None:
        would_be = _would_be_commands(messages.messages, autopilot, mission, bundle, segment, ekf_track)
    return TlogReplay(path, mission, messages, autopilot, position_source, track, ekf_track, segment, kind,
                      collision_time_s, would_be, None if bundle is None else bundle.source, problems)


def _spans(samples: list[tuple[float, bool]]) -> list[tuple[float, float]]:
    """[start, end] periods where the flag was on; an open period ends at the last sample."""
    spans = []
    start = None
    for t, on in samples:
        if on and start is None:
            start = t
        elif not on and start is not None:
            spans.append((start, t))
            start = None
    if start is not None and samples:
        spans.append((start, samples[-1][0]))
    return [s for s in spans if s[1] > s[0]]


def _would_be_commands(messages: Sequence[ReceivedMessage], autopilot: tuple[int, int], mission: Mission,
                       bundle: ActorBundle | None, segment: tuple[float, float] | None, ekf_track: Track) \
        -> list[WouldBeStep]:
    fusion = TelemetryFusion(PositionVelocityEkf(), home=mission.home.geodetic())
    runtime = PolicyRuntime(bundle, mission, bundle_camera(bundle)) if bundle is not None else None
    depth = RenderedDepthSource(mission, runtime.camera) if runtime is not None else None
    limiter = VelocityLimiter()
    guard = ActionGuard()
    period_s = 1.0 / runtime.policy_rate_hz if runtime is not None else math.inf
    schedule = StepSchedule(runtime.policy_rate_hz if runtime is not None else 1.0)  # the bridge's step times
    if segment is not None:
        schedule.start(segment[0])
    started = False
    out: list[WouldBeStep] = []
    for received in messages:
        msg = received.message
        if message_source(msg) != autopilot:
            continue
        fusion.handle(msg)
        ekf = fusion.ekf
        if not ekf.initialized:
            continue
        if msg.get_msgId() in (M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_GPS_RAW_INT,
                               M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT):
            s = ekf.state
            ekf_track.add(s.time_s, s.position_ned_m, s.velocity_ned_mps)
        stamp = message_vehicle_time_s(msg)
        if runtime is None or segment is None or stamp is None or not schedule.due(stamp) or stamp > segment[1] \
                or fusion.quaternion_wxyz is None:
            continue
        schedule.advance(stamp)
        state = ekf.predict_to(stamp)
        if not started:
            runtime.reset()
            limiter.reset(state.velocity_ned_mps)
            started = True
        frame = depth.frame(stamp, state.position_ned_m, fusion.quaternion_wxyz)  # type: ignore[union-attr]
        obs = runtime.observe(frame.depth_m, state.position_ned_m, state.velocity_ned_mps)
        act = runtime.act(obs)
        if guard.check(act.action, act.error) is None:
            command, _ = limiter.limit(runtime.setpoint(act.action, state.position_ned_m).velocity_ned_mps, period_s)
        else:
            command = np.zeros(3)
            limiter.reset(command)
        runtime.sent(command)
        out.append(WouldBeStep(stamp, state.position_ned_m, state.velocity_ned_mps, command, act.action,
                               np.asarray(obs["depth"])[-1].copy()))
    return out


def sha256_file(path: str | Path) -> str:
    """Hex SHA-256 of a file (the report records the tlog's)."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()
