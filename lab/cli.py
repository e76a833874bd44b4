"""The lab's commands: `snakefly fly` (start a local SITL and fly a mission with the actor), `snakefly replay`
(re-run a flight's log and write a report), `snakefly view` (open a flight's Rerun recording, written by
`--record` of fly / replay / bridge: lab/recording.py), the hooks of `snakefly evaluate --pipeline full`, and the
lab's `--record` / `--view` around the companion computer's `snakefly bridge` (`register_bridge_viewing`).
`--view` streams to a viewer (lab/viewer.py): live while `fly` and `bridge` fly (lab/live_recording.py follows the
log directory in a process of its own), at once for `replay` and `evaluate --view-trial`.

`fly` checks its input exactly as `snakefly bridge` does (bridge/cli.py: mission, bundle, camera against
the manifest, signing key; exit code 2 before anything is armed when one is wrong), then flies through
`lab.local_flight.LocalSitlFlight`: the SITL is a child process in a session of its own, so that Ctrl-C
reaches only the bridge, which then holds and lands. Exit code 0: the mission succeeded; 1: the flight
ran but did not succeed, or the vehicle never became ready. Neither command imports torch: the
untrained actor is made by `policy.export` in a child process.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, TextIO

from bridge.cli import (
    SUMMARY_NAME,
    ConsoleReporter,
    FlightOptions,
    add_common_arguments,
    apply_realtime,
    build_flight,
    module_main,
    prepare_inputs,
    print_not_ready,
    print_summary,
    report_link_loss_choice,
    safety_config,
    signing_setup,
    summarize_flight,
)
from bridge.flight_result import QuietReporter, Reporter
from bridge.runtime import load_policy
from lab.local_flight import AUTOPILOTS, SITL_OUTPUT_NAME, LocalSitlConfig, LocalSitlFlight
from lab.truth import truth_segment
from lab.viewer import ViewTarget, view_target
from sim.errors import UserInputError
from sim.timebase import parse_speed
from sim.world.mission import load_mission, resolve_mission_path

if TYPE_CHECKING:
    from lab.live_recording import LiveFeed

TRAJECTORY_PLOT_NAME = "trajectory.png"
REPLAY_DIR_NAME = "replay"


# ---------------------------------------------------------------------------------------------------
# fly
# ---------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FlyOptions(FlightOptions):
    """`snakefly fly`'s options: the shared flight options and the local SITL's."""

    speed: float = math.inf
    """--speed: simulated seconds per wall second of the SITL (inf: as fast as it goes)."""
    lockstep: bool = True
    """Not --no-lockstep: the SITL waits for the bridge every step (the built-in autopilot only)."""
    autopilot: str = "builtin"
    """--autopilot: snakefly's built-in autopilot, or real PX4 SITL (docs/px4.md)."""
    px4: str | None = None
    """--px4 DIR: the PX4 SITL build (None: $SNAKEFLY_PX4_DIR)."""

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> FlyOptions:
        """The options of a parsed `snakefly fly` command line (--speed: max by default, real time with PX4)."""
        autopilot = getattr(args, "autopilot", "builtin")
        speed = args.speed if args.speed is not None else (1.0 if autopilot == "px4" else math.inf)
        return cls(**cls.common_from_args(args), speed=speed, lockstep=not args.no_lockstep, autopilot=autopilot,
                   px4=getattr(args, "px4", None))


