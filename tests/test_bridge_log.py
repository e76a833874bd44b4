"""The mission log's files and readers (bridge/mission_log.py): tlog, policy log, cut-short files.

Frames are real MAVLink 2 bytes from pymavlink's encoder; the tlog is read back both by our reader and
by pymavlink's own `mavutil` tlog reader (what mavlogdump.py uses). A flight's tlog is checked with
mavlogdump.py itself in tests/test_bridge_flight.py.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from bridge.mission_log import (
    DEPTH_LOG_NAME,
    POLICY_LOG_NAME,
    LogError,
    MissionLog,
    PolicyLogWriter,
    TlogWriter,
    frame_length,
    frame_source,
    read_policy_log,
    read_tlog,
)
from sim.mavlink.px4 import VELOCITY_YAW_TYPE_MASK

VEHICLE = mavlink2.MAVLink(None, 1, 1)
BRIDGE = mavlink2.MAVLink(None, 1, 191)


def _frames() -> list[bytes]:
    return [
        VEHICLE.heartbeat_encode(2, 12, 157, 6 << 16, 4).pack(VEHICLE),
        BRIDGE.set_position_target_local_ned_encode(1234, 1, 1, 1, VELOCITY_YAW_TYPE_MASK, 0, 0, 0, 1.5, -0.25, 0.1,
                                                    0, 0, 0, 0.5, 0).pack(BRIDGE),
        VEHICLE.statustext_encode(2, b"Crash detected").pack(VEHICLE),
    ]


def test_tlog_round_trip_and_pymavlink_reads_it(tmp_path: Path) -> None:
    path = tmp_path / "f.tlog"
    writer = TlogWriter(path)
    frames = _frames()
    for i, frame in enumerate(frames):
        writer.write(1_700_000_000_000_000 + i * 1000, frame)
    writer.close()
    records = list(read_tlog(path))
    assert [r.frame for r in records] == frames
    assert [r.source for r in records] == [(1, 1), (1, 191), (1, 1)]
    assert records[1].unix_time_us - records[0].unix_time_us == 1000
    mlog = mavutil.mavlink_connection(str(path), dialect="common")
    types = []
    while (msg := mlog.recv_match()) is not None:
        types.append(msg.get_type())
        if msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
            assert (msg.vx, msg.type_mask) == (1.5, VELOCITY_YAW_TYPE_MASK)
            assert msg._timestamp == pytest.approx(1_700_000_000.001)
    assert types == ["HEARTBEAT", "SET_POSITION_TARGET_LOCAL_NED", "STATUSTEXT"]


def test_tlog_cut_short_and_garbage(tmp_path: Path) -> None:
    path = tmp_path / "f.tlog"
    writer = TlogWriter(path)
    for frame in _frames():
        writer.write(1, frame)
    writer.close()
    data = path.read_bytes()
    path.write_bytes(data[:-5])  # the last record was being written when the bridge died
    assert len(list(read_tlog(path))) == 2
    path.write_bytes(data + b"\x00" * 8 + b"garbage!!")
    with pytest.raises(LogError, match="does not start a MAVLink frame"):
        list(read_tlog(path))


def test_frame_helpers() -> None:
    frame = _frames()[0]
    assert frame_length(frame) == len(frame)
    assert frame_length(b"\x00\x01") is None
    assert frame_source(frame) == (1, 1)
    with pytest.raises(ValueError):
        frame_source(b"\x01\x02\x03")


def test_policy_log_round_trip(tmp_path: Path) -> None:
    writer = PolicyLogWriter(tmp_path, {"mission": {"name": "x"}}, (2, 3, 4))
    stacks = [np.full((2, 3, 4), i, dtype=np.uint8) for i in range(3)]
    value = 0.1 + 0.2  # not exactly representable: must come back bit for bit
    for i, stack in enumerate(stacks):
        index = writer.write_depth(stack)
        writer.write_step({"step": i, "depth_index": index, "x": value, "nan": math.nan,
                           "arr": np.array([1.0, np.inf])})
    writer.write_event({"event": "land"})
    writer.close()
    log = read_policy_log(tmp_path)
    assert log.meta["format_version"] == 1 and log.meta["depth_shape"] == [2, 3, 4]
    assert [s["step"] for s in log.steps] == [0, 1, 2]
    assert log.steps[0]["x"] == value and log.steps[0]["nan"] is None and log.steps[0]["arr"] == [1.0, None]
    assert np.array_equal(log.depth_of(log.steps[2]), stacks[2])
    assert [e["event"] for e in log.events] == ["land"]
    for line in (tmp_path / POLICY_LOG_NAME).read_text().splitlines():
        json.loads(line)  # strict JSON (no NaN tokens) for other tools


def test_policy_log_cut_short(tmp_path: Path) -> None:
    writer = PolicyLogWriter(tmp_path, {}, (1, 2, 2))
    for i in range(3):
        writer.write_step({"step": i, "depth_index": writer.write_depth(np.zeros((1, 2, 2), np.uint8))})
    writer.close()
    lines = (tmp_path / POLICY_LOG_NAME).read_bytes()
    (tmp_path / POLICY_LOG_NAME).write_bytes(lines[:-7])  # half of the last step line
    depth = (tmp_path / DEPTH_LOG_NAME).read_bytes()
    (tmp_path / DEPTH_LOG_NAME).write_bytes(depth[:-1])  # half of the last stack
    log = read_policy_log(tmp_path)
    assert [s["step"] for s in log.steps] == [0, 1]
    assert len(log.depth) == 2 and log.depth_of({"depth_index": 2}) is None


def test_policy_log_rejects_other_files(tmp_path: Path) -> None:
    (tmp_path / POLICY_LOG_NAME).write_text('{"kind": "step"}\n')
    with pytest.raises(LogError, match="not a snakefly policy log"):
        read_policy_log(tmp_path)
    (tmp_path / POLICY_LOG_NAME).write_text("not json\n")
    with pytest.raises(LogError, match=":1: not a JSON record"):
        read_policy_log(tmp_path)
    with pytest.raises(LogError, match="cannot read"):
        read_policy_log(tmp_path / "missing")


def test_mission_log_directory(tmp_path: Path) -> None:
    log = MissionLog(tmp_path / "a" / "b")
    log.event({"event": "dropped: the policy log is not open yet"})
    log.start_policy_log({}, (1, 1, 1))
    log.event({"event": "kept"})
    log.tlog.write(5, _frames()[0])
    log.close()
    log.tlog.write(6, _frames()[0])  # after close: ignored, as the link's last heartbeat may be
    assert [e["event"] for e in read_policy_log(tmp_path / "a" / "b").events] == ["kept"]
    assert len(list(read_tlog(log.tlog_path))) == 1
