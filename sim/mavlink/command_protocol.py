"""The Command microservice: COMMAND_LONG / COMMAND_INT (and SET_MODE) onto the Autopilot, answered by COMMAND_ACK.

Mirrors PX4's path from MavlinkReceiver (handle_message_command_long / _int, handle_message_set_mode: SET_MODE
becomes DO_SET_MODE) through commander and navigator (arm, take-off, land, hold, reposition, mode) to the
vehicle_command_ack that the mavlink module sends back, and the MAVLink commands the mavlink module answers
itself (REQUEST_MESSAGE, SET_MESSAGE_INTERVAL, GET_MESSAGE_INTERVAL, REQUEST_AUTOPILOT_CAPABILITIES). Every
command is acknowledged, an unknown one with UNSUPPORTED; NaN or out-of-range arguments are DENIED.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import common as mavlink2

from sim.mavlink.framing import FieldValues, MAVMessage
from sim.mavlink.identity import VehicleIdentity
from sim.mavlink.instance import MavlinkInstance, MessageHandler
from sim.mavlink.px4 import px4_mode_parts
from sim.mavlink.telemetry import Telemetry
from sim.world.frames import GeodeticPoint, geodetic_to_ned

if TYPE_CHECKING:  # only duck-typed here; importing it would load JSBSim
    from sim.autopilot.stack import Autopilot

M = mavlink2

# MAV_CMD_COMPONENT_ARM_DISARM param2 that forces arming/disarming (PX4 and ArduPilot).
ARM_FORCE_MAGIC = 21196.0

# COMMAND_INT x/y: both INT32_MAX means "not set" (PX4 turns them into NaN); 0x7ff80000 is a float NaN's
# bits sent by mistake, which PX4 answers with FAILED.
COMMAND_INT_UNSET_XY = float(0x7FFFFFFF)
COMMAND_INT_NAN_XY = float(0x7FF80000)

_GLOBAL_FRAMES_AMSL = (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT)
_GLOBAL_FRAMES_RELATIVE = (M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)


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
class CommandOutcome:
    """A command's MAV_RESULT and the messages to send after its COMMAND_ACK."""

    result: int
    followups: list[MAVMessage | FieldValues] = field(default_factory=list)


def _msg_id_arg(value: float) -> int | None:
    """A message id given as a command parameter, or None when it is not one (NaN, negative, fractional)."""
    if not math.isfinite(value) or value < 0 or value > 0xFFFFFF or value != int(value):
        return None
    return int(value)


