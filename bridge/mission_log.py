"""A flight's logs, written as the flight goes, and their readers.

One directory per flight (docs/bridge.md, "Logs"):

* `flight.tlog`: every MAVLink packet both ways, each an 8-byte big-endian Unix time in microseconds
  followed by the raw frame: the format QGroundControl writes and pymavlink's `mavlogdump.py` and
  MAVExplorer read. Received frames are the vehicle's; sent ones carry the bridge's ids (1/191).
* `policy.jsonl`: one JSON object per line: a `meta` line first (format, mission,
  bundle, camera, observation spec, configs), then `step` lines (one per policy step: times, EKF state
  and covariance diagonal, gate test ratios and decisions, the actor's inputs and output, the setpoint
  sent, the watchdog's state) and `event` lines (checklist phases, commands, guard trips).
* `policy_depth.u8`: the depth stack (k, H, W) uint8 of every step that rendered one, appended raw;
  the step line's `depth_index` says which one.
* for `snakefly fly`, the SITL's ground-truth log (`*.csv`, sim/world/truth_log.py) and `trajectory.png`.

The flight loop flushes every file at the end of each loop turn (`MissionLog.flush`: one datagram read,
its message handled, the policy step it triggered sent and logged), so a crash of the bridge loses at
most the turn being handled; the readers ignore a cut-short last line or stack. Writes in a turn only
fill Python's buffers: the received packet's tlog record no longer costs a write system call before the
step it triggers (a write can stall for milliseconds behind the file system), and the setpoint leaves
before anything of its step is written. Writers used on their own (`flush_each_record=True`, the
default of `TlogWriter` and `PolicyLogWriter`) flush every record as before. Floats are written with Python's
repr, so they read back bit for bit (a replay can compare setpoints to 1e-6 and better).
"""

from __future__ import annotations

import json
import math
import struct
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np
from numpy.typing import NDArray

POLICY_LOG_FORMAT = "snakefly-policy-log"
POLICY_LOG_VERSION = 1
TLOG_NAME = "flight.tlog"
POLICY_LOG_NAME = "policy.jsonl"
DEPTH_LOG_NAME = "policy_depth.u8"

_TLOG_STAMP = struct.Struct(">Q")
_MAVLINK1_STX = 0xFE
_MAVLINK2_STX = 0xFD
_MAVLINK2_SIGNED_FLAG = 0x01
_MAVLINK2_SIGNATURE_BYTES = 13


class LogError(ValueError):
    """A log file that cannot be read: names the file, what is wrong and where."""


# ---------------------------------------------------------------------------------------------------
# tlog
# ---------------------------------------------------------------------------------------------------


class TlogWriter:
    """Appends (timestamp, frame) records to a .tlog; `write` is the link's tlog hook."""

    def __init__(self, path: str | Path, *, flush_each_record: bool = True) -> None:
        """flush_each_record: flush after every record; False leaves flushing to `flush()` (the flight loop)."""
        self.path = Path(path)
        try:
            self._file: IO[bytes] = self.path.open("wb")
        except OSError as exc:
            raise OSError(f"cannot write the tlog {self.path}: {exc}; choose a writable --log-dir") from None
        self.flush_each_record = flush_each_record
        self.records = 0

    def write(self, unix_time_us: int, frame: bytes) -> None:
        """One packet: 8-byte big-endian microseconds, then the raw MAVLink frame (flushed unless deferred)."""
        if self._file.closed:
            return  # the link may still send its last heartbeat while the flight closes
        self._file.write(_TLOG_STAMP.pack(int(unix_time_us)) + frame)
        if self.flush_each_record:
            self._file.flush()
        self.records += 1

    def flush(self) -> None:
        """Write what is buffered to the file."""
        if not self._file.closed:
            self._file.flush()

    def close(self) -> None:
        """Close the file."""
        if not self._file.closed:
            self._file.close()


@dataclass(frozen=True)
class TlogRecord:
    """One packet of a tlog: Unix time (microseconds) and the raw frame."""

    unix_time_us: int
    frame: bytes

    @property
    def source(self) -> tuple[int, int]:
        """(system id, component id) of the frame's sender."""
        return frame_source(self.frame)


