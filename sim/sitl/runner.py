"""The SITL runner: an `Autopilot` behind a `MavlinkEndpoint`, stepped in real time, N times faster,
or as fast as the machine allows, optionally in lockstep with one client.

The loop wakes on incoming traffic (select on the link sockets) with a timeout until the next physics
step is due, so a command is handled the moment it arrives, never a tick later. All timestamps on the
wire are simulated time. In lockstep the SITL stops at every lockstep boundary until its offboard-link
client has shown that it has seen that time (protocol in docs/sitl.md); with a seed, a lockstep flight
is repeatable.

Start it from Python with `SitlServer` (a thread in this process) or `SitlProcess` (the real command
line in a child process), or from a shell with `snakefly sitl --mission NAME_OR_PATH` or
`python -m sim.sitl --mission NAME_OR_PATH`; that command line and its console are `sim.sitl.cli`'s.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import IO, Any

from sim.errors import UserInputError
from sim.mavlink.endpoint import MavlinkEndpoint
from sim.mavlink.instance import (
    PX4_GCS_LOCAL_PORT,
    PX4_GCS_REMOTE_PORT,
    PX4_OFFBOARD_LOCAL_PORT,
    PX4_OFFBOARD_REMOTE_PORT,
    MavlinkInstance,
    px4_sitl_links,
    require_udp_port,
)
from sim.mavlink.signing import SigningSetup
from sim.mavlink.streams import MAVLINK_MSG_ID_HEARTBEAT, MAVLINK_MSG_ID_TIMESYNC
from sim.validation import is_finite_number, require_fields_positive, require_non_negative, require_positive
from sim.vehicle.faults import Fault, FaultSchedule
from sim.warmup import warm_up_flight_kernels

log = logging.getLogger(__name__)

# How often (wall seconds) the links' signing timestamps follow the clock and are saved when due.
SIGNING_REFRESH_PERIOD_S = 1.0

# In --speed max the sockets are polled every this many physics steps (20 ms simulated at 250 Hz, well
# under a millisecond of wall time): one select() per step would cost a tenth of the loop. In lockstep only
# the polls at lockstep boundaries read; the others just send.
FAST_MODE_POLL_EVERY_STEPS = 5

READY_LINE = "snakefly sitl: ready"
"""Printed (and flushed) by the command line (`sim.sitl.cli`) once the sockets are bound; `SitlProcess` waits
for it."""


@dataclass(frozen=True)
class LockstepConfig:
    """Lockstep with the offboard-link client (docs/sitl.md, "Lockstep").

    At every `period_s` of simulated time the SITL sends TIMESYNC(tc1=0, ts1=t) and holds the
    simulation until the client has sent a TIMESYNC answer with ts1 >= t, or a SET_POSITION_TARGET_
    LOCAL_NED / SET_ATTITUDE_TARGET with time_boot_ms >= t. A client silent for `timeout_s` of wall
    time is dropped (the simulation runs on, so the offboard-loss failsafe fires) until it speaks again.
    """

    period_s: float = 0.04
    """Simulated seconds; a whole number of physics steps (10 at 250 Hz)."""
    timeout_s: float = 0.5
    """Wall-clock seconds."""
    resend_s: float = 0.25
    """Wall-clock seconds between repeats of the boundary TIMESYNC while waiting."""

    def __post_init__(self) -> None:
        require_fields_positive(self, ("period_s", "timeout_s", "resend_s"), unit="seconds")


@dataclass(frozen=True)
class SitlConfig:
    """Everything `snakefly sitl` takes; the defaults are PX4 SITL's."""

    mission: str = "train"
    """Bundled mission name or path to a mission YAML file."""
    speed: float = 1.0
    """Simulated seconds per wall second; math.inf = as fast as possible."""
    seed: int = 0
    noise_scale: float = 1.0
    """Multiplies every sensor noise and bias level; 0 = perfect sensors."""
    params: Mapping[str, float] = field(default_factory=dict)
    """PX4 parameter overrides at boot (name -> value)."""
    log_dir: Path | None = None
    """Directory for the ground-truth log; None = no log."""
    lockstep: LockstepConfig | None = None
    offboard_local_port: int = PX4_OFFBOARD_LOCAL_PORT
    offboard_remote_port: int = PX4_OFFBOARD_REMOTE_PORT
    gcs_local_port: int | None = PX4_GCS_LOCAL_PORT
    """None disables the ground-station link."""
    gcs_remote_port: int = PX4_GCS_REMOTE_PORT
    bind_host: str = "127.0.0.1"
    remote_host: str = "127.0.0.1"
    duration_s: float | None = None
    """Stop after this much simulated time; None = run until stopped."""
    max_lag_s: float = 0.25
    """Real-time modes: when the simulation falls this far behind the wall clock it drops the lag
    (counted in `RunStats.overruns`) instead of racing to catch up."""
    signing_key: Path | None = None
    """MAVLink 2 signing key file (`snakefly keygen`); None = no signing, as PX4's default."""
    signing_state_dir: Path | None = None
    """Where the per-link signing timestamp files live; None = beside the key."""
    faults: tuple[Fault, ...] = ()
    """Sensor faults to inject (`--fault`, sim/vehicle/faults.py); none by default."""

    def __post_init__(self) -> None:
        # math.inf is a speed (as fast as possible), so the speed is not one of the finite numbers.
        if not (self.speed == math.inf or (is_finite_number(self.speed) and self.speed > 0)):
            raise ValueError(f"SitlConfig.speed = {self.speed!r}: must be a positive factor (1 = real time) "
                             f"or math.inf (as fast as possible; --speed max)")
        require_non_negative("SitlConfig", "noise_scale", self.noise_scale,
                             zero_means="perfect sensors; 1: default noise")
        for name in ("offboard_local_port", "offboard_remote_port", "gcs_local_port", "gcs_remote_port"):
            if not (name == "gcs_local_port" and self.gcs_local_port is None):  # None: no ground-station link
                require_udp_port("SitlConfig", name, getattr(self, name))
        require_positive("SitlConfig", "duration_s", self.duration_s, unit="simulated seconds", allow_none=True,
                         none_means="run until stopped")
        require_positive("SitlConfig", "max_lag_s", self.max_lag_s, unit="seconds")


