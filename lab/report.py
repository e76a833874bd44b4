"""The replay report folder: the flight's metrics, plots and `report.md` (docs/replay.md).

    report = write_log_report(replay_log("runs/fly/ts1_..."), "runs/fly/ts1_.../replay")
    report = write_tlog_report(replay_tlog("flight.tlog", mission, bundle), "flight_replay")

Files (each figure only when there is something to draw):

* `top_view.png`: the scene from above at the route's altitude with obstacles, the route and the
  hard and soft margin zones, and the flown trajectory (`sim.world.scene_plot.plot_scene`, as the paper's
  Figs. 5 and 6);
* `timeseries.png`: speed, acceleration, curvature and clearance over the measured segment, from the
  same smoothed trajectory the metrics use (`sim.world.metrics.smooth`);
* `depth_strip.png`: the newest depth frame of evenly spaced policy steps;
* `setpoints.png`: per NED axis, the setpoints the bridge sent and the replayed ones (a snakefly log),
  or what the actor would have commanded against the velocity the vehicle flew (a foreign tlog);
* `report.md`: the replay check, the metrics and where they came from, and the problems found.

The metrics come from the SITL's truth log when the log directory has one, else from the replayed
EKF (snakefly logs) or from the vehicle's own position messages (foreign tlogs). The setpoint metrics (mean
and p95 change per step, lateral power above 1 Hz) are of the setpoints the bridge recorded in the policy log
over the same segment, as `snakefly fly` computes them; a foreign tlog has none (NA).
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bridge.cli import logged_setpoints
from lab.replay import LogReplay, TlogReplay, sha256_file
from sim.world.frames import ned_to_mission
from sim.world.geometry import Scene
from sim.world.metrics import DEFAULT_CONFIG, FlightMetrics, Trajectory, compute_metrics, smooth
from sim.world.mission import Mission

REPORT_NAME = "report.md"
TOP_VIEW_NAME = "top_view.png"
TIMESERIES_NAME = "timeseries.png"
DEPTH_STRIP_NAME = "depth_strip.png"
SETPOINTS_NAME = "setpoints.png"
METRICS_JSON_NAME = "metrics.json"


@dataclass(frozen=True)
class ReportConfig:
    """How much the report draws."""

    depth_strip_frames: int = 10
    """Depth frames in the strip, evenly spaced over the policy steps."""
    figure_dpi: int = 110


DEFAULT_REPORT_CONFIG = ReportConfig()


@dataclass
class Report:
    """What `write_*_report` wrote and measured."""

    out_dir: Path
    metrics: FlightMetrics | None
    metrics_source: str
    files: dict[str, Path] = field(default_factory=dict)
    lines: list[str] = field(default_factory=list)
    """The report's key lines, for the terminal."""


# ---------------------------------------------------------------------------------------------------
# Measuring
# ---------------------------------------------------------------------------------------------------


def _truth_log_in(log_dir: Path) -> Path | None:
    """The SITL's truth log in a `snakefly fly` log directory (the newest readable *.csv), or None."""
    from sim.world.truth_log import read_truth_log

    for path in sorted(log_dir.glob("*.csv"), key=lambda p: p.stat().st_mtime, reverse=True):
        try:
            read_truth_log(path)
        except (OSError, ValueError):
            continue
        return path
    return None


def segment_trajectory(t_s: NDArray[np.float64], position_ned_m: NDArray[np.float64],
                       collision_time_s: float | None) -> Trajectory | None:
    """A Trajectory of NED samples (mission frame), the collision clipped into its span; None if < 2 samples."""
    if len(t_s) < 2:
        return None
    if collision_time_s is not None:
        collision_time_s = min(max(collision_time_s, float(t_s[0])), float(t_s[-1]))
    return Trajectory.from_ned(t_s, position_ned_m, collision_time_s)


