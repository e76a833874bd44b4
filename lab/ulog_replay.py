"""Replay PX4's own flight log: `snakefly replay --ulog FILE --mission M` (docs/px4.md, docs/replay.md).

PX4 writes a ULog of every flight into its working directory's `log/` (with `snakefly fly --autopilot px4`:
`LOG_DIR/px4_*/log/DATE/TIME.ulg`; on a vehicle, the SD card's `log/`). pyulog, the [px4] extra, reads it. The
replay takes from it:

* PX4's estimate: `vehicle_local_position` (x, y, z, vx, vy, vz in PX4's local NED frame, whose geodetic origin
  PX4 logs with every sample: ref_lat, ref_lon, ref_alt);
* the ground truth, when PX4 flew a simulator: `vehicle_local_position_groundtruth` (snakefly's
  HIL_STATE_QUATERNION, as PX4 logs it; with its own ref_lat/ref_lon/ref_alt);
* the setpoints PX4 received: `trajectory_setpoint` (in OFFBOARD, what the companion computer sent, as PX4's
  logger keeps it: every 0.2 s, PX4's default interval for this topic, so about every other step of a 10 Hz actor);
* the modes: `vehicle_status` (nav_state, arming_state).

Every position goes into the mission frame through the geodetic origin PX4 logged with it and the mission's
home (as the bridge does with HOME_POSITION: `bridge.ekf`), so PX4's local origin (where the vehicle got its
first GPS fix) does not shift the path. The measured segment is the actor's: within the first OFFBOARD period,
from the first velocity setpoint (the way to the start is flown on position setpoints) to the end of OFFBOARD
(the bridge's HOLD); else the first OFFBOARD period, else the first armed period, else the whole log; a path that
enters the goal ball ends there, as `snakefly fly` measures it (`lab.truth.truth_segment`). The metrics are of the
truth when it was logged, else of PX4's estimate; a collision is the first sample closer to an obstacle or wall than the
vehicle's collision radius (PX4 knows nothing of snakefly's world). Nothing here imports torch or jsbsim.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sim.errors import UserInputError
from sim.world.frames import GeodeticPoint, geodetic_to_ned, ned_to_mission
from sim.world.mission import Mission

NAV_STATE_OFFBOARD = 14
"""PX4's vehicle_status.nav_state in OFFBOARD (NAVIGATION_STATE_OFFBOARD)."""
ARMING_STATE_ARMED = 2
"""PX4's vehicle_status.arming_state when armed (ARMING_STATE_ARMED)."""
COLLISION_RADIUS_M = 0.342
"""snakefly's vehicle collision radius (`sim.vehicle.quadrotor.VehicleConfig.collision_radius_m`, which the SITL's
crash detector uses); copied here, as that module loads JSBSim."""
PX4_NAV_STATES = {0: "MANUAL", 1: "ALTCTL", 2: "POSCTL", 3: "AUTO_MISSION", 4: "AUTO_LOITER", 5: "AUTO_RTL",
                  10: "ACRO", 12: "DESCEND", 13: "TERMINATION", 14: "OFFBOARD", 15: "STAB", 17: "AUTO_TAKEOFF",
                  18: "AUTO_LAND", 19: "AUTO_FOLLOW_TARGET", 20: "AUTO_PRECLAND", 21: "ORBIT"}
"""PX4's nav_state names (vehicle_status.msg), for the report."""
ULOG_FIGURE_NAME = "ulog_setpoints.png"


@dataclass
class Series:
    """Samples in the mission's NED frame: t_s (N,) PX4 time, position (N, 3) m, velocity (N, 3) m/s."""

    t_s: NDArray[np.float64]
    position_ned_m: NDArray[np.float64]
    velocity_ned_mps: NDArray[np.float64]

    def window(self, start_s: float, end_s: float) -> Series:
        keep = (self.t_s >= start_s - 1e-9) & (self.t_s <= end_s + 1e-9)
        return Series(self.t_s[keep], self.position_ned_m[keep], self.velocity_ned_mps[keep])

    def __len__(self) -> int:
        return len(self.t_s)