@dataclass
class RunStats:
    """What a run did, for logs and the benchmark."""

    steps: int = 0
    sim_time_s: float = 0.0
    wall_time_s: float = 0.0
    overruns: int = 0
    lockstep_waits: int = 0
    lockstep_wait_s: float = 0.0
    lockstep_timeouts: int = 0

    @property
    def realtime_factor(self) -> float:
        """Simulated seconds per wall second."""
        return self.sim_time_s / self.wall_time_s if self.wall_time_s > 0 else math.nan


def build_autopilot(config: SitlConfig, truth_log: Any | None = None) -> Any:
    """The Autopilot of a SITL config (mission, seed, noise, parameters), writing to `truth_log`."""
    from sim.autopilot.stack import Autopilot  # JSBSim and the controller load only when a SITL starts
    from sim.world.mission import load_mission

    mission = load_mission(config.mission)
    kwargs: dict[str, Any] = {"seed": int(config.seed), "noise": _sensor_noise(config.noise_scale)}
    if config.params:
        kwargs["params"] = dict(config.params)
    if truth_log is not None:
        kwargs["truth_log"] = truth_log
    try:
        autopilot = Autopilot(mission, **kwargs)
    except ValueError as exc:  # a bad --param: the store names the parameter, value and range
        raise UserInputError(str(exc)) from None
    if config.faults:
        autopilot.sensors.set_faults(FaultSchedule(config.faults))
    return autopilot


def truth_log_path(log_dir: Path, config: SitlConfig) -> Path:
    """Where a flight's truth log goes: DIR/<mission>_seed<N>_<local time>.csv (flights never overwrite)."""
    stem = Path(config.mission).stem
    return Path(log_dir) / f"{stem}_seed{config.seed}_{time.strftime('%Y%m%d-%H%M%S')}.csv"


def _open_truth_log(config: SitlConfig) -> tuple[Any, Path] | tuple[None, None]:
    if config.log_dir is None:
        return None, None
    from sim.world.truth_log import TruthLogWriter

    try:
        Path(config.log_dir).mkdir(parents=True, exist_ok=True)
        path = truth_log_path(config.log_dir, config)
        return TruthLogWriter(path), path
    except OSError as exc:
        raise UserInputError(f"--log {config.log_dir}: cannot write the truth log there ({exc}); "
                             f"give a writable directory") from None


def _sensor_noise(scale: float) -> Any:
    """The default SensorNoise with every level multiplied by `scale` (correlation times kept)."""
    from sim.vehicle.sensors import SensorNoise

    base = SensorNoise()
    return replace(base, **{f.name: getattr(base, f.name) * scale
                            for f in fields(base) if not f.name.endswith("_time_s")})