def log_trajectories(replay: LogReplay) -> tuple[Trajectory | None, NDArray[np.float64] | None, str]:
    """(route-following segment, whole flight in the mission frame, where they come from) of a replayed log."""
    from bridge.flight_result import FlightResult
    from lab.truth import truth_segment

    start, end = replay.route_start_vehicle_s, replay.route_end_vehicle_s
    truth_path = _truth_log_in(replay.log_dir)
    if truth_path is not None:
        result = FlightResult(route_start_vehicle_s=start, route_end_vehicle_s=end)
        segment, whole = truth_segment(truth_path, result, replay.mission.route)  # as `fly` measured it
        return segment, whole, f"SITL ground truth ({truth_path.name})"
    t, p, _v = replay.ekf_track.arrays()
    whole = ned_to_mission(p) if len(t) else None
    if start is None:
        return None, whole, "replayed EKF"
    t_seg, p_seg, _ = replay.ekf_track.arrays(start, end if end is not None else math.inf)
    collision = end if replay.outcome == "collision" else None
    return segment_trajectory(t_seg, p_seg, collision), whole, "replayed EKF (no truth log in the directory)"


def tlog_trajectories(replay: TlogReplay) -> tuple[Trajectory | None, NDArray[np.float64] | None, str]:
    """(measured segment, whole flight, source) of a foreign tlog, from the vehicle's own position messages."""
    t, p, _v = replay.vehicle_track.arrays()
    whole = ned_to_mission(p) if len(t) else None
    if replay.segment_s is None:
        return None, whole, replay.position_source
    t_seg, p_seg, _ = replay.vehicle_track.arrays(*replay.segment_s)
    collision = replay.collision_time_s
    if collision is not None and not (replay.segment_s[0] <= collision <= replay.segment_s[1]):
        collision = None
    return (segment_trajectory(t_seg, p_seg, collision), whole,
            f"the vehicle's {replay.position_source} ({replay.segment_kind} segment)")