def frame_length(buf: bytes, offset: int = 0) -> int | None:
    """Length of the MAVLink 1 or 2 frame starting at `offset`, or None if `buf` does not start one there."""
    if offset >= len(buf):
        return None
    stx = buf[offset]
    if stx == _MAVLINK2_STX and offset + 3 <= len(buf):
        length = 12 + buf[offset + 1]
        if buf[offset + 2] & _MAVLINK2_SIGNED_FLAG:
            length += _MAVLINK2_SIGNATURE_BYTES
        return length
    if stx == _MAVLINK1_STX and offset + 2 <= len(buf):
        return 8 + buf[offset + 1]
    return None


def frame_source(frame: bytes) -> tuple[int, int]:
    """(system id, component id) of a raw MAVLink 1 or 2 frame."""
    if frame and frame[0] == _MAVLINK2_STX and len(frame) >= 7:
        return frame[5], frame[6]
    if frame and frame[0] == _MAVLINK1_STX and len(frame) >= 5:
        return frame[3], frame[4]
    raise ValueError(f"not a MAVLink frame: {frame[:8].hex()}")


def read_tlog(path: str | Path) -> Iterator[TlogRecord]:
    """The records of a tlog in order; a record cut short at the end (a crash) is ignored.

    Raises LogError naming the file and the byte offset when a record does not start a MAVLink frame.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise LogError(f"cannot read the tlog {path}: {exc}") from None
    pos = 0
    n = len(data)
    while pos + _TLOG_STAMP.size < n:
        length = frame_length(data, pos + _TLOG_STAMP.size)
        if length is None:
            if pos + _TLOG_STAMP.size + 3 > n:
                return  # the last record's header is cut short
            raise LogError(f"{path}: byte {pos + _TLOG_STAMP.size} does not start a MAVLink frame (0x"
                           f"{data[pos + _TLOG_STAMP.size]:02x}); the file is not a tlog or is damaged there")
        end = pos + _TLOG_STAMP.size + length
        if end > n:
            return
        (stamp,) = _TLOG_STAMP.unpack_from(data, pos)
        yield TlogRecord(int(stamp), data[pos + _TLOG_STAMP.size:end])
        pos = end


# ---------------------------------------------------------------------------------------------------
# policy log
# ---------------------------------------------------------------------------------------------------


def _clean(value: Any) -> Any:
    """JSON-ready: numpy -> Python, non-finite floats -> None (strict JSON has no NaN)."""
    if isinstance(value, Mapping):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    if isinstance(value, np.ndarray):
        return _clean(value.tolist())
    if isinstance(value, np.generic):
        return _clean(value.item())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


class PolicyLogWriter:
    """Writes policy.jsonl and policy_depth.u8 into a directory, flushing every record."""

    def __init__(self, directory: str | Path, meta: Mapping[str, Any], depth_shape: tuple[int, int, int], *,
                 flush_each_record: bool = True) -> None:
        """flush_each_record: flush after every record; False leaves flushing to `flush()` (the flight loop)."""
        self.directory = Path(directory)
        self.flush_each_record = True  # the meta record is flushed at once either way
        self.depth_shape = tuple(int(v) for v in depth_shape)
        try:
            self._lines: IO[str] = (self.directory / POLICY_LOG_NAME).open("w", encoding="utf-8")
            self._depth: IO[bytes] = (self.directory / DEPTH_LOG_NAME).open("wb")
        except OSError as exc:
            raise OSError(f"cannot write the policy log in {self.directory}: {exc}; choose a writable "
                          f"--log-dir") from None
        self.depth_frames = 0
        self.steps = 0
        self._write({"kind": "meta", "format": POLICY_LOG_FORMAT, "format_version": POLICY_LOG_VERSION,
                     "depth_file": DEPTH_LOG_NAME, "depth_shape": list(self.depth_shape), "depth_dtype": "uint8",
                     **meta})
        self.flush_each_record = flush_each_record

    def _write(self, record: Mapping[str, Any]) -> None:
        if self._lines.closed:
            return
        self._lines.write(json.dumps(_clean(record), separators=(",", ":")) + "\n")
        if self.flush_each_record:
            self._lines.flush()

    def flush(self) -> None:
        """Write what is buffered to both files."""
        for f in (self._lines, self._depth):
            if not f.closed:
                f.flush()

    def write_depth(self, stack: NDArray[np.uint8]) -> int:
        """Append one depth stack; returns its index."""
        if tuple(stack.shape) != self.depth_shape or stack.dtype != np.uint8:
            raise ValueError(f"depth stack {stack.shape} {stack.dtype} does not fit the log's {self.depth_shape} uint8")
        self._depth.write(np.ascontiguousarray(stack).tobytes())
        if self.flush_each_record:
            self._depth.flush()
        self.depth_frames += 1
        return self.depth_frames - 1

    def write_step(self, record: Mapping[str, Any]) -> None:
        """One policy step (see the module docstring for its fields)."""
        self._write({"kind": "step", **record})
        self.steps += 1

    def write_event(self, record: Mapping[str, Any]) -> None:
        """A checklist event (phase, command, guard trip)."""
        self._write({"kind": "event", **record})

    def close(self) -> None:
        """Close both files."""
        if not self._lines.closed:
            self._lines.close()
        if not self._depth.closed:
            self._depth.close()


@dataclass(frozen=True)
class PolicyLog:
    """A policy log read back: the meta record, the step and event records, and the depth stacks."""

    meta: dict[str, Any]
    steps: list[dict[str, Any]]
    events: list[dict[str, Any]]
    depth: NDArray[np.uint8]
    """(n, k, H, W): every complete stack in the depth file."""

    def depth_of(self, step: Mapping[str, Any]) -> NDArray[np.uint8] | None:
        """The depth stack a step record points to, or None (a step without one, or past a cut-short file)."""
        index = step.get("depth_index")
        if index is None or index >= len(self.depth):
            return None
        return self.depth[int(index)]


def read_policy_log(directory: str | Path) -> PolicyLog:
    """Read policy.jsonl and policy_depth.u8 of a flight directory; cut-short last records are ignored."""
    directory = Path(directory)
    path = directory / POLICY_LOG_NAME
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise LogError(f"cannot read the policy log {path}: {exc}") from None
    lines = text.split("\n")
    if lines and lines[-1] == "":
        lines.pop()
    elif lines:
        lines.pop()  # no newline at the end: the last line was being written when the bridge stopped
    records = []
    for number, line in enumerate(lines, start=1):
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError as exc:
            raise LogError(f"{path}:{number}: not a JSON record ({exc})") from None
    if not records or records[0].get("kind") != "meta" or records[0].get("format") != POLICY_LOG_FORMAT:
        raise LogError(f"{path}: not a snakefly policy log (its first line must be the meta record of format "
                       f"{POLICY_LOG_FORMAT!r})")
    meta = records[0]
    shape = tuple(int(v) for v in meta["depth_shape"])
    size = int(np.prod(shape))
    depth_path = directory / DEPTH_LOG_NAME
    raw = depth_path.read_bytes() if depth_path.exists() else b""
    count = len(raw) // size
    depth = np.frombuffer(raw[:count * size], dtype=np.uint8).reshape((count, *shape))
    steps = [r for r in records[1:] if r.get("kind") == "step"]
    events = [r for r in records[1:] if r.get("kind") == "event"]
    return PolicyLog(meta=meta, steps=steps, events=events, depth=depth)


class MissionLog:
    """The flight directory: the tlog (opened at once, so no packet is missed) and the policy log.

    The policy log opens with `start_policy_log` once the bundle and camera are known. Records are
    buffered until `flush()`, which the flight loop calls at the end of every loop turn (module
    docstring); `flush_each_record=True` flushes every record instead.
    """

    def __init__(self, directory: str | Path, *, flush_each_record: bool = False) -> None:
        self.directory = Path(directory)
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise OSError(f"cannot create the log directory {self.directory}: {exc}; choose a writable "
                          f"--log-dir") from None
        self.flush_each_record = flush_each_record
        self.tlog = TlogWriter(self.directory / TLOG_NAME, flush_each_record=flush_each_record)
        self.policy: PolicyLogWriter | None = None

    @property
    def tlog_path(self) -> Path:
        """Where the tlog is."""
        return self.tlog.path

    def start_policy_log(self, meta: Mapping[str, Any], depth_shape: tuple[int, int, int]) -> PolicyLogWriter:
        """Open policy.jsonl / policy_depth.u8 with their meta record."""
        self.policy = PolicyLogWriter(self.directory, meta, depth_shape, flush_each_record=self.flush_each_record)
        return self.policy

    def flush(self) -> None:
        """Write every buffered record to its file (the flight loop: at the end of each loop turn)."""
        self.tlog.flush()
        if self.policy is not None:
            self.policy.flush()

    def event(self, record: Mapping[str, Any]) -> None:
        """Log a checklist event (dropped before the policy log is open)."""
        if self.policy is not None:
            self.policy.write_event(record)

    def close(self) -> None:
        """Close every file."""
        self.tlog.close()
        if self.policy is not None:
            self.policy.close()
