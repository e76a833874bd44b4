"""`snakefly bridge`: fly a vehicle that is already running (the SITL, PX4 SITL or a real drone), and what
`snakefly fly` (lab/cli.py, which starts a local SITL first) shares with it: the input checks, the
flight's build, its summary and the common options.

Both commands check every input before anything is armed (mission, bundle, camera against the manifest,
connection string) and exit with code 2 and a clear message when one is wrong. Exit code 0: the
mission succeeded; 1: the flight ran but did not succeed (collision, stop, time-out). With `--json`
the terminal stays quiet and one JSON object is printed at the end.

This is the companion computer's command: it imports neither the SITL nor torch (nor the lab). The
untrained actor (`--policy untrained`) is made by `policy.export` in a child process.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from bridge.config import AFTER_LINK_LOSS_CHOICES, AFTER_LINK_LOSS_RESUME, DEFAULT_SAFETY_CONFIG, SafetyConfig
from bridge.connection import ConnectionStringError, parse_connection_string
from bridge.depth_source import RenderedDepthSource
from bridge.flight_result import FlightResult, QuietReporter, Reporter
from bridge.mission_log import MissionLog
from bridge.realtime import DEFAULT_REALTIME_PRIORITY, request_realtime
from bridge.runtime import PolicyRuntime, bundle_camera, load_policy
from bridge.sequence import BRIDGE_LINK_CONFIG, MissionFlight, PreflightError
from policy.bundle import ActorBundle
from sim.errors import UserInputError, run_command_line
from sim.mavlink.signing import SigningSetup
from sim.world.mission import Mission, load_mission
from sim.world.render import CameraConfig

DEFAULT_RUNS_DIR = Path("runs")
UNTRAINED_BUNDLE_NAME = "untrained_actor.snakefly"
SUMMARY_NAME = "summary.json"
REQUIRED_JSON_KEYS = ("success", "collided", "avg_acceleration_mps2", "avg_curvature_per_m", "cac_percent", "log_dir")


# ---------------------------------------------------------------------------------------------------
# Terminal output
# ---------------------------------------------------------------------------------------------------


class ConsoleReporter:
    """The checklist on the terminal with rich: a tick per item, a line every few seconds of flight."""

    def __init__(self) -> None:
        from rich.console import Console

        self.console = Console(highlight=False)

    def step(self, text: str) -> None:
        """A checklist item done."""
        self.console.print(f"[green]✓[/green] {text}")

    def info(self, text: str) -> None:
        """A progress line."""
        self.console.print(text, style="dim")

    def warn(self, text: str) -> None:
        """A problem."""
        self.console.print(f"[yellow]![/yellow] {text}")


# ---------------------------------------------------------------------------------------------------
# Inputs
# ---------------------------------------------------------------------------------------------------


def parse_camera_overrides(text: str, base: CameraConfig) -> CameraConfig:
    """`width_px=64,height_px=48,...` on top of `base` (the bundle's camera); UserInputError when wrong."""
    names = {f.name: f for f in fields(CameraConfig)}
    changes: dict[str, Any] = {}
    for item in filter(None, (part.strip() for part in text.split(","))):
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or key not in names:
            raise UserInputError(f"--camera {text!r}: {item!r} is not KEY=VALUE with KEY one of "
                                 f"{', '.join(n for n in names if not n.startswith('mount'))}")
        try:
            if key in ("width_px", "height_px"):
                changes[key] = int(value)
            elif key == "depth_kind":
                changes[key] = value.strip()
            else:
                changes[key] = float(value)
        except ValueError:
            raise UserInputError(f"--camera {text!r}: {key} = {value!r} is not a number") from None
    try:
        return replace(base, **changes)
    except ValueError as exc:
        raise UserInputError(f"--camera {text!r}: {exc}") from None


def default_log_dir(mission: Mission, command: str) -> Path:
    """runs/<command>/<mission>_<local time>: flights never overwrite each other."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    base = DEFAULT_RUNS_DIR / command / f"{mission.name}_{stamp}"
    path, n = base, 1
    while path.exists():
        n += 1
        path = base.with_name(f"{base.name}_{n}")
    return path


UNTRAINED_POLICY = "untrained"
"""`--policy untrained`: fly an actor with random weights made for the flight (exercises the pipeline)."""


def make_untrained_bundle_file(path: Path, seed: int) -> Path:
    """An untrained actor bundle (random weights) made by `policy.export` in a child process.

    The child imports torch; this process never does, so `fly` stays on the companion-computer path.
    """
    code = ("import sys; from policy.export import make_untrained_bundle; "
            "make_untrained_bundle(sys.argv[1], seed=int(sys.argv[2]))")
    root = Path(__file__).resolve().parent.parent
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(root), env.get("PYTHONPATH", "")) if p)
    proc = subprocess.run([sys.executable, "-c", code, str(path), str(int(seed))], capture_output=True, text=True,
                          cwd=root, env=env, timeout=300)
    if "No module named 'torch'" in proc.stderr:
        raise UserInputError("no trained actor is shipped in this installation, and making an untrained one needs "
                             "torch: pass --policy FILE.snakefly, or install the training extra "
                             "(pip install '.[train]')")
    if proc.returncode != 0 or not path.is_file():
        raise RuntimeError(f"could not make the untrained actor bundle {path} (policy.export, exit code "
                           f"{proc.returncode}):\n{proc.stderr[-2000:]}")
    return path


# ---------------------------------------------------------------------------------------------------
# Results
# ---------------------------------------------------------------------------------------------------


def _percentiles(values: list[float], scale: float) -> dict[str, float | None]:
    if not values:
        return {"p50": None, "p99": None}
    a = np.asarray(values, dtype=np.float64) * scale
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99))}


def estimate_segment(log_dir: Path, result: FlightResult) -> Any:
    """The route-following segment as the bridge's EKF saw it (for `snakefly bridge`: no truth log)."""
    from bridge.mission_log import read_policy_log
    from sim.world.metrics import Trajectory

    steps = read_policy_log(log_dir).steps
    if len(steps) < 2:
        return None
    t = np.array([s["t_vehicle_s"] for s in steps])
    p = np.array([s["ekf"]["position_ned_m"] for s in steps])
    t, unique = np.unique(t, return_index=True)
    if len(t) < 2:
        return None
    collision = float(t[-1]) if result.collided else None
    return Trajectory.from_ned(t, p[unique], collision)


def logged_setpoints(steps: Sequence[Mapping[str, Any]], until_s: float | None = None) -> Any:
    """The velocity setpoints the bridge sent in the route-following segment, from policy-log step records.

    A `sim.world.setpoint_metrics.SetpointSequence`: each record's `setpoint.velocity_ned_mps` at its `t_vehicle_s`
    (mission frame). Left out: a record whose step ended the route phase (an arrival or a guard trip: the
    bridge then sends zero velocity to stop the actor, a command the actor did not choose; the env's episode
    has no such step), and records after `until_s` (the measured segment's end, e.g. the truth's arrival in
    the goal ball), so the setpoints cover the segment the other metrics measure. Zero setpoints of rejected
    actions within the segment stay: they were commanded.
    """
    from sim.world.setpoint_metrics import SetpointSequence

    kept = [s for s in steps if s.get("arrival") is None and (s.get("watchdog") or {}).get("trip_reason") is None
            and (until_s is None or float(s["t_vehicle_s"]) <= until_s + 1e-9)]
    t = np.array([float(s["t_vehicle_s"]) for s in kept], dtype=np.float64)
    v = np.array([s["setpoint"]["velocity_ned_mps"] for s in kept], dtype=np.float64).reshape(-1, 3)
    t, unique = np.unique(t, return_index=True)  # one setpoint per step time, as the steps are scheduled
    return SetpointSequence.from_ned(t, v[unique])


def flight_setpoints(log_dir: Path, trajectory: Any) -> Any:
    """`logged_setpoints` of a flight directory's policy log, up to the end of `trajectory` (if there is one)."""
    from bridge.mission_log import read_policy_log

    until_s = None if trajectory is None else float(trajectory.t_s[-1])
    return logged_setpoints(read_policy_log(log_dir).steps, until_s)


def summarize_flight(mission: Mission, result: FlightResult, trajectory: Any, log_dir: Path,
                     metrics_source: str, extra: dict[str, Any]) -> dict[str, Any]:
    """The JSON object printed with --json (and written to summary.json).

    The setpoint metrics (mean_setpoint_change_mps, p95_setpoint_change_mps, lateral_power_above_1hz) come
    from the policy log's setpoints over the measured segment (`flight_setpoints`), with or without a trajectory.
    """
    from sim.world.geometry import Scene
    from sim.world.metrics import compute_metrics
    from sim.world.setpoint_metrics import setpoint_metrics

    setpoints = flight_setpoints(log_dir, trajectory)
    metrics: dict[str, Any] = {"success": False, "collided": result.collided, "avg_acceleration_mps2": None,
                               "avg_curvature_per_m": None, "cac_percent": None,
                               **{k: None if math.isnan(v) else v
                                  for k, v in setpoint_metrics(setpoints, mission.route).items()}}
    if trajectory is not None:
        metrics = compute_metrics(trajectory, mission, Scene.from_mission(mission).distance,
                                  setpoints=setpoints).as_dict()
    return {**metrics, "log_dir": str(log_dir), "metrics_source": metrics_source,
            "metrics_segment": "route following: actor's first step to arrival / collision / stop",
            "mission": mission.name, "bridge": result.as_dict(),
            "latency_ms": _percentiles([float(v) for v in result.latencies_us], 1e-3),
            "inference_ms": _percentiles(result.inference_s, 1e3), **extra}


def print_summary(summary: dict[str, Any], as_json: bool) -> None:
    """The flight's summary on the terminal: the JSON line with --json, else a table and where the logs are."""
    if as_json:
        print(json.dumps(summary, default=str))
        return
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"flight of {summary['mission']} ({summary['metrics_source']})")
    table.add_column("metric")
    table.add_column("value", justify="right")
    for key in ("success", "collided", "arrival_time_s", "avg_acceleration_mps2", "avg_curvature_per_m",
                "cac_percent", "path_length_m", "min_clearance_m", "max_route_deviation_m", "duration_s",
                "mean_setpoint_change_mps", "p95_setpoint_change_mps", "lateral_power_above_1hz"):
        if key in summary:
            value = summary[key]
            table.add_row(key, f"{value:.4g}" if isinstance(value, float) else str(value))
    b = summary["bridge"]
    table.add_row("bridge outcome", f"{b['outcome']}: {b['reason']}" if b["reason"] else b["outcome"])
    table.add_row("actor steps", str(b["steps"]))
    table.add_row("vehicle left", b["final_state"])
    lat = summary["latency_ms"]
    if lat["p50"] is not None:
        table.add_row("telemetry -> setpoint p50 / p99", f"{lat['p50']:.2f} / {lat['p99']:.2f} ms")
    console = Console(highlight=False)
    console.print(table)
    console.print(f"logs: {summary['log_dir']}")
    for key in ("tlog", "policy_log", "truth_log", "plot"):
        if summary.get(key):
            console.print(f"  {key}: {summary[key]}")