@dataclass
class UlogFlight:
    """What `read_ulog` found in a ULog (module docstring)."""

    path: Path
    mission: Mission
    estimate: Series
    truth: Series | None
    setpoints: Series
    """trajectory_setpoint: position NaN where PX4 was given velocity only, velocity NaN where position only."""
    modes: list[tuple[float, int, bool]]
    """(PX4 time, nav_state, armed) of every vehicle_status sample."""
    origin: GeodeticPoint | None
    """PX4's local origin (the first estimate sample's ref_lat/ref_lon/ref_alt)."""
    origin_ned_m: NDArray[np.float64] | None
    """That origin in the mission's NED frame."""
    segment_s: tuple[float, float] | None
    segment_kind: str
    software: str
    problems: list[str] = field(default_factory=list)

    @property
    def mode_changes(self) -> list[tuple[float, str]]:
        """(PX4 time, nav_state name) at every change of mode."""
        out: list[tuple[float, str]] = []
        for t, state, _ in self.modes:
            name = PX4_NAV_STATES.get(state, str(state))
            if not out or out[-1][1] != name:
                out.append((t, name))
        return out


def _ulog_class() -> Any:
    try:
        from pyulog import ULog
    except ModuleNotFoundError:
        raise UserInputError("replay --ulog needs pyulog: pip install 'snakefly[px4]' (or pip install pyulog)") \
            from None
    return ULog


def _topic(ulog: Any, name: str) -> dict[str, NDArray[Any]] | None:
    for data in ulog.data_list:
        if data.name == name and data.multi_id == 0:
            return data.data
    return None


