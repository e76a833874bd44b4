"""The SITL's MAVLink 2 endpoint: it makes an `Autopilot` look like a PX4 quadrotor on the wire.

One `MavlinkEndpoint` owns one or more UDP links (PX4 SITL opens two: the offboard-API link, local port
14580 sending to 14540, and the ground-station link, 18570 sending to 14550). Each link learns its
client's address from the first valid MAVLink frame it receives and until then sends to its default
remote port, as PX4 does. Everything a client sends is parsed datagram by datagram with pymavlink's
common dialect (robust parsing, so hostile bytes never raise); everything the vehicle publishes is
built from the Autopilot's *estimate* (never the ground truth) and stamped with simulated time.

What PX4 behaviour is copied, and from where, is written in docs/sitl.md; the numbers (stream rates,
sensor bits, capability bits) are gathered in the frozen tables below, PX4's mode numbers and their
encoding in `sim.mavlink.px4`. The endpoint does no timing of its own: the runner (`sim/sitl.py`) calls
`receive()` when a socket is readable and `publish()` after every simulation step.
"""

from __future__ import annotations

import logging
import math
import socket
import struct
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import TYPE_CHECKING, Any, NamedTuple

from pymavlink.dialects.v20 import common as mavlink2

from sim.errors import UserInputError
from sim.mavlink.px4 import px4_base_mode, px4_custom_mode, px4_mode_parts, px4_version_word
from sim.mavlink.signing import RejectionLog, SigningPolicy, SigningSetup, share_signing, sync_rejection_counters
from sim.world.frames import GeodeticPoint, geodetic_to_ned, ned_to_geodetic

if TYPE_CHECKING:  # the endpoint only duck-types the Autopilot; importing it would load JSBSim
    from sim.autopilot.stack import Autopilot

log = logging.getLogger(__name__)

MAVMessage = mavlink2.MAVLink_message

# ---------------------------------------------------------------------------------------------------
# Identity
# ---------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class VehicleIdentity:
    """Who the endpoint claims to be: a PX4 quadrotor, system 1, autopilot component 1."""

    system_id: int = 1
    component_id: int = mavlink2.MAV_COMP_ID_AUTOPILOT1
    mav_type: int = mavlink2.MAV_TYPE_QUADROTOR
    autopilot: int = mavlink2.MAV_AUTOPILOT_PX4
    # The PX4 release whose behaviour the SITL follows; clients (QGroundControl) show it.
    flight_sw_version: int = px4_version_word(1, 15, 0)
    uid: int = 0x534E414B45464C59  # "SNAKEFLY": a fixed UID, so tools recognise the same vehicle
    # Only what the endpoint implements. MISSION_INT: the mission protocol is spoken in its int form, to
    # the minimum (the stored plan is always empty: a download gets MISSION_COUNT 0, an upload MISSION_ACK
    # UNSUPPORTED); MAVSDK refuses any mission transfer, even that download, without this bit. No
    # MISSION_FLOAT (the deprecated MISSION_ITEM form), no FTP.
    capabilities: int = (mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                         | mavlink2.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                         | mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                         | mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                         | mavlink2.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                         | mavlink2.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                         | mavlink2.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET)


# ---------------------------------------------------------------------------------------------------
# Parameter value encoding
# ---------------------------------------------------------------------------------------------------

_INT_PARAM_TYPES = {
    mavlink2.MAV_PARAM_TYPE_UINT8: "<B", mavlink2.MAV_PARAM_TYPE_INT8: "<b",
    mavlink2.MAV_PARAM_TYPE_UINT16: "<H", mavlink2.MAV_PARAM_TYPE_INT16: "<h",
    mavlink2.MAV_PARAM_TYPE_UINT32: "<I", mavlink2.MAV_PARAM_TYPE_INT32: "<i",
}


def encode_param_value(value: float, param_type: int) -> float:
    """The float that goes into PARAM_VALUE.param_value / PARAM_SET.param_value.

    PX4 encodes integer parameters bytewise: the int's little-endian bytes are reinterpreted as the
    float32 field (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE); MAVSDK decodes them that way.
    """
    if param_type == mavlink2.MAV_PARAM_TYPE_REAL32:
        return float(value)
    fmt = _INT_PARAM_TYPES.get(param_type)
    if fmt is None:
        raise ValueError(f"parameter type {param_type} is not an int or REAL32 MAV_PARAM_TYPE")
    raw = struct.pack(fmt, int(value)).ljust(4, b"\x00")
    return struct.unpack("<f", raw)[0]


def decode_param_value(wire_value: float, param_type: int) -> float:
    """Inverse of `encode_param_value`: the parameter's value from the float on the wire."""
    if param_type == mavlink2.MAV_PARAM_TYPE_REAL32:
        return float(wire_value)
    fmt = _INT_PARAM_TYPES.get(param_type)
    if fmt is None:
        raise ValueError(f"parameter type {param_type} is not an int or REAL32 MAV_PARAM_TYPE")
    raw = struct.pack("<f", wire_value)[: struct.calcsize(fmt)]
    return float(struct.unpack(fmt, raw)[0])


# ---------------------------------------------------------------------------------------------------
# Stream rates
# ---------------------------------------------------------------------------------------------------

M = mavlink2  # short alias for the tables below
MAVLINK_MSG_ID_TIMESYNC = M.MAVLINK_MSG_ID_TIMESYNC
MAVLINK_MSG_ID_HEARTBEAT = M.MAVLINK_MSG_ID_HEARTBEAT

# PX4's MAVLINK_MODE_ONBOARD defaults (src/modules/mavlink/mavlink_main.cpp, configure_streams_to_default),
# the mode PX4 SITL runs on its offboard-API link (14580 -> 14540). GPS_RAW_INT is "unlimited" there, i.e.
# sent on every new fix: it is polled at 20 Hz and sent only when the fix is new.
ONBOARD_RATES_HZ: Mapping[int, float] = {
    M.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    M.MAVLINK_MSG_ID_TIMESYNC: 10.0,
    M.MAVLINK_MSG_ID_HIGHRES_IMU: 50.0,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0,
    M.MAVLINK_MSG_ID_ATTITUDE: 100.0,
    M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 50.0,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 50.0,
    M.MAVLINK_MSG_ID_GPS_RAW_INT: 20.0,
    M.MAVLINK_MSG_ID_SYS_STATUS: 5.0,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0,
    M.MAVLINK_MSG_ID_BATTERY_STATUS: 0.5,
    M.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    M.MAVLINK_MSG_ID_ESTIMATOR_STATUS: 1.0,
}

# PX4's MAVLINK_MODE_NORMAL defaults, the mode of PX4 SITL's ground-station link (18570 -> 14550).
NORMAL_RATES_HZ: Mapping[int, float] = {
    M.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    M.MAVLINK_MSG_ID_ATTITUDE: 15.0,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 5.0,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 1.0,
    M.MAVLINK_MSG_ID_GPS_RAW_INT: 1.0,
    M.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
    M.MAVLINK_MSG_ID_BATTERY_STATUS: 0.5,
    M.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    M.MAVLINK_MSG_ID_ESTIMATOR_STATUS: 0.5,
}

_SCHEDULE_EPS_S = 1e-9