# ---------------------------------------------------------------------------------------------------
# Commands
# ---------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FlightOptions:
    """The options `snakefly bridge` and `snakefly fly` share, typed: built once from the parsed command line."""

    mission: str
    """--mission: a bundled mission's name or a mission YAML file."""
    policy: str | None
    """--policy: a shipped actor's name, a bundle file or 'untrained'; None: the shipped default."""
    camera: str | None
    """--camera: KEY=VALUE,... overrides of the bundle's depth camera."""
    seed: int
    """--seed: the SITL's sensor-noise seed and the untrained actor's."""
    json: bool
    """--json: one JSON object at the end, nothing else."""
    log_dir: Path | None
    """--log-dir; None: runs/<command>/<mission>_<time>."""
    signing_key: Path | None
    """--signing-key: the MAVLink 2 signing key file; None: no signing."""
    signing_state_dir: Path | None
    """--signing-state-dir: the folder of the signing timestamp files; None: the key's folder."""
    after_link_loss: str
    """--after-link-loss: 'land' or 'resume'."""
    realtime: int | None
    """--realtime: the SCHED_FIFO priority of the flight loop; None: the normal scheduler."""

    @classmethod
    def common_from_args(cls, args: argparse.Namespace) -> dict[str, Any]:
        """The shared options' values from a namespace parsed with `add_common_arguments`."""
        def path(value: str | None) -> Path | None:
            return None if value is None else Path(value)

        return {"mission": args.mission, "policy": args.policy, "camera": args.camera, "seed": int(args.seed),
                "json": bool(args.json), "log_dir": path(args.log_dir), "signing_key": path(args.signing_key),
                "signing_state_dir": path(args.signing_state_dir), "after_link_loss": args.after_link_loss,
                "realtime": args.realtime}

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> FlightOptions:
        """The options of a namespace parsed with `add_common_arguments`."""
        return cls(**cls.common_from_args(args))