class SitlRunner:
    """The simulation loop. Build it, then `run()` in the thread that should own it; `request_stop()`
    from any thread (or a signal handler) ends it within one wake."""

    def __init__(self, config: SitlConfig, autopilot: Any | None = None) -> None:
        self.config = config
        self.truth_log, self.truth_log_path = (None, None) if autopilot is not None else _open_truth_log(config)
        try:
            self.autopilot = autopilot if autopilot is not None else build_autopilot(config, self.truth_log)
            # Compile (or load from numba's cache) every kernel of the flight code now, before the sockets
            # open: a kernel first called in flight stalled a cold-cache SITL for seconds after arming.
            self.warm_up_s = warm_up_flight_kernels()
        except BaseException:
            self._close_truth_log()
            raise
        dt_s = float(self.autopilot.dt_s)
        self._lockstep_period_steps = 0
        if config.lockstep is not None:
            steps = round(config.lockstep.period_s / dt_s)
            if steps < 1 or abs(steps * dt_s - config.lockstep.period_s) > 1e-9:
                self._close_truth_log()
                raise UserInputError(f"--lockstep-period {config.lockstep.period_s} s is not a whole multiple of "
                                     f"the physics step {dt_s} s; use e.g. {max(1, steps) * dt_s:g}")
            self._lockstep_period_steps = steps
        links = px4_sitl_links(offboard_local_port=config.offboard_local_port,
                               offboard_remote_port=config.offboard_remote_port,
                               gcs_local_port=config.gcs_local_port, gcs_remote_port=config.gcs_remote_port,
                               bind_host=config.bind_host, remote_host=config.remote_host,
                               # Only as fast as possible is the CPU the limit: there the frames of a
                               # poll period share datagrams (docs/sitl.md, "Time"); else one per frame.
                               coalesce_datagrams=not math.isfinite(config.speed))
        signing = (SigningSetup(Path(config.signing_key), None if config.signing_state_dir is None
                                else Path(config.signing_state_dir)) if config.signing_key is not None else None)
        try:
            if signing is not None:
                signing.check()
            self.endpoint = MavlinkEndpoint(self.autopilot, links, signing=signing)
        except OSError as exc:
            self._close_truth_log()
            raise UserInputError(str(exc.strerror or exc)) from None
        except UserInputError:
            self._close_truth_log()
            raise
        self._next_signing_refresh_s = time.monotonic() + SIGNING_REFRESH_PERIOD_S
        self.stats = RunStats()
        self._stop = threading.Event()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._fds: list[Any] = [*self.endpoint.links, self._wake_r]
        self._lockstep_link: MavlinkInstance = self.endpoint.link("offboard")
        self._closed = False
        if config.lockstep is not None:
            # The boundary TIMESYNCs replace PX4's periodic 10 Hz TIMESYNC on the lockstep link, so that
            # every TIMESYNC request the client sees is a boundary.
            self._lockstep_link.scheduler.set_interval_us(MAVLINK_MSG_ID_TIMESYNC, -1, self.autopilot.time_s)

    # -- where it listens ----------------------------------------------------------------------------

    def describe(self) -> list[str]:
        """Human-readable lines: each link's local port, remote and the client URLs that reach it."""
        lines = []
        for link in self.endpoint.links:
            cfg = link.config
            host, port = link.remote_address
            if cfg.name == "offboard":
                hint = (f"MAVSDK: udpin://0.0.0.0:{port}   pymavlink: udpin:0.0.0.0:{port}   "
                        f"(or send to udpout:{cfg.bind_host}:{link.local_port})")
            else:
                hint = f"QGroundControl: UDP {port} (default)   MAVProxy: --master=udpin:0.0.0.0:{port}"
            lines.append(f"  {cfg.name:8s} link: local udp {cfg.bind_host}:{link.local_port} -> {host}:{port}"
                         f"   {hint}")
        return lines

    # -- control -------------------------------------------------------------------------------------

    def request_stop(self) -> None:
        """Ask the loop to end (thread- and signal-safe)."""
        self._stop.set()
        # A full or closed wake socket is fine: the loop sees the event at its next wake anyway.
        with contextlib.suppress(OSError):
            self._wake_w.send(b"x")

    @property
    def stopping(self) -> bool:
        """True once a stop was requested."""
        return self._stop.is_set()

    def close(self) -> None:
        """Close sockets and the truth log; idempotent."""
        if self._closed:
            return
        self._closed = True
        self.endpoint.close()
        self._wake_r.close()
        self._wake_w.close()
        self._close_truth_log()

    def _close_truth_log(self) -> None:
        if self.truth_log is not None:
            self.truth_log.close()
            self.truth_log = None

    # -- the loop ------------------------------------------------------------------------------------

    def run(self) -> RunStats:
        """Step and serve until stopped (or `duration_s` of simulated time); returns the statistics."""
        ap = self.autopilot
        speed = self.config.speed
        dt_s = float(ap.dt_s)
        real_time = math.isfinite(speed)
        end_s = math.inf if self.config.duration_s is None else ap.time_s + self.config.duration_s
        lock = _LockstepState(self.config.lockstep) if self.config.lockstep is not None else None
        wall_start = time.monotonic()
        wall_ref, sim_ref = wall_start, ap.time_s
        step_count = 0
        self.endpoint.publish()  # HEARTBEAT and friends at t = 0, before anything else
        try:
            while not self._stop.is_set() and ap.time_s + 0.5 * dt_s < end_s:
                if lock is not None and step_count % self._lockstep_period_steps == 0 \
                        and lock.boundary_step != step_count:
                    lock.boundary_step = step_count
                    if self._lockstep_boundary(lock):
                        wall_ref, sim_ref = time.monotonic(), ap.time_s  # no catch-up burst after a wait
                    continue
                if real_time:
                    due = wall_ref + (ap.time_s + dt_s - sim_ref) / speed
                    now = time.monotonic()
                    if now < due:
                        self._serve(due - now)
                        continue
                    if now - due > self.config.max_lag_s:
                        self.stats.overruns += 1
                        wall_ref, sim_ref = now, ap.time_s
                ap.step()
                step_count += 1
                self.endpoint.publish()
                if real_time or step_count % FAST_MODE_POLL_EVERY_STEPS == 0:
                    if real_time or lock is None or lock.client_lost or step_count % self._lockstep_period_steps == 0:
                        self._serve(0.0)
                    else:
                        # Fast lockstep between boundaries: send only. What the client sent is read at the
                        # boundary, so it takes effect there whatever the wall-clock timing (a reply that beat a
                        # mid-period poll, when this process lost its core between sending and polling, took
                        # effect a few steps earlier and the flight was not repeatable).
                        self.endpoint.flush()
        finally:
            self.endpoint.flush()
            self.stats.steps += step_count
            self.stats.sim_time_s += step_count * dt_s
            self.stats.wall_time_s += time.monotonic() - wall_start
        return self.stats

    def _serve(self, timeout_s: float) -> None:
        """Send what is queued, wait up to `timeout_s` for traffic, handle it and send the answers."""
        self.endpoint.flush()
        now = time.monotonic()
        if now >= self._next_signing_refresh_s:
            self._next_signing_refresh_s = now + SIGNING_REFRESH_PERIOD_S
            self.endpoint.refresh_signing()
        try:
            readable, _, _ = select.select(self._fds, [], [], max(0.0, timeout_s))
        except InterruptedError:
            return
        for item in readable:
            if item is self._wake_r:
                with contextlib.suppress(OSError):  # nothing left to drain
                    self._wake_r.recv(4096)
                continue
            self.endpoint.receive(item)
        if readable:
            self.endpoint.publish_status_texts()
            self.endpoint.flush()

    def _lockstep_boundary(self, lock: _LockstepState) -> bool:
        """Hold at a lockstep boundary until the client releases it; True if the loop waited."""
        ap = self.autopilot
        link = self._lockstep_link
        boundary_us = round(ap.time_s * 1e6)
        needed_us = (boundary_us // 1000) * 1000  # time_boot_ms stamps have millisecond resolution
        self.endpoint.send_timesync_request(link, ap.time_s)
        if lock.client_lost:
            if link.client_stamp_us > lock.stamp_at_loss_us:
                lock.client_lost = False  # it spoke again: hold at the next boundary
                log.info("lockstep: client is back at t = %.3f s", ap.time_s)
            return False
        if link.client_stamp_us >= needed_us:
            lock.engaged = True
            return False
        wait_start = time.monotonic()
        last_send = last_heartbeat = wait_start
        self.stats.lockstep_waits += 1
        while not self._stop.is_set() and link.client_stamp_us < needed_us:
            now = time.monotonic()
            if lock.engaged and now - wait_start > lock.config.timeout_s:
                self.stats.lockstep_timeouts += 1
                lock.client_lost = True
                lock.stamp_at_loss_us = link.client_stamp_us
                log.warning("lockstep: no answer for %.2f s at t = %.3f s; running on without the client",
                            lock.config.timeout_s, ap.time_s)
                break
            if now - last_send > lock.config.resend_s:
                # Repeat the marker: a client that connected late (or lost a datagram) still gets it.
                self.endpoint.send_timesync_request(link, ap.time_s)
                last_send = now
            if now - last_heartbeat >= 1.0:
                # Simulated time stands still, so the 1 Hz HEARTBEAT would too: a client that starts while
                # the SITL waits (a bridge launched after `snakefly sitl --lockstep`) must still discover it.
                for any_link in self.endpoint.links:
                    self.endpoint.send_message_now(any_link, MAVLINK_MSG_ID_HEARTBEAT)
                last_heartbeat = now
            self._serve(min(lock.config.resend_s, 0.05))
        else:
            lock.engaged = lock.engaged or link.client_stamp_us >= needed_us
        self.stats.lockstep_wait_s += time.monotonic() - wait_start
        return True


@dataclass
class _LockstepState:
    config: LockstepConfig
    boundary_step: int = -1
    engaged: bool = False
    """The client has released a boundary; before that the SITL waits for it without a timeout."""
    client_lost: bool = False
    stamp_at_loss_us: int = -1


# ---------------------------------------------------------------------------------------------------
# Starting a SITL from Python
# ---------------------------------------------------------------------------------------------------


class SitlServer:
    """A SITL in a thread of this process (tests, `snakefly fly`). Use as a context manager or call
    `start()` / `stop()`. `runner.autopilot` and `runner.endpoint` are readable while it runs; only
    read them (the loop thread owns them)."""

    def __init__(self, config: SitlConfig, autopilot: Any | None = None) -> None:
        self.runner = SitlRunner(config, autopilot)
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None

    @property
    def offboard_port(self) -> int:
        """Local UDP port of the offboard link (send to it, or listen on its remote port)."""
        return self.runner.endpoint.link("offboard").local_port

    def start(self) -> SitlServer:
        """Start the loop thread; the sockets are already bound, so clients may connect at once."""
        self._thread = threading.Thread(target=self._run, name="sitl", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        try:
            self.runner.run()
        except BaseException as exc:  # surfaced by stop(); a crashed SITL must fail the caller
            self._error = exc
            log.exception("SITL loop failed")

    def stop(self, timeout_s: float = 10.0) -> RunStats:
        """Stop the loop, close sockets and the truth log; re-raises an error of the loop thread."""
        self.runner.request_stop()
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                raise RuntimeError(f"SITL thread did not stop within {timeout_s} s")
        self.runner.close()
        if self._error is not None:
            raise RuntimeError("the SITL loop failed") from self._error
        return self.runner.stats

    def __enter__(self) -> SitlServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


class SitlProcess:
    """`python -m sim.sitl ARGS` as a child process; `start()` returns once it prints READY_LINE."""

    def __init__(self, args: Sequence[str], *, startup_timeout_s: float = 60.0,
                 log_file: IO[str] | None = None, new_session: bool = False) -> None:
        """`new_session` starts the SITL in a session of its own, so a terminal's Ctrl-C reaches only the
        parent (which can then hold and land the vehicle while the SITL keeps flying it)."""
        self.args = [sys.executable, "-m", "sim.sitl", *args]
        self.new_session = new_session
        self.startup_timeout_s = startup_timeout_s
        self.output: list[str] = []
        self._log_file = log_file
        self.proc: subprocess.Popen[str] | None = None
        self._reader: threading.Thread | None = None
        self._ready = threading.Event()

    def start(self) -> SitlProcess:
        """Launch and wait until the SITL listens; raises RuntimeError with its output if it does not."""
        root = Path(__file__).resolve().parent.parent
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(root), env.get("PYTHONPATH", "")) if p)
        self.proc = subprocess.Popen(self.args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                     cwd=root, env=env, start_new_session=self.new_session)
        self._reader = threading.Thread(target=self._read, name="sitl-output", daemon=True)
        self._reader.start()
        if not self._ready.wait(self.startup_timeout_s):
            self.stop()
            raise RuntimeError(f"SITL did not get ready within {self.startup_timeout_s} s:\n" + "".join(self.output))
        if self.proc.poll() is not None:
            raise RuntimeError(f"SITL exited with code {self.proc.returncode}:\n" + "".join(self.output))
        return self

    def _read(self) -> None:
        assert self.proc is not None and self.proc.stdout is not None
        for line in self.proc.stdout:
            self.output.append(line)
            if self._log_file is not None:
                self._log_file.write(line)
            if line.startswith(READY_LINE):
                self._ready.set()
        self._ready.set()  # process ended: wake start()

    def stop(self, timeout_s: float = 15.0) -> int:
        """SIGINT (as Ctrl-C), wait, and return the exit code; kills it if it does not stop."""
        if self.proc is None:
            return 0
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if self._reader is not None:
            self._reader.join(5.0)
        return int(self.proc.returncode)

    def __enter__(self) -> SitlProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