def _to_mission_ned(d: dict[str, NDArray[Any]], home: GeodeticPoint) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The local positions of a vehicle_local_position-like topic in the mission's NED frame, and the per-sample
    offset of its origin (ref_lat, ref_lon, ref_alt) there."""
    refs = np.stack([d["ref_lat"], d["ref_lon"], d["ref_alt"]], axis=1).astype(np.float64)
    offsets = np.zeros((len(refs), 3))
    unique, inverse = np.unique(refs, axis=0, return_inverse=True)
    for i, (lat, lon, alt) in enumerate(unique):
        offsets[inverse.reshape(-1) == i] = geodetic_to_ned(GeodeticPoint(float(lat), float(lon), float(alt)), home)
    local = np.stack([d["x"], d["y"], d["z"]], axis=1).astype(np.float64)
    return local + offsets, offsets


def _local_series(d: dict[str, NDArray[Any]], home: GeodeticPoint) -> tuple[Series, NDArray[np.float64]]:
    t = d["timestamp"].astype(np.float64) * 1e-6
    position, offsets = _to_mission_ned(d, home)
    velocity = np.stack([d["vx"], d["vy"], d["vz"]], axis=1).astype(np.float64)
    good = np.isfinite(position).all(axis=1)
    t, unique = np.unique(t[good], return_index=True)
    return Series(t, position[good][unique], velocity[good][unique]), offsets[good][unique]


def read_ulog(path: str | Path, mission: Mission) -> UlogFlight:
    """Read a PX4 ULog of a flight in `mission` (module docstring); UserInputError for a missing or unreadable file."""
    path = Path(path)
    if not path.is_file():
        raise UserInputError(f"replay --ulog {path}: no such file; PX4 writes its ULogs into its working "
                             f"directory's log/ (snakefly fly --autopilot px4: LOG_DIR/px4_*/log/DATE/*.ulg)")
    ulog_cls = _ulog_class()
    try:
        ulog = ulog_cls(str(path))
    except Exception as exc:  # pyulog raises whatever its parser meets in a damaged file
        raise UserInputError(f"replay --ulog {path}: not a readable ULog ({type(exc).__name__}: {exc})") from None
    home = mission.home.geodetic()
    problems: list[str] = []
    local = _topic(ulog, "vehicle_local_position")
    if local is None or not len(local["timestamp"]):
        raise UserInputError(f"replay --ulog {path}: no vehicle_local_position in the log: nothing to replay")
    estimate, offsets = _local_series(local, home)
    if not len(estimate):
        raise UserInputError(f"replay --ulog {path}: vehicle_local_position has no valid sample")
    refs = np.stack([local["ref_lat"], local["ref_lon"], local["ref_alt"]], axis=1).astype(np.float64)
    known = np.flatnonzero(np.isfinite(refs).all(axis=1) & (refs[:, :2] != 0.0).any(axis=1))
    origin = GeodeticPoint(*(float(v) for v in refs[known[0]])) if len(known) else None
    if origin is None:
        problems.append("PX4 logged no local origin (ref_lat/ref_lon): it never had a global position")
    truth_data = _topic(ulog, "vehicle_local_position_groundtruth")
    truth = _local_series(truth_data, home)[0] if truth_data is not None and len(truth_data["timestamp"]) else None
    if truth is not None and len(truth) < 2:
        truth = None
    sp = _topic(ulog, "trajectory_setpoint")
    if sp is not None and len(sp["timestamp"]):
        t_sp = sp["timestamp"].astype(np.float64) * 1e-6
        pos = np.stack([sp[f"position[{i}]"] for i in range(3)], axis=1).astype(np.float64)
        vel = np.stack([sp[f"velocity[{i}]"] for i in range(3)], axis=1).astype(np.float64)
        # In PX4's local frame of that moment: the estimate's origin offset at the setpoint's time.
        index = np.clip(np.searchsorted(estimate.t_s, t_sp, side="right") - 1, 0, len(estimate) - 1)
        setpoints = Series(t_sp, pos + offsets[index], vel)
    else:
        setpoints = Series(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)))
        problems.append("no trajectory_setpoint in the log: no setpoints")
    status = _topic(ulog, "vehicle_status")
    modes = [] if status is None else [
        (float(t) * 1e-6, int(n), int(a) == ARMING_STATE_ARMED)
        for t, n, a in zip(status["timestamp"], status["nav_state"], status["arming_state"], strict=True)]
    if not modes:
        problems.append("no vehicle_status in the log: no modes, the whole log is measured")
    segment, kind = _segment(modes, setpoints, estimate)
    info = ulog.msg_info_dict
    software = " ".join(str(info[k]) for k in ("sys_name", "ver_sw_release", "ver_sw") if k in info)
    return UlogFlight(path, mission, estimate, truth, setpoints, modes, origin,
                      None if origin is None else geodetic_to_ned(origin, home), segment, kind, software, problems)


def _spans(samples: list[tuple[float, bool]], end_s: float) -> list[tuple[float, float]]:
    spans, start = [], None
    for t, on in samples:
        if on and start is None:
            start = t
        elif not on and start is not None:
            spans.append((start, t))
            start = None
    if start is not None:
        spans.append((start, end_s))
    return [s for s in spans if s[1] > s[0]]


def _segment(modes: list[tuple[float, int, bool]], setpoints: Series, estimate: Series) \
        -> tuple[tuple[float, float] | None, str]:
    end_s = float(estimate.t_s[-1])
    offboard = _spans([(t, n == NAV_STATE_OFFBOARD) for t, n, _ in modes], end_s)
    if offboard:
        start, stop = offboard[0]
        inside = (setpoints.t_s >= start) & (setpoints.t_s <= stop)
        velocity_only = inside & np.isnan(setpoints.position_ned_m).all(axis=1) \
            & np.isfinite(setpoints.velocity_ned_mps).all(axis=1)
        times = setpoints.t_s[velocity_only]
        if len(times) >= 2:  # to the end of OFFBOARD: the last logged setpoint may be 0.2 s before the goal
            return (float(times[0]), float(stop)), "offboard velocity setpoints"
        return offboard[0], "OFFBOARD"
    armed = _spans([(t, a) for t, _, a in modes], end_s)
    if armed:
        return armed[0], "armed"
    return (float(estimate.t_s[0]), end_s), "whole log"


def collision_time_s(series: Series, mission: Mission) -> float | None:
    """The first sample time closer to an obstacle or wall than the vehicle's collision radius, or None."""
    from sim.world.geometry import Scene

    scene = Scene.from_mission(mission)
    for t, p in zip(series.t_s, ned_to_mission(series.position_ned_m), strict=True):
        if scene.distance((float(p[0]), float(p[1]), max(float(p[2]), COLLISION_RADIUS_M + 1e-3))) \
                <= COLLISION_RADIUS_M:
            return float(t)
    return None


