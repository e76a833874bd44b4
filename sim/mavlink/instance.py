"""One MAVLink instance: a UDP socket with its own encoder, parser, stream schedule and counters.

PX4 runs one MAVLink instance per `mavlink start -u LOCAL -o REMOTE -m MODE` (src/modules/mavlink/
mavlink_main.cpp); PX4 SITL starts two (ROMFS px4-rc.mavlink), and `px4_sitl_links` gives their layout: the
offboard-API link (local port 14580 sending to 14540, onboard rates) and the ground-station link (18570 ->
14550, normal rates). Like PX4's, an instance sends to its default remote until it learns its client's
address (here from the first valid MAVLink frame), parses every datagram on its own with pymavlink's robust
parser (hostile bytes are counted in `InstanceCounters`, never raised), and, with a signing policy, accepts
only signed packets and signs everything it sends. What the messages say is the endpoint's
(`sim.mavlink.endpoint`); an instance only moves frames.
"""

from __future__ import annotations

import logging
import math
import socket
import struct
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field, fields

from pymavlink.dialects.v20 import common as mavlink2

from sim.mavlink.framing import FieldValues, MAVMessage
from sim.mavlink.identity import VehicleIdentity
from sim.mavlink.signing import RejectionLog, SigningPolicy, share_signing, sync_rejection_counters
from sim.mavlink.streams import NORMAL_RATES_HZ, ONBOARD_RATES_HZ, StreamScheduler
from sim.validation import require_positive

log = logging.getLogger(__name__)

# PX4 SITL's ports (ROMFS px4-rc.mavlink): what MAVSDK, MAVProxy and QGroundControl expect by default.
PX4_OFFBOARD_LOCAL_PORT = 14580
PX4_OFFBOARD_REMOTE_PORT = 14540
PX4_GCS_LOCAL_PORT = 18570
PX4_GCS_REMOTE_PORT = 14550

# At most this many datagrams are read per socket per wake, so that a flood cannot starve the simulation.
MAX_DATAGRAMS_PER_WAKE = 256
MAX_DATAGRAM_BYTES = 65535
# A coalesced datagram stays within the UDP payload of one 1500-byte Ethernet frame (1500 - 20 IP - 8 UDP),
# so that it is never fragmented on a real network (--bind 0.0.0.0).
COALESCED_DATAGRAM_MAX_BYTES = 1472

# The reason pymavlink gives a packet that its signing checks rejected (robust parsing turns the error into BAD_DATA).
_SIGNATURE_REJECTED_REASON = "Invalid signature"


def require_udp_port(owner: str, name: str, value: object) -> None:
    """Raise unless `value` is a UDP port number (an int, not a bool, in 0..65535; 0 = any free port).

    Worded as `sim.validation`'s checks: `owner` is the config class's name, `name` the field's.
    """
    if isinstance(value, int) and not isinstance(value, bool) and 0 <= value <= 65535:
        return
    raise ValueError(f"{owner}.{name} = {value!r}: must be a UDP port 0..65535 (0 = any free port)")


@dataclass(frozen=True)
class InstanceConfig:
    """One MAVLink instance's UDP link: the local port the SITL binds and the default remote port it sends to."""

    name: str
    local_port: int
    remote_port: int
    bind_host: str = "127.0.0.1"
    remote_host: str = "127.0.0.1"
    rates_hz: Mapping[int, float] = field(default_factory=lambda: dict(ONBOARD_RATES_HZ))
    coalesce_datagrams: bool = False
    """Queue outgoing frames and send them several to a datagram when `MavlinkInstance.flush()` is called (or
    the datagram is full) instead of one datagram per frame as PX4 does. Same frames in the same order:
    MAVLink over UDP allows several frames per datagram and clients parse them all (pymavlink's mavudp
    buffers the whole datagram, MAVSDK's MavlinkReceiver loops over it). For --speed max, where each
    sendto and each wake-up of the receiving process costs the simulation time."""

    def __post_init__(self) -> None:
        for name in ("local_port", "remote_port"):
            require_udp_port("InstanceConfig", name, getattr(self, name))
        for msg_id, rate in self.rates_hz.items():
            require_positive("InstanceConfig", f"rates_hz[{msg_id}]", rate, unit="Hz")


