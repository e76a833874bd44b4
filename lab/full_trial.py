"""One full-pipeline trial, in a worker process: the SITL as a child (or forked) process, the bridge here.

`run_trial(spec)` flies what `snakefly fly` flies (`lab.local_flight.LocalSitlFlight`) from the trial's
jittered start (`TrialSpec.start_m`, `sim.world.trials.trial_start`) and returns the trial's CSV row: the
bridge's outcome and the metrics of the SITL's ground truth over the route-following segment
(`lab.truth.truth_segment`, `sim.world.metrics.compute_metrics`), with the setpoint metrics of the setpoints
the bridge sent over that segment (its policy log: `bridge.cli.flight_setpoints`). It never raises: a trial
that fails or passes its wall-clock limit is a row with outcome `failed` / `hung`. `FullTrialJob` is a trial as a
task of `lab.cluster`'s executors (worker processes here, or a Ray cluster: its files are the bundle and the
mission it reads and the log directory it writes); the parent's side (the aggregation and the outputs) is
`lab.evaluate_full`'s.
"""

from __future__ import annotations

import json
import math
import signal
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from dataclasses import replace as dataclass_replace
from functools import partial
from pathlib import Path
from typing import Any

from lab.cluster import Job
from sim.world.mission import load_mission

SITL_STOP_TIMEOUT_S = 5.0
"""Wall seconds a trial's SITL gets to stop after SIGINT before it is killed."""
METRIC_FIELDS = ("success", "collided", "arrival_time_s", "avg_acceleration_mps2", "avg_curvature_per_m",
                 "cac_percent", "path_length_m", "min_clearance_m", "mean_route_deviation_m", "max_route_deviation_m",
                 "duration_s", "mean_setpoint_change_mps", "p95_setpoint_change_mps", "lateral_power_above_1hz")
"""The metric columns of a trial's row (`sim.world.metrics.FlightMetrics`, in its order; the last three, of the
setpoints the bridge sent, are snakefly's additions to the paper's)."""


@dataclass(frozen=True)
class TrialSpec:
    """One trial, everything a worker needs (picklable)."""

    mission: str
    """The mission as the user named it (the CSV's label)."""
    mission_path: str
    index: int
    seed: int
    start_m: tuple[float, float, float]
    """The jittered route start (mission frame) the bridge flies to before the actor starts:
    `sim.world.trials.trial_start` of the trial's seed."""
    bundle_path: str
    log_dir: str
    timeout_s: float
    time_limit_s: float | None = None
    """Override of the mission's trials.time_limit_s (route timeout and the metrics' success limit)."""
    startup_timeout_s: float = 60.0
    fork_sitl: bool = True
    lockstep_timeout_s: float = 5.0
    local_clock_limit_s: float = 2.0
    autopilot: str = "builtin"
    """"builtin", or "px4": real PX4 SITL (docs/px4.md), a fresh process on a claimed PX4 instance, in real time."""
    px4_dir: str | None = None
    """With px4: the PX4 SITL build (None: $SNAKEFLY_PX4_DIR)."""
    px4_speed: float = 1.0
    """With px4: the SITL's speed (PX4 does not wait for the bridge, so it is finite; 1 is real time)."""


class TrialTimeout(BaseException):
    """Raised in the worker by its wall-clock timer: the trial is hung.

    A BaseException, so that no `except Exception` on the way (pymavlink, the flight loop) swallows it.
    """


def _raise_timeout(signum: int, frame: object) -> None:
    raise TrialTimeout("wall-clock limit reached")


def empty_row(spec: TrialSpec, outcome: str, reason: str, wall_s: float) -> dict[str, Any]:
    """The row of a trial without metrics (hung, failed, or before its metrics are filled in): not a success."""
    row: dict[str, Any] = {"mission": spec.mission, "trial": spec.index, "seed": spec.seed,
                           "start_x_m": spec.start_m[0], "start_y_m": spec.start_m[1], "start_z_m": spec.start_m[2],
                           "outcome": outcome, "reason": reason, **dict.fromkeys(METRIC_FIELDS),
                           "steps": None, "wall_s": wall_s, "log_dir": spec.log_dir}
    row["success"] = False
    row["collided"] = False
    return row


