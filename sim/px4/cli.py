"""`snakefly sitl --autopilot px4 [--px4 DIR]`: real PX4 SITL flies snakefly's vehicle and world.

snakefly serves PX4's simulator link (`sim.px4.simulator`), starts the PX4 binary in a fresh working
directory (`sim.px4.process`), prints READY_LINE once PX4 is connected, and steps in lockstep until Ctrl-C,
SIGTERM or --duration. PX4's own MAVLink links are the vehicle's (offboard API 14580 -> 14540, ground station
18570 -> 14550, + instance); snakefly's console shows PX4's status texts with their simulated time.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import re
import shutil
import signal
import tempfile
import time
from pathlib import Path

from sim.errors import UserInputError
from sim.mavlink.instance import (
    PX4_GCS_LOCAL_PORT,
    PX4_GCS_REMOTE_PORT,
    PX4_OFFBOARD_LOCAL_PORT,
    PX4_OFFBOARD_REMOTE_PORT,
)
from sim.px4.build import find_px4_build
from sim.px4.process import Px4Process, instance_in_use
from sim.px4.simulator import Px4LinkError, Px4SimConfig, Px4Simulator, px4_vehicle_params

AUTOPILOTS = ("builtin", "px4")
_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_CONSOLE_LEVELS = ("INFO", "WARN", "ERROR", "PANIC")


def add_px4_arguments(p: argparse.ArgumentParser) -> None:
    """`--autopilot`, `--px4`, `--px4-instance`, `--px4-workdir` (added to `snakefly sitl`)."""
    p.add_argument("--autopilot", choices=AUTOPILOTS, default="builtin",
                   help="builtin: snakefly's own PX4-like autopilot (default); px4: real PX4 SITL flies the "
                        "vehicle (--px4 DIR or SNAKEFLY_PX4_DIR; docs/px4.md)")
    p.add_argument("--px4", default=None, metavar="DIR",
                   help="with --autopilot px4: the PX4 SITL build (DIR/bin/px4, DIR/etc; default $SNAKEFLY_PX4_DIR)")
    p.add_argument("--px4-instance", type=int, default=0, metavar="N",
                   help="with --autopilot px4: PX4 instance 0..9 (simulator TCP 4560+N, MAVLink ports +N)")
    p.add_argument("--px4-workdir", type=Path, default=None, metavar="DIR",
                   help="with --autopilot px4: PX4's working directory (parameters, ULog files); default: "
                        "a fresh one under --log DIR, else a temporary one removed at exit")


def _print_status(time_s: float, severity: int, text: str) -> None:
    """snakefly's own status texts (a crash) as `snakefly sitl`'s console prints them (sim.sitl.cli)."""
    from sim.autopilot.mavlink_log import Severity

    name = Severity(severity).name if 0 <= severity <= 7 else str(severity)
    with contextlib.suppress(OSError, ValueError):
        print(f"[{time_s:8.3f} s] {name:<8} {text}", flush=True)


def _refuse_builtin_only_options(args: argparse.Namespace) -> None:
    """Options of the built-in autopilot's links that do not exist with real PX4 (its ports are its own)."""
    given = []
    if args.lockstep:
        given.append("--lockstep (PX4 always runs in lockstep with its simulator)")
    if args.signing_key is not None:
        given.append("--signing-key")
    if args.no_gcs:
        given.append("--no-gcs")
    defaults = {"offboard_port": PX4_OFFBOARD_LOCAL_PORT, "offboard_remote_port": PX4_OFFBOARD_REMOTE_PORT,
                "gcs_port": PX4_GCS_LOCAL_PORT, "gcs_remote_port": PX4_GCS_REMOTE_PORT}
    for name, default in defaults.items():
        if getattr(args, name) != default:
            given.append("--" + name.replace("_", "-") + " (PX4's ports follow --px4-instance)")
    if args.bind != "127.0.0.1" or args.remote_host != "127.0.0.1":
        given.append("--bind/--remote-host (set PX4's MAV_{i}_BROADCAST with --param instead)")
    if given:
        raise UserInputError("with --autopilot px4 these options do not apply: " + "; ".join(given))


