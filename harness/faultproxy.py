"""A UDP fault proxy between two peers on one host: loss, delay, jitter, duplication, reordering, blackouts.

It sits where the vehicle's port would be (bridge <-> proxy <-> SITL). Like the SITL, it learns its
client's address from the first datagram that reaches its listening socket, forwards every client
datagram to the fixed target address, and forwards everything the target sends back to the newest
client address. Each direction has its own `LinkFaults`, its own counters and its own random stream
(spawned from one seed), so the fate of the k-th datagram in a direction depends only on the seed and k,
never on the timing of the other direction: a run is repeatable.

Timing: every datagram that survives gets a due time and goes into one heap; the proxy thread sleeps
in `select` until the next due time or until a socket is readable, so delays are accurate to the
scheduler's wake-up latency (about 0.1 ms idle) instead of accumulating per-packet sleeps.

Used in a thread::

    with FaultProxy(FaultProxyConfig(target=("127.0.0.1", 14541), to_target=LinkFaults(loss_pct=10))) as p:
        ... point the client at p.listen_address ...
        p.blackout(2.0)             # both directions dark for 2 s from now
        print(p.counters())

or as a process (Ctrl-C prints the counters and stops it)::

    python -m harness.faultproxy --listen 14540 --target 127.0.0.1:14541 --loss 10 --delay-ms 50
"""

from __future__ import annotations

import argparse
import heapq
import math
import selectors
import socket
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from enum import StrEnum

import numpy as np

from sim.errors import UserInputError, run_command_line

# Larger than any UDP datagram (65,507 bytes of payload over IPv4), so nothing is ever truncated.
MAX_DATAGRAM_BYTES = 65_536


class Direction(StrEnum):
    """Which way a datagram travels through the proxy."""

    TO_TARGET = "to_target"  # client (e.g. the bridge) -> target (e.g. the SITL)
    TO_CLIENT = "to_client"  # target -> the learnt client address


@dataclass(frozen=True)
class Blackout:
    """A window, in seconds after the proxy starts, in which the direction carries nothing."""

    start_s: float
    duration_s: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.start_s) and self.start_s >= 0.0):
            raise UserInputError(f"blackout start_s = {self.start_s!r}: give a finite time >= 0 s after start")
        if not (math.isfinite(self.duration_s) and self.duration_s > 0.0):
            raise UserInputError(f"blackout duration_s = {self.duration_s!r}: give a finite duration > 0 s")

    @property
    def end_s(self) -> float:
        """End of the window, seconds after the proxy starts."""
        return self.start_s + self.duration_s