@dataclass
class WorkerState:
    """What a worker keeps between its trials: the bundles it has loaded (by path), its SITL fork server."""

    bundles: dict[str, Any] = field(default_factory=dict)
    fork_server: Any = None
    fork_server_error: str | None = None
    """Why the fork server could not start (the worker then starts fresh SITL processes)."""

    def bundle(self, path: str) -> Any:
        from policy.bundle import ActorBundle

        if path not in self.bundles:
            self.bundles[path] = ActorBundle.load(path)
        return self.bundles[path]

    def sitl_launcher(self, spec: TrialSpec) -> tuple[Callable[[list[str]], Any], str]:
        """What makes the trial's SITL from its arguments, and how it is launched: 'forked' from the warm
        server or 'process'."""
        from sim.sitl.runner import SitlProcess

        if spec.fork_sitl and self.fork_server_error is None:
            from lab.sitl_fork import ForkedSitl, ForkServerError, SitlForkServer

            if self.fork_server is None or not self.fork_server.alive:
                try:
                    self.fork_server = SitlForkServer(spec.mission_path, startup_timeout_s=spec.startup_timeout_s)
                except ForkServerError as exc:
                    self.fork_server_error = str(exc)
            if self.fork_server is not None and self.fork_server_error is None:
                return partial(ForkedSitl, self.fork_server, startup_timeout_s=spec.startup_timeout_s), "forked"
        # Not a session of its own (unlike `snakefly fly`): the SITL stays in the worker's process group,
        # so the parent's kill of a hung worker takes its SITL with it.
        return partial(SitlProcess, startup_timeout_s=spec.startup_timeout_s), "process"

    def drop_fork_server(self) -> None:
        """Stop the fork server (after a trial cut short: its request and answer may be out of step)."""
        if self.fork_server is not None:
            self.fork_server.close()
            self.fork_server = None

    def close(self) -> None:
        """Release what the worker holds."""
        self.drop_fork_server()


def run_trial(spec: TrialSpec, state: WorkerState | None = None) -> dict[str, Any]:
    """Fly one trial (SITL child process + bridge in this process); the CSV row. Never raises (but Ctrl-C)."""
    state = state if state is not None else WorkerState()
    t0 = time.monotonic()
    log_dir = Path(spec.log_dir)
    log_dir.mkdir(parents=True, exist_ok=True)
    previous = signal.signal(signal.SIGALRM, _raise_timeout)
    signal.setitimer(signal.ITIMER_REAL, spec.timeout_s)
    try:
        return _fly_trial(spec, state, log_dir, t0)
    except TrialTimeout:
        state.drop_fork_server()
        return empty_row(spec, "hung", f"no result within the trial's wall-clock limit of {spec.timeout_s:g} s",
                          time.monotonic() - t0)
    except Exception as exc:  # a failed trial is a result row, with the traceback in its log directory
        state.drop_fork_server()
        (log_dir / "error.txt").write_text(traceback.format_exc(), encoding="utf-8")
        wall_s = time.monotonic() - t0
        if wall_s >= spec.timeout_s:  # the timer fired inside code that turned it into its own error
            return empty_row(spec, "hung", f"no result within the trial's wall-clock limit of {spec.timeout_s:g} s "
                                            f"(then {type(exc).__name__}: {exc})", wall_s)
        return empty_row(spec, "failed", f"{type(exc).__name__}: {exc}", wall_s)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0.0)
        signal.signal(signal.SIGALRM, previous)


def _disarm_timer() -> None:
    """The trial's wall-clock timer off: the clean-up (stopping the SITL) must not be cut short."""
    signal.setitimer(signal.ITIMER_REAL, 0.0)