def measured_segment(flight: UlogFlight) -> tuple[Any, str]:
    """(route-following Trajectory or None, where it comes from): the truth if logged, else the estimate, over the
    measured segment, ending where it enters the goal ball (before any collision)."""
    from sim.world.metrics import Trajectory, arrival_time_s
    from sim.world.trials import arrived_before_collision

    series, source = (flight.truth, "PX4's logged ground truth (vehicle_local_position_groundtruth)") \
        if flight.truth is not None else (flight.estimate, "PX4's estimate (vehicle_local_position)")
    if flight.segment_s is None:
        return None, source
    seg = series.window(*flight.segment_s)
    if len(seg) < 2:
        return None, source
    collision = collision_time_s(seg, flight.mission)
    trajectory = Trajectory.from_ned(seg.t_s, seg.position_ned_m, collision)
    arrived = arrival_time_s(trajectory, flight.mission.route)
    if arrived_before_collision(arrived, collision):
        last = min(int(np.searchsorted(seg.t_s, arrived, side="left")), len(seg) - 1)
        if last >= 1:
            trajectory = Trajectory.from_ned(seg.t_s[:last + 1], seg.position_ned_m[:last + 1], None)
    return trajectory, f"{source}, {flight.segment_kind} segment"


def segment_setpoints(flight: UlogFlight, until_s: float | None) -> Any:
    """The velocity setpoints PX4 received over the measured segment (as its logger kept them), or None."""
    from sim.world.setpoint_metrics import SetpointSequence

    if flight.segment_s is None:
        return None
    start, end = flight.segment_s
    end = end if until_s is None else min(end, until_s)
    sp = flight.setpoints
    keep = (sp.t_s >= start - 1e-9) & (sp.t_s <= end + 1e-9) & np.isfinite(sp.velocity_ned_mps).all(axis=1)
    t, unique = np.unique(sp.t_s[keep], return_index=True)
    return SetpointSequence.from_ned(t, sp.velocity_ned_mps[keep][unique])


