"""`snakefly sitl` and `python -m sim.sitl`: the SITL process's command line and its console.

The options (PX4 SITL's ports and defaults) become a `SitlConfig`; `run_command` builds the `SitlRunner`,
prints where each link listens, READY_LINE once the sockets are bound, every status text of the autopilot as
one console line with its simulated time (as PX4's shell does), and the link counters when it stops on
Ctrl-C or SIGTERM. `register` adds the sub-command to `snakefly` (snakefly/cli.py); `main` is the entry point
of `python -m sim.sitl` (sim/sitl/__main__.py).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import math
import signal
import sys
from collections.abc import Sequence
from pathlib import Path

from sim.errors import UserInputError, run_command_line
from sim.mavlink.instance import (
    PX4_GCS_LOCAL_PORT,
    PX4_GCS_REMOTE_PORT,
    PX4_OFFBOARD_LOCAL_PORT,
    PX4_OFFBOARD_REMOTE_PORT,
)
from sim.sitl.runner import READY_LINE, LockstepConfig, SitlConfig, SitlRunner
from sim.timebase import parse_speed
from sim.vehicle.faults import Fault, parse_fault

log = logging.getLogger(__name__)


def _noise(text: str) -> float:
    if text.strip().lower() in ("none", "off", "0"):
        return 0.0
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (value >= 0.0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"expected a scale >= 0 (1 = default noise) or 'none', got {text!r}")
    return value


def _fault(text: str) -> Fault:
    try:
        return parse_fault(text)
    except UserInputError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _port(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = -1
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"expected a UDP port 0..65535 (0 = any free port), got {text!r}")
    return value


def _param(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    try:
        number = float(value)
    except ValueError:
        number = math.nan
    if not sep or not name or not math.isfinite(number):
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE with a PX4 parameter name and a number, "
                                         f"e.g. COM_OF_LOSS_T=0.5; got {text!r}")
    return name.strip().upper(), number


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of `snakefly sitl` (shared with `python -m sim.sitl`)."""
    p.add_argument("--mission", default="train", metavar="NAME_OR_PATH",
                   help="bundled mission name (train, ts1, ...) or mission YAML file (default train)")
    p.add_argument("--speed", type=parse_speed, default=1.0, metavar="N|max",
                   help="simulated seconds per wall second: 1 = real time (default), N = N times, "
                        "max = as fast as possible")
    p.add_argument("--seed", type=int, default=0, help="seed of the sensor noise (default 0)")
    p.add_argument("--noise", type=_noise, default=1.0, metavar="SCALE|none",
                   help="scale of sensor noise and biases, 1 = default, none = perfect sensors")
    p.add_argument("--param", type=_param, action="append", default=[], metavar="NAME=VALUE",
                   help="set a PX4 parameter at boot (repeatable), e.g. --param COM_OF_LOSS_T=0.5")
    p.add_argument("--log", type=Path, default=None, metavar="DIR",
                   help="write the ground-truth log of the flight into DIR")
    p.add_argument("--lockstep", action="store_true",
                   help="hold the simulation at every lockstep period until the offboard client answers "
                        "(see docs/sitl.md); makes seeded flights repeatable")
    p.add_argument("--lockstep-period", type=float, default=LockstepConfig.period_s, metavar="S",
                   help=f"lockstep period in simulated seconds (default {LockstepConfig.period_s})")
    p.add_argument("--lockstep-timeout", type=float, default=LockstepConfig.timeout_s, metavar="S",
                   help="wall seconds without an answer after which the client counts as gone and "
                        f"simulated time runs on (default {LockstepConfig.timeout_s})")
    p.add_argument("--offboard-port", type=_port, default=PX4_OFFBOARD_LOCAL_PORT, metavar="PORT",
                   help=f"local UDP port of the offboard-API link (default {PX4_OFFBOARD_LOCAL_PORT})")
    p.add_argument("--offboard-remote-port", type=_port, default=PX4_OFFBOARD_REMOTE_PORT, metavar="PORT",
                   help=f"where the offboard link sends until a client speaks (default {PX4_OFFBOARD_REMOTE_PORT})")
    p.add_argument("--gcs-port", type=_port, default=PX4_GCS_LOCAL_PORT, metavar="PORT",
                   help=f"local UDP port of the ground-station link (default {PX4_GCS_LOCAL_PORT})")
    p.add_argument("--gcs-remote-port", type=_port, default=PX4_GCS_REMOTE_PORT, metavar="PORT",
                   help=f"where the ground-station link sends until a client speaks (default {PX4_GCS_REMOTE_PORT})")
    p.add_argument("--no-gcs", action="store_true", help="open the offboard link only")
    p.add_argument("--bind", default="127.0.0.1", metavar="HOST",
                   help="address to bind the links to (default 127.0.0.1; 0.0.0.0 for other machines)")
    p.add_argument("--remote-host", default="127.0.0.1", metavar="HOST",
                   help="host the links send to until a client speaks (default 127.0.0.1)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after this many simulated seconds (default: run until Ctrl-C)")
    p.add_argument("--signing-key", type=Path, default=None, metavar="FILE",
                   help="MAVLink 2 signing key (make one with `snakefly keygen FILE`): every link signs what it "
                        "sends and rejects unsigned and wrongly signed packets (docs/reliability.md)")
    p.add_argument("--signing-state-dir", type=Path, default=None, metavar="DIR",
                   help="folder of the signing timestamp files, one per link (default: the key's folder)")
    p.add_argument("--fault", type=_fault, action="append", default=[], metavar="KIND@START[+DUR][:MAG[:AXIS]]",
                   help="inject a sensor fault at a simulated time (repeatable): gps_jump@20s:50m, "
                        "gps_jump@20s+3s:50m:e, gps_loss@20s+5s, imu_bias@20s:0.5mps2:x (docs/reliability.md)")
    from sim.px4.cli import add_px4_arguments

    add_px4_arguments(p)  # --autopilot builtin|px4, --px4 DIR (docs/px4.md)


