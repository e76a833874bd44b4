"""Seeded evaluation trials through the full pipeline: SITL + MAVLink + bridge, spread over worker processes.

    evaluation = evaluate_full("runs/w_smooth/actor.snakefly", ["ts1"], trials=100, seed=0, workers=2)
    evaluation.per_mission["ts1"]["success_rate"]

Each trial is what `snakefly fly` does (`lab.local_flight.LocalSitlFlight`), in a worker process: the
SITL as its own child process (`python -m sim.sitl --speed max --lockstep --seed S`, truth log on) and
the bridge (`MissionFlight`) in the worker, talking MAVLink over UDP on 127.0.0.1. Trial i of a mission
uses seed `seed + i`:

* start jitter: `numpy.random.default_rng(seed + i).uniform(-j, j)` with j the mission's
  `trials.start_jitter_m`, added to the route start: the point the bridge flies to (and holds at)
  before the actor starts. The route itself (target, corridor, goal) stays the mission's, as in the
  env (`policy.env.NavEnv.reset` draws its start with the same generator and seed, so trial i starts
  at the same point in both pipelines);
* sensor noise: the SITL's `--seed seed + i`.

Metrics are `sim.world.metrics.compute_metrics` on the SITL's ground truth over the route-following segment
(as `snakefly fly` measures). A trial that fails (an exception, the vehicle never ready) or hangs
(its wall-clock limit passes: a timer in the worker, and a harder one in the parent that kills the
worker and its SITL) is a row with outcome `failed` / `hung`, its seed and its log directory, and
counts in every rate's denominator as a trial that did not succeed.

Outputs in `out_dir`: `trials.csv` (one row per trial), `results.md` (a table per mission and one row
per trial), `results.json` (per mission, the keys of `snakefly evaluate --json`), and `trials/<mission>_
<i>_seed<S>/` with each trial's logs (replayable with `snakefly replay`).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import math
import os
import signal
import sys
import time
import traceback
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from functools import partial
from multiprocessing import get_context
from multiprocessing.connection import Connection, wait
from pathlib import Path
from typing import Any

import numpy as np

from sim.errors import UserInputError, run_command_line
from sim.world.metrics import FlightMetrics, summarize
from sim.world.mission import Mission, load_mission, resolve_mission_path

CSV_NAME = "trials.csv"
MARKDOWN_NAME = "results.md"
JSON_NAME = "results.json"
TRIALS_DIR_NAME = "trials"
SITL_STOP_TIMEOUT_S = 5.0
"""Wall seconds a trial's SITL gets to stop after SIGINT before it is killed."""
DEFAULT_OUT_ROOT = Path("runs") / "evaluate"
METRIC_FIELDS = ("success", "collided", "arrival_time_s", "avg_acceleration_mps2", "avg_curvature_per_m",
                 "cac_percent", "path_length_m", "min_clearance_m", "mean_route_deviation_m", "max_route_deviation_m",
                 "duration_s")
CSV_FIELDS = ("mission", "trial", "seed", "start_x_m", "start_y_m", "start_z_m", "outcome", "reason",
              *METRIC_FIELDS, "steps", "wall_s", "log_dir")


@dataclass(frozen=True)
class FullEvalConfig:
    """Wall-clock limits and sizes of a full-pipeline evaluation."""

    trial_timeout_s: float = 300.0
    """Wall seconds a trial may take (SITL start to landing) before it is stopped and reported as hung."""
    kill_grace_s: float = 30.0
    """Extra wall seconds after the trial's limit before the parent kills the worker and its SITL."""
    sitl_startup_timeout_s: float = 60.0
    fork_sitl: bool = True
    """Fork each trial's SITL from a warm server per worker (lab/sitl_fork.py: the same SITL program in
    a process of its own, without ~1.2 s of interpreter start, imports and kernel loading per trial);
    False starts a fresh `python -m sim.sitl` per trial."""
    lockstep_timeout_s: float = 5.0
    """The SITL's lockstep timeout (wall seconds; its own default is 0.5 s). A bridge that the loaded machine
    leaves without a core for longer than that is dropped by the SITL, which then flies on without it: the
    trial would measure the machine's load. The evaluation holds the simulation for up to this long."""
    local_clock_limit_s: float = 2.0
    """In these lockstep trials, the watchdog's two limits on the companion computer's clock (state age,
    inference time) are raised to this (wall seconds). The simulated vehicle does not move while the bridge
    or the SITL waits for a core, so a stall on a loaded machine is not a stale state of the flight; with
    the flight's limits (0.35 s, 0.1 s) such stalls ended trials as 'stopped'. Every other guard is the
    flight's. The trial's policy log records the safety configuration it flew with."""

    def __post_init__(self) -> None:
        for name in ("trial_timeout_s", "kill_grace_s", "sitl_startup_timeout_s", "lockstep_timeout_s",
                     "local_clock_limit_s"):
            value = getattr(self, name)
            if isinstance(value, bool) or not (isinstance(value, int | float) and 0.0 < value < math.inf):
                raise ValueError(f"FullEvalConfig.{name} = {value!r}: must be a positive finite number of seconds")