def write_ulog_report(flight: UlogFlight, out_dir: str | Path) -> Any:
    """The report folder of a ULog (lab.report's layout): top view, time series, setpoints, report.md, metrics.json."""
    from lab.report import (
        DEFAULT_REPORT_CONFIG,
        Report,
        finish_report,
        metrics_table,
        plot_setpoints,
        report_figures,
        sha256_file,
    )
    from sim.world.geometry import Scene
    from sim.world.metrics import compute_metrics

    config = DEFAULT_REPORT_CONFIG
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    mission = flight.mission
    trajectory, source = measured_segment(flight)
    setpoints = segment_setpoints(flight, None if trajectory is None else float(trajectory.t_s[-1]))
    metrics = compute_metrics(trajectory, mission, Scene.from_mission(mission).distance, setpoints=setpoints) \
        if trajectory is not None else None
    report = Report(out, metrics, source)
    whole = ned_to_mission((flight.truth if flight.truth is not None else flight.estimate).position_ned_m)
    report_figures(report, trajectory, whole, mission, f"{mission.name}: {flight.path.name} (PX4 ULog)", config)
    series = []
    if flight.segment_s is not None:
        sp = flight.setpoints.window(*flight.segment_s)
        est = flight.estimate.window(*flight.segment_s)
        series = [("setpoints PX4 received (trajectory_setpoint)", sp.t_s, sp.velocity_ned_mps, "o-"),
                  ("PX4's estimate (vehicle_local_position)", est.t_s, est.velocity_ned_mps, ":")]
        if flight.truth is not None:
            tr = flight.truth.window(*flight.segment_s)
            series.append(("ground truth", tr.t_s, tr.velocity_ned_mps, "-"))
    figure = plot_setpoints(series, "velocity: PX4's setpoints, its estimate and the truth", out / ULOG_FIGURE_NAME,
                            config) if series else None
    if figure is not None:
        report.files["setpoints, estimate and truth"] = figure
    estimate_error = None
    if flight.truth is not None and flight.segment_s is not None:
        tr = flight.truth.window(*flight.segment_s)
        if len(tr) and len(flight.estimate) >= 2:
            est = np.stack([np.interp(tr.t_s, flight.estimate.t_s, flight.estimate.position_ned_m[:, k])
                            for k in range(3)], axis=1)
            estimate_error = float(np.max(np.linalg.norm(est - tr.position_ned_m, axis=1)))
    seg = flight.segment_s
    modes = ", ".join(f"{name} at {t:.1f} s" for t, name in flight.mode_changes)
    origin = "unknown" if flight.origin_ned_m is None else ", ".join(f"{v:.2f}" for v in flight.origin_ned_m)
    lines = [f"- ULog: {flight.path} (sha256 {sha256_file(flight.path)[:16]}...), {flight.software or 'PX4'}",
             f"- PX4's local origin in the mission's NED frame: ({origin}) m",
             f"- modes: {modes or 'none logged'}",
             f"- measured segment: {flight.segment_kind}"
             + ("" if seg is None else f", PX4 time {seg[0]:.2f} - {seg[1]:.2f} s"),
             f"- setpoints PX4 received in it: {0 if setpoints is None else len(setpoints.t_s)} "
             f"(trajectory_setpoint, as PX4's logger keeps it)"]
    if estimate_error is not None:
        lines.append(f"- largest distance between PX4's estimate and the truth in the segment: {estimate_error:.3f} m")
    report.lines = [f"replay of {flight.path}: {len(flight.estimate)} estimate samples, "
                    f"{len(flight.setpoints)} setpoints, {source}", *(f"problem: {p}" for p in flight.problems)]
    md = [f"# Replay of {flight.path.name} (a PX4 ULog)", "", f"Mission `{mission.name}`.", "", *lines]
    if flight.problems:
        md += ["", "## Problems", "", *(f"- {p}" for p in flight.problems)]
    md += ["", "## Metrics (measured segment)", "", *metrics_table(metrics, source)]
    origin_ned = None if flight.origin_ned_m is None else flight.origin_ned_m.tolist()
    return finish_report(report, md, {"segment_kind": flight.segment_kind, "segment_s": seg,
                                      "software": flight.software, "origin_ned_m": origin_ned,
                                      "estimate_max_error_m": estimate_error, "mode_changes": flight.mode_changes,
                                      "problems": flight.problems})


def find_ulogs(directory: str | Path) -> list[Path]:
    """The ULog files under a flight's log directory (PX4's working directory's log/), oldest first."""
    return sorted(Path(directory).glob("px4_*/log/*/*.ulg"), key=lambda p: p.stat().st_mtime)


__all__ = ["UlogFlight", "collision_time_s", "find_ulogs", "measured_segment", "read_ulog", "segment_setpoints",
           "write_ulog_report"]