@dataclass(frozen=True)
class LinkFaults:
    """Faults applied to one direction. All zero (the default) forwards datagrams untouched.

    The effects, in the order they are decided for each datagram:

    - blackout: a datagram that arrives in a blackout window, or falls due in one, is dropped;
    - `loss_pct`: independent (Bernoulli) loss;
    - `duplicate_pct`: the datagram is sent twice (the copy right after the original);
    - `reorder_pct`: the datagram is held back until `reorder_depth` later datagrams of this direction
      have been sent (or `reorder_max_hold_ms` has passed, so a quiet link never keeps it forever);
    - `delay_ms` + uniform jitter in [-`jitter_ms`, +`jitter_ms`] (never below zero). Jitter keeps the
      order of datagrams, as a real queue does: a datagram never goes out before the one ahead of it,
      so reordering happens only where `reorder_pct` asks for it and is counted.
    """

    loss_pct: float = 0.0
    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    duplicate_pct: float = 0.0
    reorder_pct: float = 0.0
    reorder_depth: int = 1
    reorder_max_hold_ms: float = 200.0
    blackouts: tuple[Blackout, ...] = ()

    def __post_init__(self) -> None:
        for name in ("loss_pct", "duplicate_pct", "reorder_pct"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0.0 <= value <= 100.0):
                raise UserInputError(f"{name} = {value!r}: give a percentage between 0 and 100")
        for name in ("delay_ms", "jitter_ms", "reorder_max_hold_ms"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise UserInputError(f"{name} = {value!r}: give a finite time >= 0 ms")
        if not (isinstance(self.reorder_depth, int) and self.reorder_depth >= 1):
            raise UserInputError(f"reorder_depth = {self.reorder_depth!r}: give a whole number of datagrams >= 1")


@dataclass(frozen=True)
class FaultProxyConfig:
    """Where the proxy listens, where it forwards, the faults per direction, and the seed."""

    target: tuple[str, int]
    listen: tuple[str, int] = ("127.0.0.1", 0)  # port 0: the OS picks a free port (see listen_address)
    to_target: LinkFaults = field(default_factory=LinkFaults)
    to_client: LinkFaults = field(default_factory=LinkFaults)
    seed: int = 0


@dataclass
class DirectionCounters:
    """What happened to the datagrams of one direction (a snapshot; `FaultProxy.counters` copies them)."""

    received: int = 0            # datagrams that reached the proxy
    forwarded: int = 0           # datagrams sent on (a duplicate counts twice)
    dropped_loss: int = 0        # dropped by loss_pct
    dropped_blackout: int = 0    # dropped because they arrived or fell due in a blackout
    dropped_no_client: int = 0   # target datagrams before any client was known (nowhere to send them)
    duplicated: int = 0          # extra copies made
    reordered: int = 0           # held back and actually overtaken by at least one later datagram
    delayed: int = 0             # datagrams given a non-zero delay
    send_errors: int = 0         # sendto failures (for example the peer's socket was closed)

    @property
    def dropped(self) -> int:
        """All datagrams dropped for any reason."""
        return self.dropped_loss + self.dropped_blackout + self.dropped_no_client


@dataclass
class _Held:
    """A datagram held back for reordering."""

    data: bytes
    remaining: int           # later datagrams still to overtake it
    release_at: float        # monotonic time after which it goes anyway
    overtaken: bool = False


@dataclass
class _DirectionState:
    faults: LinkFaults
    rng: np.random.Generator
    counters: DirectionCounters = field(default_factory=DirectionCounters)
    blackout_until: float = -math.inf   # monotonic end of a run-time blackout
    last_due: float = -math.inf         # keeps jitter from reordering
    held: list[_Held] = field(default_factory=list)


class FaultProxy:
    """The proxy; `start()` runs it in a daemon thread, `stop()` (or leaving the `with` block) ends it."""

    def __init__(self, config: FaultProxyConfig) -> None:
        self.config = config
        streams = np.random.SeedSequence(config.seed).spawn(2)
        self._dirs = {
            Direction.TO_TARGET: _DirectionState(config.to_target, np.random.Generator(np.random.PCG64(streams[0]))),
            Direction.TO_CLIENT: _DirectionState(config.to_client, np.random.Generator(np.random.PCG64(streams[1]))),
        }
        self._lock = threading.Lock()  # guards counters and run-time blackouts against the caller's thread
        self._client_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._target_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._client_sock.bind(config.listen)
        except OSError as exc:
            self._client_sock.close()
            self._target_sock.close()
            raise UserInputError(f"fault proxy cannot listen on {config.listen[0]}:{config.listen[1]} ({exc}); "
                                 f"choose a free port") from None
        self._target_sock.bind((config.listen[0], 0))
        for s in (self._client_sock, self._target_sock):
            s.setblocking(False)
        self._wake_r, self._wake_w = socket.socketpair()
        self._client_address: tuple[str, int] | None = None
        self._heap: list[tuple[float, int, Direction, bytes]] = []
        self._order = 0  # tie-breaker so equal due times keep arrival order
        self._t0 = time.monotonic()
        self._thread: threading.Thread | None = None
        self._stopping = threading.Event()
        self._failure: BaseException | None = None

    # ------------------------------------------------------------------ public API

    @property
    def listen_address(self) -> tuple[str, int]:
        """The (host, port) clients send to."""
        host, port = self._client_sock.getsockname()[:2]
        return host, port

    @property
    def upstream_address(self) -> tuple[str, int]:
        """The (host, port) the proxy sends to the target from: the address the target sees and answers."""
        host, port = self._target_sock.getsockname()[:2]
        return host, port

    @property
    def client_address(self) -> tuple[str, int] | None:
        """The learnt client address (the source of the newest client datagram), or None before one."""
        return self._client_address

    def start(self) -> FaultProxy:
        """Start forwarding in a daemon thread; blackout windows count from now."""
        if self._thread is not None:
            raise RuntimeError("FaultProxy.start() called twice")
        self._t0 = time.monotonic()
        self._thread = threading.Thread(target=self._run_guarded, name="faultproxy", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the thread and close the sockets (a second call does nothing); raise if the thread had failed."""
        if self._stopping.is_set():
            return
        self._stopping.set()
        self._wake_w.send(b"x")
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        for s in (self._client_sock, self._target_sock, self._wake_r, self._wake_w):
            s.close()
        if self._failure is not None:
            raise RuntimeError("fault proxy thread failed") from self._failure

    def __enter__(self) -> FaultProxy:
        return self.start()

    def __exit__(self, *exc_info: object) -> None:
        self.stop()

    def blackout(self, duration_s: float, direction: Direction | None = None) -> None:
        """Drop everything in `direction` (both if None) for `duration_s` from now."""
        if not (math.isfinite(duration_s) and duration_s > 0.0):
            raise UserInputError(f"blackout duration_s = {duration_s!r}: give a finite duration > 0 s")
        until = time.monotonic() + duration_s
        with self._lock:
            for d in (direction,) if direction is not None else tuple(Direction):
                self._dirs[d].blackout_until = max(self._dirs[d].blackout_until, until)

    def counters(self) -> dict[Direction, DirectionCounters]:
        """A consistent copy of both directions' counters."""
        with self._lock:
            return {d: DirectionCounters(**asdict(s.counters)) for d, s in self._dirs.items()}

    # ------------------------------------------------------------------ the loop

    def _run_guarded(self) -> None:
        try:
            self._run()
        except BaseException as exc:  # kept and re-raised by stop(), so a dead proxy is never silent
            self._failure = exc

    def _run(self) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self._client_sock, selectors.EVENT_READ, Direction.TO_TARGET)
        sel.register(self._target_sock, selectors.EVENT_READ, Direction.TO_CLIENT)
        sel.register(self._wake_r, selectors.EVENT_READ, None)
        try:
            while not self._stopping.is_set():
                deadline = self._next_deadline()
                timeout = None if deadline is None else max(0.0, deadline - time.monotonic())
                for key, _ in sel.select(timeout):
                    if key.data is None:
                        self._wake_r.recv(64)
                    else:
                        self._drain(key.fileobj, key.data)  # type: ignore[arg-type]
                self._send_due(time.monotonic())
        finally:
            sel.close()

    def _next_deadline(self) -> float | None:
        times = [self._heap[0][0]] if self._heap else []
        times += [h.release_at for s in self._dirs.values() for h in s.held]
        return min(times) if times else None

    def _drain(self, sock: socket.socket, direction: Direction) -> None:
        while True:
            try:
                data, address = sock.recvfrom(MAX_DATAGRAM_BYTES)
            except (BlockingIOError, InterruptedError):
                return
            except ConnectionRefusedError:
                # An ICMP port-unreachable from an earlier send; the datagram that caused it is already
                # counted as forwarded, nothing was received now.
                continue
            now = time.monotonic()
            if direction is Direction.TO_TARGET:
                self._client_address = address[:2]
            self._accept(direction, data, now)

    def _in_blackout(self, state: _DirectionState, now: float) -> bool:
        if now < state.blackout_until:
            return True
        since_start = now - self._t0
        return any(b.start_s <= since_start < b.end_s for b in state.faults.blackouts)

    def _accept(self, direction: Direction, data: bytes, now: float) -> None:
        state = self._dirs[direction]
        f = state.faults
        # Draw every random number for this datagram up front, whatever its fate, so the k-th datagram's
        # decisions depend only on the seed and k (repeatable runs, even when timing differs).
        u_loss, u_dup, u_reorder = state.rng.random(3)
        jitter_u = state.rng.uniform(-1.0, 1.0, size=2)
        with self._lock:
            c = state.counters
            c.received += 1
            if direction is Direction.TO_CLIENT and self._client_address is None:
                c.dropped_no_client += 1
                return
            if self._in_blackout(state, now):
                c.dropped_blackout += 1
                return
            if u_loss * 100.0 < f.loss_pct:
                c.dropped_loss += 1
                return
            copies = 2 if u_dup * 100.0 < f.duplicate_pct else 1
            c.duplicated += copies - 1
            if u_reorder * 100.0 < f.reorder_pct:
                # Held packets are released by the datagrams that overtake them (see _schedule).
                hold_s = f.reorder_max_hold_ms / 1000.0
                for _ in range(copies):
                    state.held.append(_Held(data, f.reorder_depth, now + hold_s))
                return
        for k in range(copies):
            self._schedule(direction, data, now, float(jitter_u[k]))

    def _schedule(self, direction: Direction, data: bytes, now: float, jitter_u: float) -> None:
        """Give a datagram its due time and push it; then let it overtake any held datagrams."""
        state = self._dirs[direction]
        f = state.faults
        delay_s = max(0.0, f.delay_ms + f.jitter_ms * jitter_u) / 1000.0
        due = max(now + delay_s, state.last_due)
        state.last_due = due
        if delay_s > 0.0:
            with self._lock:
                state.counters.delayed += 1
        heapq.heappush(self._heap, (due, self._order, direction, data))
        self._order += 1
        released = []
        for h in state.held:
            h.remaining -= 1
            h.overtaken = True
            if h.remaining <= 0:
                released.append(h)
        for h in released:
            state.held.remove(h)
            with self._lock:
                state.counters.reordered += 1
            # Same due time as the datagram that overtook it last: it leaves right after it.
            heapq.heappush(self._heap, (due, self._order, direction, h.data))
            self._order += 1

    def _send_due(self, now: float) -> None:
        for direction, state in self._dirs.items():
            timed_out = [h for h in state.held if h.release_at <= now]
            for h in timed_out:
                # Nothing (or too little) came to overtake it: it goes behind whatever is queued.
                state.held.remove(h)
                if h.overtaken:
                    with self._lock:
                        state.counters.reordered += 1
                due = max(now, state.last_due)
                state.last_due = due
                heapq.heappush(self._heap, (due, self._order, direction, h.data))
                self._order += 1
        while self._heap and self._heap[0][0] <= now:
            _, _, direction, data = heapq.heappop(self._heap)
            state = self._dirs[direction]
            if self._in_blackout(state, now):
                with self._lock:
                    state.counters.dropped_blackout += 1
                continue
            if direction is Direction.TO_TARGET:
                sock, address = self._target_sock, self.config.target
            else:
                sock, address = self._client_sock, self._client_address
            try:
                sock.sendto(data, address)
            except OSError:
                with self._lock:
                    state.counters.send_errors += 1
                continue
            with self._lock:
                state.counters.forwarded += 1


# ---------------------------------------------------------------------- command line


def _host_port(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep:
        host, port = "127.0.0.1", text
    try:
        number = int(port)
    except ValueError:
        number = -1
    if not 0 <= number <= 65535:
        raise argparse.ArgumentTypeError(f"{text!r}: give HOST:PORT or PORT with a port in 0..65535")
    return host or "127.0.0.1", number


def _blackout(text: str) -> Blackout:
    try:
        start, duration = (float(v) for v in text.split(":"))
        return Blackout(start, duration)
    except (ValueError, UserInputError) as exc:
        raise argparse.ArgumentTypeError(f"{text!r}: give START_S:DURATION_S, e.g. 5:2 ({exc})") from None


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of `python -m harness.faultproxy`."""
    p = argparse.ArgumentParser(prog="python -m harness.faultproxy", description=__doc__.split("\n\n")[0])
    p.add_argument("--listen", type=_host_port, default=("127.0.0.1", 14540),
                   help="HOST:PORT or PORT the client (bridge) sends to (default 127.0.0.1:14540)")
    p.add_argument("--target", type=_host_port, required=True, help="HOST:PORT of the target (SITL)")
    p.add_argument("--loss", type=float, default=0.0, help="loss in %% (default 0)")
    p.add_argument("--delay-ms", type=float, default=0.0, help="fixed one-way delay in ms")
    p.add_argument("--jitter-ms", type=float, default=0.0, help="uniform jitter +- ms around the delay")
    p.add_argument("--duplicate", type=float, default=0.0, help="duplication in %%")
    p.add_argument("--reorder", type=float, default=0.0, help="reordering in %%")
    p.add_argument("--reorder-depth", type=int, default=1, help="datagrams that overtake a reordered one")
    p.add_argument("--blackout", type=_blackout, action="append", default=[],
                   help="START_S:DURATION_S after start with no traffic (repeatable)")
    p.add_argument("--only", choices=[d.value for d in Direction],
                   help="apply the faults to one direction only (default: both)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--stats-every-s", type=float, default=0.0, help="print the counters this often (0: at exit)")
    return p


def _format_counters(counters: dict[Direction, DirectionCounters]) -> str:
    return "\n".join(f"  {d.value}: " + ", ".join(f"{k}={v}" for k, v in asdict(c).items())
                     for d, c in counters.items())


def main(argv: Sequence[str] | None = None) -> int:
    """Run the proxy in the foreground until Ctrl-C; return the process exit code."""
    args = build_parser().parse_args(argv)
    return run_command_line(lambda: run(args), prog="faultproxy")


def run(args: argparse.Namespace) -> int:
    """Run the proxy with parsed options (`build_parser`) until Ctrl-C; return the exit code."""
    faults = LinkFaults(loss_pct=args.loss, delay_ms=args.delay_ms, jitter_ms=args.jitter_ms,
                        duplicate_pct=args.duplicate, reorder_pct=args.reorder,
                        reorder_depth=args.reorder_depth, blackouts=tuple(args.blackout))
    config = FaultProxyConfig(
        target=args.target, listen=args.listen, seed=args.seed,
        to_target=faults if args.only in (None, Direction.TO_TARGET.value) else LinkFaults(),
        to_client=faults if args.only in (None, Direction.TO_CLIENT.value) else LinkFaults())
    proxy = FaultProxy(config)  # a bad option is a UserInputError: one line and exit code 2 (main, snakefly)
    host, port = proxy.listen_address
    print(f"faultproxy: listening on {host}:{port}, forwarding to {args.target[0]}:{args.target[1]}; "
          f"faults {asdict(faults)} on {args.only or 'both directions'}; seed {args.seed}; Ctrl-C stops",
          flush=True)
    proxy.start()
    try:
        while True:
            time.sleep(args.stats_every_s if args.stats_every_s > 0 else 3600.0)
            if args.stats_every_s > 0:
                print(_format_counters(proxy.counters()), flush=True)
    except KeyboardInterrupt:
        pass
    finally:
        counters = proxy.counters()
        proxy.stop()
        print("faultproxy: stopped\n" + _format_counters(counters), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