@dataclass(frozen=True)
class TrialSpec:
    """One trial, everything a worker needs (picklable)."""

    mission: str
    """The mission as the user named it (the CSV's label)."""
    mission_path: str
    index: int
    seed: int
    start_m: tuple[float, float, float]
    """The jittered route start (mission frame) the bridge flies to before the actor starts."""
    bundle_path: str
    log_dir: str
    timeout_s: float
    time_limit_s: float | None = None
    """Override of the mission's trials.time_limit_s (route timeout and the metrics' success limit)."""
    startup_timeout_s: float = 60.0
    fork_sitl: bool = True
    lockstep_timeout_s: float = 5.0
    local_clock_limit_s: float = 2.0


def jittered_start(mission: Mission, seed: int) -> tuple[float, float, float]:
    """The route start plus the mission's uniform start jitter, drawn as `NavEnv.reset(seed=seed)` draws it."""
    rng = np.random.default_rng(seed)
    jitter = np.asarray(mission.trials.start_jitter_m, dtype=np.float64)
    start = np.asarray(mission.route.start, dtype=np.float64) + rng.uniform(-jitter, jitter)
    return float(start[0]), float(start[1]), float(start[2])


def trial_specs(missions: Mapping[str, str], trials: int | None, seed: int, bundle_path: str | Path, out_dir: Path,
                config: FullEvalConfig, time_limit_s: float | None = None) -> list[TrialSpec]:
    """The seeded trials of every mission (`trials` each, default the mission's trials.count)."""
    specs = []
    for label, name in missions.items():
        mission = load_mission(name)
        path = str(resolve_mission_path(name).resolve())
        count = trials if trials is not None else mission.trials.count
        for i in range(count):
            s = seed + i
            safe = "".join(c if c.isalnum() or c in "-_" else "_" for c in Path(label).stem)
            log_dir = out_dir / TRIALS_DIR_NAME / f"{safe}_{i:03d}_seed{s}"
            specs.append(TrialSpec(label, path, i, s, jittered_start(mission, s), str(Path(bundle_path).resolve()),
                                   str(log_dir.resolve()), config.trial_timeout_s, time_limit_s,
                                   config.sitl_startup_timeout_s, config.fork_sitl, config.lockstep_timeout_s,
                                   config.local_clock_limit_s))
    return specs


# ---------------------------------------------------------------------------------------------------
# One trial (in a worker process)
# ---------------------------------------------------------------------------------------------------


class TrialTimeout(BaseException):
    """Raised in the worker by its wall-clock timer: the trial is hung.

    A BaseException, so that no `except Exception` on the way (pymavlink, the flight loop) swallows it.
    """


def _raise_timeout(signum: int, frame: object) -> None:
    raise TrialTimeout("wall-clock limit reached")


def _empty_row(spec: TrialSpec, outcome: str, reason: str, wall_s: float) -> dict[str, Any]:
    row: dict[str, Any] = {"mission": spec.mission, "trial": spec.index, "seed": spec.seed,
                           "start_x_m": spec.start_m[0], "start_y_m": spec.start_m[1], "start_z_m": spec.start_m[2],
                           "outcome": outcome, "reason": reason, **dict.fromkeys(METRIC_FIELDS),
                           "steps": None, "wall_s": wall_s, "log_dir": spec.log_dir}
    row["success"] = False
    row["collided"] = False
    return row