@dataclass(frozen=True)
class BridgeOptions(FlightOptions):
    """`snakefly bridge`'s options: the shared ones and the vehicle's connection."""

    connect: str = ""
    """--connect: the MAVLink connection string (docs/conventions.md)."""

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> BridgeOptions:
        """The options of a parsed `snakefly bridge` command line."""
        return cls(**cls.common_from_args(args), connect=args.connect)


def signing_setup(options: FlightOptions) -> SigningSetup | None:
    """The `--signing-key` / `--signing-state-dir` options, checked (a bad key file is a UserInputError)."""
    if options.signing_key is None:
        return None
    setup = SigningSetup(options.signing_key, options.signing_state_dir)
    setup.check()
    return setup


def prepare_inputs(options: FlightOptions, command: str) -> tuple[Mission, Path, PolicyRuntime, str]:
    """Everything that can be wrong in the user's input, checked before any connection or arming."""
    signing_setup(options)  # the key first: a wrong key file needs no mission or bundle to be reported
    mission = load_mission(options.mission)  # MissionError is a UserInputError naming the file and the field
    log_dir = options.log_dir if options.log_dir is not None else default_log_dir(mission, command)
    try:
        log_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserInputError(f"--log-dir {log_dir}: cannot create it ({exc}); give a writable directory") from None
    from policy.shipped import DEFAULT_ACTOR, shipped_names

    if options.policy is not None and options.policy != UNTRAINED_POLICY:
        bundle = load_policy(options.policy)
        policy_note = str(options.policy)
    elif options.policy is None and DEFAULT_ACTOR in shipped_names():
        bundle = load_policy(DEFAULT_ACTOR)
        policy_note = f"{DEFAULT_ACTOR} (shipped)"
    else:
        path = make_untrained_bundle_file(log_dir / UNTRAINED_BUNDLE_NAME, options.seed)
        bundle = ActorBundle.load(path)
        why = "as asked" if options.policy == UNTRAINED_POLICY else "no trained actor is shipped in this installation"
        policy_note = (f"UNTRAINED actor (random weights, made for this flight: {path}; {why}); pass --policy "
                       f"w_smooth or --policy FILE.snakefly for a trained one")
    camera = bundle_camera(bundle)
    if options.camera:
        camera = parse_camera_overrides(options.camera, camera)
    runtime = PolicyRuntime(bundle, mission, camera)  # BundleError (camera mismatch) before anything flies
    return mission, log_dir, runtime, policy_note