def run_fly(args: argparse.Namespace) -> int:
    """`snakefly fly`: start the SITL, fly the mission with the actor, print the metrics, write logs and plot."""
    options = FlyOptions.from_args(args)
    if options.autopilot == "px4":  # a missing PX4 build or a wrong option is told before anything is made
        from sim.px4.build import find_px4_build

        find_px4_build(options.px4)
        LocalSitlConfig(mission=options.mission, log_dir=Path("."), speed=options.speed, autopilot="px4",
                        signing=signing_setup(options))
    record_path = _record_path(args)  # before the flight: a missing [view] extra is told before anything flies
    notes = sys.stderr if options.json else sys.stdout  # --json: stdout is the one summary line
    view = view_target(args, notes)  # and a --view-url that nothing answers
    reporter: Reporter = QuietReporter() if options.json else ConsoleReporter()
    mission, log_dir, runtime, policy_note = prepare_inputs(options, "fly")
    reporter.step(f"policy: {policy_note}")
    speed = options.speed
    signing = signing_setup(options)
    if signing is not None:
        reporter.step(f"MAVLink signing on both sides with {signing.key_path}")
    local = LocalSitlFlight(LocalSitlConfig(mission=str(resolve_mission_path(options.mission)), log_dir=log_dir,
                                            speed=speed, lockstep=options.lockstep, seed=options.seed,
                                            signing=signing, autopilot=options.autopilot, px4_dir=options.px4),
                            output_path=log_dir / SITL_OUTPUT_NAME)
    px4_note = "" if local.config.px4_instance is None else \
        f", real PX4 (instance {local.config.px4_instance}, {local.config.px4_dir})"
    since_ns = time.time_ns()  # the live feed (--view) follows the files written from now on
    flight, mission_log = build_flight(local.connection, mission, runtime, log_dir, reporter, policy_note, signing,
                                       safety_config(options))
    report_link_loss_choice(flight.safety, reporter)
    feed = _start_live_feed(view, log_dir, since_ns)
    # Before the SITL starts: it is a child and keeps the normal scheduler (SCHED_RESET_ON_FORK).
    scheduler = apply_realtime(options, reporter)
    wall_start = time.monotonic()

    def started(_sitl: object) -> None:
        reporter.step(f"SITL started: mission {mission.name}, speed {'max' if math.isinf(speed) else f'{speed:g}x'}"
                      f"{', lockstep' if options.lockstep and not px4_note else ''}, seed {options.seed}{px4_note}")

    try:
        flown = local.fly(flight, started=started)
    finally:
        if feed is not None:
            print(feed.stop(), file=notes, flush=True)
    result = flown.result
    if result is None:
        assert flown.not_ready is not None
        print_not_ready(flown.not_ready)
        _hold(view)
        return 1
    truth_path = flown.truth_log
    trajectory, whole = truth_segment(truth_path, result, mission.route) if truth_path is not None else (None, None)
    plot = None
    if whole is not None and len(whole) >= 2:
        from sim.world.scene_plot import plot_scene

        plot = plot_scene(mission, log_dir / TRAJECTORY_PLOT_NAME, trajectories=[whole],
                          title=f"{mission.name}: {result.outcome}")
    summary = summarize_flight(mission, result, trajectory, log_dir, "SITL ground truth", {
        "policy": policy_note, "untrained_policy": runtime.untrained, "tlog": str(mission_log.tlog_path),
        "policy_log": str(log_dir / "policy.jsonl"), "truth_log": None if truth_path is None else str(truth_path),
        "plot": None if plot is None else str(plot), "wall_time_s": time.monotonic() - wall_start,
        "after_link_loss": flight.safety.after_link_loss, "scheduler": scheduler, "autopilot": options.autopilot,
        **({"px4_workdir": str(local.px4_workdir)} if px4_note else {})})
    (log_dir / SUMMARY_NAME).write_text(json.dumps(summary, indent=2, default=str), encoding="utf-8")
    print_summary(summary, options.json)
    if record_path is not None:
        _record(log_dir, record_path, notes)
    _hold(view)
    return 0 if summary["success"] else 1


def _start_live_feed(view: ViewTarget | None, log_dir: Path, since_ns: int) -> LiveFeed | None:
    """--view of fly / bridge: open the viewer and start following the log directory (lab.live_recording)."""
    if view is None:
        return None
    from lab.live_recording import LiveFeed
    from lab.recording import APPLICATION_ID, flight_recording_id

    view.open(APPLICATION_ID, flight_recording_id(log_dir))
    assert view.url is not None
    return LiveFeed(log_dir, view.url, since_ns)


def _hold(view: ViewTarget | None) -> None:
    """A web viewer served by this command stays up until Ctrl-C (lab.viewer); then its relay goes."""
    if view is not None:
        view.hold()
        view.close()


def _record_path(args: argparse.Namespace) -> Path | None:
    """--record FILE.rrd, with the recording module imported now (ModuleNotFoundError 'rerun' without [view])."""
    if getattr(args, "record", None) is None:
        return None
    import lab.recording  # noqa: F401

    return Path(args.record)


def _record(log_dir: Path, out_path: Path | None, stream: TextIO, view: ViewTarget | None = None) -> None:
    """Write the flight of `log_dir` as a Rerun recording and/or stream it to `view`, and say so (lab.recording)."""
    from lab.recording import record_flight

    print(record_flight(log_dir, out_path, view).line(), file=stream, flush=True)