@dataclass
class _WorkerState:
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
        from sim.sitl import SitlProcess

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


def run_trial(spec: TrialSpec, state: _WorkerState | None = None) -> dict[str, Any]:
    """Fly one trial (SITL child process + bridge in this process); the CSV row. Never raises (but Ctrl-C)."""
    state = state if state is not None else _WorkerState()
    t0 = time.monotonic()
    log_dir = Path(spec.log_dir)
    log_dir.mkdir(parents=True, exist_ok=True)
    previous = signal.signal(signal.SIGALRM, _raise_timeout)
    signal.setitimer(signal.ITIMER_REAL, spec.timeout_s)
    try:
        return _fly_trial(spec, state, log_dir, t0)
    except TrialTimeout:
        state.drop_fork_server()
        return _empty_row(spec, "hung", f"no result within the trial's wall-clock limit of {spec.timeout_s:g} s",
                          time.monotonic() - t0)
    except Exception as exc:  # a failed trial is a result row, with the traceback in its log directory
        state.drop_fork_server()
        (log_dir / "error.txt").write_text(traceback.format_exc(), encoding="utf-8")
        wall_s = time.monotonic() - t0
        if wall_s >= spec.timeout_s:  # the timer fired inside code that turned it into its own error
            return _empty_row(spec, "hung", f"no result within the trial's wall-clock limit of {spec.timeout_s:g} s "
                                            f"(then {type(exc).__name__}: {exc})", wall_s)
        return _empty_row(spec, "failed", f"{type(exc).__name__}: {exc}", wall_s)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0.0)
        signal.signal(signal.SIGALRM, previous)


def _disarm_timer() -> None:
    """The trial's wall-clock timer off: the clean-up (stopping the SITL) must not be cut short."""
    signal.setitimer(signal.ITIMER_REAL, 0.0)


def _fly_trial(spec: TrialSpec, state: _WorkerState, log_dir: Path, t0: float) -> dict[str, Any]:
    from dataclasses import replace

    from bridge.cli import SUMMARY_NAME, flight_meta
    from bridge.config import DEFAULT_SAFETY_CONFIG, FlightConfig
    from bridge.depth_source import RenderedDepthSource
    from bridge.mission_log import MissionLog
    from bridge.runtime import PolicyRuntime, bundle_camera
    from bridge.sequence import MissionFlight
    from lab.local_flight import SITL_OUTPUT_NAME, LocalSitlConfig, LocalSitlFlight
    from lab.truth import truth_segment
    from sim.world.geometry import Scene
    from sim.world.metrics import compute_metrics

    mission = load_mission(spec.mission_path)
    if spec.time_limit_s is not None:
        mission = mission.model_copy(update={"trials": mission.trials.model_copy(
            update={"time_limit_s": spec.time_limit_s})})
    bundle = state.bundle(spec.bundle_path)
    runtime = PolicyRuntime(bundle, mission, bundle_camera(bundle))
    depth = RenderedDepthSource(mission, runtime.camera)
    mission_log = MissionLog(log_dir)
    try:
        launcher, launch = state.sitl_launcher(spec)
        local = LocalSitlFlight(LocalSitlConfig(mission=spec.mission_path, log_dir=log_dir, speed=math.inf,
                                                lockstep=True, lockstep_timeout_s=spec.lockstep_timeout_s,
                                                seed=spec.seed),
                                launcher=launcher, stop_timeout_s=SITL_STOP_TIMEOUT_S,
                                output_path=log_dir / SITL_OUTPUT_NAME, start_failure_is_user_error=False)
        safety = replace(DEFAULT_SAFETY_CONFIG,
                         max_state_age_s=max(DEFAULT_SAFETY_CONFIG.max_state_age_s, spec.local_clock_limit_s),
                         max_inference_s=max(DEFAULT_SAFETY_CONFIG.max_inference_s, spec.local_clock_limit_s))
        flight = MissionFlight(local.connection, mission, runtime, depth, mission_log, safety=safety,
                               flight=FlightConfig(route_timeout_s=spec.time_limit_s), start_m=spec.start_m)
        meta = flight_meta(mission, runtime, flight, spec.bundle_path)
        meta["trial"] = {"mission": spec.mission, "index": spec.index, "seed": spec.seed, "start_m": spec.start_m,
                         "sitl_launch": launch, "sitl_args": list(local.sitl.args),
                         "fork_server_error": state.fork_server_error}
        mission_log.start_policy_log(meta, runtime.spec.depth_shape)
        flown = local.fly(flight, stopping=_disarm_timer)
    finally:
        _disarm_timer()
        mission_log.close()
    result = flown.result
    if result is None:
        return _empty_row(spec, "failed", f"the vehicle never became ready: {flown.not_ready}", time.monotonic() - t0)
    truth_path = flown.truth_log
    trajectory = truth_segment(truth_path, result, mission.route)[0] if truth_path is not None else None
    row = _empty_row(spec, result.outcome, result.reason, time.monotonic() - t0)
    row["steps"] = result.steps
    row["collided"] = result.collided
    if trajectory is not None:
        row.update(compute_metrics(trajectory, mission, Scene.from_mission(mission).distance).as_dict())
    (log_dir / SUMMARY_NAME).write_text(json.dumps({**row, "bridge": result.as_dict()}, indent=2, default=str),
                                        encoding="utf-8")
    return row