class CommandProtocol:
    """The vehicle's command handling. `handlers()` are its entries in the endpoint's dispatch table.

    `say_first` sends what the Autopilot said while handling a command (its STATUSTEXTs, on every link):
    it is called before the COMMAND_ACK goes out, as PX4's commander reports a failed pre-arm check before
    it answers, so a client reading the ACK already has the reason.
    """

    def __init__(self, autopilot: Autopilot, identity: VehicleIdentity, telemetry: Telemetry,
                 say_first: Callable[[], None]) -> None:
        self.autopilot = autopilot
        self.identity = identity
        self.telemetry = telemetry
        self._say_first = say_first
        self._commands: dict[int, Callable[[CommandArgs, MavlinkInstance], CommandOutcome]] = {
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

    @property
    def supported_commands(self) -> frozenset[int]:
        """MAV_CMD ids answered with something other than UNSUPPORTED."""
        return frozenset(self._commands)

    def handlers(self) -> dict[int, MessageHandler]:
        """Message id -> handler of the messages this microservice answers."""
        return {M.MAVLINK_MSG_ID_COMMAND_LONG: self.on_command, M.MAVLINK_MSG_ID_COMMAND_INT: self.on_command,
                M.MAVLINK_MSG_ID_SET_MODE: self.on_set_mode}

    def on_command(self, msg: MAVMessage, link: MavlinkInstance) -> None:
        """COMMAND_LONG / COMMAND_INT: run the command, then COMMAND_ACK and any follow-up messages."""
        if not self.identity.is_addressed(int(msg.target_system), int(msg.target_component)):
            link.counters.rx_other_target += 1
            return
        args = CommandArgs.from_message(msg)
        handler = self._commands.get(args.command)
        if handler is None:
            outcome = CommandOutcome(M.MAV_RESULT_UNSUPPORTED)
            link.counters.rx_unsupported_commands += 1
        else:
            outcome = handler(args, link)
        if outcome.result != M.MAV_RESULT_ACCEPTED:
            link.counters.rx_rejected_commands += 1
        self._say_first()
        link.send(link.encoder.command_ack_encode(args.command, int(outcome.result), 0, 0,
                                                  msg.get_srcSystem(), msg.get_srcComponent()))
        for followup in outcome.followups:
            link.send(followup)

    def on_set_mode(self, msg: MAVMessage, link: MavlinkInstance) -> None:
        """SET_MODE: as DO_SET_MODE, acknowledged as that command (PX4's commander does the same)."""
        if not self.identity.is_addressed(int(msg.target_system)):
            link.counters.rx_other_target += 1
            return
        main, sub = px4_mode_parts(int(msg.custom_mode))
        result = self._set_mode(float(msg.base_mode), float(main), float(sub))
        if result != M.MAV_RESULT_ACCEPTED:
            link.counters.rx_rejected_commands += 1
        link.send(link.encoder.command_ack_encode(M.MAV_CMD_DO_SET_MODE, result, 0, 0,
                                                  msg.get_srcSystem(), msg.get_srcComponent()))

    # -- the commands: MAV_CMDs onto the Autopilot --------------------------------------------------

    def _cmd_arm_disarm(self, args: CommandArgs, link: MavlinkInstance) -> CommandOutcome:
        force = args.param2 == ARM_FORCE_MAGIC
        if args.param1 == 1.0:
            return CommandOutcome(int(self.autopilot.arm(force=force)))
        if args.param1 == 0.0:
            return CommandOutcome(int(self.autopilot.disarm(force=force)))
        return CommandOutcome(M.MAV_RESULT_DENIED)

    def _cmd_takeoff(self, args: CommandArgs, link: MavlinkInstance) -> CommandOutcome:
        altitude = args.altitude_above_home_m(self.autopilot.home.alt_m)
        return CommandOutcome(int(self.autopilot.takeoff(altitude)))

    def _cmd_land(self, args: CommandArgs, link: MavlinkInstance) -> CommandOutcome:
        return CommandOutcome(int(self.autopilot.land()))

    def _cmd_hold(self, args: CommandArgs, link: MavlinkInstance) -> CommandOutcome:
        return CommandOutcome(int(self.autopilot.hold()))

    def _cmd_reposition(self, args: CommandArgs, link: MavlinkInstance) -> CommandOutcome:
        # PX4: p1 ground speed (<= 0: default), p2 MAV_DO_REPOSITION_FLAGS (bit 0: switch to Hold), p4 yaw in
        # radians (what PX4's navigator uses and MAVSDK sends), p5/p6 latitude/longitude, p7 altitude
        # (AMSL; COMMAND_INT: by its frame). NaN (COMMAND_INT: x = y = INT32_MAX) keeps that coordinate.
        if args.is_int and args.frame not in _GLOBAL_FRAMES_AMSL + _GLOBAL_FRAMES_RELATIVE:
            return CommandOutcome(M.MAV_RESULT_UNSUPPORTED)  # a global position is what the command carries
        lat, lon = args.param5, args.param6
        if args.is_int:
            if lat == lon == COMMAND_INT_NAN_XY:
                return CommandOutcome(M.MAV_RESULT_FAILED)  # a float NaN sent as int32, as PX4 answers it
            lat, lon = (math.nan, math.nan) if lat == lon == COMMAND_INT_UNSET_XY else (lat * 1e-7, lon * 1e-7)
        move = math.isfinite(lat) and math.isfinite(lon)  # PX4: otherwise the position does not change
        if move and not (abs(lat) <= 90.0 and abs(lon) <= 180.0):
            return CommandOutcome(M.MAV_RESULT_DENIED)
        home = self.autopilot.home
        rel_alt = args.altitude_above_home_m(home.alt_m)  # None: NaN, keep the altitude
        north = east = math.nan
        if move:
            north, east, _ = (float(c) for c in geodetic_to_ned(GeodeticPoint(lat, lon, home.alt_m), home))
        down = math.nan if rel_alt is None else -rel_alt
        change_mode = math.isfinite(args.param2) and bool(int(args.param2) & M.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE)
        return CommandOutcome(int(self.autopilot.reposition((north, east, down), args.param4, args.param1,
                                                            change_mode)))

    def _set_mode(self, base_mode: float, main: float, sub: float) -> int:
        if not (math.isfinite(base_mode) and math.isfinite(main) and math.isfinite(sub)):
            return M.MAV_RESULT_DENIED
        # The armed bit (MAVSDK sets it when armed) says nothing about the wanted mode: ignore it.
        if not int(base_mode) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return M.MAV_RESULT_UNSUPPORTED  # legacy base-mode-only switching is not implemented
        if not (0 <= main <= 255 and 0 <= sub <= 255):
            return M.MAV_RESULT_DENIED
        return int(self.autopilot.set_px4_mode(int(main), int(sub)))

    def _cmd_set_mode(self, args: CommandArgs, link: MavlinkInstance) -> CommandOutcome:
        return CommandOutcome(self._set_mode(args.param1, args.param2, args.param3))

    # -- the commands the mavlink module answers itself ---------------------------------------------

    def _cmd_request_message(self, args: CommandArgs, link: MavlinkInstance) -> CommandOutcome:
        msg_id = _msg_id_arg(args.param1)
        if msg_id is None or msg_id not in self.telemetry.builders:
            return CommandOutcome(M.MAV_RESULT_DENIED)
        msg = self.telemetry.build_requested(link, msg_id)
        if msg is None:  # e.g. HOME_POSITION before the first fix
            return CommandOutcome(M.MAV_RESULT_TEMPORARILY_REJECTED)
        return CommandOutcome(M.MAV_RESULT_ACCEPTED, [msg])

    def _cmd_set_message_interval(self, args: CommandArgs, link: MavlinkInstance) -> CommandOutcome:
        msg_id = _msg_id_arg(args.param1)
        interval_us = args.param2
        if msg_id is None or msg_id not in self.telemetry.builders or not math.isfinite(interval_us) \
                or (interval_us < 0 and interval_us != -1):
            return CommandOutcome(M.MAV_RESULT_DENIED)
        link.scheduler.set_interval_us(msg_id, interval_us, self.autopilot.time_s)
        return CommandOutcome(M.MAV_RESULT_ACCEPTED)

    def _cmd_get_message_interval(self, args: CommandArgs, link: MavlinkInstance) -> CommandOutcome:
        msg_id = _msg_id_arg(args.param1)
        if msg_id is None:
            return CommandOutcome(M.MAV_RESULT_DENIED)
        # MESSAGE_INTERVAL: -1 disabled, 0 not available, > 0 the interval.
        interval = link.scheduler.interval_us(msg_id) if msg_id in self.telemetry.builders else 0
        return CommandOutcome(M.MAV_RESULT_ACCEPTED, [link.encoder.message_interval_encode(msg_id, interval)])

    def _cmd_request_autopilot_capabilities(self, args: CommandArgs, link: MavlinkInstance) -> CommandOutcome:
        return CommandOutcome(M.MAV_RESULT_ACCEPTED, [self.telemetry.autopilot_version(link)])