class StreamScheduler:
    """Which periodic messages are due at a simulated time, with per-message intervals.

    Intervals follow SET_MESSAGE_INTERVAL's convention: -1 disables a stream, 0 restores its default,
    a positive value is the interval in microseconds. Times are simulated seconds, so fast mode sends
    the same messages per simulated second as real time.
    """

    def __init__(self, default_rates_hz: Mapping[int, float]) -> None:
        for msg_id, rate in default_rates_hz.items():
            if not (rate > 0.0 and math.isfinite(rate)):
                raise ValueError(f"default rate of message {msg_id} must be a positive number of Hz, got {rate}")
        self._default_interval_s = {int(k): 1.0 / v for k, v in default_rates_hz.items()}
        self._interval_s: dict[int, float] = dict(self._default_interval_s)
        self._next_due_s: dict[int, float] = dict.fromkeys(self._interval_s, 0.0)
        self._earliest_s = 0.0

    def set_interval_us(self, msg_id: int, interval_us: float, now_s: float) -> None:
        """Apply SET_MESSAGE_INTERVAL semantics (-1 off, 0 default, > 0 microseconds)."""
        msg_id = int(msg_id)
        if interval_us < 0:
            self._interval_s.pop(msg_id, None)
            self._next_due_s.pop(msg_id, None)
        else:
            if interval_us == 0:
                default = self._default_interval_s.get(msg_id)
                if default is None:
                    self._interval_s.pop(msg_id, None)
                    self._next_due_s.pop(msg_id, None)
                    self._update_earliest()
                    return
                interval_s = default
            else:
                interval_s = interval_us * 1e-6
            self._interval_s[msg_id] = interval_s
            self._next_due_s[msg_id] = now_s
        self._update_earliest()

    def interval_us(self, msg_id: int) -> int:
        """Current interval of a message in microseconds, -1 when it is not streamed."""
        interval = self._interval_s.get(int(msg_id))
        return -1 if interval is None else round(interval * 1e6)

    def streamed_ids(self) -> list[int]:
        """The message ids streamed now."""
        return list(self._interval_s)

    def due(self, now_s: float) -> list[int]:
        """Messages due at `now_s`; advances their next due time. Empty most of the time (cheap check)."""
        if now_s + _SCHEDULE_EPS_S < self._earliest_s:
            return []
        out = []
        for msg_id, next_s in self._next_due_s.items():
            if now_s + _SCHEDULE_EPS_S >= next_s:
                out.append(msg_id)
                nxt = next_s + self._interval_s[msg_id]
                # After a pause (lockstep wait, time jump) restart the period instead of bursting.
                self._next_due_s[msg_id] = nxt if nxt > now_s else now_s + self._interval_s[msg_id]
        self._update_earliest()
        return out

    def _update_earliest(self) -> None:
        self._earliest_s = min(self._next_due_s.values(), default=math.inf)


# ---------------------------------------------------------------------------------------------------
# Links
# ---------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LinkConfig:
    """One UDP link: the local port the SITL binds and the default remote port it sends to."""

    name: str
    local_port: int
    remote_port: int
    bind_host: str = "127.0.0.1"
    remote_host: str = "127.0.0.1"
    rates_hz: Mapping[int, float] = field(default_factory=lambda: dict(ONBOARD_RATES_HZ))
    coalesce_datagrams: bool = False
    """Queue outgoing frames and send them several to a datagram when `MavlinkLink.flush()` is called (or
    the datagram is full) instead of one datagram per frame as PX4 does. Same frames in the same order:
    MAVLink over UDP allows several frames per datagram and clients parse them all (pymavlink's mavudp
    buffers the whole datagram, MAVSDK's MavlinkReceiver loops over it). For --speed max, where each
    sendto and each wake-up of the receiving process costs the simulation time."""


# PX4 SITL's ports (ROMFS px4-rc.mavlink): what MAVSDK, MAVProxy and QGroundControl expect by default.
PX4_OFFBOARD_LOCAL_PORT = 14580
PX4_OFFBOARD_REMOTE_PORT = 14540
PX4_GCS_LOCAL_PORT = 18570
PX4_GCS_REMOTE_PORT = 14550


def px4_sitl_links(*, offboard_local_port: int = PX4_OFFBOARD_LOCAL_PORT,
                   offboard_remote_port: int = PX4_OFFBOARD_REMOTE_PORT,
                   gcs_local_port: int | None = PX4_GCS_LOCAL_PORT,
                   gcs_remote_port: int = PX4_GCS_REMOTE_PORT,
                   bind_host: str = "127.0.0.1", remote_host: str = "127.0.0.1",
                   coalesce_datagrams: bool = False) -> list[LinkConfig]:
    """The two links PX4 SITL opens: offboard API (onboard rates) and ground station (normal rates).

    `gcs_local_port=None` leaves the ground-station link out; `coalesce_datagrams` see LinkConfig.
    """
    links = [LinkConfig("offboard", offboard_local_port, offboard_remote_port, bind_host, remote_host,
                        dict(ONBOARD_RATES_HZ), coalesce_datagrams)]
    if gcs_local_port is not None:
        links.append(LinkConfig("gcs", gcs_local_port, gcs_remote_port, bind_host, remote_host,
                                dict(NORMAL_RATES_HZ), coalesce_datagrams))
    return links