def add_view_arguments(parser: argparse.ArgumentParser, what: str) -> None:
    """--view and --view-url (lab.viewer): stream `what` to a Rerun viewer."""
    parser.add_argument("--view", action="store_true",
                        help=f"stream {what} to a Rerun viewer: the native one where there is a display, else the web "
                             f"viewer served here (its address is printed; Ctrl-C ends it); needs the [view] extra "
                             f"(docs/viewer.md)")
    parser.add_argument("--view-url", default=None, metavar="URL",
                        help="stream to the viewer or Rerun relay listening at URL (rerun+http://HOST:PORT/proxy, "
                             "HOST:PORT or PORT) instead; implies --view")


def register_fly(subparsers: argparse._SubParsersAction) -> None:
    """Add `fly` to the `snakefly` command line."""
    fly = subparsers.add_parser("fly", help="start the SITL and fly a mission with the actor (the demo)",
                                description="Start the SITL (fast, lockstep), fly the mission with the actor over "
                                            "MAVLink, print the flight's metrics, write the logs and a top-view "
                                            "plot. See docs/bridge.md.")
    add_common_arguments(fly, policy_required=False)
    fly.add_argument("--speed", type=parse_speed, default=None, metavar="max|N",
                     help="SITL speed: max (default, with lockstep) or N times real time (with --autopilot px4: "
                          "N only, default 1)")
    fly.add_argument("--no-lockstep", action="store_true", help="let the SITL run without waiting for the bridge")
    fly.add_argument("--autopilot", choices=AUTOPILOTS, default="builtin",
                     help="builtin: snakefly's own PX4-like autopilot (default); px4: real PX4 SITL flies the "
                          "vehicle (--px4 DIR or SNAKEFLY_PX4_DIR; docs/px4.md)")
    fly.add_argument("--px4", default=None, metavar="DIR",
                     help="with --autopilot px4: the PX4 SITL build (DIR/bin/px4, DIR/etc; default $SNAKEFLY_PX4_DIR)")
    fly.add_argument("--record", default=None, metavar="FILE.rrd",
                     help="after the flight, write its logs as a Rerun recording (needs the [view] extra; "
                          "docs/viewer.md)")
    add_view_arguments(fly, "the flight live, as its logs grow,")
    fly.set_defaults(func=run_fly)


# ---------------------------------------------------------------------------------------------------
# bridge --view / --record: the lab around the companion computer's command
# ---------------------------------------------------------------------------------------------------


def register_bridge_viewing(bridge: argparse.ArgumentParser) -> None:
    """Give `snakefly bridge` (bridge/cli.py) --record, --view and --view-url, run around its own command.

    The bridge never imports Rerun: the recording (lab.recording) and the live feed (lab.live_recording, a process
    of its own that follows the log directory) are the lab's, wrapped around `run_bridge` here. `python -m
    bridge.cli bridge`, the companion computer's own entry, has none of them.
    """
    bridge.add_argument("--record", default=None, metavar="FILE.rrd",
                        help="after the flight, write its logs as a Rerun recording (needs the [view] extra; "
                             "docs/viewer.md)")
    add_view_arguments(bridge, "the flight live, as its logs grow,")
    run = bridge.get_default("func")
    bridge.set_defaults(func=lambda args: run_bridge_viewing(args, run))


def run_bridge_viewing(args: argparse.Namespace, run: Callable[[argparse.Namespace], int]) -> int:
    """`snakefly bridge ... [--record FILE.rrd] [--view]`: the bridge's command with the lab's recording and feed."""
    record_path = _record_path(args)
    notes = sys.stderr if args.json else sys.stdout
    view = view_target(args, notes)
    if record_path is None and view is None:
        return run(args)
    from bridge.cli import default_log_dir

    if args.log_dir is None:  # chosen here, as the bridge would, so that the feed knows where to look
        args.log_dir = str(default_log_dir(load_mission(args.mission), "bridge"))
    log_dir = Path(args.log_dir)
    log_dir.mkdir(parents=True, exist_ok=True)
    feed = _start_live_feed(view, log_dir, time.time_ns())
    try:
        code = run(args)
    finally:
        if feed is not None:
            print(feed.stop(), file=notes, flush=True)
    if record_path is not None:
        _record(log_dir, record_path, notes)
    _hold(view)
    return code


