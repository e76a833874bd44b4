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
"""

from __future__ import annotations

import math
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
"""The SITL's console, in the flight's log directory."""
LOCALHOST = "127.0.0.1"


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


def sitl_arguments(config: LocalSitlConfig) -> list[str]:
    """The `python -m sim.sitl` arguments of a local flight (the one place they are written)."""
    if config.bridge_port is None:
        raise ValueError("LocalSitlConfig.bridge_port is not chosen yet (LocalSitlFlight picks a free one)")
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
        if config.bridge_port is None:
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
        output = list(self.sitl.output)
        return LocalFlightResult(result, not_ready, output, truth_log_from_output(output, Path(self.config.log_dir)),
                                 list(self.sitl_args))
