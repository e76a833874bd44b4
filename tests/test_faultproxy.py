"""The UDP fault proxy, between two real UDP endpoints on 127.0.0.1 exchanging numbered datagrams.

Each datagram carries its sequence number and the sender's monotonic send time, so the receiving peer
measures one-way delay, loss, duplicates and order directly. Every test also checks the proxy's own
accounting against what the peer saw (nothing may be lost outside the proxy's counters).
"""

from __future__ import annotations

import math
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from harness.faultproxy import Blackout, Direction, FaultProxy, FaultProxyConfig, LinkFaults
from sim.errors import UserInputError

ROOT = Path(__file__).resolve().parent.parent
DATAGRAM = struct.Struct("<Id")  # sequence number, send time (time.monotonic)
# Binomial bounds at 5 standard deviations: a correct proxy fails them about once in 3.5 million runs.
SIGMAS = 5.0


class Peer:
    """A plain UDP endpoint that records every numbered datagram it receives, in a thread."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.received: list[tuple[int, float, float]] = []  # (seq, sent_at, received_at)
        self.last_source: tuple[str, int] | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    @property
    def address(self) -> tuple[str, int]:
        return self.sock.getsockname()

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                data, source = self.sock.recvfrom(2048)
            except (TimeoutError, OSError):
                continue
            now = time.monotonic()
            seq, sent_at = DATAGRAM.unpack(data)
            self.received.append((seq, sent_at, now))
            self.last_source = source

    def send(self, seq: int, to: tuple[str, int]) -> None:
        self.sock.sendto(DATAGRAM.pack(seq, time.monotonic()), to)

    def seqs(self) -> list[int]:
        return [r[0] for r in self.received]

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self.sock.close()


@pytest.fixture
def peers():
    client, target = Peer(), Peer()
    yield client, target
    client.close()
    target.close()


def send_paced(peer: Peer, to: tuple[str, int], count: int, spacing_s: float = 0.0, first: int = 0) -> None:
    """Send datagrams first..first+count-1; with spacing 0, pause briefly every 20 so no socket buffer overflows."""
    for i in range(count):
        peer.send(first + i, to)
        if spacing_s > 0.0:
            time.sleep(spacing_s)
        elif i % 20 == 19:
            time.sleep(0.002)


def settle(proxy: FaultProxy, peer: Peer, expected: int, timeout_s: float = 3.0) -> None:
    """Wait until the peer has at least `expected` datagrams and has stopped receiving for 0.1 s (or timeout)."""
    deadline = time.monotonic() + timeout_s
    last_count, quiet_since = -1, time.monotonic()
    while time.monotonic() < deadline:
        count = len(peer.received)
        if count != last_count:
            last_count, quiet_since = count, time.monotonic()
        elif count >= expected and time.monotonic() - quiet_since > 0.1:
            return
        time.sleep(0.01)


def binomial_bounds(n: int, p: float) -> tuple[float, float]:
    sd = math.sqrt(n * p * (1.0 - p))
    return n * p - SIGMAS * sd, n * p + SIGMAS * sd


def make_proxy(target: Peer, seed: int = 1, **faults) -> FaultProxy:
    return FaultProxy(FaultProxyConfig(target=target.address, to_target=LinkFaults(**faults), seed=seed))


def test_passthrough_both_directions_and_client_learnt(peers) -> None:
    client, target = peers
    with make_proxy(target) as proxy:
        send_paced(client, proxy.listen_address, 300)
        settle(proxy, target, 300)
        assert proxy.client_address == client.address
        # The target answers the proxy's address; the proxy sends it on to the learnt client.
        send_paced(target, target.last_source, 300)
        settle(proxy, client, 300)
        counters = proxy.counters()
        listen_address = proxy.listen_address
    assert target.seqs() == list(range(300))
    assert client.seqs() == list(range(300))
    assert client.last_source == listen_address
    for d in Direction:
        assert counters[d].received == counters[d].forwarded == 300
        assert counters[d].dropped == counters[d].duplicated == counters[d].reordered == 0


def test_target_datagrams_before_any_client_are_dropped_and_counted(peers) -> None:
    client, target = peers
    with make_proxy(target) as proxy:
        upstream = proxy.upstream_address
        for i in range(5):
            target.send(i, upstream)
        time.sleep(0.1)
        counters = proxy.counters()[Direction.TO_CLIENT]
    assert counters.received == 5
    assert counters.dropped_no_client == 5
    assert counters.forwarded == 0
    assert client.received == []


def test_loss_rate_is_binomial_and_accounted(peers) -> None:
    client, target = peers
    n, loss = 3000, 0.2
    with make_proxy(target, loss_pct=100 * loss) as proxy:
        send_paced(client, proxy.listen_address, n)
        settle(proxy, target, int(n * (1 - loss)) - 200)
        c = proxy.counters()[Direction.TO_TARGET]
    lo, hi = binomial_bounds(n, loss)
    assert c.received == n
    assert lo <= c.dropped_loss <= hi, (c.dropped_loss, lo, hi)
    assert c.forwarded == n - c.dropped_loss == len(target.received)
    assert len(set(target.seqs())) == len(target.received)
    assert target.seqs() == sorted(target.seqs())


def test_delay_and_jitter_measured_within_tolerance(peers) -> None:
    client, target = peers
    delay_ms, jitter_ms = 20.0, 5.0
    # Spacing above 2 x jitter, so the order-keeping rule never lengthens a delay.
    with make_proxy(target, delay_ms=delay_ms, jitter_ms=jitter_ms) as proxy:
        send_paced(client, proxy.listen_address, 150, spacing_s=0.011)
        settle(proxy, target, 150)
        c = proxy.counters()[Direction.TO_TARGET]
    delays_ms = np.array([(rx - tx) * 1000.0 for _, tx, rx in target.received])
    assert len(delays_ms) == 150 == c.forwarded == c.delayed
    # Never early: the proxy cannot deliver before its delay minus the jitter.
    assert delays_ms.min() >= delay_ms - jitter_ms - 0.1
    # Robust statistics: on a shared machine a few datagrams wait for a busy core, which moves the mean
    # and the extremes but hardly the quartiles. Uniform on +-jitter: median = delay, IQR = jitter.
    q25, median, q75, q90 = np.percentile(delays_ms, [25, 50, 75, 90])
    # Late by scheduling is possible on a loaded machine (a core busy for a millisecond); early never is.
    assert -1.0 < median - delay_ms < 2.5, median
    assert 0.6 * jitter_ms < q75 - q25 < 1.5 * jitter_ms, (q25, q75)
    assert q90 < delay_ms + jitter_ms + 2.0, q90


def test_fixed_delay_without_jitter(peers) -> None:
    client, target = peers
    with make_proxy(target, delay_ms=40.0) as proxy:
        send_paced(client, proxy.listen_address, 40, spacing_s=0.005)
        settle(proxy, target, 40)
    delays_ms = np.array([(rx - tx) * 1000.0 for _, tx, rx in target.received])
    assert len(delays_ms) == 40
    assert delays_ms.min() >= 40.0 - 0.1
    assert np.median(delays_ms) < 41.5, np.median(delays_ms)
    assert target.seqs() == list(range(40))


def test_duplicates_are_made_and_counted(peers) -> None:
    client, target = peers
    n, dup = 1000, 0.3
    with make_proxy(target, duplicate_pct=100 * dup) as proxy:
        send_paced(client, proxy.listen_address, n)
        settle(proxy, target, int(n * (1 + dup)) - 100)
        c = proxy.counters()[Direction.TO_TARGET]
    lo, hi = binomial_bounds(n, dup)
    assert lo <= c.duplicated <= hi
    assert c.forwarded == n + c.duplicated == len(target.received)
    counts = np.bincount(target.seqs(), minlength=n)
    assert set(counts.tolist()) == {1, 2}
    assert int((counts == 2).sum()) == c.duplicated


def test_reordering_occurs_and_is_counted(peers) -> None:
    client, target = peers
    n, depth = 1000, 3
    with make_proxy(target, reorder_pct=10.0, reorder_depth=depth) as proxy:
        send_paced(client, proxy.listen_address, n)
        settle(proxy, target, n)
        time.sleep(0.25)  # datagrams still held at the end go after reorder_max_hold_ms
        c = proxy.counters()[Direction.TO_TARGET]
    seqs = target.seqs()
    assert sorted(seqs) == list(range(n))  # nothing lost, nothing doubled
    late = 0
    highest = -1
    for s in seqs:
        if s < highest:
            late += 1
        highest = max(highest, s)
    lo, hi = binomial_bounds(n, 0.1)
    assert lo <= c.reordered <= hi
    # Every datagram the proxy says it reordered arrives after a later one, and no other does.
    assert late == c.reordered
    assert c.forwarded == n


def test_scheduled_blackout_drops_its_window_and_traffic_resumes(peers) -> None:
    client, target = peers
    window = Blackout(start_s=0.3, duration_s=0.4)
    with make_proxy(target, blackouts=(window,)) as proxy:
        t0 = time.monotonic()
        send_times = []
        for i in range(200):  # 1.0 s of traffic at 200 Hz
            send_times.append(time.monotonic() - t0)
            client.send(i, proxy.listen_address)
            time.sleep(0.005)
        settle(proxy, target, 100)
        c = proxy.counters()[Direction.TO_TARGET]
    delivered = set(target.seqs())
    margin_s = 0.01  # loopback transit and the few microseconds between start() and t0
    inside = [i for i, t in enumerate(send_times) if window.start_s + margin_s <= t < window.end_s - margin_s]
    outside = [i for i, t in enumerate(send_times) if t < window.start_s - margin_s or t >= window.end_s + margin_s]
    assert inside and not delivered.intersection(inside)
    assert set(outside) <= delivered  # before and after the window everything arrives
    assert any(send_times[i] > window.end_s for i in delivered)
    assert c.dropped_blackout == c.received - c.forwarded == 200 - len(delivered)
    assert abs(c.dropped_blackout - 0.4 * 200) < 20


def test_blackout_at_run_time_both_directions(peers) -> None:
    client, target = peers
    with make_proxy(target) as proxy:
        send_paced(client, proxy.listen_address, 20, spacing_s=0.002)
        settle(proxy, target, 20)
        proxy.blackout(0.3)
        send_paced(client, proxy.listen_address, 20, spacing_s=0.002, first=100)
        send_paced(target, target.last_source, 20, spacing_s=0.002, first=100)
        time.sleep(0.35)
        send_paced(client, proxy.listen_address, 20, spacing_s=0.002, first=200)
        send_paced(target, target.last_source, 20, spacing_s=0.002, first=200)
        settle(proxy, target, 40)
        settle(proxy, client, 20)
        counters = proxy.counters()
    assert sorted(target.seqs()) == list(range(20)) + list(range(200, 220))
    assert sorted(client.seqs()) == list(range(200, 220))
    assert counters[Direction.TO_TARGET].dropped_blackout == 20
    assert counters[Direction.TO_CLIENT].dropped_blackout == 20


def run_pattern(seed: int) -> list[int]:
    client, target = Peer(), Peer()
    try:
        with make_proxy(target, seed=seed, loss_pct=30.0, duplicate_pct=10.0, reorder_pct=5.0,
                        reorder_depth=2) as proxy:
            send_paced(client, proxy.listen_address, 500)
            settle(proxy, target, 350)
            time.sleep(0.25)
        return target.seqs()
    finally:
        client.close()
        target.close()


def test_same_seed_gives_the_same_pattern() -> None:
    first, second, other = run_pattern(7), run_pattern(7), run_pattern(8)
    assert first == second
    assert first != other
    assert 250 < len(first) < 500


def test_bad_fault_values_are_named() -> None:
    with pytest.raises(UserInputError, match="loss_pct"):
        LinkFaults(loss_pct=150.0)
    with pytest.raises(UserInputError, match="delay_ms"):
        LinkFaults(delay_ms=float("nan"))
    with pytest.raises(UserInputError, match="reorder_depth"):
        LinkFaults(reorder_depth=0)
    with pytest.raises(UserInputError, match="duration_s"):
        Blackout(1.0, 0.0)


def test_command_line_proxy_forwards_and_stops_on_ctrl_c(peers) -> None:
    client, target = peers
    host, port = target.address
    proc = subprocess.Popen([sys.executable, "-m", "harness.faultproxy", "--listen", "127.0.0.1:0",
                             "--target", f"{host}:{port}", "--loss", "0", "--delay-ms", "5", "--seed", "3"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        banner = proc.stdout.readline()
        assert "listening on 127.0.0.1:" in banner, banner + proc.stderr.read()
        listen_port = int(banner.split("listening on 127.0.0.1:")[1].split(",")[0])
        send_paced(client, ("127.0.0.1", listen_port), 10, spacing_s=0.002)
        deadline = time.monotonic() + 3.0
        while len(target.received) < 10 and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=5)
    assert proc.returncode == 0, err
    assert target.seqs() == list(range(10))
    assert "to_target: received=10, forwarded=10" in out