# ---------------------------------------------------------------------------------------------------
# replay
# ---------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ReplayOptions:
    """`snakefly replay`'s options, typed: a snakefly log directory, or a tlog with its mission."""

    log_dir: Path | None
    """LOG_DIR: a log directory of `snakefly fly` / `snakefly bridge`."""
    tlog: Path | None
    """--tlog: a .tlog recorded by another tool."""
    mission: str | None
    """--mission: with --tlog, the mission flown."""
    policy: str | None
    """--policy: the bundle that flew (LOG_DIR) or whose would-be commands to show (--tlog)."""
    out: Path | None
    """--out: the report folder; None: LOG_DIR/replay or FILE_replay beside the tlog."""
    record: Path | None = None
    """--record: also write the flight (LOG_DIR: lab.recording) or the tlog (lab.tlog_recording) as a recording."""
    ulog: Path | None = None
    """--ulog: a PX4 ULog (lab.ulog_replay), with --mission."""

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> ReplayOptions:
        """The options of a parsed `snakefly replay` command line, checked for what goes together."""
        def path(value: str | None) -> Path | None:
            return None if value is None else Path(value)

        options = cls(path(args.log_dir), path(args.tlog), args.mission, args.policy, path(args.out),
                      path(getattr(args, "record", None)), path(getattr(args, "ulog", None)))
        if [options.log_dir, options.tlog, options.ulog].count(None) != 2:
            raise UserInputError("replay: give one of a LOG_DIR of snakefly fly/bridge, --tlog FILE --mission M or "
                                 "--ulog FILE --mission M")
        if options.ulog is not None:
            if options.mission is None:
                raise UserInputError(f"replay --ulog {options.ulog}: also give --mission NAME_OR_PATH (the scene the "
                                     f"flight was flown in), e.g. --mission ts1")
            if options.record is not None or getattr(args, "view", False) or getattr(args, "view_url", None):
                raise UserInputError("replay --ulog: --record and --view are for LOG_DIR and --tlog")
            return options
        if options.tlog is not None and options.mission is None:
            raise UserInputError(f"replay --tlog {options.tlog}: also give --mission NAME_OR_PATH (the scene the "
                                 f"flight was flown in), e.g. --mission ts1")
        if options.log_dir is not None and options.mission is not None:
            raise UserInputError("replay LOG_DIR: the mission is the one the log recorded; drop --mission (it is "
                                 "for --tlog)")
        return options


def run_replay(args: argparse.Namespace) -> int:
    """`snakefly replay LOG_DIR | --tlog FILE --mission M`: re-run EKF, renderer and actor; write the report.

    Exit code 0: replayed (a snakefly log: every setpoint reproduced within 1e-6); 1: a snakefly log
    whose setpoints were not all reproduced (or that ends before its last step), or a tlog without an
    autopilot's messages; 2: bad input (no such directory, mission, bundle).
    """
    from lab.replay import SETPOINT_TOLERANCE_MPS, replay_log, replay_tlog
    from lab.report import write_log_report, write_tlog_report

    options = ReplayOptions.from_args(args)
    _record_path(args)  # a missing [view] extra is told before the replay runs
    view = view_target(args)  # and a --view-url that nothing answers
    if options.ulog is not None:
        return _replay_ulog(options)
    if options.tlog is not None:
        assert options.mission is not None  # from_args checked it
        mission = load_mission(options.mission)  # MissionError is a UserInputError naming the file and the field
        bundle = load_policy(options.policy) if options.policy is not None else None
        tlog = options.tlog
        out = options.out if options.out is not None else tlog.with_name(f"{tlog.stem}_replay")
        replay = replay_tlog(tlog, mission, bundle)
        report = write_tlog_report(replay, out)
        ok = replay.autopilot is not None  # nothing of a vehicle in the file: say so with exit code 1
        if options.record is not None or view is not None:
            from lab.tlog_recording import record_tlog

            print(record_tlog(tlog, options.record, view, mission, replay).line(), flush=True)
    else:
        assert options.log_dir is not None
        log_dir = options.log_dir
        out = options.out if options.out is not None else log_dir / REPLAY_DIR_NAME
        replay = replay_log(log_dir, options.policy)
        report = write_log_report(replay, out)
        ok = replay.reproduced
        print(f"largest setpoint difference: {replay.max_setpoint_diff_mps:.3g} m/s over {len(replay.steps)} of "
              f"{replay.recorded_steps} steps (tolerance {SETPOINT_TOLERANCE_MPS:g}): "
              f"{'reproduced' if ok else 'NOT reproduced'}")
        if options.record is not None or view is not None:
            _record(log_dir, options.record, sys.stdout, view)
    for line in report.lines:
        print(line)
    if report.metrics is not None:
        m = report.metrics
        print(f"metrics ({report.metrics_source}): success {m.success}, collided {m.collided}, avg acceleration "
              f"{m.avg_acceleration_mps2:.4g} m/s^2, avg curvature {m.avg_curvature_per_m:.4g} 1/m, CAC "
              f"{m.cac_percent:.4g} %")
        if not math.isnan(m.mean_setpoint_change_mps):
            print(f"setpoints (bridge's policy log): change per step mean {m.mean_setpoint_change_mps:.4g} m/s, p95 "
                  f"{m.p95_setpoint_change_mps:.4g} m/s, lateral power above 1 Hz "
                  f"{m.lateral_power_above_1hz:.4g}")
    print(f"report: {report.files['report']}")
    _hold(view)
    return 0 if ok else 1


