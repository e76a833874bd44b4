"""The bridge's MAVLink 2 link to a PX4 vehicle (the SITL, PX4 SITL or a real drone).

`MavlinkLink` opens the transport with pymavlink's `mavutil.mavlink_connection` (UDP, TCP, serial) and
does all MAVLink itself with its own common-dialect MAVLink 2 encoder and parser, so that no pymavlink
process-wide dialect or protocol-version state is involved. It

* sends the bridge's HEARTBEAT at 1 Hz as an onboard controller (type ONBOARD_CONTROLLER, autopilot
  INVALID, system 1, component ONBOARD_COMPUTER 191: see `LinkConfig` for why);
* discovers the autopilot (first HEARTBEAT whose autopilot is not INVALID) and records its ids;
* asks for the message rates the bridge needs with SET_MESSAGE_INTERVAL, again after a vehicle restart;
* runs TIMESYNC as PX4 does (offset between the vehicle's boot clock and the local monotonic clock) and
  answers the vehicle's TIMESYNC requests, holding an answer back (at most `TIMESYNC_HOLD_MAX_S`) while a
  command it sent waits for its COMMAND_ACK: a lockstep SITL reads the answer as "the bridge has seen
  this time", so the commands (the rate requests after discovery go out one after another, each on the
  previous one's ACK) all take effect while it holds, at simulated times that do not depend on the wall clock;
* watches link health (time since the last vehicle HEARTBEAT; lost after 3 s as MAVSDK);
* detects a vehicle restart (its boot-time stamps jump back), resets the time sync, re-requests the rates
  and reports it as a `LinkEvent`;
* sends commands with COMMAND_ACK tracking and retries as MAVSDK does, and offboard setpoints;
* hands every packet, both ways, to an optional tlog hook (Unix time in microseconds, raw frame).

Nothing blocks except the explicit `command_long(..., wait_ack=True)` and `wait_for_autopilot()`; both
keep the messages they receive meanwhile for the next `poll()`.

Connection strings: pymavlink's forms and MAVSDK's URLs, parsed by `bridge.connection`; the table is in
docs/conventions.md. The vehicle's clock (stamps, TIMESYNC, restarts) is `bridge.vehicle_clock`, a command in
flight `bridge.command`, what the link reports `bridge.link_status`.

Why `MavlinkLink` stays one class of about 500 lines: discovery, rate requests, TIMESYNC, restarts,
heartbeat watch and command retries all act on one parser, one transport and one autopilot identity, in
the order messages arrive; split, each part would need the others' state.
"""

from __future__ import annotations

import logging
import math
import select
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from bridge.command import CommandError, PendingCommand
from bridge.config import DEFAULT_LINK_CONFIG, LinkConfig
from bridge.connection import ConnectionSpec, parse_connection_string
from bridge.link_status import AutopilotInfo, LinkCounters, LinkEvent, LinkEventKind, VehicleStatus
from bridge.vehicle_clock import RestartDetector, TimeSync, message_vehicle_time_s
from sim.mavlink.px4 import (
    POSITION_YAW_RATE_TYPE_MASK,
    POSITION_YAW_TYPE_MASK,
    PX4_MAIN_AUTO,
    PX4_MAIN_OFFBOARD,
    PX4_SUB_AUTO_LOITER,
    VELOCITY_YAW_RATE_TYPE_MASK,
    VELOCITY_YAW_TYPE_MASK,
)
from sim.mavlink.signing import RejectionLog, SigningPolicy, share_signing, sync_rejection_counters
from sim.world.frames import GeodeticPoint

log = logging.getLogger(__name__)

SIGNING_ROLE = "bridge"
"""The role in the name of the bridge link's signing timestamp file (`SigningSetup.state_path`)."""
SIGNING_LINK_ID = 0
"""The bridge's signing link id: its one link, channel 0 (the signing guide's convention)."""
_SIGNATURE_REJECTED_REASON = "Invalid signature"
"""pymavlink's BAD_DATA reason for a packet its signing checks rejected."""

