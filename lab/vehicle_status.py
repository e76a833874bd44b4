"""The vehicle's own events in a MAVLink log: its mode and arming changes, its state, its status texts.

`VehicleStatus` turns the messages of a tlog, in order, into (vehicle time, text, level) events: a HEARTBEAT's mode
(PX4's custom mode by name, `sim.mavlink.px4.px4_mode_name`; another autopilot's numbers) and arming when they
change, its system state when it turns critical (and back), and every STATUSTEXT (warnings and worse as WARN /
ERROR). The clock is the autopilot's: its messages' boot-time stamps (a message without one sits at the latest
before it). `VehicleStatusReader` feeds it from a tlog's bytes as they come (decoding only what it needs), for a
finished log (`read_vehicle_status`) or one a flight is still writing (lab.live_recording). Levels are Rerun's
text-log level names; nothing here imports Rerun.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from bridge.mission_log import frame_length, frame_source
from bridge.vehicle_clock import message_vehicle_time_s
from lab.replay_inputs import is_autopilot_heartbeat, message_source
from sim.mavlink.px4 import px4_mode_name

M = mavlink2
INFO, WARN, ERROR = "INFO", "WARN", "ERROR"
_CRITICAL_STATES = (M.MAV_STATE_CRITICAL, M.MAV_STATE_EMERGENCY, M.MAV_STATE_FLIGHT_TERMINATION)


def enum_name(enum: str, value: int) -> str:
    entry = M.enums.get(enum, {}).get(int(value))
    return entry.name if entry is not None else f"{enum}({int(value)})"


class VehicleStatus:
    """The vehicle's mode, arming, state and status texts as events, from its messages in order.

    `feed(msg)` takes every message of the log and returns the events it makes: (vehicle time, text, level). The
    autopilot is the first that sends an autopilot HEARTBEAT; its stamped messages move the clock.
    """

    def __init__(self) -> None:
        self.autopilot: tuple[int, int] | None = None
        self.time_s: float | None = None
        self._mode: str | None = None
        self._armed: bool | None = None
        self._state: int | None = None

    def feed(self, msg: Any) -> list[tuple[float, str, str]]:
        """The events of one message (mostly none)."""
        if self.autopilot is None and is_autopilot_heartbeat(msg):
            self.autopilot = message_source(msg)
        if self.autopilot is None or message_source(msg) != self.autopilot:
            return []
        stamp = message_vehicle_time_s(msg)
        if stamp is not None:
            self.time_s = stamp if self.time_s is None else max(self.time_s, stamp)
        t_s = 0.0 if self.time_s is None else self.time_s
        msg_id = msg.get_msgId()
        out: list[tuple[float, str, str]] = []
        if msg_id == M.MAVLINK_MSG_ID_HEARTBEAT:
            px4 = int(msg.autopilot) == M.MAV_AUTOPILOT_PX4
            mode = px4_mode_name(int(msg.custom_mode)) if px4 else \
                f"base_mode {int(msg.base_mode)}, custom_mode {int(msg.custom_mode)}"
            if mode != self._mode:
                out.append((t_s, f"mode: {mode}", INFO))
                self._mode = mode
            armed = bool(int(msg.base_mode) & M.MAV_MODE_FLAG_SAFETY_ARMED)
            if armed != self._armed:
                if self._armed is not None or armed:
                    out.append((t_s, "vehicle armed" if armed else "vehicle disarmed", INFO))
                self._armed = armed
            state = int(msg.system_status)
            if state != self._state:
                if state in _CRITICAL_STATES:
                    out.append((t_s, f"vehicle state: {enum_name('MAV_STATE', state)}", ERROR))
                elif self._state in _CRITICAL_STATES:
                    out.append((t_s, f"vehicle state: {enum_name('MAV_STATE', state)}", WARN))
                self._state = state
        elif msg_id == M.MAVLINK_MSG_ID_STATUSTEXT:
            severity = int(msg.severity)
            level = ERROR if severity <= M.MAV_SEVERITY_ERROR else \
                WARN if severity <= M.MAV_SEVERITY_WARNING else INFO
            text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode("utf-8", "replace")
            out.append((t_s, f"vehicle: {text.rstrip(chr(0))}", level))
        return out


_STATUS_MESSAGES = frozenset({M.MAVLINK_MSG_ID_HEARTBEAT, M.MAVLINK_MSG_ID_STATUSTEXT, M.MAVLINK_MSG_ID_ATTITUDE,
                              M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT})
"""What `VehicleStatusReader` decodes: the status messages and the stamped ones that move the clock."""


def _frame_message_id(frame: bytes) -> int | None:
    if frame[0] == 0xFD and len(frame) >= 10:
        return frame[7] | frame[8] << 8 | frame[9] << 16
    if frame[0] == 0xFE and len(frame) >= 6:
        return frame[5]
    return None


class VehicleStatusReader:
    """`VehicleStatus` over a tlog's bytes, fed as they come (the whole file, or what a flight appended since).

    Decodes only the messages `VehicleStatus` needs (_STATUS_MESSAGES), skips those of `exclude_source` (the
    bridge's own), keeps a record cut short for the next `feed`, and stops at bytes that start no record.
    """

    def __init__(self, exclude_source: tuple[int, int] | None = None) -> None:
        self.status = VehicleStatus()
        self.exclude_source = exclude_source
        self._parser = M.MAVLink(None, 0, 0)
        self._parser.robust_parsing = True
        self._buffer = b""
        self.broken = False

    def feed(self, data: bytes) -> list[tuple[float, str, str]]:
        """The events of the records completed by `data`."""
        if self.broken:
            return []
        buf = self._buffer + data
        pos, out = 0, []
        while pos + 8 < len(buf):
            length = frame_length(buf, pos + 8)
            if length is None:
                if pos + 8 + 3 > len(buf):
                    break  # the header is not all there yet
                self.broken = True
                break
            end = pos + 8 + length
            if end > len(buf):
                break
            frame = buf[pos + 8:end]
            pos = end
            if _frame_message_id(frame) not in _STATUS_MESSAGES:
                continue
            if self.exclude_source is not None and frame_source(frame) == self.exclude_source:
                continue
            for msg in self._parser.parse_buffer(frame) or []:
                if msg.get_msgId() != M.MAVLINK_MSG_ID_BAD_DATA:
                    out.extend(self.status.feed(msg))
        self._buffer = buf[pos:]
        return out


def read_vehicle_status(path: Path, exclude_source: tuple[int, int] | None = None) -> list[tuple[float, str, str]]:
    """The vehicle's events (`VehicleStatus`) in a tlog: (vehicle time, text, level), in the log's order."""
    return VehicleStatusReader(exclude_source).feed(Path(path).read_bytes())