def flight_meta(mission: Mission, runtime: PolicyRuntime, flight: MissionFlight, policy_note: str) -> dict[str, Any]:
    """The policy log's meta record: mission, bundle, camera, observation spec, every config of the flight."""
    from dataclasses import asdict

    return {"mission": mission.model_dump(mode="json"), "bundle": runtime.bundle.source,
            "bundle_manifest": runtime.bundle.manifest, "policy": policy_note, "camera": asdict(runtime.camera),
            "observation_spec": asdict(runtime.spec), "action_config": asdict(runtime.action_config),
            "safety_config": asdict(flight.safety), "flight_config": asdict(flight.flight),
            "ekf_config": asdict(flight.ekf.config),
            "policy_rate_hz": flight.policy_rate_hz, "connection": str(flight.connection),
            "bridge_ids": [flight.link_config.system_id, flight.link_config.component_id]}


def safety_config(options: FlightOptions) -> SafetyConfig:
    """The flight's SafetyConfig: the defaults with the command-line choices (`--after-link-loss`)."""
    return replace(DEFAULT_SAFETY_CONFIG, after_link_loss=options.after_link_loss)


def apply_realtime(options: FlightOptions, reporter: Reporter) -> str | None:
    """`--realtime [PRIORITY]`: put this process under SCHED_FIFO; the line saying what it runs under, or None.

    Called before the flight. Without the privilege the flight goes on under the normal scheduler, with a
    warning: real-time scheduling shortens the latency tail, the flight's safety does not depend on it.
    """
    if options.realtime is None:
        return None
    line = request_realtime(options.realtime)
    if line.startswith("SCHED_FIFO"):
        reporter.step(f"scheduler: {line}")
    else:
        reporter.warn(f"scheduler: {line}")
    return line