def config_from_args(args: argparse.Namespace) -> SitlConfig:
    """A SitlConfig of parsed `snakefly sitl` arguments; a value the configs refuse is a UserInputError that
    names the option."""
    if args.lockstep:
        for option, value, example in (("--lockstep-period", args.lockstep_period, LockstepConfig.period_s),
                                       ("--lockstep-timeout", args.lockstep_timeout, LockstepConfig.timeout_s)):
            if not (value > 0 and math.isfinite(value)):
                raise UserInputError(f"{option} {value!r}: give a positive number of seconds (e.g. {option} "
                                     f"{example})")
    if args.duration is not None and not (args.duration > 0 and math.isfinite(args.duration)):
        raise UserInputError(f"--duration {args.duration}: give a positive number of simulated seconds")
    try:
        lockstep = LockstepConfig(args.lockstep_period, args.lockstep_timeout) if args.lockstep else None
        return SitlConfig(
            mission=args.mission, speed=args.speed, seed=args.seed, noise_scale=args.noise,
            params=dict(args.param), log_dir=args.log, lockstep=lockstep,
            offboard_local_port=args.offboard_port, offboard_remote_port=args.offboard_remote_port,
            gcs_local_port=None if args.no_gcs else args.gcs_port, gcs_remote_port=args.gcs_remote_port,
            bind_host=args.bind, remote_host=args.remote_host, duration_s=args.duration,
            signing_key=args.signing_key, signing_state_dir=args.signing_state_dir, faults=tuple(args.fault))
    except ValueError as exc:  # argparse checked each option; this is what the configs check together
        raise UserInputError(str(exc)) from None


