"""A flight streamed to a Rerun viewer while it flies, from its logs as they grow (`fly --view`, `bridge --view`).

The flight itself is not touched: the bridge writes its log directory as always (bridge/mission_log.py flushes
every file at the end of each loop turn; the SITL flushes every truth-log row), and a separate process,
`python -m lab.live_recording LOG_DIR --url URL`, follows the files and hands every complete new record to
lab/recording.py's `FlightRecorder`, the same code that records a finished flight: so the live stream holds
what `--record` writes afterwards, entity by entity. Only files written since the feed started count (`--since-ns`;
a reused log directory's old files are skipped until the flight rewrites them). When its standard input closes
(the command's flight is over, or the command died), the feed reads what is left, logs the static trails and
the metrics, and exits.

Being a process of its own, the feed costs the flight loop no time under the interpreter lock; it runs in a
session of its own, so the Ctrl-C that tells the bridge to hold and land does not stop it. `LiveFeed` is the
command's side: start, wait until it is ready, stop.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import IO, Any

import numpy as np

from bridge.mission_log import DEPTH_LOG_NAME, POLICY_LOG_FORMAT, POLICY_LOG_NAME, TLOG_NAME
from lab.recording import APPLICATION_ID, FlightRecorder, close_stream, flight_blueprint, flight_recording_id
from lab.vehicle_status import VehicleStatusReader
from sim.world.truth_log import COLUMNS as TRUTH_COLUMNS
from sim.world.truth_log import TruthLog

POLL_S = 0.1
"""How often the feed looks for new records (wall seconds)."""
READY_LINE = "live feed ready"
FEED_OUTPUT_NAME = "viewer_feed.txt"
"""The feed's own messages (Rerun's warnings), in the flight's log directory."""
_MTIME_SLACK_NS = 100_000_000  # file times come from a coarse clock: count files up to 0.1 s older than the start
_TRUTH_NUMERIC = len(TRUTH_COLUMNS) - 1