def build_flight(connection: str, mission: Mission, runtime: PolicyRuntime, log_dir: Path, reporter: Reporter,
                 policy_note: str, signing: SigningSetup | None = None,
                 safety: SafetyConfig = DEFAULT_SAFETY_CONFIG) -> tuple[MissionFlight, MissionLog]:
    """The flight and its open logs (policy log started with `flight_meta`); its link stays shut until it flies.

    A bad connection string is a UserInputError (the logs are closed first).
    """
    depth = RenderedDepthSource(mission, runtime.camera)
    mission_log = MissionLog(log_dir)
    link_config = replace(BRIDGE_LINK_CONFIG, signing=signing)
    try:
        flight = MissionFlight(connection, mission, runtime, depth, mission_log, link_config=link_config,
                               safety=safety, reporter=reporter)
    except ConnectionStringError as exc:
        mission_log.close()
        raise UserInputError(str(exc)) from None
    mission_log.start_policy_log(flight_meta(mission, runtime, flight, policy_note), runtime.spec.depth_shape)
    return flight, mission_log


def run_bridge(args: argparse.Namespace) -> int:
    """`snakefly bridge`: fly a running vehicle (SITL, PX4 SITL, drone) with the actor."""
    options = BridgeOptions.from_args(args)
    reporter: Reporter = QuietReporter() if options.json else ConsoleReporter()
    try:
        parse_connection_string(options.connect)
    except ConnectionStringError as exc:
        raise UserInputError(f"--connect: {exc}") from None
    mission, log_dir, runtime, policy_note = prepare_inputs(options, "bridge")
    reporter.step(f"policy: {policy_note}")
    signing = signing_setup(options)
    if signing is not None:
        reporter.step(f"MAVLink signing with {signing.key_path}")
    flight, mission_log = build_flight(options.connect, mission, runtime, log_dir, reporter, policy_note, signing,
                                       safety_config(options))
    report_link_loss_choice(flight.safety, reporter)
    scheduler = apply_realtime(options, reporter)
    try:
        result = run_checklist(flight)
    finally:
        mission_log.close()
    if result is None:
        return 1
    trajectory = estimate_segment(log_dir, result)
    summary = summarize_flight(mission, result, trajectory, log_dir, "bridge EKF estimate", {
        "policy": policy_note, "untrained_policy": runtime.untrained, "tlog": str(mission_log.tlog_path),
        "policy_log": str(log_dir / "policy.jsonl"), "after_link_loss": flight.safety.after_link_loss,
        "scheduler": scheduler})
    (log_dir / SUMMARY_NAME).write_text(json.dumps(summary, indent=2, default=str), encoding="utf-8")
    print_summary(summary, options.json)
    return 0 if summary["success"] else 1


def report_link_loss_choice(safety: SafetyConfig, reporter: Reporter) -> None:
    """A checklist line when the flight will resume after a link loss (landing is the default, not announced)."""
    if safety.after_link_loss == AFTER_LINK_LOSS_RESUME:
        reporter.step(f"after a link loss: hold, resume when the link is back within "
                      f"{safety.link_return_timeout_s:g} s (at most {safety.max_link_loss_resumes} times), else land")


def run_checklist(flight: MissionFlight) -> FlightResult | None:
    """Run the checklist; None (after printing why) when the vehicle never got ready: nothing armed."""
    try:
        return flight.run()
    except PreflightError as exc:
        print_not_ready(exc)
        return None


def print_not_ready(exc: PreflightError) -> None:
    """Say on stderr that the vehicle never became ready (exit code 1 follows)."""
    print(f"snakefly: the vehicle is not ready, nothing was armed: {exc}", file=sys.stderr)