def _worker_main(conn: Connection) -> None:
    """A worker: its own process group (so the parent can kill it with its SITL), trials until told to stop."""
    os.setpgrp()  # also keeps the terminal's Ctrl-C away from it: stopping workers is the parent's job
    # Import the flight stack before the first trial's wall-clock timer starts: an import is not a trial's
    # time, and onnxruntime turns a timer signal during its import into an ImportError.
    import bridge.cli  # noqa: F401
    import sim.sitl  # noqa: F401
    from lab import local_flight, truth  # noqa: F401

    state = _WorkerState()
    while True:
        try:
            spec = conn.recv()
        except EOFError:
            return
        if spec is None:
            state.close()
            return
        conn.send(("started", spec.index))
        conn.send(("done", run_trial(spec, state)))


# ---------------------------------------------------------------------------------------------------
# The parent: workers, progress, outputs
# ---------------------------------------------------------------------------------------------------


@dataclass
class _Worker:
    process: Any
    conn: Connection
    spec: TrialSpec | None = None
    started_s: float = 0.0


class _Pool:
    """Worker processes (spawned), each running one trial at a time; a hung or dead one is replaced."""

    def __init__(self, count: int, kill_grace_s: float) -> None:
        self._ctx = get_context("spawn")
        self.kill_grace_s = kill_grace_s
        self.workers = [self._start() for _ in range(count)]

    def _start(self) -> _Worker:
        parent, child = self._ctx.Pipe()
        process = self._ctx.Process(target=_worker_main, args=(child,), daemon=True)
        process.start()
        child.close()
        return _Worker(process, parent)

    def _kill(self, worker: _Worker) -> None:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(worker.process.pid, signal.SIGKILL)
        worker.process.join(5.0)
        worker.conn.close()

    def run(self, specs: Sequence[TrialSpec], on_row: Callable[[dict[str, Any]], None]) -> list[dict[str, Any]]:
        """Every trial's row, in the order of `specs`."""
        pending = deque(specs)
        rows: dict[tuple[str, int], dict[str, Any]] = {}
        try:
            while pending or any(w.spec is not None for w in self.workers):
                for w in self.workers:
                    if w.spec is None and pending:
                        w.spec, w.started_s = pending.popleft(), time.monotonic()
                        w.conn.send(w.spec)
                busy = [w for w in self.workers if w.spec is not None]
                ready = wait([w.conn for w in busy] + [w.process.sentinel for w in busy], timeout=0.5)
                for i, w in enumerate(self.workers):
                    if w.spec is None:
                        continue
                    row = self._collect(w, ready)
                    if row is not None:
                        rows[(row["mission"], row["trial"])] = row
                        on_row(row)
                        if w.spec is None and not w.process.is_alive():
                            self.workers[i] = self._start()
        finally:
            self.close()
        return [rows[(s.mission, s.index)] for s in specs]

    def _collect(self, w: _Worker, ready: list[Any]) -> dict[str, Any] | None:
        spec = w.spec
        assert spec is not None
        if w.conn in ready:
            try:
                kind, payload = w.conn.recv()
            except (EOFError, OSError):
                kind, payload = "died", None
            if kind == "done":
                w.spec = None
                return payload
            if kind == "started":
                return None
        elapsed = time.monotonic() - w.started_s
        died = not w.process.is_alive()
        if died or elapsed > spec.timeout_s + self.kill_grace_s:
            code = w.process.exitcode
            self._kill(w)
            w.spec = None
            outcome, reason = ("failed", f"the worker process died (exit code {code})") if died else \
                ("hung", f"no result within {spec.timeout_s:g} s + {self.kill_grace_s:g} s: worker and SITL killed")
            row = _empty_row(spec, outcome, reason, elapsed)
            return row
        return None

    def close(self) -> None:
        """Stop every worker (politely, then by killing its process group)."""
        for w in self.workers:
            if w.process is None:
                continue
            if w.spec is None and w.process.is_alive():
                with contextlib.suppress(OSError, BrokenPipeError):
                    w.conn.send(None)
                w.process.join(2.0)
            if w.process.is_alive():
                self._kill(w)