def flight_series(traj: Trajectory, scene: Scene) -> dict[str, NDArray[np.float64]]:
    """Speed, acceleration, curvature (NaN below the metrics' speed floor) and clearance on the smoothed grid."""
    sm = smooth(traj)
    if sm is None:
        return {}
    speed = np.linalg.norm(sm.velocity_mps, axis=1)
    accel = np.linalg.norm(sm.acceleration_mps2, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        curvature = np.linalg.norm(np.cross(sm.velocity_mps, sm.acceleration_mps2), axis=1) / speed ** 3
    curvature[speed < DEFAULT_CONFIG.min_speed_mps] = np.nan
    return {"t_s": sm.t_s - sm.t_s[0], "speed_mps": speed, "acceleration_mps2": accel, "curvature_per_m": curvature,
            "clearance_m": scene.distances(sm.position_m)}


# ---------------------------------------------------------------------------------------------------
# Drawing
# ---------------------------------------------------------------------------------------------------


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_timeseries(traj: Trajectory, mission: Mission, path: Path, config: ReportConfig = DEFAULT_REPORT_CONFIG) \
        -> Path | None:
    """Speed, acceleration, curvature and clearance over the segment; None if it is too short to smooth."""
    series = flight_series(traj, Scene.from_mission(mission))
    if not series:
        return None
    plt = _pyplot()
    fig, axes = plt.subplots(4, 1, figsize=(8.0, 8.0), sharex=True, dpi=config.figure_dpi)
    rows = (("speed_mps", "speed (m/s)"), ("acceleration_mps2", "acceleration (m/s²)"),
            ("curvature_per_m", "curvature (1/m)"), ("clearance_m", "clearance (m)"))
    for ax, (key, label) in zip(axes, rows, strict=True):
        ax.plot(series["t_s"], series[key], lw=1.0)
        ax.set_ylabel(label)
        ax.grid(True, lw=0.3, alpha=0.5)
    from sim.world.margins import DEFAULT_MARGINS

    axes[3].axhline(DEFAULT_MARGINS.d_soft_m, color="#f4a582", lw=1.0, ls="--", label="soft margin")
    axes[3].axhline(DEFAULT_MARGINS.d_hard_m, color="#b2182b", lw=1.0, ls="--", label="hard margin")
    axes[3].legend(fontsize=7, loc="upper right")
    axes[3].set_xlabel("time since the segment start (s)")
    axes[0].set_title(f"{mission.name}: the measured segment (smoothed as the metrics smooth it)")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_depth_strip(frames: Sequence[tuple[float, NDArray[np.uint8]]], full_scale_m: float, path: Path,
                     config: ReportConfig = DEFAULT_REPORT_CONFIG) -> Path | None:
    """Evenly spaced (time, uint8 frame) pairs side by side; None when there is no frame."""
    if not frames:
        return None
    n = min(config.depth_strip_frames, len(frames))
    chosen = [frames[int(i)] for i in np.linspace(0, len(frames) - 1, n).round().astype(int)]
    plt = _pyplot()
    fig, axes = plt.subplots(1, n, figsize=(1.6 * n, 2.0), dpi=config.figure_dpi, squeeze=False)
    for ax, (t, frame) in zip(axes[0], chosen, strict=True):
        ax.imshow(frame, cmap="gray", vmin=0, vmax=255)
        ax.set_title(f"t {t:.1f} s", fontsize=7)
        ax.set_xticks([])
        ax.set_yticks([])  # keep the frame's border: far (white) pixels would melt into the page
    fig.suptitle(f"newest depth frame of the actor's input (black near, white >= {full_scale_m:g} m)", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_setpoints(series: Sequence[tuple[str, NDArray[np.float64], NDArray[np.float64], str]], title: str,
                   path: Path, config: ReportConfig = DEFAULT_REPORT_CONFIG) -> Path | None:
    """Per NED axis, each (label, t (N,), velocity (N, 3), matplotlib style); None if every series is empty."""
    if not any(len(t) for _, t, _, _ in series):
        return None
    plt = _pyplot()
    fig, axes = plt.subplots(3, 1, figsize=(8.0, 6.5), sharex=True, dpi=config.figure_dpi)
    for axis, ax in enumerate(axes):
        for label, t, v, style in series:
            if len(t):
                ax.plot(t, v[:, axis], style, lw=1.0, ms=3, label=label)
        ax.set_ylabel(f"v {'NED'[axis]} (m/s)")
        ax.grid(True, lw=0.3, alpha=0.5)
    axes[0].legend(fontsize=7, loc="upper right")
    axes[0].set_title(title)
    axes[2].set_xlabel("vehicle time (s)")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


# ---------------------------------------------------------------------------------------------------
# Reports
# ---------------------------------------------------------------------------------------------------


def metrics_table(metrics: FlightMetrics | None, source: str) -> list[str]:
    if metrics is None:
        return [f"No metrics: the measured segment has fewer than two samples ({source})."]
    lines = [f"Metrics source: {source}.", "", "| metric | value |", "|---|---|"]
    for key, value in metrics.as_dict().items():
        shown = "NA" if value is None else (f"{value:.4g}" if isinstance(value, float) else str(value))
        lines.append(f"| {key} | {shown} |")
    return lines


def report_figures(report: Report, traj: Trajectory | None, whole: NDArray[np.float64] | None, mission: Mission,
             title: str, config: ReportConfig) -> None:
    from sim.world.scene_plot import plot_scene

    out = report.out_dir
    if whole is not None and len(whole) >= 2:
        report.files["top view"] = plot_scene(mission, out / TOP_VIEW_NAME, trajectories=[whole], title=title)
    if traj is not None:
        path = plot_timeseries(traj, mission, out / TIMESERIES_NAME, config)
        if path is not None:
            report.files["speed, acceleration, curvature, clearance"] = path


def finish_report(report: Report, md: list[str], extra_json: dict[str, Any]) -> Report:
    md += ["", "## Files", ""] + [f"- {name}: [{path.name}]({path.name})" for name, path in report.files.items()]
    (report.out_dir / REPORT_NAME).write_text("\n".join(md) + "\n", encoding="utf-8")
    payload = {"metrics_source": report.metrics_source,
               "metrics": None if report.metrics is None else report.metrics.as_dict(), **extra_json}
    (report.out_dir / METRICS_JSON_NAME).write_text(json.dumps(payload, indent=2, default=str), encoding="utf-8")
    report.files["report"] = report.out_dir / REPORT_NAME
    report.files["metrics (JSON)"] = report.out_dir / METRICS_JSON_NAME
    return report


def write_log_report(replay: LogReplay, out_dir: str | Path, config: ReportConfig = DEFAULT_REPORT_CONFIG) -> Report:
    """The report folder of a replayed snakefly log (see the module docstring)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    mission = replay.mission
    traj, whole, source = log_trajectories(replay)
    # The setpoints the bridge sent (recorded, as `fly` measured them) over the same segment as the other metrics.
    setpoints = logged_setpoints(replay.policy_log.steps, None if traj is None else float(traj.t_s[-1]))
    metrics = compute_metrics(traj, mission, Scene.from_mission(mission).distance, setpoints=setpoints) \
        if traj is not None else None
    report = Report(out, metrics, source)
    report_figures(report, traj, whole, mission, f"{mission.name}: {replay.outcome} (replay of {replay.log_dir.name})",
             config)
    plog = replay.policy_log
    frames = [(float(s["t_vehicle_s"]), plog.depth_of(s)[-1]) for s in plog.steps if plog.depth_of(s) is not None]
    path = plot_depth_strip(frames, float(plog.meta["observation_spec"]["depth_full_scale_m"]), out / DEPTH_STRIP_NAME,
                            config)
    if path is not None:
        report.files["depth strip (policy log)"] = path
    steps = replay.steps
    t_steps = np.array([s.t_vehicle_s for s in steps])
    t_ekf, _p, v_ekf = replay.ekf_track.arrays(*(float(t_steps[0]), float(t_steps[-1])) if len(steps) else (0, -1))
    path = plot_setpoints([
        ("sent by the bridge", t_steps, np.array([s.recorded_velocity_ned_mps for s in steps]).reshape(-1, 3), "o"),
        ("replayed", t_steps, np.array([s.replayed_velocity_ned_mps for s in steps]).reshape(-1, 3), "-"),
        ("EKF velocity (replayed)", t_ekf, v_ekf, ":")], "velocity setpoints: recorded and replayed",
        out / SETPOINTS_NAME, config)
    if path is not None:
        report.files["setpoints"] = path
    worst = replay.max_setpoint_diff_mps
    depth_checked = [s.depth_equal for s in steps if s.depth_equal is not None]
    actions = [s.action_diff for s in steps if s.action_diff is not None]
    from_log = [s for s in steps if s.from_log is not None]
    check = [
        f"- steps replayed: {len(steps)} of {replay.recorded_steps} recorded",
        f"- largest setpoint difference: {worst:.3g} m/s (tolerance 1e-6): "
        f"{'REPRODUCED' if replay.reproduced else 'NOT reproduced'}",
        f"- setpoint kinds equal: {sum(s.recorded_kind == s.replayed_kind for s in steps)} of {len(steps)}",
        f"- largest EKF position difference: {max((s.position_diff_m for s in steps), default=math.nan):.3g} m",
        f"- largest action difference: {max(actions, default=math.nan):.3g}",
        f"- depth stacks equal to the logged ones: {sum(depth_checked)} of {len(depth_checked)}",
        f"- decisions of the bridge's own clock taken from the log: {len(from_log)}"
        + (f" (steps {', '.join(str(s.step) for s in from_log[:10])})" if from_log else ""),
        f"- messages replayed: {len(replay.messages.messages)} received "
        f"({replay.messages.sent_records} sent by the bridge skipped)",
    ]
    report.lines = [f"replay of {replay.log_dir}: {len(steps)} of {replay.recorded_steps} steps, largest setpoint "
                    f"difference {worst:.3g} m/s: {'reproduced' if replay.reproduced else 'NOT reproduced'}",
                    *(f"problem: {p}" for p in replay.problems)]
    md = [f"# Replay of {replay.log_dir}", "", f"Mission `{mission.name}`, bundle `{replay.bundle_source}`, bridge "
          f"outcome: {replay.outcome}.", "", "## Setpoints recomputed from the recorded messages", "", *check]
    if replay.problems:
        md += ["", "## Problems", "", *(f"- {p}" for p in replay.problems)]
    md += ["", "## Metrics (route-following segment)", "", *metrics_table(metrics, source)]
    summary_path = replay.log_dir / "summary.json"
    if summary_path.is_file() and metrics is not None:
        try:
            flown = json.loads(summary_path.read_text(encoding="utf-8"))
            md += ["", f"The flight's own summary.json: success {flown.get('success')}, avg acceleration "
                   f"{flown.get('avg_acceleration_mps2')}, avg curvature {flown.get('avg_curvature_per_m')}, CAC "
                   f"{flown.get('cac_percent')} ({flown.get('metrics_source')})."]
        except (OSError, ValueError) as exc:
            md += ["", f"summary.json could not be read: {exc}"]
    return finish_report(report, md, {"max_setpoint_diff_mps": None if math.isnan(worst) else worst,
                                "reproduced": replay.reproduced, "steps_replayed": len(steps),
                                "steps_recorded": replay.recorded_steps, "problems": replay.problems})


def write_tlog_report(replay: TlogReplay, out_dir: str | Path, config: ReportConfig = DEFAULT_REPORT_CONFIG) -> Report:
    """The report folder of a foreign tlog (see the module docstring)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    mission = replay.mission
    traj, whole, source = tlog_trajectories(replay)
    metrics = compute_metrics(traj, mission, Scene.from_mission(mission).distance) if traj is not None else None
    report = Report(out, metrics, source)
    report_figures(report, traj, whole, mission, f"{mission.name}: {replay.path.name}", config)
    steps = replay.would_be
    if steps:
        t_steps = np.array([s.t_vehicle_s for s in steps])
        t_v, _p, v = replay.vehicle_track.arrays(float(t_steps[0]), float(t_steps[-1]))
        path = plot_setpoints([("actor would have commanded", t_steps, np.array([s.command_ned_mps for s in steps]),
                                "-"), (f"flown ({replay.position_source})", t_v, v, ":")],
                              "what the actor would have commanded vs the velocity flown", out / SETPOINTS_NAME, config)
        if path is not None:
            report.files["would-be commands vs flown velocity"] = path
        frames = [(s.t_vehicle_s, s.newest_frame) for s in steps if s.newest_frame is not None]
        path = plot_depth_strip(frames, _full_scale(replay), out / DEPTH_STRIP_NAME, config)
        if path is not None:
            report.files["depth strip (rendered at the EKF pose)"] = path
    seg = replay.segment_s
    lines = [f"- tlog: {replay.path} (sha256 {sha256_file(replay.path)[:16]}...), "
             f"{len(replay.messages.messages)} messages decoded",
             f"- autopilot: {'none found' if replay.autopilot is None else f'system {replay.autopilot[0]} component {replay.autopilot[1]}'}",  # noqa: E501
             f"- measured segment: {replay.segment_kind}"
             + ("" if seg is None else f", vehicle time {seg[0]:.2f} - {seg[1]:.2f} s"),
             f"- actor: {replay.bundle_source or 'none (pass --policy to see what an actor would have commanded)'}"
             + (f", {len(steps)} would-be commands" if replay.bundle_source else "")]
    if steps:
        t_v, _p, v = replay.vehicle_track.arrays()
        flown = np.array([[np.interp(s.t_vehicle_s, t_v, v[:, k]) for k in range(3)] for s in steps]) \
            if len(t_v) else None
        if flown is not None:
            gap = np.linalg.norm(np.array([s.command_ned_mps for s in steps]) - flown, axis=1)
            lines.append(f"- |would-be command - flown velocity|: mean {float(np.mean(gap)):.3f} m/s, max "
                         f"{float(np.max(gap)):.3f} m/s")
    report.lines = [f"replay of {replay.path}: {len(replay.messages.messages)} messages, {source}, "
                    f"{len(steps)} would-be commands", *(f"problem: {p}" for p in replay.problems)]
    md = [f"# Replay of {replay.path.name} (a tlog of another tool)", "", f"Mission `{mission.name}`.", "", *lines]
    if replay.problems:
        md += ["", "## Problems", "", *(f"- {p}" for p in replay.problems)]
    md += ["", "## Metrics (measured segment)", "", *metrics_table(metrics, source)]
    return finish_report(report, md, {"segment_kind": replay.segment_kind, "segment_s": seg,
                                "would_be_commands": len(steps), "problems": replay.problems})


def _full_scale(replay: TlogReplay) -> float:
    from policy.bundle import ActorBundle

    if replay.bundle_source is None:
        return math.nan
    return ActorBundle.load(replay.bundle_source).depth_full_scale_m