CLI_DESCRIPTION = ("Run the JSBSim quadrotor with its PX4-like autopilot behind PX4 SITL's two MAVLink links "
                   "(offboard API 14580 -> 14540, ground station 18570 -> 14550). Stop with Ctrl-C. "
                   "See docs/sitl.md.")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `sitl` to the `snakefly` command line."""
    p = subparsers.add_parser("sitl", help="run the simulated PX4 quadrotor on PX4 SITL's MAVLink ports",
                              description=CLI_DESCRIPTION)
    add_arguments(p)
    p.set_defaults(func=run_command)


def console_line(time_s: float, severity: int, text: str) -> str:
    """A status text as one line of the SITL's console: `[  12.340 s] CRITICAL Crash detected: ...`, with the
    simulated time and the MAV_SEVERITY's name (docs/sitl.md, "Console")."""
    from sim.autopilot.stack import Severity

    name = Severity(severity).name if 0 <= severity <= 7 else str(severity)
    return f"[{time_s:8.3f} s] {name:<8} {text}"


def _print_console_line(time_s: float, severity: int, text: str) -> None:
    """The console's status listener: print and flush at once; a closed stdout (its reader gone) never stops
    the flight."""
    with contextlib.suppress(OSError, ValueError):
        print(console_line(time_s, severity, text), flush=True)


def run_command(args: argparse.Namespace) -> int:
    """`snakefly sitl`: build, print where it listens, run until Ctrl-C / SIGTERM, close the truth log.

    The console: every status text of the autopilot (arming, disarming and why, modes, failsafes, the
    geofence, crashes and what was hit, take-off, landing) is printed as it is said, one flushed line each
    (a parent such as `SitlProcess` reads them through a pipe).
    """
    if getattr(args, "autopilot", "builtin") == "px4":
        from sim.px4.cli import run_px4_command

        return run_px4_command(args)
    config = config_from_args(args)
    runner = SitlRunner(config)
    runner.autopilot.status_listener = _print_console_line
    previous = {}

    def _on_signal(signum: int, frame: object) -> None:
        runner.request_stop()

    for sig in (signal.SIGINT, signal.SIGTERM):
        previous[sig] = signal.signal(sig, _on_signal)
    try:
        speed = "max" if math.isinf(config.speed) else f"{config.speed:g}x"
        lock = (f", lockstep every {config.lockstep.period_s:g} s (timeout {config.lockstep.timeout_s:g} s)"
                if config.lockstep else "")
        signing = f", MAVLink signing with {config.signing_key}" if config.signing_key is not None else ""
        print(f"snakefly sitl: mission {config.mission}, speed {speed}, seed {config.seed}, "
              f"noise {config.noise_scale:g}{lock}{signing}")
        for fault in config.faults:
            print(f"  fault: {fault.describe()}")
        for line in runner.describe():
            print(line)
        if runner.truth_log_path is not None:
            print(f"  truth log: {runner.truth_log_path}")
        print(f"  flight code ready in {runner.warm_up_s:.2f} s (numba kernels compiled, or loaded from their cache)")
        print(READY_LINE, flush=True)
        stats = runner.run()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        runner.close()
    counters = runner.endpoint.counters()
    print(f"snakefly sitl: stopped at t = {stats.sim_time_s:.2f} s simulated after {stats.wall_time_s:.2f} s "
          f"({stats.realtime_factor:.1f}x), overruns {stats.overruns}, lockstep timeouts {stats.lockstep_timeouts}")
    print("  link counters: " + ", ".join(f"{k} {v}" for k, v in counters.items() if v), flush=True)
    log.info("SITL stopped: %s; counters %s", stats, counters)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """`python -m sim.sitl`: the same options as `snakefly sitl`."""
    parser = argparse.ArgumentParser(prog="python -m sim.sitl", description=CLI_DESCRIPTION)
    add_arguments(parser)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    return run_command_line(lambda: run_command(args), prog="snakefly sitl")


if __name__ == "__main__":
    sys.exit(main())