def px4_sitl_links(*, offboard_local_port: int = PX4_OFFBOARD_LOCAL_PORT,
                   offboard_remote_port: int = PX4_OFFBOARD_REMOTE_PORT,
                   gcs_local_port: int | None = PX4_GCS_LOCAL_PORT,
                   gcs_remote_port: int = PX4_GCS_REMOTE_PORT,
                   bind_host: str = "127.0.0.1", remote_host: str = "127.0.0.1",
                   coalesce_datagrams: bool = False) -> list[InstanceConfig]:
    """The two instances PX4 SITL starts: offboard API (onboard rates) and ground station (normal rates).

    `gcs_local_port=None` leaves the ground-station link out; `coalesce_datagrams` see InstanceConfig.
    """
    links = [InstanceConfig("offboard", offboard_local_port, offboard_remote_port, bind_host, remote_host,
                            dict(ONBOARD_RATES_HZ), coalesce_datagrams)]
    if gcs_local_port is not None:
        links.append(InstanceConfig("gcs", gcs_local_port, gcs_remote_port, bind_host, remote_host,
                                    dict(NORMAL_RATES_HZ), coalesce_datagrams))
    return links


@dataclass
class InstanceCounters:
    """What one instance received and sent; hostile input shows up in the rx_* counters, never as a crash."""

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
    tx_datagrams: int = 0         # equal to tx_messages unless the instance coalesces frames (InstanceConfig)
    tx_errors: int = 0            # messages that could not be packed or sent

    def as_dict(self) -> dict[str, int]:
        """Counters by name."""
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def add(self, other: InstanceCounters) -> None:
        """Add another instance's counts to these (the endpoint's totals)."""
        for f in fields(self):
            setattr(self, f.name, getattr(self, f.name) + getattr(other, f.name))


def all_counter_names() -> Iterable[str]:
    """Names of the counters `MavlinkEndpoint.counters()` returns."""
    return [f.name for f in fields(InstanceCounters)]


class MavlinkInstance:
    """A UDP socket with its own MAVLink encoder (sequence numbers), parser, schedule and counters.

    With a `SigningPolicy` the parser accepts only signed packets (the policy's allow-list aside) and
    the encoder signs everything it sends, with the same signing state (`sim.mavlink.signing.share_signing`).
    """

    def __init__(self, config: InstanceConfig, identity: VehicleIdentity, signing: SigningPolicy | None = None) -> None:
        self.config = config
        self.counters = InstanceCounters()
        self.scheduler = StreamScheduler(config.rates_hz)
        self.remote_address: tuple[str, int] = (config.remote_host, int(config.remote_port))
        self.client_learnt = False
        self.client_system_id: int | None = None
        self.client_stamp_us = -1  # newest simulated-time stamp from the client (lockstep)
        self.last_gps_sent_s = -math.inf
        self._coalesce = bool(config.coalesce_datagrams)
        self._outbox: list[bytes] = []  # frames queued for the next datagram (coalescing instances only)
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
        """The pymavlink object that builds this instance's messages (`encoder.heartbeat_encode(...)`)."""
        return self._encoder

    @property
    def parser(self) -> mavlink2.MAVLink:
        """The pymavlink object that parses what arrives (robust parsing; with signing, its checks)."""
        return self._parser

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
        """Send the queued frames in one datagram (a coalescing instance; otherwise nothing is queued)."""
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


MessageHandler = Callable[[MAVMessage, MavlinkInstance], None]
"""What handles one received message on the instance it came in on (the endpoint's dispatch table)."""