def realtime_priority(text: str) -> int:
    """`--realtime PRIORITY`: a SCHED_FIFO priority 1..99 (argparse turns the error into exit code 2)."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if not 1 <= value <= 99:
        raise argparse.ArgumentTypeError(f"{text!r} is not a real-time priority: give a whole number from 1 to 99 "
                                         f"(or --realtime alone for {DEFAULT_REALTIME_PRIORITY})")
    return value


def add_common_arguments(p: argparse.ArgumentParser, *, policy_required: bool) -> None:
    """The options `fly` and `bridge` share (`policy_required` for `bridge`: it has no default actor)."""
    p.add_argument("--mission", required=True, metavar="NAME_OR_PATH",
                   help="bundled mission (train, ts1, ts2, ts3) or a mission YAML file")
    p.add_argument("--policy", required=policy_required, default=None, metavar="NAME_OR_FILE",
                   help="a shipped actor's name (w_smooth, ...) or an actor bundle (.snakefly) written by "
                        "`snakefly export`, or 'untrained' (random weights, made for the flight)"
                        + ("" if policy_required else "; default: the shipped w_smooth"))
    p.add_argument("--camera", default=None, metavar="KEY=VALUE,...",
                   help="the depth camera when it differs from the bundle's, e.g. width_px=64,height_px=48 "
                        "(checked against the bundle's manifest before arming)")
    p.add_argument("--seed", type=int, default=0, help="SITL sensor-noise seed and untrained-actor seed (default 0)")
    p.add_argument("--json", action="store_true", help="print one JSON object at the end, nothing else")
    p.add_argument("--log-dir", default=None, metavar="DIR",
                   help="where the tlog, policy log (and truth log, plot) go (default runs/<command>/<mission>_<time>)")
    p.add_argument("--signing-key", default=None, metavar="FILE",
                   help="MAVLink 2 signing key (`snakefly keygen FILE`; the vehicle must have the same key): sign "
                        "everything sent, reject unsigned and wrongly signed packets" +
                        ("; fly gives it to the SITL too" if not policy_required else ""))
    p.add_argument("--signing-state-dir", default=None, metavar="DIR",
                   help="folder of the signing timestamp files (default: the key's folder)")
    safety = DEFAULT_SAFETY_CONFIG
    p.add_argument("--after-link-loss", choices=AFTER_LINK_LOSS_CHOICES, default=safety.after_link_loss,
                   help="after a link loss the bridge holds; then 'land' (default) or 'resume': once telemetry "
                        f"is back within {safety.link_return_timeout_s:g} s and the vehicle holds, re-enter "
                        f"OFFBOARD and fly on (at most {safety.max_link_loss_resumes} times a flight)")
    p.add_argument("--realtime", nargs="?", type=realtime_priority, const=DEFAULT_REALTIME_PRIORITY, default=None,
                   metavar="PRIORITY",
                   help=f"run the flight loop under SCHED_FIFO at PRIORITY (1-99, default "
                        f"{DEFAULT_REALTIME_PRIORITY}): a shorter latency tail on a busy computer; needs root, "
                        "CAP_SYS_NICE or an rtprio limit, and without it the flight goes on under the normal "
                        "scheduler (docs/bridge.md)")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `bridge` to the `snakefly` command line (`fly` and `replay` are the lab's: lab/cli.py)."""
    bridge = subparsers.add_parser("bridge", help="fly a running vehicle (SITL, PX4 SITL, drone) with the actor",
                                   description="Connect to a running PX4 vehicle, fly the mission with the actor "
                                               "and land. See docs/bridge.md.")
    bridge.add_argument("--connect", required=True, metavar="URL",
                        help="MAVLink connection: udpin://0.0.0.0:14540, udpin:0.0.0.0:14540, udpout:HOST:PORT, "
                             "tcp:HOST:PORT, /dev/ttyACM0:57600")
    add_common_arguments(bridge, policy_required=True)
    bridge.set_defaults(func=run_bridge)


def run_parsed(args: argparse.Namespace) -> int:
    """Run a parsed command: a user's mistake prints one line and gives exit code 2, Ctrl-C 130."""
    return run_command_line(lambda: args.func(args))


def module_main(prog: str, register_commands: Callable[[argparse._SubParsersAction], None],
                argv: list[str] | None = None) -> int:
    """`python -m PACKAGE.cli COMMAND ...`: the commands `register_commands` adds, without the snakefly entry
    point (warnings logged, a user's mistake exit code 2)."""
    import logging

    parser = argparse.ArgumentParser(prog=prog)
    register_commands(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    return run_parsed(args)


def main(argv: list[str] | None = None) -> int:
    """`python -m bridge.cli bridge ...`: the command without the snakefly entry point."""
    return module_main("python -m bridge.cli", register, argv)


if __name__ == "__main__":
    sys.exit(main())