def _replay_ulog(options: ReplayOptions) -> int:
    """`snakefly replay --ulog FILE --mission M`: PX4's own log of a flight, its metrics and plots (lab.ulog_replay)."""
    from lab.ulog_replay import read_ulog, write_ulog_report

    assert options.ulog is not None and options.mission is not None
    mission = load_mission(options.mission)
    out = options.out if options.out is not None else options.ulog.with_name(f"{options.ulog.stem}_replay")
    report = write_ulog_report(read_ulog(options.ulog, mission), out)
    for line in report.lines:
        print(line)
    if report.metrics is not None:
        m = report.metrics
        print(f"metrics ({report.metrics_source}): success {m.success}, collided {m.collided}, avg acceleration "
              f"{m.avg_acceleration_mps2:.4g} m/s^2, avg curvature {m.avg_curvature_per_m:.4g} 1/m, CAC "
              f"{m.cac_percent:.4g} %, setpoint change per logged setpoint mean {m.mean_setpoint_change_mps:.4g} m/s")
    print(f"report: {report.files['report']}")
    return 0 if report.metrics is not None else 1


def register_replay(subparsers: argparse._SubParsersAction) -> None:
    """Add `replay` to the `snakefly` command line."""
    p = subparsers.add_parser("replay", help="replay a flight's log: recompute setpoints and metrics, write a report",
                              description="Re-run the EKF, the depth renderer and the actor on a flight's recorded "
                                          "messages, compare the setpoints with the ones sent (largest difference), "
                                          "recompute the metrics and write a report folder with plots. With --tlog, "
                                          "replay a .tlog of another tool (MAVProxy, QGroundControl, PX4). See "
                                          "docs/replay.md.")
    p.add_argument("log_dir", nargs="?", default=None, metavar="LOG_DIR",
                   help="log directory of snakefly fly / snakefly bridge (its --log-dir)")
    p.add_argument("-o", "--out", default=None, metavar="REPORT_DIR",
                   help="report folder (default LOG_DIR/replay, or FILE_replay next to the --tlog)")
    p.add_argument("--tlog", default=None, metavar="FILE", help="a .tlog recorded by another tool")
    p.add_argument("--ulog", default=None, metavar="FILE",
                   help="a PX4 ULog (.ulg; snakefly fly --autopilot px4 leaves it in LOG_DIR/px4_*/log/): the "
                        "setpoints PX4 received, its estimate, the path, the metrics (needs the [px4] extra)")
    p.add_argument("--mission", default=None, metavar="NAME_OR_PATH", help="with --tlog or --ulog: the mission flown")
    p.add_argument("--policy", default=None, metavar="FILE",
                   help="with LOG_DIR: the bundle that flew, if it is no longer where the log says; with --tlog: "
                        "the actor whose would-be commands to show")
    p.add_argument("--record", default=None, metavar="FILE.rrd",
                   help="also write the flight (LOG_DIR) or what the tlog holds (--tlog) as a Rerun recording "
                        "(needs the [view] extra; docs/viewer.md)")
    add_view_arguments(p, "the flight (or the tlog)")
    p.set_defaults(func=run_replay)