@dataclass
class LinkCounters:
    """What one link received and sent; hostile input shows up in the rx_* counters, never as a crash."""

    rx_datagrams: int = 0
    rx_messages: int = 0
    rx_bad_crc: int = 0
    rx_bad_data: int = 0          # bytes that are not a MAVLink frame (bad prefix, bad length, bad flags)
    rx_truncated: int = 0         # a datagram that ended inside a frame
    rx_unknown: int = 0           # well-formed frames of message ids the common dialect does not know
    rx_other_target: int = 0      # messages addressed to another system or component
    rx_rejected_setpoints: int = 0
    rx_rejected_commands: int = 0  # commands answered with DENIED / UNSUPPORTED / FAILED / TEMP. REJECTED
    rx_unsupported_commands: int = 0
    rx_unknown_params: int = 0
    rx_ignored: int = 0           # valid messages the vehicle does not act on (client heartbeats, ...)
    rx_errors: int = 0            # socket errors and parser failures outside pymavlink's robust mode
    # With signing on (--signing-key): packets rejected before any handler saw them.
    rx_unsigned_rejected: int = 0  # unsigned (or MAVLink 1), not on the allow-list
    rx_bad_signature: int = 0      # signed with another key, or altered after signing
    rx_replay_rejected: int = 0    # a timestamp not newer than the stream's newest: a replayed or stale packet
    tx_messages: int = 0
    tx_datagrams: int = 0         # equal to tx_messages unless the link coalesces frames (LinkConfig)
    tx_errors: int = 0            # messages that could not be packed or sent

    def as_dict(self) -> dict[str, int]:
        """Counters by name."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


# ---------------------------------------------------------------------------------------------------
# Fast framing of the high-rate streams
# ---------------------------------------------------------------------------------------------------

_V2_HEADER = struct.Struct("<BBBBBBBHB")
_V2_LEN_FLAGS_SEQ = struct.Struct("<BBBB")  # the header bytes after the marker that change per frame
_V2_CRC = struct.Struct("<H")
# pymavlink's own CRC-16/MCRF4XX function (fastcrc's C code when installed, as pymavlink uses it).
_MCRF4XX: Callable[[bytes, int], int] | None = getattr(mavlink2, "mcrf4xx", None)


class FramePacker:
    """Unsigned MAVLink 2 frames of one message type, built from field values without a message object.

    The same bytes as pymavlink's `MAVLink_message.pack` (its payload struct, trailing-zero truncation,
    header, CRC with CRC_EXTRA; tests/test_frame_packer.py compares them), at about a quarter of the cost:
    pymavlink builds a message object, a header object and a bytearray per frame. For the streams sent
    at 30-100 Hz; anything signed goes through pymavlink (`MavlinkLink.send` decides).
    """

    def __init__(self, msg_cls: type[MAVMessage]) -> None:
        if list(msg_cls.fieldnames) != list(msg_cls.ordered_fieldnames):
            raise ValueError(f"{msg_cls.msgname}: its wire order differs from its field order; FramePacker "
                             f"takes field values in wire order, use pymavlink's pack for this message")
        self.msg_cls = msg_cls
        self.msg_id = int(msg_cls.id)
        self._payload = msg_cls.unpacker
        self._crc_extra = bytes([msg_cls.crc_extra])
        self._array_fields = tuple(i for i, n in enumerate(msg_cls.array_lengths) if n)
        # The header bytes after the sequence number (system, component, 24-bit id) per sender.
        self._header_tails: dict[tuple[int, int], bytes] = {}

    def message(self, values: Sequence[Any]) -> MAVMessage:
        """The pymavlink message of these field values (for signing, logging)."""
        return self.msg_cls(*values)

    def frame(self, values: Sequence[Any], seq: int, system_id: int, component_id: int) -> bytes:
        """The unsigned MAVLink 2 frame of these field values (in the message's field order)."""
        if self._array_fields:
            flat: list[Any] = []
            for i, v in enumerate(values):
                if i in self._array_fields:
                    flat.extend(v)
                else:
                    flat.append(v)
            values = flat
        payload = self._payload.pack(*values)
        # MAVLink 2 drops trailing zero bytes of the payload, keeping at least one byte.
        payload = payload.rstrip(b"\x00") or payload[:1]
        tail = self._header_tails.get((system_id, component_id))
        if tail is None:
            tail = _V2_HEADER.pack(mavlink2.PROTOCOL_MARKER_V2, 0, 0, 0, 0, system_id, component_id,
                                   self.msg_id & 0xFFFF, self.msg_id >> 16)[5:]
            self._header_tails[(system_id, component_id)] = tail
        body = _V2_LEN_FLAGS_SEQ.pack(len(payload), 0, 0, seq) + tail + payload
        if _MCRF4XX is not None:
            crc = _MCRF4XX(self._crc_extra, _MCRF4XX(body, 0xFFFF))
        else:
            x25 = mavlink2.x25crc(body)
            x25.accumulate(self._crc_extra)
            crc = x25.crc
        return b"\xfd" + body + _V2_CRC.pack(crc)


class FieldValues(NamedTuple):
    """A message given as its field values, for `MavlinkLink.send` to frame with a `FramePacker`.

    (A NamedTuple: one is built per streamed message, and a frozen dataclass costs a microsecond.)
    """

    packer: FramePacker
    values: tuple[Any, ...]

    def get_type(self) -> str:
        """The message name (as MAVMessage.get_type)."""
        return str(self.packer.msg_cls.msgname)


_PACKERS = {m.id: FramePacker(m) for m in (
    mavlink2.MAVLink_attitude_message, mavlink2.MAVLink_attitude_quaternion_message,
    mavlink2.MAVLink_highres_imu_message, mavlink2.MAVLink_global_position_int_message,
    mavlink2.MAVLink_local_position_ned_message, mavlink2.MAVLink_timesync_message)}


# The reason pymavlink gives a packet that its signing checks rejected (robust parsing turns the error into BAD_DATA).
_SIGNATURE_REJECTED_REASON = "Invalid signature"

# At most this many datagrams are read per socket per wake, so that a flood cannot starve the simulation.
MAX_DATAGRAMS_PER_WAKE = 256
MAX_DATAGRAM_BYTES = 65535
# A coalesced datagram stays within the UDP payload of one 1500-byte Ethernet frame (1500 - 20 IP - 8 UDP),
# so that it is never fragmented on a real network (--bind 0.0.0.0).
COALESCED_DATAGRAM_MAX_BYTES = 1472


class MavlinkLink:
    """A UDP socket with its own MAVLink encoder (sequence numbers), parser, schedule and counters.

    With a `SigningPolicy` the parser accepts only signed packets (the policy's allow-list aside) and
    the encoder signs everything it sends, with the same signing state (`sim.mavlink.signing.share_signing`).
    """

    def __init__(self, config: LinkConfig, identity: VehicleIdentity, signing: SigningPolicy | None = None) -> None:
        self.config = config
        self.counters = LinkCounters()
        self.scheduler = StreamScheduler(config.rates_hz)
        self.remote_address: tuple[str, int] = (config.remote_host, int(config.remote_port))
        self.client_learnt = False
        self.client_system_id: int | None = None
        self.client_stamp_us = -1  # newest simulated-time stamp from the client (lockstep)
        self.last_gps_sent_s = -math.inf
        self._coalesce = bool(config.coalesce_datagrams)
        self._outbox: list[bytes] = []  # frames queued for the next datagram (coalescing links only)
        self._outbox_bytes = 0
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind((config.bind_host, int(config.local_port)))
        except OSError as exc:
            self.sock.close()
            raise OSError(exc.errno, f"MAVLink link {config.name!r}: cannot bind UDP {config.bind_host}:"
                                     f"{config.local_port} ({exc.strerror}); is another SITL or PX4 running? "
                                     f"Choose another port") from None
        self.sock.setblocking(False)
        self._encoder = mavlink2.MAVLink(None, identity.system_id, identity.component_id)
        self._parser = mavlink2.MAVLink(None, 0, 0)
        self._parser.robust_parsing = True
        self.signing = signing
        self._rejection_log: RejectionLog | None = None
        if signing is not None:
            try:
                signing.apply(self._parser)
            except BaseException:
                self.sock.close()
                raise
            share_signing(self._parser, self._encoder)
            self._rejection_log = RejectionLog(log, config.name)

    @property
    def local_port(self) -> int:
        """The UDP port actually bound (differs from the config when it asked for port 0)."""
        return int(self.sock.getsockname()[1])

    @property
    def encoder(self) -> mavlink2.MAVLink:
        """The pymavlink object that builds this link's messages (`encoder.heartbeat_encode(...)`)."""
        return self._encoder

    def fileno(self) -> int:
        """The socket's descriptor, for select()."""
        return self.sock.fileno()

    def send(self, msg: MAVMessage | FieldValues) -> None:
        """Pack and send one message to the client (or the default remote until a client is known)."""
        enc = self._encoder
        try:
            if type(msg) is FieldValues:
                if enc.signing.sign_outgoing:  # signing is pymavlink's: let it build the frame
                    buf = msg.packer.message(msg.values).pack(enc)
                else:
                    buf = msg.packer.frame(msg.values, enc.seq, enc.srcSystem, enc.srcComponent)
            else:
                buf = msg.pack(enc)
        except (struct.error, TypeError, ValueError, OverflowError) as exc:
            # A value that does not fit its field is a bug in a builder; count it and say which.
            self.counters.tx_errors += 1
            log.error("link %s: cannot pack %s: %s", self.config.name, msg.get_type(), exc)
            return
        enc.seq = (enc.seq + 1) % 256
        if self._coalesce:
            if self._outbox_bytes + len(buf) > COALESCED_DATAGRAM_MAX_BYTES:
                self.flush()
            self._outbox.append(buf)
            self._outbox_bytes += len(buf)
            return
        self._sendto(buf, 1)

    def flush(self) -> None:
        """Send the queued frames in one datagram (a coalescing link; otherwise nothing is queued)."""
        if not self._outbox:
            return
        frames = self._outbox
        self._outbox = []
        self._outbox_bytes = 0
        self._sendto(frames[0] if len(frames) == 1 else b"".join(frames), len(frames))

    def _sendto(self, data: bytes, n_messages: int) -> None:
        try:
            self.sock.sendto(data, self.remote_address)
            self.counters.tx_messages += n_messages
            self.counters.tx_datagrams += 1
        except OSError as exc:
            self.counters.tx_errors += n_messages
            log.debug("link %s: sendto %s failed: %s", self.config.name, self.remote_address, exc)

    def receive(self) -> list[tuple[MAVMessage, tuple[str, int]]]:
        """Read the pending datagrams; return the valid messages with the address each came from."""
        out: list[tuple[MAVMessage, tuple[str, int]]] = []
        for _ in range(MAX_DATAGRAMS_PER_WAKE):
            try:
                data, address = self.sock.recvfrom(MAX_DATAGRAM_BYTES)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:  # e.g. ICMP errors surfacing on the socket: count and go on
                self.counters.rx_errors += 1
                log.debug("link %s: recvfrom failed: %s", self.config.name, exc)
                break
            self.counters.rx_datagrams += 1
            for msg in self.parse_datagram(data):
                out.append((msg, address))
            if out and not self.client_learnt:
                # PX4 learns its partner from the first packet; we wait for a valid MAVLink frame, so
                # that a stray datagram cannot take the link away from the default remote.
                self.remote_address = (address[0], int(address[1]))
                self.client_learnt = True
                log.info("link %s: client at %s:%d", self.config.name, *self.remote_address)
        return out

    def parse_datagram(self, data: bytes) -> list[MAVMessage]:
        """Parse one datagram on its own (frames never span UDP datagrams); count what is not valid."""
        parser = self._parser
        # Reset the parser so that a truncated frame in one datagram cannot swallow the next datagram.
        parser.buf = bytearray()
        parser.buf_index = 0
        parser.expected_length = mavlink2.HEADER_LEN_V1 + 2
        parser.have_prefix_error = False
        try:
            msgs = parser.parse_buffer(data) or []
        except Exception as exc:  # robust_parsing should make this unreachable; never let it kill the SITL
            self.counters.rx_errors += 1
            log.warning("link %s: parser failed on a %d-byte datagram: %s", self.config.name, len(data), exc)
            return []
        if parser.buf_len() > 0:
            self.counters.rx_truncated += 1
        valid = []
        for msg in msgs:
            msg_id = msg.get_msgId()
            if msg_id == mavlink2.MAVLINK_MSG_ID_BAD_DATA:
                reason = str(getattr(msg, "reason", ""))
                if reason == _SIGNATURE_REJECTED_REASON and self.signing is not None:
                    pass  # counted by the policy, with its reason (below)
                elif "CRC" in reason:
                    self.counters.rx_bad_crc += 1
                else:
                    self.counters.rx_bad_data += 1
            elif isinstance(msg, mavlink2.MAVLink_unknown):
                self.counters.rx_unknown += 1
            else:
                self.counters.rx_messages += 1
                valid.append(msg)
        if self.signing is not None:
            self._count_signing()
        return valid

    def _count_signing(self) -> None:
        sync_rejection_counters(self.signing.counters, self.counters, self._rejection_log)  # type: ignore[union-attr]

    def refresh_signing(self) -> None:
        """Move the signing timestamp to the clock and save it when due (call about once a second)."""
        if self.signing is not None:
            self.signing.refresh()
            # Rejections after the last log line of a burst are reported here, a second later at most.
            self._rejection_log.update(self.signing.counters, time.monotonic())  # type: ignore[union-attr]

    def close(self) -> None:
        """Send what is queued, close the socket; with signing, save the timestamps (on shutdown)."""
        self.flush()
        self.sock.close()
        if self.signing is not None:
            self.signing.close()


# ---------------------------------------------------------------------------------------------------
# Commands
# ---------------------------------------------------------------------------------------------------

# MAV_CMD_COMPONENT_ARM_DISARM param2 that forces arming/disarming (PX4 and ArduPilot).
ARM_FORCE_MAGIC = 21196.0

# The vehicle's SYS_STATUS sensors: gyro, accel, mag, baro, GPS and the controllers PX4 reports.
SENSORS_PRESENT = (M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                   | M.MAV_SYS_STATUS_SENSOR_3D_MAG | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
                   | M.MAV_SYS_STATUS_SENSOR_GPS | M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
                   | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION | M.MAV_SYS_STATUS_SENSOR_YAW_POSITION
                   | M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
                   | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | M.MAV_SYS_STATUS_AHRS
                   | M.MAV_SYS_STATUS_PREARM_CHECK)
_ALWAYS_HEALTHY = SENSORS_PRESENT & ~(M.MAV_SYS_STATUS_SENSOR_GPS | M.MAV_SYS_STATUS_PREARM_CHECK)

GNSS_DATA_TIMEOUT_S = 1.0
"""EKF2 stops GNSS fusion when no usable fix came for 2 x GNSS_MAX_INTERVAL (0.5 s): "GPS data stopped"."""

# ESTIMATOR_STATUS.flags of a GNSS-aided solution, as EKF2's get_ekf_soln_status sets them when it fuses GNSS
# (velocity and height are GNSS-aided here: the SITL's estimator fuses no barometer).
_GNSS_AIDED_FLAGS = (M.ESTIMATOR_VELOCITY_HORIZ | M.ESTIMATOR_VELOCITY_VERT | M.ESTIMATOR_POS_HORIZ_REL
                     | M.ESTIMATOR_POS_HORIZ_ABS | M.ESTIMATOR_POS_VERT_ABS | M.ESTIMATOR_PRED_POS_HORIZ_REL
                     | M.ESTIMATOR_PRED_POS_HORIZ_ABS)

_GLOBAL_FRAMES_AMSL = (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT)
_GLOBAL_FRAMES_RELATIVE = (M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)

UINT16_UNKNOWN = 0xFFFF
# COMMAND_INT x/y: both INT32_MAX means "not set" (PX4 turns them into NaN); 0x7ff80000 is a float NaN's
# bits sent by mistake, which PX4 answers with FAILED.
COMMAND_INT_UNSET_XY = float(0x7FFFFFFF)
COMMAND_INT_NAN_XY = float(0x7FF80000)
INT16_UNKNOWN = 0x7FFF
STATUSTEXT_CHUNK_CHARS = 50


@dataclass(frozen=True)
class CommandArgs:
    """A COMMAND_LONG or COMMAND_INT, with its seven parameters in COMMAND_LONG's layout.

    For COMMAND_INT, param5/param6 are the raw x/y integers (degE7 in global frames) and param7 is z.
    """

    command: int
    param1: float
    param2: float
    param3: float
    param4: float
    param5: float
    param6: float
    param7: float
    is_int: bool = False
    frame: int = M.MAV_FRAME_GLOBAL

    @classmethod
    def from_message(cls, msg: MAVMessage) -> CommandArgs:
        """Arguments of a COMMAND_LONG or COMMAND_INT message."""
        if msg.get_msgId() == M.MAVLINK_MSG_ID_COMMAND_INT:
            return cls(int(msg.command), float(msg.param1), float(msg.param2), float(msg.param3),
                       float(msg.param4), float(msg.x), float(msg.y), float(msg.z), True, int(msg.frame))
        return cls(int(msg.command), float(msg.param1), float(msg.param2), float(msg.param3),
                   float(msg.param4), float(msg.param5), float(msg.param6), float(msg.param7))

    def altitude_above_home_m(self, home_alt_m: float) -> float | None:
        """The altitude in param7/z relative to home, or None when it is NaN (use the default).

        COMMAND_LONG altitudes are AMSL, as PX4 reads NAV_TAKEOFF's param7; COMMAND_INT tells its frame.
        """
        if not math.isfinite(self.param7):
            return None
        if self.is_int and self.frame in _GLOBAL_FRAMES_RELATIVE:
            return self.param7
        return self.param7 - home_alt_m


@dataclass
class _Outcome:
    """A command's MAV_RESULT and the messages to send after its COMMAND_ACK."""

    result: int
    followups: list[MAVMessage] = field(default_factory=list)


# ---------------------------------------------------------------------------------------------------
# The endpoint
# ---------------------------------------------------------------------------------------------------


def _time_ms(time_s: float) -> int:
    """time_boot_ms of a simulated time (via whole microseconds, so that 0.052 s is 52 ms, never 51)."""
    return (round(time_s * 1e6) // 1000) & 0xFFFFFFFF


def _time_us(time_s: float) -> int:
    return max(0, round(time_s * 1e6))


_NO_REPR_OFFSET_Q = (0.0, 0.0, 0.0, 0.0)
"""ATTITUDE_QUATERNION.repr_offset_q of a vehicle without a rotated estimator frame (pymavlink's default)."""


def _f(value: float) -> float:
    """A float field; NaN stays NaN (MAVLink's "unknown")."""
    return float(value)


def _clamp_int(value: float, lo: int, hi: int) -> int:
    if not math.isfinite(value):
        return 0
    return max(lo, min(hi, round(value)))


class MavlinkEndpoint:
    """PX4's MAVLink behaviour in front of an `Autopilot`, on one or more UDP links.

    Call `receive(link)` when a link's socket is readable and `publish()` after every simulation step.
    Counters of everything received (valid, hostile, rejected) are in `counters()`.
    """

    def __init__(self, autopilot: Autopilot, links: Sequence[LinkConfig],
                 identity: VehicleIdentity | None = None, signing: SigningSetup | None = None) -> None:
        """`signing`: sign every link (link id = its index in `links`, state file per link name)."""
        if not links:
            raise ValueError("MavlinkEndpoint needs at least one LinkConfig")
        self.autopilot = autopilot
        self.identity = identity or VehicleIdentity()
        self._statustext_id = 0  # id of the last chunked STATUSTEXT
        # The estimate and its geodetic position change only when the Autopilot steps: build them once
        # per step for all messages and links (the snapshot and the projection cost microseconds each).
        self._cache_time_s = math.nan
        self._cached_estimate: Any = None
        self._cached_geodetic: Any = None
        self.links: list[MavlinkLink] = []
        try:
            for link_id, cfg in enumerate(links):
                policy = signing.policy(cfg.name, link_id) if signing is not None else None
                self.links.append(MavlinkLink(cfg, self.identity, policy))
        except (OSError, UserInputError):
            self.close()
            raise
        self._builders: dict[int, Callable[[MavlinkLink], MAVMessage | FieldValues | None]] = {
            M.MAVLINK_MSG_ID_HEARTBEAT: self._build_heartbeat,
            M.MAVLINK_MSG_ID_SYS_STATUS: self._build_sys_status,
            M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._build_extended_sys_state,
            M.MAVLINK_MSG_ID_HOME_POSITION: self._build_home_position,
            M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._build_global_position_int,
            M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._build_local_position_ned,
            M.MAVLINK_MSG_ID_ATTITUDE: self._build_attitude,
            M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: self._build_attitude_quaternion,
            M.MAVLINK_MSG_ID_HIGHRES_IMU: self._build_highres_imu,
            M.MAVLINK_MSG_ID_GPS_RAW_INT: self._build_gps_raw_int,
            M.MAVLINK_MSG_ID_BATTERY_STATUS: self._build_battery_status,
            M.MAVLINK_MSG_ID_ESTIMATOR_STATUS: self._build_estimator_status,
            M.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._build_autopilot_version,
            M.MAVLINK_MSG_ID_TIMESYNC: self._build_timesync_request,
        }
        self._commands: dict[int, Callable[[CommandArgs, MavlinkLink], _Outcome]] = {
            M.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm_disarm,
            M.MAV_CMD_NAV_TAKEOFF: self._cmd_takeoff,
            M.MAV_CMD_NAV_LAND: self._cmd_land,
            M.MAV_CMD_DO_SET_MODE: self._cmd_set_mode,
            M.MAV_CMD_NAV_LOITER_UNLIM: self._cmd_hold,
            M.MAV_CMD_DO_REPOSITION: self._cmd_reposition,
            M.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            M.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_set_message_interval,
            M.MAV_CMD_GET_MESSAGE_INTERVAL: self._cmd_get_message_interval,
            M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._cmd_request_autopilot_capabilities,
        }
        self._handlers: dict[int, Callable[[MAVMessage, MavlinkLink], None]] = {
            M.MAVLINK_MSG_ID_COMMAND_LONG: self._on_command,
            M.MAVLINK_MSG_ID_COMMAND_INT: self._on_command,
            M.MAVLINK_MSG_ID_SET_MODE: self._on_set_mode,
            M.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED: self._on_set_position_target_local_ned,
            M.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET: self._on_set_attitude_target,
            M.MAVLINK_MSG_ID_PARAM_REQUEST_LIST: self._on_param_request_list,
            M.MAVLINK_MSG_ID_PARAM_REQUEST_READ: self._on_param_request_read,
            M.MAVLINK_MSG_ID_PARAM_SET: self._on_param_set,
            M.MAVLINK_MSG_ID_TIMESYNC: self._on_timesync,
            M.MAVLINK_MSG_ID_PING: self._on_ping,
            M.MAVLINK_MSG_ID_MISSION_REQUEST_LIST: self._on_mission_request_list,
            M.MAVLINK_MSG_ID_MISSION_COUNT: self._on_mission_count,
            M.MAVLINK_MSG_ID_MISSION_CLEAR_ALL: self._on_mission_clear_all,
            M.MAVLINK_MSG_ID_HEARTBEAT: self._on_ignored,
            # PX4 ignores the legacy stream request (it has SET_MESSAGE_INTERVAL); MAVProxy still sends it.
            M.MAVLINK_MSG_ID_REQUEST_DATA_STREAM: self._on_ignored,
        }

    # -- introspection -------------------------------------------------------------------------------

    @property
    def supported_commands(self) -> frozenset[int]:
        """MAV_CMD ids answered with something other than UNSUPPORTED."""
        return frozenset(self._commands)

    @property
    def streamable_messages(self) -> frozenset[int]:
        """Message ids that REQUEST_MESSAGE / SET_MESSAGE_INTERVAL accept."""
        return frozenset(self._builders)

    def link(self, name: str) -> MavlinkLink:
        """The link of that name ("offboard" or "gcs" for `px4_sitl_links`)."""
        for link in self.links:
            if link.config.name == name:
                return link
        raise KeyError(f"no MAVLink link named {name!r}; links: {[lk.config.name for lk in self.links]}")

    def counters(self) -> dict[str, int]:
        """All links' counters summed, by name (rx_bad_crc, rx_unknown, rx_rejected_setpoints, ...)."""
        total = LinkCounters()
        for link in self.links:
            for name, value in link.counters.as_dict().items():
                setattr(total, name, getattr(total, name) + value)
        return total.as_dict()

    @property
    def signing(self) -> bool:
        """Whether the links sign and check signatures."""
        return any(link.signing is not None for link in self.links)

    def refresh_signing(self) -> None:
        """Advance every link's signing timestamp to the clock and save it when due (about once a second)."""
        for link in self.links:
            link.refresh_signing()

    def flush(self) -> None:
        """Send every coalescing link's queued frames (the runner calls it before it waits or polls)."""
        for link in self.links:
            link.flush()

    def close(self) -> None:
        """Close every socket (and save the signing timestamps)."""
        for link in self.links:
            link.close()

    # -- outgoing ------------------------------------------------------------------------------------

    def publish(self) -> None:
        """Send the streams due at the Autopilot's current time and any new STATUSTEXT, on every link."""
        now_s = self.autopilot.time_s
        texts = self.autopilot.pop_status_texts()
        for link in self.links:
            for msg_id in link.scheduler.due(now_s):
                msg = self._builders[msg_id](link)
                if msg is not None:
                    link.send(msg)
            for severity, text in texts:
                for msg in self._statustext_messages(link, severity, text):
                    link.send(msg)

    def publish_status_texts(self) -> None:
        """Send the STATUSTEXTs queued since the last publish at once (the runner calls it after handling
        received messages, so that a command's text goes out with its COMMAND_ACK even while simulated
        time stands still in a lockstep hold)."""
        texts = self.autopilot.pop_status_texts()
        for link in self.links:
            for severity, text in texts:
                for msg in self._statustext_messages(link, severity, text):
                    link.send(msg)

    def send_timesync_request(self, link: MavlinkLink, time_s: float) -> None:
        """Send TIMESYNC(tc1 = 0, ts1 = simulated time in ns): the lockstep boundary marker."""
        link.send(link.encoder.timesync_encode(0, _time_us(time_s) * 1000))

    def send_message_now(self, link: MavlinkLink, msg_id: int) -> bool:
        """Build and send one message by id; False when it is not available now (e.g. no GPS fix yet)."""
        builder = self._builders.get(int(msg_id))
        if builder is None:
            return False
        if msg_id == M.MAVLINK_MSG_ID_GPS_RAW_INT:
            link.last_gps_sent_s = -math.inf  # a request always gets the newest fix
        msg = builder(link)
        if msg is None:
            return False
        link.send(msg)
        return True

    def _statustext_messages(self, link: MavlinkLink, severity: int, text: str) -> list[MAVMessage]:
        raw = text.encode("utf-8", errors="replace")
        if len(raw) <= STATUSTEXT_CHUNK_CHARS:
            return [link.encoder.statustext_encode(int(severity), raw)]
        # Longer texts go in chunks sharing a non-zero id (MAVLink's STATUSTEXT chunking).
        self._statustext_id = self._statustext_id % 0xFFFF + 1
        chunks = [raw[i:i + STATUSTEXT_CHUNK_CHARS] for i in range(0, len(raw), STATUSTEXT_CHUNK_CHARS)]
        return [link.encoder.statustext_encode(int(severity), c, self._statustext_id, seq)
                for seq, c in enumerate(chunks)]

    # -- message builders (PX4's estimate and status, simulated time) -------------------------------

    def _estimate(self) -> Any:
        """The Autopilot's estimate, snapshotted once per simulation step."""
        now_s = self.autopilot.time_s
        if now_s != self._cache_time_s:
            self._cache_time_s = now_s
            self._cached_estimate = self.autopilot.estimate
            self._cached_geodetic = None
        return self._cached_estimate

    def _estimate_geodetic(self) -> Any:
        """Geodetic position of the estimate (PX4's projection around home), once per step."""
        est = self._estimate()
        if self._cached_geodetic is None:
            self._cached_geodetic = ned_to_geodetic(est.position_ned_m, self.autopilot.home)
        return self._cached_geodetic

    def _main_sub_mode(self) -> tuple[int, int]:
        nav = self.autopilot.nav_state
        return int(nav.px4_main_mode), int(nav.px4_sub_mode)

    def _system_status(self) -> int:
        # PX4's HEARTBEAT: armed -> CRITICAL while a failsafe is active, else ACTIVE; disarmed -> STANDBY.
        ap = self.autopilot
        if ap.crashed:
            return M.MAV_STATE_EMERGENCY
        if not ap.armed:
            return M.MAV_STATE_STANDBY
        return M.MAV_STATE_CRITICAL if ap.failsafe else M.MAV_STATE_ACTIVE

    def _build_heartbeat(self, link: MavlinkLink) -> MAVMessage:
        main, sub = self._main_sub_mode()
        ident = self.identity
        return link.encoder.heartbeat_encode(ident.mav_type, ident.autopilot,
                                             px4_base_mode(main, self.autopilot.armed),
                                             px4_custom_mode(main, sub), self._system_status())

    def _prearm_ok(self) -> bool:
        # The Autopilot's own arming checks (sim/autopilot/stack.py arm()): a valid position estimate, not crashed.
        ap = self.autopilot
        est = self._estimate()
        return bool(est.position_valid and est.velocity_valid and ap.gps is not None and not ap.crashed)

    def _gnss_fusion_active(self) -> bool:
        """EKF2's control_status `gps` flag: the estimator runs and a 3D fix came within GNSS_DATA_TIMEOUT_S.

        A fix rejected by the gate (a glitch) keeps it set, as in EKF2, until the estimator resets to GNSS;
        a receiver reporting no fix (a GPS loss) clears it with its first such report, as EKF2's GNSS
        quality check (fix type >= 3) stops the fusion.
        """
        ap = self.autopilot
        gps = ap.gps
        return bool(gps is not None and gps.has_3d_fix and ap.time_s - gps.time_s <= GNSS_DATA_TIMEOUT_S
                    and ap.estimator.initialised)

    def _build_sys_status(self, link: MavlinkLink) -> MAVMessage:
        ap = self.autopilot
        health = _ALWAYS_HEALTHY
        # PX4's commander counts the GPS present and healthy only while EKF2 fuses GNSS (estimatorCheck.cpp:
        # setIsPresent(gps) under CS_GNSS_POS), so a lost GPS clears the bit while the position, dead-reckoned,
        # is still valid.
        if self._gnss_fusion_active() and self._estimate().position_valid:
            health |= M.MAV_SYS_STATUS_SENSOR_GPS
        if self._prearm_ok():
            health |= M.MAV_SYS_STATUS_PREARM_CHECK
        bat = ap.battery
        return link.encoder.sys_status_encode(
            SENSORS_PRESENT, SENSORS_PRESENT, health, 0,
            _clamp_int(bat.voltage_v * 1000.0, 0, 0xFFFE), _clamp_int(bat.current_a * 100.0, -1, 0x7FFF),
            _clamp_int(bat.remaining_frac * 100.0, 0, 100), 0, 0, 0, 0, 0, 0)

    def _build_extended_sys_state(self, link: MavlinkLink) -> MAVMessage:
        return link.encoder.extended_sys_state_encode(M.MAV_VTOL_STATE_UNDEFINED,
                                                      int(self.autopilot.landed_state))

    def _build_home_position(self, link: MavlinkLink) -> MAVMessage | None:
        ap = self.autopilot
        # PX4 publishes home once it has a global position; before the first fix there is none.
        if ap.gps is None or not self._estimate().position_valid:
            return None
        home = ap.home
        return link.encoder.home_position_encode(
            round(home.lat_deg * 1e7), round(home.lon_deg * 1e7), round(home.alt_m * 1000.0),
            0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, _time_us(ap.time_s))

    def _build_global_position_int(self, link: MavlinkLink) -> FieldValues | None:
        est = self._estimate()
        if not est.position_valid:
            return None
        pos = est.position_ned_m
        geo = self._estimate_geodetic()
        vel = est.velocity_ned_mps
        yaw_deg = math.degrees(float(est.euler_rad[2])) % 360.0
        return FieldValues(_PACKERS[M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT], (
            _time_ms(est.time_s), round(geo.lat_deg * 1e7), round(geo.lon_deg * 1e7),
            round(geo.alt_m * 1000.0), round(-float(pos[2]) * 1000.0),
            _clamp_int(vel[0] * 100.0, -32767, 32767), _clamp_int(vel[1] * 100.0, -32767, 32767),
            _clamp_int(vel[2] * 100.0, -32767, 32767), round(yaw_deg * 100.0) % 36000))

    def _build_local_position_ned(self, link: MavlinkLink) -> FieldValues | None:
        est = self._estimate()
        if not est.position_valid:
            return None
        p, v = est.position_ned_m.tolist(), est.velocity_ned_mps.tolist()
        return FieldValues(_PACKERS[M.MAVLINK_MSG_ID_LOCAL_POSITION_NED],
                           (_time_ms(est.time_s), p[0], p[1], p[2], v[0], v[1], v[2]))

    def _build_attitude(self, link: MavlinkLink) -> FieldValues:
        est = self._estimate()
        e, w = est.euler_rad.tolist(), est.angular_velocity_frd_radps.tolist()
        return FieldValues(_PACKERS[M.MAVLINK_MSG_ID_ATTITUDE],
                           (_time_ms(est.time_s), e[0], e[1], e[2], w[0], w[1], w[2]))

    def _build_attitude_quaternion(self, link: MavlinkLink) -> FieldValues:
        est = self._estimate()
        q, w = est.quaternion_wxyz.tolist(), est.angular_velocity_frd_radps.tolist()
        return FieldValues(_PACKERS[M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION],
                           (_time_ms(est.time_s), q[0], q[1], q[2], q[3], w[0], w[1], w[2], _NO_REPR_OFFSET_Q))

    def _build_highres_imu(self, link: MavlinkLink) -> FieldValues:
        imu = self.autopilot.imu
        a, g, m = imu.accel_frd_mps2.tolist(), imu.gyro_frd_radps.tolist(), imu.mag_frd_gauss.tolist()
        # fields_updated: accel, gyro, mag (bits 0-8), abs pressure, pressure altitude, temperature.
        updated = 0x1FF | 0x200 | 0x800 | 0x1000
        return FieldValues(_PACKERS[M.MAVLINK_MSG_ID_HIGHRES_IMU], (
            _time_us(imu.time_s), a[0], a[1], a[2], g[0], g[1], g[2], m[0], m[1], m[2],
            _f(imu.pressure_hpa), 0.0, _f(imu.pressure_altitude_m), _f(imu.temperature_degc), updated, 0))

    def _build_gps_raw_int(self, link: MavlinkLink) -> MAVMessage | None:
        gps = self.autopilot.gps
        if gps is None or gps.time_s <= link.last_gps_sent_s:
            return None  # PX4 sends GPS_RAW_INT per new fix
        link.last_gps_sent_s = gps.time_s
        v = gps.velocity_ned_mps
        ground_speed = math.hypot(float(v[0]), float(v[1]))
        cog_cdeg = round(math.degrees(math.atan2(float(v[1]), float(v[0]))) % 360.0 * 100.0) % 36000
        # HDOP/VDOP approximated as eph/epv over a 1 m user-equivalent range error.
        return link.encoder.gps_raw_int_encode(
            _time_us(gps.time_s), int(gps.fix_type), round(gps.lat_deg * 1e7), round(gps.lon_deg * 1e7),
            round(gps.alt_m * 1000.0), _clamp_int(gps.eph_m * 100.0, 0, 0xFFFE),
            _clamp_int(gps.epv_m * 100.0, 0, 0xFFFE), _clamp_int(ground_speed * 100.0, 0, 0xFFFE),
            cog_cdeg if ground_speed > 0.05 else UINT16_UNKNOWN, int(gps.satellites_visible),
            round(gps.alt_m * 1000.0), _clamp_int(gps.eph_m * 1000.0, 0, 0xFFFFFFFF),
            _clamp_int(gps.epv_m * 1000.0, 0, 0xFFFFFFFF), 0, 0, 0)

    def _build_battery_status(self, link: MavlinkLink) -> MAVMessage:
        bat = self.autopilot.battery
        # PX4 without per-cell data: total voltage in the first cell, the rest "unknown".
        voltages = [_clamp_int(bat.voltage_v * 1000.0, 0, 0xFFFE)] + [UINT16_UNKNOWN] * 9
        return link.encoder.battery_status_encode(
            0, M.MAV_BATTERY_FUNCTION_ALL, M.MAV_BATTERY_TYPE_LIPO, INT16_UNKNOWN, voltages,
            _clamp_int(bat.current_a * 100.0, -1, 0x7FFF), -1, -1,
            _clamp_int(bat.remaining_frac * 100.0, 0, 100), 0, M.MAV_BATTERY_CHARGE_STATE_OK)

    def _build_estimator_status(self, link: MavlinkLink) -> MAVMessage:
        """ESTIMATOR_STATUS as PX4's stream fills it from EKF2 (get_ekf_soln_status, get_innovation_test_status).

        Test ratios are EKF2's: the square root of innovation^2 / (gate^2 * innovation variance) of the
        newest fix, per group (horizontal position, height, velocity), NaN while GNSS is not fused (EKF2
        reports NaN without an aiding source of that kind). What the SITL's estimator does not model is
        sent as EKF2 sends it without that sensor: mag 0 (no magnetometer fusion: the heading error is a
        model, not a filter), hagl NaN (no range finder), tas 0 (no airspeed). The accuracies are the
        estimate's eph/epv (EKF2's local position accuracy), inf before the first fix.
        """
        est = self._estimate()
        ratios = self.autopilot.estimator.test_ratios
        gnss = self._gnss_fusion_active()
        flags = M.ESTIMATOR_ATTITUDE | (_GNSS_AIDED_FLAGS if gnss else M.ESTIMATOR_CONST_POS_MODE)
        if ratios["pos_h"] > 1.0 or ratios["vel"] > 1.0:
            flags |= M.ESTIMATOR_GPS_GLITCH  # EKF2: the newest GNSS position or velocity innovation was rejected

        def ratio(group: str) -> float:
            return math.sqrt(ratios[group]) if gnss else math.nan

        return link.encoder.estimator_status_encode(
            _time_us(est.time_s), flags, ratio("vel"), ratio("pos_h"), ratio("pos_v"), 0.0, math.nan, 0.0,
            float(est.eph_m), float(est.epv_m))

    def _build_autopilot_version(self, link: MavlinkLink) -> MAVMessage:
        ident = self.identity
        return link.encoder.autopilot_version_encode(
            ident.capabilities, ident.flight_sw_version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, ident.uid)

    def _build_timesync_request(self, link: MavlinkLink) -> FieldValues:
        return FieldValues(_PACKERS[M.MAVLINK_MSG_ID_TIMESYNC], (0, _time_us(self.autopilot.time_s) * 1000))

    # -- incoming ------------------------------------------------------------------------------------

    def receive(self, link: MavlinkLink) -> int:
        """Read and handle everything pending on a link's socket; returns the number of valid messages."""
        messages = link.receive()
        for msg, _address in messages:
            handler = self._handlers.get(msg.get_msgId())
            if handler is None:
                link.counters.rx_ignored += 1
                continue
            if link.client_system_id is None and msg.get_srcSystem() != self.identity.system_id:
                link.client_system_id = msg.get_srcSystem()
            try:
                handler(msg, link)
            except Exception:  # one bad message must not stop the vehicle; it is counted and logged
                link.counters.rx_errors += 1
                log.exception("link %s: handling %s failed", link.config.name, msg.get_type())
        return len(messages)

    def _targets_us(self, target_system: int, target_component: int | None = None) -> bool:
        """PX4's target rule: our system id or broadcast 0, and our component or broadcast 0."""
        if target_system not in (0, self.identity.system_id):
            return False
        return target_component is None or target_component in (0, self.identity.component_id)

    def _on_ignored(self, msg: MAVMessage, link: MavlinkLink) -> None:
        link.counters.rx_ignored += 1

    def _on_command(self, msg: MAVMessage, link: MavlinkLink) -> None:
        if not self._targets_us(int(msg.target_system), int(msg.target_component)):
            link.counters.rx_other_target += 1
            return
        args = CommandArgs.from_message(msg)
        handler = self._commands.get(args.command)
        if handler is None:
            outcome = _Outcome(M.MAV_RESULT_UNSUPPORTED)
            link.counters.rx_unsupported_commands += 1
        else:
            outcome = handler(args, link)
        if outcome.result != M.MAV_RESULT_ACCEPTED:
            link.counters.rx_rejected_commands += 1
        # What the command made the vehicle say goes out before its COMMAND_ACK, as PX4's commander reports a
        # failed pre-arm check before it answers: a client reading the ACK already has the reason.
        self.publish_status_texts()
        link.send(link.encoder.command_ack_encode(args.command, int(outcome.result), 0, 0,
                                                  msg.get_srcSystem(), msg.get_srcComponent()))
        for followup in outcome.followups:
            link.send(followup)

    # The handlers below map MAV_CMDs onto the Autopilot; NaN or out-of-range arguments are DENIED.

    def _cmd_arm_disarm(self, args: CommandArgs, link: MavlinkLink) -> _Outcome:
        force = args.param2 == ARM_FORCE_MAGIC
        if args.param1 == 1.0:
            return _Outcome(int(self.autopilot.arm(force=force)))
        if args.param1 == 0.0:
            return _Outcome(int(self.autopilot.disarm(force=force)))
        return _Outcome(M.MAV_RESULT_DENIED)

    def _cmd_takeoff(self, args: CommandArgs, link: MavlinkLink) -> _Outcome:
        altitude = args.altitude_above_home_m(self.autopilot.home.alt_m)
        return _Outcome(int(self.autopilot.takeoff(altitude)))

    def _cmd_land(self, args: CommandArgs, link: MavlinkLink) -> _Outcome:
        return _Outcome(int(self.autopilot.land()))

    def _cmd_hold(self, args: CommandArgs, link: MavlinkLink) -> _Outcome:
        return _Outcome(int(self.autopilot.hold()))

    def _cmd_reposition(self, args: CommandArgs, link: MavlinkLink) -> _Outcome:
        # PX4: p1 ground speed (<= 0: default), p2 MAV_DO_REPOSITION_FLAGS (bit 0: switch to Hold), p4 yaw in
        # radians (what PX4's navigator uses and MAVSDK sends), p5/p6 latitude/longitude, p7 altitude
        # (AMSL; COMMAND_INT: by its frame). NaN (COMMAND_INT: x = y = INT32_MAX) keeps that coordinate.
        if args.is_int and args.frame not in _GLOBAL_FRAMES_AMSL + _GLOBAL_FRAMES_RELATIVE:
            return _Outcome(M.MAV_RESULT_UNSUPPORTED)  # a global position is what the command carries
        lat, lon = args.param5, args.param6
        if args.is_int:
            if lat == lon == COMMAND_INT_NAN_XY:
                return _Outcome(M.MAV_RESULT_FAILED)  # a float NaN sent as int32, as PX4 answers it
            lat, lon = (math.nan, math.nan) if lat == lon == COMMAND_INT_UNSET_XY else (lat * 1e-7, lon * 1e-7)
        move = math.isfinite(lat) and math.isfinite(lon)  # PX4: otherwise the position does not change
        if move and not (abs(lat) <= 90.0 and abs(lon) <= 180.0):
            return _Outcome(M.MAV_RESULT_DENIED)
        home = self.autopilot.home
        rel_alt = args.altitude_above_home_m(home.alt_m)  # None: NaN, keep the altitude
        north = east = math.nan
        if move:
            north, east, _ = (float(c) for c in geodetic_to_ned(GeodeticPoint(lat, lon, home.alt_m), home))
        down = math.nan if rel_alt is None else -rel_alt
        change_mode = math.isfinite(args.param2) and bool(int(args.param2) & M.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE)
        return _Outcome(int(self.autopilot.reposition((north, east, down), args.param4, args.param1, change_mode)))

    def _set_mode(self, base_mode: float, main: float, sub: float) -> int:
        if not (math.isfinite(base_mode) and math.isfinite(main) and math.isfinite(sub)):
            return M.MAV_RESULT_DENIED
        # The armed bit (MAVSDK sets it when armed) says nothing about the wanted mode: ignore it.
        if not int(base_mode) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return M.MAV_RESULT_UNSUPPORTED  # legacy base-mode-only switching is not implemented
        if not (0 <= main <= 255 and 0 <= sub <= 255):
            return M.MAV_RESULT_DENIED
        return int(self.autopilot.set_px4_mode(int(main), int(sub)))

    def _cmd_set_mode(self, args: CommandArgs, link: MavlinkLink) -> _Outcome:
        return _Outcome(self._set_mode(args.param1, args.param2, args.param3))

    def _msg_id_arg(self, value: float) -> int | None:
        if not math.isfinite(value) or value < 0 or value > 0xFFFFFF or value != int(value):
            return None
        return int(value)

    def _cmd_request_message(self, args: CommandArgs, link: MavlinkLink) -> _Outcome:
        msg_id = self._msg_id_arg(args.param1)
        builder = self._builders.get(msg_id) if msg_id is not None else None
        if builder is None:
            return _Outcome(M.MAV_RESULT_DENIED)
        if msg_id == M.MAVLINK_MSG_ID_GPS_RAW_INT:
            link.last_gps_sent_s = -math.inf
        msg = builder(link)
        if msg is None:  # e.g. HOME_POSITION before the first fix
            return _Outcome(M.MAV_RESULT_TEMPORARILY_REJECTED)
        return _Outcome(M.MAV_RESULT_ACCEPTED, [msg])

    def _cmd_set_message_interval(self, args: CommandArgs, link: MavlinkLink) -> _Outcome:
        msg_id = self._msg_id_arg(args.param1)
        interval_us = args.param2
        if msg_id is None or msg_id not in self._builders or not math.isfinite(interval_us) \
                or (interval_us < 0 and interval_us != -1):
            return _Outcome(M.MAV_RESULT_DENIED)
        link.scheduler.set_interval_us(msg_id, interval_us, self.autopilot.time_s)
        return _Outcome(M.MAV_RESULT_ACCEPTED)

    def _cmd_get_message_interval(self, args: CommandArgs, link: MavlinkLink) -> _Outcome:
        msg_id = self._msg_id_arg(args.param1)
        if msg_id is None:
            return _Outcome(M.MAV_RESULT_DENIED)
        # MESSAGE_INTERVAL: -1 disabled, 0 not available, > 0 the interval.
        interval = link.scheduler.interval_us(msg_id) if msg_id in self._builders else 0
        return _Outcome(M.MAV_RESULT_ACCEPTED, [link.encoder.message_interval_encode(msg_id, interval)])

    def _cmd_request_autopilot_capabilities(self, args: CommandArgs, link: MavlinkLink) -> _Outcome:
        return _Outcome(M.MAV_RESULT_ACCEPTED, [self._build_autopilot_version(link)])

    def _on_set_mode(self, msg: MAVMessage, link: MavlinkLink) -> None:
        if not self._targets_us(int(msg.target_system)):
            link.counters.rx_other_target += 1
            return
        main, sub = px4_mode_parts(int(msg.custom_mode))
        result = self._set_mode(float(msg.base_mode), float(main), float(sub))
        if result != M.MAV_RESULT_ACCEPTED:
            link.counters.rx_rejected_commands += 1
        # PX4's commander turns SET_MODE into DO_SET_MODE and acknowledges that command.
        link.send(link.encoder.command_ack_encode(M.MAV_CMD_DO_SET_MODE, result, 0, 0,
                                                  msg.get_srcSystem(), msg.get_srcComponent()))

    def _note_client_stamp(self, link: MavlinkLink, stamp_us: int) -> None:
        if stamp_us > link.client_stamp_us:
            link.client_stamp_us = stamp_us

    def _on_set_position_target_local_ned(self, msg: MAVMessage, link: MavlinkLink) -> None:
        if not self._targets_us(int(msg.target_system), int(msg.target_component)):
            link.counters.rx_other_target += 1
            return
        accepted = self.autopilot.set_position_target_local_ned(
            int(msg.type_mask), (msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz),
            (msg.afx, msg.afy, msg.afz), float(msg.yaw), float(msg.yaw_rate), int(msg.coordinate_frame))
        if not accepted:
            link.counters.rx_rejected_setpoints += 1
        self._note_client_stamp(link, int(msg.time_boot_ms) * 1000)

    def _on_set_attitude_target(self, msg: MAVMessage, link: MavlinkLink) -> None:
        if not self._targets_us(int(msg.target_system), int(msg.target_component)):
            link.counters.rx_other_target += 1
            return
        accepted = self.autopilot.set_attitude_target(
            int(msg.type_mask), tuple(float(c) for c in msg.q),
            (float(msg.body_roll_rate), float(msg.body_pitch_rate), float(msg.body_yaw_rate)),
            float(msg.thrust))
        if not accepted:
            link.counters.rx_rejected_setpoints += 1
        self._note_client_stamp(link, int(msg.time_boot_ms) * 1000)

    def _on_timesync(self, msg: MAVMessage, link: MavlinkLink) -> None:
        if int(msg.tc1) == 0:
            # A request: answer with our (simulated) clock and the requester's ts1, as PX4 does. At boot
            # the clock reads 0, and tc1 = 0 would make the answer look like a request: send 1 ns instead.
            tc1 = max(1, _time_us(self.autopilot.time_s) * 1000)
            link.send(link.encoder.timesync_encode(tc1, int(msg.ts1)))
        else:
            # An answer to our request: ts1 echoes our simulated time, i.e. the client has seen that time.
            self._note_client_stamp(link, int(msg.ts1) // 1000)

    def _on_ping(self, msg: MAVMessage, link: MavlinkLink) -> None:
        if int(msg.target_system) == 0 and int(msg.target_component) == 0:
            link.send(link.encoder.ping_encode(int(msg.time_usec), int(msg.seq), msg.get_srcSystem(),
                                               msg.get_srcComponent()))
        else:
            link.counters.rx_ignored += 1  # an answer to a ping we did not send, or a ping for others

    def _on_mission_request_list(self, msg: MAVMessage, link: MavlinkLink) -> None:
        if not self._targets_us(int(msg.target_system), int(msg.target_component)):
            link.counters.rx_other_target += 1
            return
        # No mission storage: report an empty plan so that ground stations finish their sync.
        link.send(link.encoder.mission_count_encode(msg.get_srcSystem(), msg.get_srcComponent(), 0,
                                                    int(getattr(msg, "mission_type", 0))))

    def _on_mission_count(self, msg: MAVMessage, link: MavlinkLink) -> None:
        if not self._targets_us(int(msg.target_system), int(msg.target_component)):
            link.counters.rx_other_target += 1
            return
        # An upload. No mission storage: refused honestly (UNSUPPORTED), so the client does not wait for
        # MISSION_REQUEST_INTs that never come. Uploading an empty plan (count 0, how MAVLink clears one)
        # is what the vehicle already holds: accepted.
        result = M.MAV_MISSION_ACCEPTED if int(msg.count) == 0 else M.MAV_MISSION_UNSUPPORTED
        if result != M.MAV_MISSION_ACCEPTED:
            link.counters.rx_rejected_commands += 1
        link.send(link.encoder.mission_ack_encode(msg.get_srcSystem(), msg.get_srcComponent(), result,
                                                  int(getattr(msg, "mission_type", 0))))

    def _on_mission_clear_all(self, msg: MAVMessage, link: MavlinkLink) -> None:
        if not self._targets_us(int(msg.target_system), int(msg.target_component)):
            link.counters.rx_other_target += 1
            return
        # Clearing the (always empty) plan succeeds; QGroundControl waits for this ACK.
        link.send(link.encoder.mission_ack_encode(msg.get_srcSystem(), msg.get_srcComponent(),
                                                  M.MAV_MISSION_ACCEPTED, int(getattr(msg, "mission_type", 0))))

    # -- parameters ----------------------------------------------------------------------------------

    def _param_value_message(self, link: MavlinkLink, name: str, index: int, count: int) -> MAVMessage:
        params = self.autopilot.params
        ptype = int(params.type(name))  # MAV_PARAM_TYPE (sim.autopilot.params)
        wire = encode_param_value(params.get(name), ptype)
        return link.encoder.param_value_encode(name.encode("ascii"), wire, ptype, count, index)

    def _on_param_request_list(self, msg: MAVMessage, link: MavlinkLink) -> None:
        if not self._targets_us(int(msg.target_system), int(msg.target_component)):
            link.counters.rx_other_target += 1
            return
        names = list(self.autopilot.params.names())
        for index, name in enumerate(names):
            link.send(self._param_value_message(link, name, index, len(names)))

    def _on_param_request_read(self, msg: MAVMessage, link: MavlinkLink) -> None:
        if not self._targets_us(int(msg.target_system), int(msg.target_component)):
            link.counters.rx_other_target += 1
            return
        names = list(self.autopilot.params.names())
        index = int(msg.param_index)
        if index >= 0:
            if index >= len(names):
                link.counters.rx_unknown_params += 1
                return
            name = names[index]
        else:
            name = _param_name(msg.param_id)
            if name not in names:
                link.counters.rx_unknown_params += 1  # PX4 stays silent; the client times out
                return
            index = names.index(name)
        link.send(self._param_value_message(link, name, index, len(names)))

    def _on_param_set(self, msg: MAVMessage, link: MavlinkLink) -> None:
        if not self._targets_us(int(msg.target_system), int(msg.target_component)):
            link.counters.rx_other_target += 1
            return
        params = self.autopilot.params
        names = list(params.names())
        name = _param_name(msg.param_id)
        if name not in names:
            link.counters.rx_unknown_params += 1
            link.send(link.encoder.statustext_encode(M.MAV_SEVERITY_ERROR,
                                                     f"[pm] unknown param: {name}"[:50].encode()))
            return
        ptype = int(params.type(name))  # MAV_PARAM_TYPE (sim.autopilot.params)
        try:
            value = decode_param_value(float(msg.param_value), ptype)
        except (ValueError, struct.error, OverflowError):
            value = math.nan
        if not (math.isfinite(value) and params.set(name, value)):
            link.counters.rx_rejected_commands += 1
        # PX4 always answers with the value it now holds, so a rejected set shows the old value.
        link.send(self._param_value_message(link, name, names.index(name), len(names)))


def _param_name(raw: Any) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    return str(raw).rstrip("\x00")


def all_counter_names() -> Iterable[str]:
    """Names of the counters `MavlinkEndpoint.counters()` returns."""
    return [f.name for f in fields(LinkCounters)]
