"""One mission flown by the bridge against a SITL started on this machine.

    local = LocalSitlFlight(LocalSitlConfig(mission="ts1", log_dir=log_dir, seed=3))
    flight = MissionFlight(local.connection, mission, runtime, depth, mission_log)
    flown = local.fly(flight)
    flown.result, flown.sitl_output, flown.truth_log

`snakefly fly`, each trial of the full-pipeline evaluation and benchmarks/bridge.py fly this way. The
SITL's command line is built in one place, `sitl_arguments`, from a `LocalSitlConfig`. `fly` runs the
steps in the order every local flight needs: the bridge's link is opened (bound to its UDP port) before
the SITL starts, so the SITL's first HEARTBEAT finds it listening; the SITL starts (a fresh
`python -m sim.sitl` child, or whatever the `launcher` makes, e.g. a `lab.sitl_fork.ForkedSitl`); the
bridge flies its checklist (`bridge.sequence.MissionFlight`); then, whatever happened, the flight's logs
are closed, the SITL is stopped and its console kept.

With `LocalSitlConfig.autopilot = "px4"` the SITL is real PX4 SITL on snakefly's vehicle (`python -m sim.sitl
--autopilot px4`, sim/px4, docs/px4.md) on a free PX4 instance N, claimed for the flight (`claim_px4_instance`),
and the bridge listens where PX4's offboard link sends: UDP 14540 + N. PX4 steps in lockstep with its simulator
only, never with the bridge, so it runs at a finite `speed` (1: real time, as a vehicle flies) and the bridge
has to keep up as it would on a drone.
"""

from __future__ import annotations

import contextlib
import fcntl
import math
import os
import socket
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from bridge.flight_result import FlightResult
from bridge.sequence import MissionFlight, PreflightError
from lab.truth import truth_log_from_output
from sim.errors import UserInputError
from sim.mavlink.signing import SigningSetup