def _metrics_of(row: Mapping[str, Any]) -> FlightMetrics:
    def num(name: str) -> float:
        value = row.get(name)
        return math.nan if value is None else float(value)

    return FlightMetrics(success=bool(row["success"]), collided=bool(row["collided"]),
                         **{name: num(name) for name in METRIC_FIELDS if name not in ("success", "collided")})


def summarize_rows(rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """The keys of `snakefly evaluate --json` for some trial rows; hung and failed trials count as unsuccessful.

    mean_return is None: the full pipeline has no reward. `outcomes` counts every outcome, hung and failed
    included; `hung` and `failed` repeat those two counts.
    """
    if not rows:
        raise ValueError("summarize_rows needs at least one trial row")
    s = summarize([_metrics_of(r) for r in rows])
    report: dict[str, Any] = {"trials": s.n_trials, "success_rate": s.success.rate,
                              "success_ci95_low": s.success.ci_low, "success_ci95_high": s.success.ci_high,
                              "collision_rate": s.collision.rate}
    for name in ("avg_acceleration_mps2", "avg_curvature_per_m", "cac_percent", "path_length_m", "min_clearance_m"):
        m = s.means[name]
        report[name] = None if math.isnan(m.mean) else m.mean
        report[f"{name}_n"] = m.n
    report["mean_return"] = None
    outcomes: dict[str, int] = {}
    for r in rows:
        outcomes[str(r["outcome"])] = outcomes.get(str(r["outcome"]), 0) + 1
    report["outcomes"] = dict(sorted(outcomes.items()))
    report["hung"] = outcomes.get("hung", 0)
    report["failed"] = outcomes.get("failed", 0)
    return report


@dataclass
class FullEvaluation:
    """The result of `evaluate_full`."""

    rows: list[dict[str, Any]]
    per_mission: dict[str, dict[str, Any]]
    pooled: dict[str, Any]
    out_dir: Path
    wall_s: float
    workers: int

    @property
    def csv_path(self) -> Path:
        """trials.csv."""
        return self.out_dir / CSV_NAME

    @property
    def markdown_path(self) -> Path:
        """results.md."""
        return self.out_dir / MARKDOWN_NAME


def _fmt(value: Any, digits: int = 3) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "NA"
    if isinstance(value, float):
        return f"{value:.{digits}g}" if abs(value) < 1e-3 or abs(value) >= 1e4 else f"{value:.{digits}f}"
    return str(value)


def markdown_tables(evaluation: FullEvaluation, title: str) -> str:
    """The per-mission table and the per-trial table, as Markdown."""
    lines = [f"# {title}", "", f"{len(evaluation.rows)} trials, {evaluation.workers} workers, "
             f"{evaluation.wall_s:.1f} s wall. Hung and failed trials count as unsuccessful.", "",
             "| mission | trials | success (95 % CI) | collisions | hung | failed | avg accel (m/s²) | "
             "avg curvature (1/m) | CAC (%) | path length (m) |", "|---|---|---|---|---|---|---|---|---|---|"]
    table = dict(evaluation.per_mission)
    if len(table) > 1:
        table["all (pooled)"] = evaluation.pooled
    for name, r in table.items():
        lines.append(f"| {name} | {r['trials']} | {100 * r['success_rate']:.1f} % ({100 * r['success_ci95_low']:.1f}"
                     f"-{100 * r['success_ci95_high']:.1f}) | {100 * r['collision_rate']:.1f} % | {r['hung']} | "
                     f"{r['failed']} | {_fmt(r['avg_acceleration_mps2'])} | {_fmt(r['avg_curvature_per_m'])} | "
                     f"{_fmt(r['cac_percent'])} | {_fmt(r['path_length_m'])} |")
    lines += ["", "## Trials", "", "| mission | trial | seed | outcome | success | avg accel | avg curvature | CAC | "
              "wall (s) | log |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in evaluation.rows:
        lines.append(f"| {r['mission']} | {r['trial']} | {r['seed']} | {r['outcome']} | {r['success']} | "
                     f"{_fmt(r['avg_acceleration_mps2'])} | {_fmt(r['avg_curvature_per_m'])} | "
                     f"{_fmt(r['cac_percent'])} | {_fmt(r['wall_s'], 1)} | {r['log_dir']} |")
    return "\n".join(lines) + "\n"


def evaluate_full(policy: str | Path, missions: Sequence[str], trials: int | None = None, seed: int = 0,
                  workers: int | None = None, out_dir: str | Path | None = None,
                  config: FullEvalConfig = FullEvalConfig(), time_limit_s: float | None = None,
                  progress: bool = True) -> FullEvaluation:
    """Run the seeded trials of `policy` (a bundle file) on `missions` through SITL + MAVLink + bridge.

    workers: worker processes (default: the usable cores). out_dir: default runs/evaluate/<policy>_<time>.
    time_limit_s: overrides every mission's trials.time_limit_s (route timeout and success limit).
    Writes trials.csv, results.md and results.json into out_dir (module docstring).
    """
    from policy.bundle import ActorBundle

    if trials is not None and (isinstance(trials, bool) or not isinstance(trials, int) or trials < 1):
        raise UserInputError(f"--trials {trials!r}: give a whole number of trials >= 1")
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    workers = usable if workers is None else workers
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise UserInputError(f"--workers {workers!r}: give a whole number of worker processes >= 1")
    if time_limit_s is not None and not (time_limit_s > 0 and math.isfinite(time_limit_s)):
        raise UserInputError(f"--time-limit-s {time_limit_s!r}: give a positive number of seconds")
    bundle_path = Path(policy)
    ActorBundle.load(bundle_path)  # a bad bundle is the user's error, found before any worker starts
    named = {name: name for name in missions}
    for name in named:
        load_mission(name)
    out = Path(out_dir) if out_dir is not None else \
        DEFAULT_OUT_ROOT / f"{bundle_path.stem}_{time.strftime('%Y%m%d-%H%M%S')}"
    out.mkdir(parents=True, exist_ok=True)
    specs = trial_specs(named, trials, seed, bundle_path, out, config, time_limit_s)
    t0 = time.monotonic()
    pool = _Pool(min(workers, len(specs)), config.kill_grace_s)
    with _progress(progress, len(specs)) as advance:
        rows = pool.run(specs, advance)
    per_mission = {name: summarize_rows([r for r in rows if r["mission"] == name]) for name in named}
    evaluation = FullEvaluation(rows, per_mission, summarize_rows(rows), out, time.monotonic() - t0,
                                min(workers, len(specs)))
    with (out / CSV_NAME).open("w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=CSV_FIELDS)
        writer.writeheader()
        for r in rows:
            writer.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in CSV_FIELDS})
    (out / MARKDOWN_NAME).write_text(markdown_tables(evaluation, f"Full-pipeline evaluation of {bundle_path.name}"),
                                     encoding="utf-8")
    (out / JSON_NAME).write_text(json.dumps({"policy": str(policy), "bundle": str(bundle_path), "pipeline": "full",
                                             "seed": seed, **evaluation.pooled, "missions": per_mission,
                                             "wall_s": evaluation.wall_s, "workers": evaluation.workers,
                                             "config": asdict(config), "time_limit_s": time_limit_s}, indent=2),
                                 encoding="utf-8")
    return evaluation


@contextlib.contextmanager
def _progress(enabled: bool, total: int) -> Any:
    """A rich progress bar on stderr; yields the callback that advances it by one finished trial."""
    if not enabled:
        yield lambda row: None
        return
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(TextColumn("trials"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  TextColumn("{task.description}"), console=Console(stderr=True)) as bar:
        task = bar.add_task("", total=total)

        def advance(row: Mapping[str, Any]) -> None:
            bar.update(task, advance=1, description=f"last: {row['mission']} #{row['trial']} {row['outcome']}")

        yield advance


# ---------------------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------------------


def add_full_pipeline_arguments(parser: argparse.ArgumentParser) -> None:
    """--workers, --out, --trial-timeout-s, --time-limit-s (used by `--pipeline full` only)."""
    parser.add_argument("--workers", type=int, default=None, metavar="N",
                        help="full pipeline: worker processes, each running one SITL + bridge trial at a time "
                             "(default: the usable cores)")
    parser.add_argument("--out", default=None, metavar="DIR",
                        help="full pipeline: where trials.csv, results.md, results.json and the trial logs go "
                             "(default runs/evaluate/<policy>_<time>)")
    parser.add_argument("--trial-timeout-s", type=float, default=FullEvalConfig.trial_timeout_s, metavar="S",
                        help=f"full pipeline: wall seconds per trial before it is reported as hung (default "
                             f"{FullEvalConfig.trial_timeout_s:g})")
    parser.add_argument("--fresh-sitl", action="store_true",
                        help="full pipeline: start every trial's SITL as a fresh `python -m sim.sitl` process "
                             "instead of forking it from a warm SITL server per worker (slower by ~1.5 s a trial)")
    parser.add_argument("--time-limit-s", type=float, default=None, metavar="S",
                        help="full pipeline: simulated seconds of route following per trial (default: the mission's "
                             "trials.time_limit_s)")


def run_command(args: argparse.Namespace) -> int:
    """`snakefly evaluate --pipeline full` (and `python -m lab.evaluate_full`): run, print the table or JSON."""
    try:
        from policy.shipped import resolve_actor

        bundle = resolve_actor(args.policy)
    except ImportError:
        bundle = Path(args.policy)
    timeout = getattr(args, "trial_timeout_s", FullEvalConfig.trial_timeout_s)
    try:
        config = FullEvalConfig(trial_timeout_s=timeout, fork_sitl=not getattr(args, "fresh_sitl", False))
    except ValueError as exc:
        raise UserInputError(f"--trial-timeout-s {timeout!r}: {exc}") from None
    evaluation = evaluate_full(bundle, list(args.mission), args.trials, args.seed, getattr(args, "workers", None),
                               getattr(args, "out", None), config, getattr(args, "time_limit_s", None),
                               progress=not args.json)
    if args.json:
        print(json.dumps({"policy": args.policy, "bundle": str(bundle), "pipeline": "full", "seed": args.seed,
                          **evaluation.pooled, "missions": evaluation.per_mission, "csv": str(evaluation.csv_path),
                          "markdown": str(evaluation.markdown_path), "out_dir": str(evaluation.out_dir),
                          "wall_s": evaluation.wall_s, "workers": evaluation.workers}))
    else:
        print(evaluation.markdown_path.read_text(encoding="utf-8").split("\n## Trials")[0].rstrip())
        print(f"\ntrials: {evaluation.csv_path}\ntables: {evaluation.markdown_path}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """`python -m lab.evaluate_full --policy P --mission M [M ...] [--trials N] ...`."""
    parser = argparse.ArgumentParser(prog="python -m lab.evaluate_full", description=__doc__.splitlines()[0])
    parser.add_argument("--policy", required=True, metavar="P", help="bundle file or shipped actor name")
    parser.add_argument("--mission", required=True, nargs="+", metavar="M", help="missions (names or YAML paths)")
    parser.add_argument("--trials", type=int, default=None, metavar="N", help="trials per mission")
    parser.add_argument("--seed", type=int, default=0, metavar="S", help="trial i uses seed S + i (default 0)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    add_full_pipeline_arguments(parser)
    args = parser.parse_args(argv)
    return run_command_line(lambda: run_command(args))


if __name__ == "__main__":
    sys.exit(main())