def _fly_trial(spec: TrialSpec, state: WorkerState, log_dir: Path, t0: float) -> dict[str, Any]:
    from dataclasses import replace

    from bridge.cli import SUMMARY_NAME, flight_meta, flight_setpoints
    from bridge.config import DEFAULT_SAFETY_CONFIG, FlightConfig
    from bridge.depth_source import RenderedDepthSource
    from bridge.mission_log import MissionLog
    from bridge.runtime import PolicyRuntime, bundle_camera
    from bridge.sequence import MissionFlight
    from lab.local_flight import SITL_OUTPUT_NAME, LocalSitlConfig, LocalSitlFlight
    from lab.truth import truth_segment
    from sim.world.geometry import Scene
    from sim.world.metrics import compute_metrics
    from sim.world.setpoint_metrics import setpoint_metrics

    mission = load_mission(spec.mission_path)
    if spec.time_limit_s is not None:
        mission = mission.model_copy(update={"trials": mission.trials.model_copy(
            update={"time_limit_s": spec.time_limit_s})})
    bundle = state.bundle(spec.bundle_path)
    runtime = PolicyRuntime(bundle, mission, bundle_camera(bundle))
    depth = RenderedDepthSource(mission, runtime.camera)
    mission_log = MissionLog(log_dir)
    try:
        px4 = spec.autopilot == "px4"
        launcher, launch = state.sitl_launcher(dataclass_replace(spec, fork_sitl=spec.fork_sitl and not px4))
        local = LocalSitlFlight(LocalSitlConfig(mission=spec.mission_path, log_dir=log_dir,
                                                speed=spec.px4_speed if px4 else math.inf, lockstep=not px4,
                                                lockstep_timeout_s=spec.lockstep_timeout_s, seed=spec.seed,
                                                autopilot=spec.autopilot, px4_dir=spec.px4_dir),
                                launcher=launcher, stop_timeout_s=SITL_STOP_TIMEOUT_S,
                                output_path=log_dir / SITL_OUTPUT_NAME, start_failure_is_user_error=False)
        safety = replace(DEFAULT_SAFETY_CONFIG,
                         max_state_age_s=max(DEFAULT_SAFETY_CONFIG.max_state_age_s, spec.local_clock_limit_s),
                         max_inference_s=max(DEFAULT_SAFETY_CONFIG.max_inference_s, spec.local_clock_limit_s))
        flight = MissionFlight(local.connection, mission, runtime, depth, mission_log, safety=safety,
                               flight=FlightConfig(route_timeout_s=spec.time_limit_s), start_m=spec.start_m)
        meta = flight_meta(mission, runtime, flight, spec.bundle_path)
        meta["trial"] = {"mission": spec.mission, "index": spec.index, "seed": spec.seed, "start_m": spec.start_m,
                         "sitl_launch": launch, "sitl_args": list(local.sitl.args), "autopilot": spec.autopilot,
                         "fork_server_error": state.fork_server_error}
        mission_log.start_policy_log(meta, runtime.spec.depth_shape)
        flown = local.fly(flight, stopping=_disarm_timer)
    finally:
        _disarm_timer()
        mission_log.close()
    result = flown.result
    if result is None:
        return empty_row(spec, "failed", f"the vehicle never became ready: {flown.not_ready}", time.monotonic() - t0)
    truth_path = flown.truth_log
    trajectory = truth_segment(truth_path, result, mission.route)[0] if truth_path is not None else None
    row = empty_row(spec, result.outcome, result.reason, time.monotonic() - t0)
    row["steps"] = result.steps
    row["collided"] = result.collided
    # The setpoints the bridge sent over the measured segment (its policy log), for the setpoint metrics.
    setpoints = flight_setpoints(log_dir, trajectory)
    if trajectory is not None:
        row.update(compute_metrics(trajectory, mission, Scene.from_mission(mission).distance,
                                   setpoints=setpoints).as_dict())
    else:
        row.update({k: None if math.isnan(v) else v for k, v in setpoint_metrics(setpoints, mission.route).items()})
    (log_dir / SUMMARY_NAME).write_text(json.dumps({**row, "bridge": result.as_dict()}, indent=2, default=str),
                                        encoding="utf-8")
    return row


def import_flight_stack() -> None:
    """Import the flight stack before the first trial's wall-clock timer starts: an import is not a trial's
    time, and onnxruntime turns a timer signal during its import into an ImportError."""
    import bridge.cli  # noqa: F401
    import sim.sitl.runner  # noqa: F401
    from lab import local_flight, truth  # noqa: F401


class FullTrialRunner:
    """A worker's runner of full-pipeline trials: the flight stack imported, and its `WorkerState` kept."""

    def __init__(self) -> None:
        import_flight_stack()
        self.state = WorkerState()

    def __call__(self, spec: TrialSpec) -> dict[str, Any]:
        return run_trial(spec, self.state)

    def close(self) -> None:
        """Stop the worker's SITL fork server."""
        self.state.close()


@dataclass(frozen=True)
class FullTrialJob(Job):
    """A full-pipeline trial as a `lab.cluster` task: it reads its bundle and mission, writes its log directory."""

    def runner(self) -> FullTrialRunner:
        return FullTrialRunner()

    def failed(self, spec: TrialSpec, outcome: str, reason: str, wall_s: float) -> dict[str, Any]:
        return empty_row(spec, outcome, reason, wall_s)

    def timeout_s(self, spec: TrialSpec) -> float:
        return spec.timeout_s

    def inputs(self, spec: TrialSpec) -> tuple[str, str]:
        return spec.bundle_path, spec.mission_path

    def output_dir(self, spec: TrialSpec) -> str:
        return spec.log_dir

    def relocate(self, spec: TrialSpec, files: Any, out_dir: str | None) -> TrialSpec:
        return dataclass_replace(spec, bundle_path=files[spec.bundle_path], mission_path=files[spec.mission_path],
                                 log_dir=out_dir if out_dir is not None else spec.log_dir)

    def restore(self, spec: TrialSpec, row: dict[str, Any]) -> dict[str, Any]:
        return {**row, "log_dir": spec.log_dir}

    def label(self, spec: TrialSpec) -> str:
        return f"{spec.mission} trial {spec.index} (seed {spec.seed})"