class _Tail:
    """The bytes appended to a file since the last read (from the start again if the file was rewritten)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.offset = 0

    def read(self) -> bytes:
        try:
            size = self.path.stat().st_size
        except FileNotFoundError:
            return b""
        if size < self.offset:
            self.offset = 0
        if size == self.offset:
            return b""
        with self.path.open("rb") as f:
            f.seek(self.offset)
            data = f.read(size - self.offset)
        self.offset += len(data)
        return data


class _Lines:
    """Complete lines appended to a text file (a line still being written waits for its end)."""

    def __init__(self, path: Path) -> None:
        self._tail = _Tail(path)
        self._partial = b""

    def read(self) -> list[str]:
        data = self._partial + self._tail.read()
        lines = data.split(b"\n")
        self._partial = lines.pop()
        return [line.decode("utf-8", errors="replace") for line in lines]


def truth_rows(lines: list[str]) -> TruthLog | None:
    """Truth-log data rows (no comments, no header) as a TruthLog, as sim.world.truth_log reads them; None if none."""
    rows = [next(csv.reader(io.StringIO(line))) for line in lines if line and not line.startswith("#")]
    rows = [r for r in rows if len(r) == len(TRUTH_COLUMNS) and r[0] != TRUTH_COLUMNS[0]]
    if not rows:
        return None
    num = np.array([[float(v) for v in r[:_TRUTH_NUMERIC]] for r in rows], dtype=np.float64)
    return TruthLog(t_s=num[:, 0], position_ned_m=num[:, 1:4], velocity_ned_mps=num[:, 4:7],
                    acceleration_ned_mps2=num[:, 7:10], quaternion_wxyz=num[:, 10:14], rotor_commands=num[:, 14:18],
                    nav_state=num[:, 18].astype(np.int64), armed=num[:, 19] > 0.5, crashed=num[:, 20] > 0.5,
                    events=tuple((float(r[0]), r[-1]) for r in rows if r[-1]))


class LiveFlightFeed:
    """Follows one log directory and logs what is new to `rec` (through a FlightRecorder), poll by poll."""

    def __init__(self, log_dir: Path, rec: Any, since_ns: int) -> None:
        self.log_dir = Path(log_dir)
        self.rec = rec
        self.since_ns = since_ns - _MTIME_SLACK_NS
        self.recorder: FlightRecorder | None = None
        self._policy: _Lines | None = None
        self._pending: list[dict[str, Any]] = []
        self._depth_size = 0
        self._depth_shape: tuple[int, ...] = ()
        self._truth_path: Path | None = None
        self._truth: _Lines | None = None
        self._tlog: _Tail | None = None
        self._status: VehicleStatusReader | None = None

    def _fresh(self, path: Path) -> bool:
        try:
            return path.stat().st_mtime_ns >= self.since_ns
        except FileNotFoundError:
            return False

    def poll(self, final: bool = False) -> None:
        """Log every complete record written since the last poll (final: also steps whose depth never came)."""
        if self._policy is None:
            path = self.log_dir / POLICY_LOG_NAME
            if not self._fresh(path):
                return
            self._policy = _Lines(path)
        for line in self._policy.read():
            self._policy_record(json.loads(line))
        if self.recorder is None:
            return
        self._log_pending(final)
        self._poll_truth()
        self._poll_tlog()

    def _policy_record(self, record: dict[str, Any]) -> None:
        kind = record.get("kind")
        if self.recorder is None:
            if kind != "meta" or record.get("format") != POLICY_LOG_FORMAT:
                raise ValueError(f"{self.log_dir / POLICY_LOG_NAME}: not a snakefly policy log (no meta record first)")
            self.recorder = FlightRecorder(self.rec, record, str(self.log_dir / POLICY_LOG_NAME))
            self.rec.send_blueprint(flight_blueprint(mission=self.recorder.mission))
            self._depth_size = int(np.prod(record["depth_shape"]))
            self._depth_shape = tuple(int(v) for v in record["depth_shape"])
            ids = record.get("bridge_ids", (1, 191))
            self._status = VehicleStatusReader((int(ids[0]), int(ids[1])))
        elif kind == "step":
            self._pending.append(record)
        elif kind == "event":
            self.recorder.add_event(record)

    def _log_pending(self, final: bool) -> None:
        assert self.recorder is not None
        depth_path = self.log_dir / DEPTH_LOG_NAME
        size = depth_path.stat().st_size if depth_path.is_file() else 0
        while self._pending:
            step = self._pending[0]
            index = step.get("depth_index")
            stack = None
            if index is not None:
                end = (int(index) + 1) * self._depth_size
                if end > size and not final:
                    return  # its stack is not in the file yet
                if end <= size:
                    with depth_path.open("rb") as f:
                        f.seek(int(index) * self._depth_size)
                        raw = f.read(self._depth_size)
                    stack = np.frombuffer(raw, dtype=np.uint8).reshape(self._depth_shape)
            self.recorder.add_step(self._pending.pop(0), stack)

    def _poll_truth(self) -> None:
        assert self.recorder is not None
        if self._truth is None:
            fresh = [p for p in self.log_dir.glob("*.csv") if self._fresh(p)]
            if not fresh:
                return
            self._truth_path = max(fresh, key=lambda p: p.stat().st_mtime_ns)
            self._truth = _Lines(self._truth_path)
        rows = truth_rows(self._truth.read())
        if rows is not None:
            self.recorder.add_truth(rows)

    def _poll_tlog(self) -> None:
        assert self.recorder is not None and self._status is not None
        if self._tlog is None:
            path = self.log_dir / TLOG_NAME
            if not self._fresh(path):
                return
            self._tlog = _Tail(path)
        for t_s, text, level in self._status.feed(self._tlog.read()):
            self.recorder.add_status(t_s, text, level)

    def finish(self) -> None:
        """The flight is over: log what is left, then the static trails and the metrics (FlightRecorder.finish)."""
        self.poll(final=True)
        if self.recorder is not None:
            self.recorder.finish(self.log_dir, self._truth_path)


def run_feed(log_dir: Path, url: str, since_ns: int, stop: threading.Event, poll_s: float = POLL_S,
             ready: IO[str] | None = None) -> LiveFlightFeed:
    """Follow `log_dir`, streaming to the viewer at `url`, until `stop` is set; then finish and disconnect."""
    import rerun as rr

    rec = rr.RecordingStream(APPLICATION_ID, recording_id=flight_recording_id(log_dir))
    rec.set_sinks(rr.GrpcSink(url))  # the blueprint follows with the policy log's meta record (the mission's view)
    feed = LiveFlightFeed(log_dir, rec, since_ns)
    if ready is not None:
        print(READY_LINE, file=ready, flush=True)
    try:
        while not stop.wait(poll_s):
            feed.poll()
        feed.finish()
    finally:
        close_stream(rec)
    return feed


class LiveFeed:
    """The command's side of a feed: `python -m lab.live_recording` started, ready, and stopped when done."""

    def __init__(self, log_dir: Path, url: str, since_ns: int, ready_timeout_s: float = 60.0) -> None:
        self.log_dir = Path(log_dir)
        self.output_path = self.log_dir / FEED_OUTPUT_NAME
        self._output = self.output_path.open("w", encoding="utf-8")
        self.proc = subprocess.Popen([sys.executable, "-m", "lab.live_recording", str(self.log_dir), "--url", url,
                                      "--since-ns", str(since_ns)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=self._output, text=True, start_new_session=True)
        assert self.proc.stdout is not None
        line = _read_line(self.proc.stdout, ready_timeout_s)
        if line is None or line.strip() != READY_LINE:
            self.proc.kill()
            self.proc.wait()
            raise RuntimeError(f"the viewer feed did not start (see {self.output_path})")

    def stop(self, timeout_s: float = 120.0) -> str:
        """Tell the feed the flight is over and wait for it to finish: its last line (or why it has none)."""
        try:
            out, _ = self.proc.communicate(timeout=timeout_s)  # closes its stdin first: the feed's signal to end
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            out = f"viewer: the feed took longer than {timeout_s:g} s to finish and was stopped"
        finally:
            self._output.close()
        lines = [ln for ln in (out or "").splitlines() if ln.strip()]
        if self.proc.returncode not in (0, None) and not lines:
            return f"viewer: the feed failed (exit code {self.proc.returncode}; see {self.output_path})"
        return lines[-1] if lines else "viewer: the feed ended"


def _read_line(stream: IO[str], timeout_s: float) -> str | None:
    """One line of a child's output, or None if none comes within the timeout."""
    result: list[str] = []
    reader = threading.Thread(target=lambda: result.append(stream.readline()), daemon=True)
    reader.start()
    reader.join(timeout_s)
    return result[0] if result else None


def main(argv: list[str] | None = None) -> int:
    """`python -m lab.live_recording LOG_DIR --url URL [--since-ns NS]`: the feed (stops when stdin closes)."""
    parser = argparse.ArgumentParser(prog="python -m lab.live_recording", description=__doc__.splitlines()[0])
    parser.add_argument("log_dir", type=Path)
    parser.add_argument("--url", required=True, help="the viewer's gRPC URL (rerun+http://HOST:PORT/proxy)")
    parser.add_argument("--since-ns", type=int, default=None,
                        help="count only files written since this time (time.time_ns(); default: now)")
    parser.add_argument("--poll-s", type=float, default=POLL_S)
    args = parser.parse_args(argv)
    stop = threading.Event()

    def wait_for_eof() -> None:
        sys.stdin.read()
        stop.set()

    threading.Thread(target=wait_for_eof, daemon=True).start()
    since_ns = args.since_ns if args.since_ns is not None else time.time_ns()
    feed = run_feed(args.log_dir, args.url, since_ns, stop, args.poll_s, ready=sys.stdout)
    recorder = feed.recorder
    if recorder is None:
        print(f"viewer: no policy log appeared in {args.log_dir}: nothing streamed")
        return 1
    print(f"viewer: streamed the flight live ({recorder.steps} steps, {recorder.truth_rows} truth rows, "
          f"{recorder.events} events)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
