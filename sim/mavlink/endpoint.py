"""The SITL's MAVLink 2 endpoint: it makes an `Autopilot` look like a PX4 quadrotor on the wire.

One `MavlinkEndpoint` owns one or more MAVLink instances (`sim.mavlink.instance`; PX4 SITL starts two: the
offboard-API link, local port 14580 sending to 14540, and the ground-station link, 18570 sending to 14550),
receives what their clients send and dispatches each message to the microservice that answers it, and
publishes the telemetry due at the Autopilot's simulated time. It mirrors PX4's mavlink module
(src/modules/mavlink): MavlinkReceiver's dispatch, and the pieces kept in their own modules here:

* `telemetry`: the message builders (PX4's streams), from the Autopilot's *estimate*, never the ground truth;
* `streams`: which messages each instance sends and how often (PX4's default rates, SET_MESSAGE_INTERVAL);
* `command_protocol`: COMMAND_LONG / COMMAND_INT / SET_MODE and their COMMAND_ACK;
* `mission_protocol`, `param_protocol`: the Mission and Parameter microservices;
* `instance`, `framing`, `identity`: the UDP links, the fast frame packer, who the vehicle is.

The endpoint answers TIMESYNC and PING itself, and takes the offboard setpoints (SET_POSITION_TARGET_LOCAL_NED,
SET_ATTITUDE_TARGET; `setpoints` decodes them). What PX4 behaviour is copied, and from where, is written in
docs/sitl.md; PX4's mode numbers and their encoding are in `sim.mavlink.px4`. The endpoint does no timing of
its own: the runner (`sim/sitl/runner.py`) calls `receive()` when a socket is readable and `publish()` after every
simulation step.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import common as mavlink2

from sim.errors import UserInputError
from sim.mavlink.command_protocol import CommandProtocol
from sim.mavlink.framing import MAVMessage
from sim.mavlink.identity import VehicleIdentity
from sim.mavlink.instance import InstanceConfig, InstanceCounters, MavlinkInstance, MessageHandler
from sim.mavlink.mission_protocol import MissionProtocol
from sim.mavlink.param_protocol import ParamProtocol
from sim.mavlink.setpoints import receive_attitude_target, receive_position_target
from sim.mavlink.signing import SigningSetup
from sim.mavlink.telemetry import Telemetry, time_usec

if TYPE_CHECKING:  # the endpoint only duck-types the Autopilot; importing it would load JSBSim
    from sim.autopilot.stack import Autopilot

log = logging.getLogger(__name__)

M = mavlink2


class MavlinkEndpoint:
    """PX4's MAVLink behaviour in front of an `Autopilot`, on one or more UDP links (MAVLink instances).

    Call `receive(link)` when a link's socket is readable and `publish()` after every simulation step.
    Counters of everything received (valid, hostile, rejected) are in `counters()`.
    """

    def __init__(self, autopilot: Autopilot, links: Sequence[InstanceConfig],
                 identity: VehicleIdentity | None = None, signing: SigningSetup | None = None) -> None:
        """`signing`: sign every link (link id = its index in `links`, state file per link name)."""
        if not links:
            raise ValueError("MavlinkEndpoint needs at least one InstanceConfig")
        self.autopilot = autopilot
        self.identity = identity or VehicleIdentity()
        self.links: list[MavlinkInstance] = []
        try:
            for link_id, cfg in enumerate(links):
                policy = signing.policy(cfg.name, link_id) if signing is not None else None
                self.links.append(MavlinkInstance(cfg, self.identity, policy))
        except (OSError, UserInputError):
            self.close()
            raise
        self.telemetry = Telemetry(autopilot, self.identity)
        self.command_protocol = CommandProtocol(autopilot, self.identity, self.telemetry, self.publish_status_texts)
        self.mission_protocol = MissionProtocol(self.identity)
        self.param_protocol = ParamProtocol(autopilot, self.identity)
        self._handlers: dict[int, MessageHandler] = {
            **self.command_protocol.handlers(),
            M.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED: self._on_set_position_target_local_ned,
            M.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET: self._on_set_attitude_target,
            **self.param_protocol.handlers(),
            M.MAVLINK_MSG_ID_TIMESYNC: self._on_timesync,
            M.MAVLINK_MSG_ID_PING: self._on_ping,
            **self.mission_protocol.handlers(),
            M.MAVLINK_MSG_ID_HEARTBEAT: self._on_ignored,
            # PX4 ignores the legacy stream request (it has SET_MESSAGE_INTERVAL); MAVProxy still sends it.
            M.MAVLINK_MSG_ID_REQUEST_DATA_STREAM: self._on_ignored,
        }

    # -- introspection -------------------------------------------------------------------------------

    @property
    def supported_commands(self) -> frozenset[int]:
        """MAV_CMD ids answered with something other than UNSUPPORTED."""
        return self.command_protocol.supported_commands

    @property
    def streamable_messages(self) -> frozenset[int]:
        """Message ids that REQUEST_MESSAGE / SET_MESSAGE_INTERVAL accept."""
        return frozenset(self.telemetry.builders)

    def link(self, name: str) -> MavlinkInstance:
        """The link of that name ("offboard" or "gcs" for `px4_sitl_links`)."""
        for link in self.links:
            if link.config.name == name:
                return link
        raise KeyError(f"no MAVLink link named {name!r}; links: {[lk.config.name for lk in self.links]}")

    def counters(self) -> dict[str, int]:
        """All links' counters summed, by name (rx_bad_crc, rx_unknown, rx_rejected_setpoints, ...)."""
        total = InstanceCounters()
        for link in self.links:
            total.add(link.counters)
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
        builders = self.telemetry.builders
        for link in self.links:
            for msg_id in link.scheduler.due(now_s):
                msg = builders[msg_id](link)
                if msg is not None:
                    link.send(msg)
            for severity, text in texts:
                for msg in self.telemetry.statustext_messages(link, severity, text):
                    link.send(msg)

    def publish_status_texts(self) -> None:
        """Send the STATUSTEXTs queued since the last publish at once (the runner calls it after handling
        received messages, so that a command's text goes out with its COMMAND_ACK even while simulated
        time stands still in a lockstep hold)."""
        texts = self.autopilot.pop_status_texts()
        for link in self.links:
            for severity, text in texts:
                for msg in self.telemetry.statustext_messages(link, severity, text):
                    link.send(msg)

    def send_timesync_request(self, link: MavlinkInstance, time_s: float) -> None:
        """Send TIMESYNC(tc1 = 0, ts1 = simulated time in ns): the lockstep boundary marker."""
        link.send(link.encoder.timesync_encode(0, time_usec(time_s) * 1000))

    def send_message_now(self, link: MavlinkInstance, msg_id: int) -> bool:
        """Build and send one message by id; False when it is not available now (e.g. no GPS fix yet)."""
        msg = self.telemetry.build_requested(link, int(msg_id))
        if msg is None:
            return False
        link.send(msg)
        return True

    # -- incoming ------------------------------------------------------------------------------------

    def receive(self, link: MavlinkInstance) -> int:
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
        """PX4's target rule (`VehicleIdentity.is_addressed`)."""
        return self.identity.is_addressed(target_system, target_component)

    def _on_ignored(self, msg: MAVMessage, link: MavlinkInstance) -> None:
        link.counters.rx_ignored += 1

    def _note_client_stamp(self, link: MavlinkInstance, stamp_us: int) -> None:
        if stamp_us > link.client_stamp_us:
            link.client_stamp_us = stamp_us

    def _on_set_position_target_local_ned(self, msg: MAVMessage, link: MavlinkInstance) -> None:
        if not self._targets_us(int(msg.target_system), int(msg.target_component)):
            link.counters.rx_other_target += 1
            return
        # Decoded here into a trajectory setpoint (sim.mavlink.setpoints), as PX4's mavlink_receiver does.
        accepted = receive_position_target(
            self.autopilot, int(msg.type_mask), (msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz),
            (msg.afx, msg.afy, msg.afz), float(msg.yaw), float(msg.yaw_rate), int(msg.coordinate_frame))
        if not accepted:
            link.counters.rx_rejected_setpoints += 1
        self._note_client_stamp(link, int(msg.time_boot_ms) * 1000)

    def _on_set_attitude_target(self, msg: MAVMessage, link: MavlinkInstance) -> None:
        if not self._targets_us(int(msg.target_system), int(msg.target_component)):
            link.counters.rx_other_target += 1
            return
        accepted = receive_attitude_target(
            self.autopilot, int(msg.type_mask), tuple(float(c) for c in msg.q),
            (float(msg.body_roll_rate), float(msg.body_pitch_rate), float(msg.body_yaw_rate)),
            float(msg.thrust))
        if not accepted:
            link.counters.rx_rejected_setpoints += 1
        self._note_client_stamp(link, int(msg.time_boot_ms) * 1000)

    def _on_timesync(self, msg: MAVMessage, link: MavlinkInstance) -> None:
        if int(msg.tc1) == 0:
            # A request: answer with our (simulated) clock and the requester's ts1, as PX4 does. At boot
            # the clock reads 0, and tc1 = 0 would make the answer look like a request: send 1 ns instead.
            tc1 = max(1, time_usec(self.autopilot.time_s) * 1000)
            link.send(link.encoder.timesync_encode(tc1, int(msg.ts1)))
        else:
            # An answer to our request: ts1 echoes our simulated time, i.e. the client has seen that time.
            self._note_client_stamp(link, int(msg.ts1) // 1000)

    def _on_ping(self, msg: MAVMessage, link: MavlinkInstance) -> None:
        if int(msg.target_system) == 0 and int(msg.target_component) == 0:
            link.send(link.encoder.ping_encode(int(msg.time_usec), int(msg.seq), msg.get_srcSystem(),
                                               msg.get_srcComponent()))
        else:
            link.counters.rx_ignored += 1  # an answer to a ping we did not send, or a ping for others
