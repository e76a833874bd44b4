"""What a replay reads: the received messages of a tlog, and what a flight's policy log says about it.

`read_received_messages` decodes a tlog's records as the bridge's link decoded them (robust parsing, the
bridge's own packets left out); `mission_from_meta`, `camera_from_meta`, `ekf_config_from_meta`,
`flight_config_from_meta` and `find_bundle` rebuild the flight's mission, camera, EKF and flight
configurations and bundle from the policy log's meta record; `route_start_boundaries` finds where each
actor phase began. `lab.replay` runs the flight's code on them. Nothing here imports torch or jsbsim.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from bridge.config import DEFAULT_FLIGHT_CONFIG, EkfConfig, FlightConfig
from bridge.mission_log import LogError, read_tlog
from policy.bundle import ActorBundle, BundleError, onnx_sha256, read_bundle
from sim.errors import UserInputError
from sim.world.mission import Mission
from sim.world.render import CameraConfig

M = mavlink2
_TLOG_STAMP_BYTES = 8


class ReplayError(UserInputError):
    """A log directory or tlog that cannot be replayed at all; names the file and what is missing."""


# ---------------------------------------------------------------------------------------------------
# Reading the received messages
# ---------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ReceivedMessage:
    """One message as the bridge handled it: its number (1 = first received), read time, the message."""

    index: int
    unix_time_us: int
    message: mavlink2.MAVLink_message


@dataclass(frozen=True)
class TlogMessages:
    """The decodable received messages of a tlog, and what could not be read."""

    path: Path
    messages: list[ReceivedMessage]
    sent_records: int
    """Records from the excluded sender (the bridge's own packets)."""
    undecodable_records: int
    """Records whose frame did not decode (bad CRC, unknown message id): skipped."""
    problems: list[str]
    """Why the file could not be read to its end (cut short, garbage), empty if it could."""


def read_received_messages(path: str | Path, exclude_source: tuple[int, int] | None = None) -> TlogMessages:
    """The messages of a tlog in file order, without those sent by `exclude_source` (system, component).

    Each record is decoded with a fresh common-dialect MAVLink 2 parser as the bridge's link decodes
    what it reads (robust parsing; MAVLink 1 frames too). A file that is cut short or turns into
    garbage is read up to its last complete record; `problems` says where it stopped. Raises
    ReplayError when the file cannot be opened.
    """
    path = Path(path)
    if not path.is_file():
        raise ReplayError(f"{path}: no such tlog file; give the .tlog of the flight")
    size = path.stat().st_size
    parser = mavlink2.MAVLink(None, 0, 0)
    parser.robust_parsing = True
    messages: list[ReceivedMessage] = []
    problems: list[str] = []
    sent = undecodable = 0
    consumed = 0
    try:
        for record in read_tlog(path):
            consumed += _TLOG_STAMP_BYTES + len(record.frame)
            if exclude_source is not None and record.source == exclude_source:
                sent += 1
                continue
            decoded = [m for m in (parser.parse_buffer(record.frame) or [])
                       if m.get_msgId() != M.MAVLINK_MSG_ID_BAD_DATA and not isinstance(m, mavlink2.MAVLink_unknown)]
            if not decoded:
                undecodable += 1
                continue
            for msg in decoded:
                messages.append(ReceivedMessage(len(messages) + 1, record.unix_time_us, msg))
    except LogError as exc:
        problems.append(f"the tlog stops being readable at byte {consumed} of {size}: {exc}; replayed the "
                        f"{len(messages)} messages before it")
    else:
        if consumed < size:
            problems.append(f"the tlog ends with a record cut short (bytes {consumed}..{size} of {size} ignored): "
                            f"replayed the {len(messages)} complete messages before it")
    return TlogMessages(path, messages, sent, undecodable, problems)


def is_autopilot_heartbeat(msg: mavlink2.MAVLink_message) -> bool:
    """The bridge link's discovery rule: a HEARTBEAT whose autopilot is not INVALID and that is not a GCS."""
    return msg.get_msgId() == M.MAVLINK_MSG_ID_HEARTBEAT and int(msg.autopilot) != M.MAV_AUTOPILOT_INVALID \
        and int(msg.type) != M.MAV_TYPE_GCS


def message_source(msg: mavlink2.MAVLink_message) -> tuple[int, int]:
    """The (system, component) that sent a message."""
    return msg.get_srcSystem(), msg.get_srcComponent()


# ---------------------------------------------------------------------------------------------------
# What a flight's policy log says
# ---------------------------------------------------------------------------------------------------


def mission_from_meta(meta: Mapping[str, Any], source: str) -> Mission:
    """The mission recorded in a policy log's meta record."""
    try:
        return Mission.model_validate(meta["mission"])
    except (KeyError, ValueError) as exc:
        raise ReplayError(f"{source}: the meta record's mission cannot be read ({exc})") from None


def camera_from_meta(meta: Mapping[str, Any]) -> CameraConfig:
    """The camera recorded in a policy log's meta record."""
    cam = dict(meta["camera"])
    for name in ("mount_offset_frd_m", "mount_rpy_deg"):
        cam[name] = tuple(cam[name])
    return CameraConfig(**cam)


def ekf_config_from_meta(meta: Mapping[str, Any]) -> EkfConfig:
    """The EKF configuration recorded in a policy log's meta record (JSON lists back to tuples)."""
    cfg = dict(meta["ekf_config"])
    cfg["sources"] = tuple(cfg["sources"])
    return EkfConfig(**cfg)


def flight_config_from_meta(meta: Mapping[str, Any]) -> FlightConfig:
    """The flight configuration recorded in a policy log's meta record (the default for logs without one)."""
    cfg = meta.get("flight_config")
    if not isinstance(cfg, Mapping):
        return DEFAULT_FLIGHT_CONFIG
    known = {f.name for f in fields(FlightConfig)}
    return FlightConfig(**{k: v for k, v in cfg.items() if k in known})


def find_bundle(meta: Mapping[str, Any], log_dir: Path, override: str | Path | None = None) -> ActorBundle:
    """The bundle that flew: `override`, else the path in the log, else a copy in the log directory.

    The candidate's ONNX checksum must equal the one the flight logged (manifest `onnx.sha256`); the
    error names every place looked at and what to pass instead.
    """
    want = str(meta.get("bundle_manifest", {}).get("onnx", {}).get("sha256", ""))
    logged = Path(str(meta.get("bundle", "")))
    candidates = [Path(override)] if override is not None else [logged, log_dir / logged.name]
    tried = []
    for path in candidates:
        if not path.is_file():
            tried.append(f"{path} (missing)")
            continue
        try:
            onnx_bytes, _manifest = read_bundle(path)
        except BundleError as exc:
            tried.append(f"{path} ({exc})")
            continue
        have = onnx_sha256(onnx_bytes)
        if want and have != want:
            tried.append(f"{path} (ONNX sha256 {have[:12]}..., the flight's is {want[:12]}...)")
            continue
        return ActorBundle.load(path)
    raise ReplayError(f"the bundle that flew (ONNX sha256 {want[:12] or '?'}...) was not found: tried "
                      f"{'; '.join(tried)}. Pass it with --policy FILE.snakefly")


def route_start_boundaries(events: Sequence[Mapping[str, Any]], messages: Sequence[ReceivedMessage]) -> list[int]:
    """How many messages had been handled when each actor phase began (the limiter starts from the EKF then).

    One per route_start event: the first, and one per resume after a link loss (follow_route runs again).
    From the event's `rx_count` when the bridge logged it; otherwise from its Unix time: a message is
    stamped (in the tlog) when it is read and handled in the same loop turn, before any event of that
    turn, so the messages handled before the event are exactly those stamped at or before it.
    """
    out = []
    for event in events:
        if event.get("event") != "route_start":
            continue
        if event.get("rx_count") is not None:
            out.append(int(event["rx_count"]))
        else:
            stamp = int(event["unix_us"])
            out.append(sum(1 for m in messages if m.unix_time_us <= stamp))
    return out