SITL_OUTPUT_NAME = "sitl_output.txt"
PX4_WORKDIR_LINE = "PX4 working directory:"
"""How `snakefly sitl --autopilot px4` names PX4's working directory on its console."""
"""The SITL's console, in the flight's log directory."""
LOCALHOST = "127.0.0.1"
AUTOPILOTS = ("builtin", "px4")
"""`LocalSitlConfig.autopilot`: snakefly's built-in PX4-like autopilot, or real PX4 SITL."""
PX4_CLAIM_PATH = "/tmp/snakefly_px4_claim-{instance}"
"""The lock file a local flight holds while it uses a PX4 instance (so two flights never pick the same one)."""


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that is free now (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((LOCALHOST, 0))
        return int(s.getsockname()[1])


@dataclass(frozen=True)
class LocalSitlConfig:
    """What the local SITL is started with (its command line: `sitl_arguments`)."""

    mission: str | Path
    """The mission as the SITL's --mission takes it: a bundled name or a YAML path."""
    log_dir: Path
    """Where the SITL writes its ground-truth log (--log, made absolute); also searched for it afterwards."""
    bridge_port: int | None = None
    """The UDP port on 127.0.0.1 the bridge listens on and the SITL's offboard link sends to
    (--offboard-remote-port); None: `LocalSitlFlight` picks a free one."""
    sitl_port: int = 0
    """The SITL's own offboard port (--offboard-port; 0: any free one). Its GCS link stays shut (--no-gcs)."""
    speed: float = math.inf
    """--speed: times real time, math.inf for max."""
    lockstep: bool = True
    lockstep_timeout_s: float | None = None
    """--lockstep-timeout in wall seconds (with lockstep); None: the SITL's own default."""
    seed: int = 0
    """--seed: the SITL's sensor-noise seed."""
    signing: SigningSetup | None = None
    """MAVLink 2 signing: the SITL gets the same key (and signing-state folder) as the bridge."""
    autopilot: str = "builtin"
    """"builtin" (snakefly's autopilot) or "px4" (real PX4 SITL; then bridge_port is PX4's 14540 + instance,
    sitl_port, lockstep and signing do not apply, and speed must be finite)."""
    px4_dir: str | None = None
    """With px4: the PX4 SITL build (`--px4 DIR`); None: $SNAKEFLY_PX4_DIR."""
    px4_instance: int | None = None
    """With px4: the PX4 instance (0..9); None: `LocalSitlFlight` claims a free one."""

    def __post_init__(self) -> None:
        if self.autopilot not in AUTOPILOTS:
            raise UserInputError(f"--autopilot {self.autopilot!r}: give one of {', '.join(AUTOPILOTS)}")
        if self.autopilot == "px4":
            if not (math.isfinite(self.speed) and self.speed > 0):
                raise UserInputError("--speed max with --autopilot px4: real PX4 steps in lockstep with its simulator, "
                                     "not with the bridge, so the bridge must keep up with it; give --speed N "
                                     "(default 1, real time)")
            if self.signing is not None:
                raise UserInputError("--signing-key with --autopilot px4: PX4's signing is set up over MAVLink "
                                     "(SETUP_SIGNING), which snakefly does not do yet; fly real PX4 unsigned")


def sitl_arguments(config: LocalSitlConfig) -> list[str]:
    """The `python -m sim.sitl` arguments of a local flight (the one place they are written)."""
    if config.bridge_port is None:
        raise ValueError("LocalSitlConfig.bridge_port is not chosen yet (LocalSitlFlight picks a free one)")
    if config.autopilot == "px4":
        return px4_sitl_arguments(config)
    args = ["--mission", str(config.mission), "--speed", "max" if math.isinf(config.speed) else repr(config.speed)]
    if config.lockstep:
        args.append("--lockstep")
        if config.lockstep_timeout_s is not None:
            args += ["--lockstep-timeout", repr(config.lockstep_timeout_s)]
    args += ["--seed", str(int(config.seed)), "--log", str(Path(config.log_dir).resolve()),
             "--offboard-port", str(int(config.sitl_port)), "--offboard-remote-port", str(int(config.bridge_port)),
             "--no-gcs"]
    if config.signing is not None:
        args += ["--signing-key", str(Path(config.signing.key_path).resolve())]
        if config.signing.state_dir is not None:
            args += ["--signing-state-dir", str(Path(config.signing.state_dir).resolve())]
    return args


def px4_sitl_arguments(config: LocalSitlConfig) -> list[str]:
    """The `python -m sim.sitl --autopilot px4` arguments of a local flight on real PX4 (docs/px4.md). PX4's
    working directory (parameters, its ULog files under log/) goes under the log dir."""
    if config.px4_instance is None:
        raise ValueError("LocalSitlConfig.px4_instance is not chosen yet (LocalSitlFlight claims a free one)")
    args = ["--autopilot", "px4", "--px4-instance", str(int(config.px4_instance))]
    if config.px4_dir is not None:
        args += ["--px4", str(Path(config.px4_dir).resolve())]
    args += ["--mission", str(config.mission), "--speed", repr(config.speed), "--seed", str(int(config.seed)),
             "--log", str(Path(config.log_dir).resolve())]
    return args


def _udp_port_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind((LOCALHOST, port))
        except OSError:
            return False
    return True


def claim_px4_instance(first: int = 0) -> tuple[int, int]:
    """A PX4 instance that nothing on this machine uses (`sim.px4.process.instance_in_use`, and the bridge's port
    14540 + N free), claimed with an exclusive lock on PX4_CLAIM_PATH: (instance, the lock's file descriptor; close
    it to release). UserInputError when all of first..9 are taken."""
    from sim.px4.process import MAX_INSTANCE, instance_in_use, px4_ports

    for instance in range(first, MAX_INSTANCE + 1):
        fd = os.open(PX4_CLAIM_PATH.format(instance=instance), os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            continue
        if instance_in_use(instance) is None and _udp_port_free(px4_ports(instance)["offboard_remote"]):
            return instance, fd
        os.close(fd)
    raise UserInputError(f"every PX4 SITL instance {first}..{MAX_INSTANCE} is in use on this machine: stop a PX4 "
                         f"SITL (or a flight) first")


@dataclass
class LocalFlightResult:
    """What a local flight left: the bridge's result, the SITL's console and its truth log."""

    result: FlightResult | None
    """The bridge's FlightResult; None when the vehicle never became ready (nothing armed: `not_ready`)."""
    not_ready: PreflightError | None
    sitl_output: list[str]
    """The SITL's console lines."""
    truth_log: Path | None
    """The SITL's ground-truth log (the one it announced, else the newest CSV in the log dir)."""
    sitl_args: list[str]


SitlLauncher = Callable[[list[str]], Any]
"""Makes a SITL (not started) from its arguments: an object with `start()`, `stop(timeout_s)`, `output`, `args`."""


class LocalSitlFlight:
    """A local SITL and the bridge flying one mission against it (module docstring).

    The SITL object is made (not started) here, so that `sitl.args` can be logged before the flight:
    by default a fresh `sim.sitl.runner.SitlProcess` (in a session of its own with `new_session`, so that the
    terminal's Ctrl-C reaches only the bridge, which then holds and lands the vehicle while the SITL keeps
    flying it); `launcher` makes another kind (a forked SITL). `output_path`: where the SITL's console is
    written once it was launched. With `start_failure_is_user_error`, a SITL that does not start is a
    UserInputError ("the SITL did not start: ...", exit code 2 for a command); else its RuntimeError.
    """

    def __init__(self, config: LocalSitlConfig, *, launcher: SitlLauncher | None = None, new_session: bool = True,
                 startup_timeout_s: float = 60.0, stop_timeout_s: float = 15.0, output_path: Path | None = None,
                 start_failure_is_user_error: bool = True) -> None:
        self._px4_claim: int | None = None
        if config.autopilot == "px4":
            from sim.px4.build import find_px4_build
            from sim.px4.process import px4_ports

            build = find_px4_build(config.px4_dir)  # a missing or incomplete build: UserInputError, before anything
            instance = config.px4_instance
            if instance is None:
                instance, self._px4_claim = claim_px4_instance()
            config = replace(config, px4_dir=str(build.root), px4_instance=instance,
                             bridge_port=px4_ports(instance)["offboard_remote"])
        elif config.bridge_port is None:
            config = replace(config, bridge_port=free_udp_port())
        self.config = config
        self.sitl_args = sitl_arguments(config)
        if launcher is None:
            from sim.sitl.runner import SitlProcess  # the SITL runs in its own process; this one only starts it

            self.sitl = SitlProcess(self.sitl_args, new_session=new_session, startup_timeout_s=startup_timeout_s)
        else:
            self.sitl = launcher(list(self.sitl_args))
        self.stop_timeout_s = stop_timeout_s
        self.output_path = output_path
        self.start_failure_is_user_error = start_failure_is_user_error

    @property
    def connection(self) -> str:
        """The bridge's connection string: listening on `config.bridge_port` of 127.0.0.1."""
        return f"udpin:{LOCALHOST}:{self.config.bridge_port}"

    def fly(self, flight: MissionFlight, *, started: Callable[[Any], None] | None = None,
            stopping: Callable[[], None] | None = None) -> LocalFlightResult:
        """Open the flight's link, start the SITL, fly the checklist; stop the SITL whatever happens.

        `flight` must use `self.connection`. `started(sitl)` runs once the SITL is ready, before the
        checklist; `stopping()` first thing after the flight (before its logs close and the SITL stops),
        also when it raised. A vehicle that never became ready is `not_ready` in the result; every other
        error (and Ctrl-C) propagates after the clean-up.
        """
        result: FlightResult | None = None
        not_ready: PreflightError | None = None
        launched = False
        try:
            flight.open_link()  # bound before the SITL's first HEARTBEAT goes out
            launched = True
            try:
                self.sitl.start()
            except RuntimeError as exc:
                if self.start_failure_is_user_error:
                    raise UserInputError(f"the SITL did not start: {exc}") from None
                raise
            if started is not None:
                started(self.sitl)
            try:
                result = flight.run()
            except PreflightError as exc:
                not_ready = exc
        finally:
            if stopping is not None:
                stopping()
            flight.log.close()
            if launched:
                self.sitl.stop(timeout_s=self.stop_timeout_s)
                if self.output_path is not None:
                    self.output_path.write_text("".join(self.sitl.output), encoding="utf-8")
            self.release()
        output = list(self.sitl.output)
        return LocalFlightResult(result, not_ready, output, truth_log_from_output(output, Path(self.config.log_dir)),
                                 list(self.sitl_args))

    def release(self) -> None:
        """Give up the claim on the PX4 instance (after the flight; idempotent)."""
        if self._px4_claim is not None:
            with contextlib.suppress(OSError):
                os.close(self._px4_claim)
            self._px4_claim = None

    @property
    def px4_workdir(self) -> Path | None:
        """With real PX4: its working directory (parameters, `log/` with the flight's ULog), from its console."""
        for line in self.sitl.output:
            if line.strip().startswith(PX4_WORKDIR_LINE):
                return Path(line.split(PX4_WORKDIR_LINE, 1)[1].split(" (removed")[0].strip())
        return None