def run_px4_command(args: argparse.Namespace) -> int:
    """`snakefly sitl --autopilot px4`: serve the simulator link, start PX4, step until stopped."""
    from sim.sitl.runner import READY_LINE
    from sim.warmup import warm_up_flight_kernels

    _refuse_builtin_only_options(args)
    build = find_px4_build(args.px4)
    if args.duration is not None and not (args.duration > 0 and math.isfinite(args.duration)):
        raise UserInputError(f"--duration {args.duration}: give a positive number of simulated seconds")
    config = Px4SimConfig(mission=args.mission, seed=args.seed, noise_scale=args.noise, speed=args.speed,
                          instance=args.px4_instance, log_dir=args.log, duration_s=args.duration,
                          faults=tuple(args.fault))
    busy = instance_in_use(config.instance)
    if busy is not None:
        raise UserInputError(f"--px4-instance {config.instance}: {busy}; use another instance")
    params = px4_vehicle_params()
    params.update(dict(args.param))
    warm_up_s = warm_up_flight_kernels()
    sim = Px4Simulator(config, status_listener=_print_status)
    remove_workdir = False
    if args.px4_workdir is not None:
        workdir = Path(args.px4_workdir)
        if workdir.exists() and any(workdir.iterdir()):
            sim.close()
            raise UserInputError(f"--px4-workdir {workdir}: not empty; PX4 needs a fresh working directory "
                                 f"(its parameters persist there)")
    elif args.log is not None:
        workdir = Path(args.log) / f"px4_{time.strftime('%Y%m%d-%H%M%S')}_i{config.instance}"
    else:
        workdir = Path(tempfile.mkdtemp(prefix="snakefly-px4-"))
        remove_workdir = True

    def _px4_line(line: str) -> None:
        """PX4's console lines (its module messages, as PX4's pxh shell shows them) with the simulated time."""
        text = _ANSI.sub("", line).strip()
        if text.startswith(_CONSOLE_LEVELS):
            with contextlib.suppress(OSError, ValueError):
                print(f"[{sim.time_s:8.3f} s] PX4      {text}", flush=True)

    px4 = Px4Process(build, workdir, instance=config.instance, params=params, on_line=_px4_line)
    previous = {}

    def _on_signal(signum: int, frame: object) -> None:
        sim.request_stop()

    for sig in (signal.SIGINT, signal.SIGTERM):
        previous[sig] = signal.signal(sig, _on_signal)
    code = 0
    try:
        speed = "max" if math.isinf(config.speed) else f"{config.speed:g}x"
        print(f"snakefly sitl: mission {config.mission}, speed {speed}, seed {config.seed}, noise "
              f"{config.noise_scale:g}, autopilot: real PX4 ({build.root})")
        for fault in config.faults:
            print(f"  fault: {fault.describe()}")
        print(f"  PX4 working directory: {workdir}" + (" (removed at exit)" if remove_workdir else ""))
        print("  PX4 parameters: " + " ".join(f"{k}={v:g}" for k, v in params.items()))
        px4.start()

        def _alive() -> str | None:
            rc = px4.exit_code()
            return None if rc is None else f"PX4 exited with code {rc} before connecting:\n{px4.log_tail()}"

        sim.wait_for_px4(_alive)
        print(f"  PX4 pid {px4.pid} connected; console log {px4.log_path}")
        for line in sim.describe():
            print(line)
        if sim.truth_log_path is not None:
            print(f"  truth log: {sim.truth_log_path}")
        print(f"  flight code ready in {warm_up_s:.2f} s")
        print(READY_LINE, flush=True)
        try:
            stats = sim.run()
        except Px4LinkError as exc:
            rc = px4.exit_code()
            print(f"snakefly sitl: PX4 went away ({exc}; exit code {rc}):\n{px4.log_tail()}", flush=True)
            stats = sim.stats
            code = 1
    except Px4LinkError as exc:
        raise UserInputError(f"real PX4 did not start: {exc}") from None
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        px4.stop()
        sim.close()
        if remove_workdir:
            shutil.rmtree(workdir, ignore_errors=True)
    print(f"snakefly sitl: stopped at t = {stats.sim_time_s:.2f} s simulated after {stats.wall_time_s:.2f} s "
          f"({stats.realtime_factor:.1f}x), overruns {stats.overruns}; PX4 answered {stats.answered_steps} steps, "
          f"missed {stats.unanswered_steps} after its first answer"
          + (f" (at t = {', '.join(f'{t:.3f}' for t in stats.unanswered_at_s)} s)" if stats.unanswered_at_s else ""),
          flush=True)
    return code