M = mavlink2
MAVMessage = mavlink2.MAVLink_message
TlogHook = Callable[[int, bytes], None]
"""Called with (Unix time in microseconds, one raw MAVLink frame) for every packet sent and received."""
_NAN7 = (math.nan,) * 7
TIMESYNC_HOLD_MAX_S = 0.1
"""Local seconds the answer to a vehicle's TIMESYNC request is held back at most while a command awaits its ACK
(well under the lockstep SITL's default 0.5 s timeout; a vehicle acknowledges in milliseconds)."""
# ---------------------------------------------------------------------------------------------------
# The link
# ---------------------------------------------------------------------------------------------------


class MavlinkLink:
    """A MAVLink 2 link to a PX4 vehicle; see the module docstring.

    connection: a connection string (`parse_connection_string`) or a `ConnectionSpec`.
    tlog: called with (Unix time in microseconds, raw frame) for every packet both ways.
    clock: the local monotonic clock (seconds); injectable for tests.
    Call `poll()` often (it also sends the heartbeat, TIMESYNC and command retries); `close()` at the end.
    Not thread-safe: one thread owns the link (the bridge's loop is single-threaded).
    """

    def __init__(self, connection: str | ConnectionSpec, config: LinkConfig = DEFAULT_LINK_CONFIG, *,
                 tlog: TlogHook | None = None, clock: Callable[[], float] = time.monotonic) -> None:
        self.spec = connection if isinstance(connection, ConnectionSpec) else parse_connection_string(connection)
        self.config = config
        self._tlog = tlog
        self._clock = clock
        self._conn = self._open(self.spec)
        # Our own encoder and parser: MAVLink 2, common dialect, independent of mavutil's global dialect.
        self._mav = mavlink2.MAVLink(self._conn, config.system_id, config.component_id)
        self._parser = mavlink2.MAVLink(None, 0, 0)
        self._parser.robust_parsing = True
        self._datagrams = self.spec.kind in ("udpin", "udpout")  # one recv = one whole datagram
        self.signing: SigningPolicy | None = None
        self._rejection_log: RejectionLog | None = None
        if config.signing is not None:
            try:
                self.signing = config.signing.policy(SIGNING_ROLE, SIGNING_LINK_ID)
                self.signing.apply(self._parser)
            except BaseException:
                self._conn.close()
                raise
            share_signing(self._parser, self._mav)
            self._rejection_log = RejectionLog(log, str(self.spec), config.signing.reject_log_period_s)
        self.counters = LinkCounters()
        self.status = VehicleStatus()
        self.timesync = TimeSync(config)
        self._restart = RestartDetector(config.time_jump_back_tolerance_s)
        self.autopilot: AutopilotInfo | None = None
        self.rate_requests: dict[int, PendingCommand] = {}
        self._commands: list[PendingCommand] = []
        self._backlog: deque[MAVMessage] = deque()
        self._events: list[LinkEvent] = []
        self._timesync_sent: deque[int] = deque(maxlen=16)  # ts1 (local ns) of our recent requests
        self._held_timesync: tuple[int, float] | None = None  # (ts1, local time) of a request not answered yet
        self._last_heartbeat_sent_s = -math.inf
        self._last_timesync_sent_s = -math.inf
        self._last_vehicle_heartbeat_s: float | None = None
        self._lost = False
        self._closed = False

    # -- transport -----------------------------------------------------------------------------------

    def _open(self, spec: ConnectionSpec) -> Any:
        cfg = self.config
        try:
            if spec.kind == "serial":
                return mavutil.mavlink_connection(spec.pymavlink_device, baud=spec.baud,
                                                  source_system=cfg.system_id, source_component=cfg.component_id,
                                                  autoreconnect=True)
            return mavutil.mavlink_connection(spec.pymavlink_device, source_system=cfg.system_id,
                                              source_component=cfg.component_id,
                                              autoreconnect=spec.kind == "tcp", reconnect_delay=0.2)
        except OSError as exc:
            raise OSError(exc.errno, f"cannot open MAVLink connection {spec}: {exc.strerror or exc}. "
                                     f"Check that the port is free (udpin) or the peer is up (tcp/udpout) and "
                                     f"the device exists (serial)") from None

    def _fileno(self) -> int | None:
        port = getattr(self._conn, "port", None)
        try:
            return port.fileno() if port is not None else self._conn.fd
        except (OSError, ValueError, AttributeError):
            return None

    def input_waiting(self) -> bool:
        """Whether received data is waiting to be read (a message held back, or bytes on the transport).

        A transport without a file descriptor to ask (some serial ports) answers False.
        """
        if self._backlog:
            return True
        fd = self._fileno()
        if fd is None or self._closed:
            return False
        try:
            readable, _, _ = select.select([fd], [], [], 0.0)
        except (OSError, ValueError):
            return False
        return bool(readable)

    def close(self) -> None:
        """Close the transport."""
        if not self._closed:
            self._closed = True
            self._conn.close()
            if self.signing is not None:
                self.signing.close()  # the signing guide: store the timestamp on shutdown

    def __enter__(self) -> MavlinkLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def local_port(self) -> int | None:
        """The local UDP/TCP port the transport uses (None for serial)."""
        port = getattr(self._conn, "port", None)
        try:
            return int(port.getsockname()[1])
        except (OSError, AttributeError, TypeError, IndexError):
            return None

    # -- sending -------------------------------------------------------------------------------------

    def send(self, msg: MAVMessage) -> None:
        """Send one message built with `encoder` (e.g. `link.encoder.ping_encode(...)`)."""
        buf = msg.pack(self._mav)
        self._mav.seq = (self._mav.seq + 1) % 256
        try:
            self._conn.write(buf)
        except OSError as exc:  # pymavlink's UDP transport swallows its own errors; TCP and serial raise
            self.counters.tx_errors += 1
            log.warning("MAVLink send of %s on %s failed: %s", msg.get_type(), self.spec, exc)
            return
        self.counters.tx_messages += 1
        if self._tlog is not None:
            self._tlog(time.time_ns() // 1000, bytes(buf))

    @property
    def encoder(self) -> mavlink2.MAVLink:
        """The pymavlink object that builds this link's messages."""
        return self._mav

    def _send_heartbeat(self) -> None:
        self.send(self._mav.heartbeat_encode(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0,
                                             M.MAV_STATE_ACTIVE))
        self.counters.heartbeats_sent += 1

    def _send_timesync_request(self, now_s: float) -> None:
        ts1 = round(now_s * 1e9)
        self._timesync_sent.append(ts1)
        self.send(self._mav.timesync_encode(0, ts1))
        self.counters.timesync_requests_sent += 1

    # -- receiving -----------------------------------------------------------------------------------

    def poll(self, timeout_s: float = 0.0) -> list[MAVMessage]:
        """Messages received within `timeout_s` (returns as soon as some arrive; 0 = do not wait).

        Also sends the heartbeat and TIMESYNC when due, re-sends unacknowledged commands and updates
        link health. Every message is returned, the vehicle's and any other system's.
        """
        if self._closed:
            raise RuntimeError("poll() on a closed MavlinkLink")
        out = list(self._backlog)
        self._backlog.clear()
        self._service(self._clock())
        wait_s = 0.0 if out else max(0.0, float(timeout_s))
        out.extend(self._read(wait_s))
        self._service(self._clock())
        return out

    def _read(self, wait_s: float) -> list[MAVMessage]:
        out: list[MAVMessage] = []
        deadline = self._clock() + wait_s
        reads = 0
        while reads < self.config.max_reads_per_poll:
            fd = self._fileno()
            remaining = max(0.0, deadline - self._clock()) if not out else 0.0
            if fd is not None:
                # Wake for the next heartbeat too, so a long wait does not starve it.
                remaining = min(remaining, max(0.0, self._next_service_s() - self._clock()))
                try:
                    readable, _, _ = select.select([fd], [], [], remaining)
                except (OSError, ValueError):
                    readable = []
                if not readable:
                    if out or self._clock() >= deadline:
                        break
                    self._service(self._clock())
                    continue
            data = self._conn.recv(self.config.max_read_bytes)
            reads += 1
            if not data:
                if fd is None and not out and self._clock() < deadline:
                    time.sleep(min(0.001, wait_s))
                    continue
                break
            out.extend(self._parse(bytes(data) if not isinstance(data, bytes) else data))
        return out

    def _start_datagram(self) -> None:
        """Forget a frame left unfinished by the previous datagram.

        Frames never span UDP datagrams, so a datagram that ends inside a frame (garbage, or a header
        claiming more bytes than came) must not swallow the start of the next one: the fuzzer found that a
        stream parser kept across datagrams lost the next valid frame after about a third of hostile inputs.
        TCP and serial are byte streams, where the parser's state must carry over.
        """
        parser = self._parser
        if parser.buf_len() > 0:
            self.counters.rx_truncated += 1
        parser.buf = bytearray()
        parser.buf_index = 0
        parser.expected_length = mavlink2.HEADER_LEN_V1 + 2
        parser.have_prefix_error = False

    def _parse(self, data: bytes) -> list[MAVMessage]:
        if self._datagrams:
            self._start_datagram()
        msgs = self._parser.parse_buffer(data) or []
        now = self._clock()
        good = []
        for msg in msgs:
            if msg.get_msgId() == M.MAVLINK_MSG_ID_BAD_DATA:
                if self.signing is None or str(getattr(msg, "reason", "")) != _SIGNATURE_REJECTED_REASON:
                    self.counters.rx_bad_data += 1  # (signing rejections are counted with their reason below)
                continue
            if isinstance(msg, mavlink2.MAVLink_unknown):
                self.counters.rx_unknown += 1
                continue
            self.counters.rx_messages += 1
            if self._tlog is not None:
                self._tlog(time.time_ns() // 1000, bytes(msg.get_msgbuf()))
            self._handle(msg, now)
            good.append(msg)
        if self.signing is not None:
            self._count_signing()
        return good

    def _count_signing(self) -> None:
        sync_rejection_counters(self.signing.counters, self.counters, self._rejection_log)  # type: ignore[union-attr]

    def _from_autopilot(self, msg: MAVMessage) -> bool:
        ap = self.autopilot
        return ap is not None and msg.get_srcSystem() == ap.system_id and msg.get_srcComponent() == ap.component_id

    def _handle(self, msg: MAVMessage, now_s: float) -> None:
        msg_id = msg.get_msgId()
        if msg_id == M.MAVLINK_MSG_ID_HEARTBEAT:
            self._on_heartbeat(msg, now_s)
            return
        if not self._from_autopilot(msg):
            return
        stamp = message_vehicle_time_s(msg)
        if stamp is not None:
            if self._restart.observe(msg_id, stamp):
                previous = self.status.latest_vehicle_time_s
                self._on_restart(now_s, f"{msg.get_type()} time went back from {previous:.3f} s to {stamp:.3f} s")
            if self.status.latest_vehicle_time_s is None or stamp > self.status.latest_vehicle_time_s:
                self.status.latest_vehicle_time_s = stamp
        if msg_id == M.MAVLINK_MSG_ID_COMMAND_ACK:
            self._on_command_ack(msg, now_s)
        elif msg_id == M.MAVLINK_MSG_ID_TIMESYNC:
            self._on_timesync(msg, now_s)
        elif msg_id == M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            self.status.landed_state = int(msg.landed_state)
        elif msg_id == M.MAVLINK_MSG_ID_HOME_POSITION:
            self.status.home = GeodeticPoint(msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)

    def _on_heartbeat(self, msg: MAVMessage, now_s: float) -> None:
        if self.autopilot is None:
            if int(msg.autopilot) == M.MAV_AUTOPILOT_INVALID or int(msg.type) == M.MAV_TYPE_GCS:
                return
            self.autopilot = AutopilotInfo(msg.get_srcSystem(), msg.get_srcComponent(), int(msg.type),
                                           int(msg.autopilot))
            self._emit(LinkEventKind.AUTOPILOT_DISCOVERED, now_s,
                       f"autopilot system {self.autopilot.system_id} component {self.autopilot.component_id} "
                       f"(MAV_TYPE {self.autopilot.mav_type}, MAV_AUTOPILOT {self.autopilot.autopilot})")
            self._request_streams()
        elif not self._from_autopilot(msg):
            return
        self.status.base_mode = int(msg.base_mode)
        self.status.custom_mode = int(msg.custom_mode)
        self.status.system_status = int(msg.system_status)
        self._last_vehicle_heartbeat_s = now_s
        if self._lost:
            self._lost = False
            self._emit(LinkEventKind.LINK_REGAINED, now_s, "vehicle HEARTBEAT received again")
            self._request_streams()

    def _on_timesync(self, msg: MAVMessage, now_s: float) -> None:
        tc1, ts1 = int(msg.tc1), int(msg.ts1)
        if ts1 in self._timesync_sent:
            # An answer to one of our requests, whatever its tc1: a vehicle whose clock still reads 0
            # (a lockstep SITL waiting at t = 0) answers with tc1 = 0, which is also how a request looks.
            if tc1 > 0:
                self.timesync.add_round_trip(ts1 * 1e-9, tc1 * 1e-9, now_s)
        elif tc1 == 0:
            # The vehicle asks for our clock (PX4 estimates its offset to us this way; the SITL's
            # lockstep reads it as "the bridge has seen this time": held while a command awaits its ACK).
            self._held_timesync = (ts1, now_s)
            self._answer_timesync(now_s)

    def _awaiting_ack(self) -> bool:
        """Whether a command sent has had no COMMAND_ACK yet (IN_PROGRESS counts as one)."""
        return any(c.attempts > 0 and c.progress is None for c in self._commands)

    def _answer_timesync(self, now_s: float) -> None:
        """Answer the newest held TIMESYNC request once no command awaits its ACK (or it was held long enough)."""
        held = self._held_timesync
        if held is None or (self._awaiting_ack() and now_s - held[1] < TIMESYNC_HOLD_MAX_S):
            return
        self._held_timesync = None
        self.send(self._mav.timesync_encode(round(now_s * 1e9), held[0]))

    def _on_restart(self, now_s: float, detail: str) -> None:
        self.counters.restarts += 1
        self.timesync.reset()
        self._timesync_sent.clear()
        self._held_timesync = None
        self.status.latest_vehicle_time_s = None
        self.status.home = None
        self._emit(LinkEventKind.VEHICLE_RESTARTED, now_s, detail)
        self._request_streams()

    def _emit(self, kind: LinkEventKind, now_s: float, detail: str) -> None:
        log.info("MAVLink link: %s: %s", kind.value, detail)
        self._events.append(LinkEvent(kind, now_s, detail))

    def pop_events(self) -> list[LinkEvent]:
        """Link events since the last call (discovery, lost, regained, restarted), oldest first."""
        events, self._events = self._events, []
        return events

    # -- periodic work -------------------------------------------------------------------------------

    def _next_service_s(self) -> float:
        t = self._last_heartbeat_sent_s + self.config.heartbeat_period_s
        for cmd in self._commands:
            t = min(t, cmd.deadline_local_s)
        return t

    def _service(self, now_s: float) -> None:
        cfg = self.config
        if self.signing is not None:
            # Sign with the clock's time, save the timestamp when due, report late rejections (all cheap).
            self.signing.refresh()
            self._rejection_log.update(self.signing.counters, time.monotonic())  # type: ignore[union-attr]
        self._answer_timesync(now_s)
        if now_s - self._last_heartbeat_sent_s >= cfg.heartbeat_period_s:
            self._last_heartbeat_sent_s = now_s
            self._send_heartbeat()
        if self.autopilot is not None and now_s - self._last_timesync_sent_s >= cfg.timesync_period_s:
            self._last_timesync_sent_s = now_s
            self._send_timesync_request(now_s)
        if self._last_vehicle_heartbeat_s is not None and not self._lost \
                and now_s - self._last_vehicle_heartbeat_s > cfg.link_lost_timeout_s:
            self._lost = True
            self._emit(LinkEventKind.LINK_LOST, now_s,
                       f"no vehicle HEARTBEAT for {now_s - self._last_vehicle_heartbeat_s:.1f} s")
        self._service_commands(now_s)

    # -- health --------------------------------------------------------------------------------------

    def time_since_heartbeat_s(self) -> float:
        """Seconds since the last HEARTBEAT of the autopilot (inf before the first)."""
        if self._last_vehicle_heartbeat_s is None:
            return math.inf
        return self._clock() - self._last_vehicle_heartbeat_s

    @property
    def link_lost(self) -> bool:
        """Whether the vehicle's HEARTBEAT has been missing for longer than `link_lost_timeout_s`.

        True before the first vehicle HEARTBEAT too: no link is a lost link for flight code.
        """
        return self._lost or self.time_since_heartbeat_s() > self.config.link_lost_timeout_s

    @property
    def connected(self) -> bool:
        """An autopilot was discovered and its heartbeat is current."""
        return self.autopilot is not None and not self.link_lost

    def vehicle_time_now_s(self) -> float | None:
        """The vehicle's boot time now, from TIMESYNC (None before the first sample)."""
        return self.timesync.vehicle_time_s(self._clock())

    def wait_for_autopilot(self, timeout_s: float) -> AutopilotInfo:
        """Poll until an autopilot is discovered; raises TimeoutError naming the connection otherwise."""
        deadline = self._clock() + timeout_s
        while self.autopilot is None:
            remaining = deadline - self._clock()
            if remaining <= 0.0:
                raise TimeoutError(f"no autopilot HEARTBEAT on {self.spec} within {timeout_s:g} s: is the vehicle "
                                   f"(SITL) running and sending to this address and port?")
            self._backlog.extend(self.poll(min(remaining, 0.1)))
        return self.autopilot

    # -- commands ------------------------------------------------------------------------------------

    def _target(self) -> tuple[int, int]:
        if self.autopilot is None:
            raise CommandError(f"no autopilot discovered on {self.spec} yet; call wait_for_autopilot() first")
        return self.autopilot.system_id, self.autopilot.component_id

    def _request_streams(self) -> None:
        # A request not sent yet is superseded by the new one (a restart right after a regained link).
        superseded = {M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAV_CMD_REQUEST_MESSAGE}
        self._commands = [c for c in self._commands if c.attempts > 0 or c.command not in superseded]
        for msg_id, rate_hz in self.config.message_rates_hz.items():
            interval_us = round(1e6 / rate_hz)
            self.rate_requests[msg_id] = self.command_long(M.MAV_CMD_SET_MESSAGE_INTERVAL,
                                                           (msg_id, interval_us), wait_ack=False)
        self.command_long(M.MAV_CMD_REQUEST_MESSAGE, (M.MAVLINK_MSG_ID_HOME_POSITION,), wait_ack=False)

    def command_long(self, command: int, params: Sequence[float] = (), *, wait_ack: bool = True,
                     timeout_s: float | None = None) -> PendingCommand:
        """Send a COMMAND_LONG to the autopilot and track its COMMAND_ACK, re-sending as MAVSDK does.

        params: up to seven parameters (missing ones are 0). With wait_ack the call polls until the ack
        or the retries are used up (or `timeout_s` passes); otherwise it returns at once and the
        `PendingCommand` completes during later `poll()` calls. One command per MAV_CMD id is in flight
        at a time (an ack names only the command id); others of the same id wait their turn.
        """
        values = tuple(float(p) for p in params)
        if len(values) > 7:
            raise CommandError(f"COMMAND_LONG {command}: at most 7 parameters, got {len(values)}")
        values = values + (0.0,) * (7 - len(values))
        system, component = self._target()
        cmd = PendingCommand(int(command), values, system, component)  # type: ignore[arg-type]
        self._commands.append(cmd)
        self._service_commands(self._clock())
        if wait_ack:
            limit = timeout_s if timeout_s is not None else \
                (self.config.command_retries + 1) * self.config.command_timeout_s + \
                self.config.command_in_progress_timeout_s
            deadline = self._clock() + limit
            while not cmd.done and self._clock() < deadline:
                self._backlog.extend(self.poll(min(0.02, max(0.0, deadline - self._clock()))))
            if not cmd.done:
                cmd.done = cmd.timed_out = True
                if cmd in self._commands:
                    self._commands.remove(cmd)
        return cmd

    def _service_commands(self, now_s: float) -> None:
        in_flight = {c.command for c in self._commands if c.attempts > 0}
        for cmd in list(self._commands):
            if cmd.attempts == 0:
                if cmd.command in in_flight:
                    continue
                in_flight.add(cmd.command)
                self._send_command(cmd, now_s)
            elif now_s >= cmd.deadline_local_s:
                if cmd.progress is None and cmd.attempts <= self.config.command_retries:
                    self._send_command(cmd, now_s)
                else:
                    self._finish(cmd, timed_out=True)

    def _send_command(self, cmd: PendingCommand, now_s: float) -> None:
        # `confirmation` counts re-sends, so the vehicle can tell a retry from a new command.
        self.send(self._mav.command_long_encode(cmd.target_system, cmd.target_component, cmd.command,
                                                cmd.attempts & 0xFF, *cmd.params))
        cmd.attempts += 1
        cmd.sent_local_s = now_s
        cmd.deadline_local_s = now_s + self.config.command_timeout_s

    def _finish(self, cmd: PendingCommand, *, timed_out: bool = False) -> None:
        cmd.done = True
        cmd.timed_out = timed_out
        if cmd in self._commands:
            self._commands.remove(cmd)
        if timed_out:
            log.warning("MAVLink command %s", cmd)
        if cmd.on_done is not None:
            cmd.on_done(cmd)

    def _on_command_ack(self, msg: MAVMessage, now_s: float) -> None:
        target_system = int(getattr(msg, "target_system", 0))
        target_component = int(getattr(msg, "target_component", 0))
        if target_system not in (0, self.config.system_id) or target_component not in (0, self.config.component_id):
            return  # an answer to another client's command
        for cmd in self._commands:
            if cmd.command == int(msg.command) and cmd.attempts > 0:
                if int(msg.result) == M.MAV_RESULT_IN_PROGRESS:
                    cmd.progress = int(msg.progress)
                    cmd.deadline_local_s = now_s + self.config.command_in_progress_timeout_s
                else:
                    cmd.result = int(msg.result)
                    self._finish(cmd)
                    self._service_commands(now_s)  # the next command of this id goes out at once
                self._answer_timesync(now_s)
                return

    def set_mode_px4(self, main_mode: int, sub_mode: int = 0, *, wait_ack: bool = True) -> PendingCommand:
        """Switch PX4's mode with DO_SET_MODE (base mode: custom-mode flag; main, sub as px4_custom_mode.h)."""
        return self.command_long(M.MAV_CMD_DO_SET_MODE, (M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main_mode, sub_mode),
                                 wait_ack=wait_ack)

    def arm(self, *, wait_ack: bool = True) -> PendingCommand:
        """Arm (COMPONENT_ARM_DISARM, param1 = 1)."""
        return self.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,), wait_ack=wait_ack)

    def disarm(self, *, wait_ack: bool = True) -> PendingCommand:
        """Disarm (COMPONENT_ARM_DISARM, param1 = 0); PX4 refuses it in flight."""
        return self.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, (0.0,), wait_ack=wait_ack)

    def takeoff(self, altitude_above_home_m: float | None = None, *, wait_ack: bool = True) -> PendingCommand:
        """NAV_TAKEOFF. None climbs to PX4's MIS_TAKEOFF_ALT; otherwise the AMSL altitude home + this.

        PX4 reads param7 as AMSL, so a given altitude needs the home from HOME_POSITION.
        """
        params = list(_NAN7)
        if altitude_above_home_m is not None:
            if not math.isfinite(altitude_above_home_m):
                raise CommandError(f"takeoff altitude {altitude_above_home_m!r} must be a finite number of metres")
            if self.status.home is None:
                raise CommandError("takeoff to an altitude needs the vehicle's HOME_POSITION, which has not arrived; "
                                   "wait for it or take off with altitude None (MIS_TAKEOFF_ALT)")
            params[6] = self.status.home.alt_m + float(altitude_above_home_m)
        return self.command_long(M.MAV_CMD_NAV_TAKEOFF, params, wait_ack=wait_ack)

    def land(self, *, wait_ack: bool = True) -> PendingCommand:
        """NAV_LAND where the vehicle is (position parameters NaN, as MAVSDK sends them)."""
        return self.command_long(M.MAV_CMD_NAV_LAND, (0.0, 0.0, 0.0, *_NAN7[:4]), wait_ack=wait_ack)

    def hold(self, *, wait_ack: bool = True) -> PendingCommand:
        """Hold position: PX4's AUTO.LOITER via DO_SET_MODE (what MAVSDK's hold() sends)."""
        return self.set_mode_px4(PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER, wait_ack=wait_ack)

    def start_offboard(self, *, wait_ack: bool = True) -> PendingCommand:
        """Enter OFFBOARD; PX4 needs a setpoint younger than COM_OF_LOSS_T first."""
        return self.set_mode_px4(PX4_MAIN_OFFBOARD, 0, wait_ack=wait_ack)

    # -- setpoints -----------------------------------------------------------------------------------

    def _setpoint_time_ms(self, time_boot_ms: int | None) -> int:
        if time_boot_ms is not None:
            return int(time_boot_ms) & 0xFFFFFFFF
        # Stamp with the vehicle's clock as last seen: PX4 ignores it, the SITL's lockstep reads it.
        latest = self.status.latest_vehicle_time_s
        return 0 if latest is None else round(latest * 1000.0) & 0xFFFFFFFF

    def send_velocity_setpoint_ned(self, vx_mps: float, vy_mps: float, vz_mps: float, *,
                                   yaw_rad: float | None = None, yaw_rate_radps: float | None = None,
                                   time_boot_ms: int | None = None) -> None:
        """SET_POSITION_TARGET_LOCAL_NED, frame LOCAL_NED: velocity (m/s) and either yaw or yaw rate.

        Raises CommandError (and sends nothing) for a non-finite value or when not exactly one of yaw_rad
        and yaw_rate_radps is given: flight code must never put NaN on the wire.
        """
        values = (vx_mps, vy_mps, vz_mps)
        yaw, yaw_rate, mask = self._yaw_fields(yaw_rad, yaw_rate_radps, VELOCITY_YAW_TYPE_MASK,
                                               VELOCITY_YAW_RATE_TYPE_MASK)
        if not all(math.isfinite(v) for v in values):
            raise CommandError(f"velocity setpoint {values} must be finite; nothing sent")
        system, component = self._target()
        self.send(self._mav.set_position_target_local_ned_encode(
            self._setpoint_time_ms(time_boot_ms), system, component, M.MAV_FRAME_LOCAL_NED, mask,
            0.0, 0.0, 0.0, float(vx_mps), float(vy_mps), float(vz_mps), 0.0, 0.0, 0.0, yaw, yaw_rate))

    def send_position_setpoint_ned(self, north_m: float, east_m: float, down_m: float, *,
                                   yaw_rad: float | None = None, yaw_rate_radps: float | None = None,
                                   time_boot_ms: int | None = None) -> None:
        """SET_POSITION_TARGET_LOCAL_NED, frame LOCAL_NED: position (m, NED) and either yaw or yaw rate."""
        values = (north_m, east_m, down_m)
        yaw, yaw_rate, mask = self._yaw_fields(yaw_rad, yaw_rate_radps, POSITION_YAW_TYPE_MASK,
                                               POSITION_YAW_RATE_TYPE_MASK)
        if not all(math.isfinite(v) for v in values):
            raise CommandError(f"position setpoint {values} must be finite; nothing sent")
        system, component = self._target()
        self.send(self._mav.set_position_target_local_ned_encode(
            self._setpoint_time_ms(time_boot_ms), system, component, M.MAV_FRAME_LOCAL_NED, mask,
            float(north_m), float(east_m), float(down_m), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, yaw, yaw_rate))

    @staticmethod
    def _yaw_fields(yaw_rad: float | None, yaw_rate_radps: float | None, yaw_mask: int,
                    rate_mask: int) -> tuple[float, float, int]:
        if (yaw_rad is None) == (yaw_rate_radps is None):
            raise CommandError("give exactly one of yaw_rad and yaw_rate_radps")
        value = yaw_rad if yaw_rad is not None else yaw_rate_radps
        if not math.isfinite(float(value)):  # type: ignore[arg-type]
            raise CommandError(f"yaw value {value!r} must be finite; nothing sent")
        if yaw_rad is not None:
            return float(yaw_rad), 0.0, yaw_mask
        return 0.0, float(yaw_rate_radps), rate_mask  # type: ignore[arg-type]