# ---------------------------------------------------------------------------------------------------
# view
# ---------------------------------------------------------------------------------------------------


def run_view(args: argparse.Namespace) -> int:
    """`snakefly view FILE.rrd`: open a recording in Rerun's viewer, or say how to without a display.

    Exit code 2: no such file; without the [view] extra, one line naming it (snakefly.cli).
    """
    import importlib.util
    import os
    import subprocess

    if importlib.util.find_spec("rerun") is None:  # the viewer comes with the [view] extra's rerun-sdk
        raise ModuleNotFoundError("No module named 'rerun'", name="rerun")
    path = Path(args.file)
    if not path.is_file():
        raise UserInputError(f"view: {path}: no such recording; make one with snakefly fly/replay ... --record "
                             f"{path.name}")
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        print(f"no display here: open it with `rerun {path}` on a machine with a display, or serve it to a "
              f"browser with `rerun --web-viewer {path}`")
        return 0
    # The viewer ships with the rerun-sdk wheel; run through this interpreter so the venv's copy is used.
    return subprocess.call([sys.executable, "-m", "rerun", str(path)])


def register_view(subparsers: argparse._SubParsersAction) -> None:
    """Add `view` to the `snakefly` command line."""
    p = subparsers.add_parser("view", help="open a flight's Rerun recording (.rrd) in the viewer",
                              description="Open a recording written by --record of snakefly fly / replay in "
                                          "Rerun's viewer; without a display, print how to open it. Needs the "
                                          "[view] extra. See docs/viewer.md.")
    p.add_argument("file", metavar="FILE.rrd", help="the recording")
    p.set_defaults(func=run_view)


# ---------------------------------------------------------------------------------------------------
# The full-pipeline evaluation's hooks into `snakefly evaluate`
# ---------------------------------------------------------------------------------------------------


def evaluate_full_command(args: argparse.Namespace) -> int:
    """`snakefly evaluate --pipeline full`: seeded trials through SITL + MAVLink + bridge (lab.evaluate_full).

    Reads the `snakefly evaluate` options policy, mission (list), trials, seed, json, and, when the
    parser has them, workers, out, trial_timeout_s (see `register_evaluate_full_options`).
    """
    from lab.evaluate_full import run_command

    if getattr(args, "autopilot", "builtin") == "px4":  # a missing PX4 build is told before any trial (exit code 2)
        from sim.px4.build import find_px4_build

        args.px4 = str(find_px4_build(args.px4).root)
    return run_command(args)


def register_evaluate_full_options(parser: argparse.ArgumentParser) -> None:
    """The options only the full pipeline uses, for `snakefly evaluate` (the top level hooks them in), and the env
    pipeline's recorder of `--view-trial N --record FILE.rrd` (the options themselves are policy/cli.py's)."""
    from lab.evaluate_env import cluster_env_trials
    from lab.evaluate_full import add_full_pipeline_arguments

    add_full_pipeline_arguments(parser)  # --cluster (lab/cluster.py) among them, for both pipelines
    parser.set_defaults(env_trial_recorder=load_env_trial_recorder, env_trials_elsewhere=cluster_env_trials)


def load_env_trial_recorder(args: argparse.Namespace) -> Callable[..., str]:
    """The env pipeline's recorder (lab.env_recording) for the command's --record / --view, imported and checked now
    (before any trial): ModuleNotFoundError 'rerun' without [view], UserInputError for a --view-url that nothing
    answers. It returns the line `evaluate` prints; a web viewer it serves stays up until Ctrl-C first."""
    from functools import partial

    from lab.env_recording import record_env_trial_line

    view = view_target(args, sys.stderr if args.json else sys.stdout)
    return partial(record_env_trial_line, view=view)


# ---------------------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------------------


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `fly`, `replay` and `view` (for `python -m lab.cli`; `snakefly` registers them around `bridge`)."""
    register_fly(subparsers)
    register_replay(subparsers)
    register_view(subparsers)


def main(argv: list[str] | None = None) -> int:
    """`python -m lab.cli fly|replay|view ...`: the same commands without the snakefly entry point."""
    return module_main("python -m lab.cli", register, argv)


if __name__ == "__main__":
    sys.exit(main())
