"""The Mission microservice, to the minimum: the vehicle stores no plan, and says so in the protocol's terms.

Mirrors the answers of PX4's MavlinkMissionManager (src/modules/mavlink/mavlink_mission.cpp) for a vehicle
whose stored plan is empty: a download (MISSION_REQUEST_LIST) gets MISSION_COUNT 0, so ground stations finish
their sync; an upload (MISSION_COUNT) is refused with MISSION_ACK UNSUPPORTED unless it is the empty plan;
MISSION_CLEAR_ALL is accepted. VehicleIdentity's MISSION_INT capability bit announces this much (MAVSDK
refuses any mission transfer without it).
"""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink2

from sim.mavlink.framing import MAVMessage
from sim.mavlink.identity import VehicleIdentity
from sim.mavlink.instance import MavlinkInstance, MessageHandler

M = mavlink2


def _mission_type(msg: MAVMessage) -> int:
    """The message's mission_type (a MAVLink 2 extension field; 0, the flight plan, when absent)."""
    return int(getattr(msg, "mission_type", 0))


class MissionProtocol:
    """The mission handlers of a vehicle without mission storage. `handlers()` are its dispatch entries."""

    def __init__(self, identity: VehicleIdentity) -> None:
        self.identity = identity

    def handlers(self) -> dict[int, MessageHandler]:
        """Message id -> handler of the messages this microservice answers."""
        return {M.MAVLINK_MSG_ID_MISSION_REQUEST_LIST: self.on_mission_request_list,
                M.MAVLINK_MSG_ID_MISSION_COUNT: self.on_mission_count,
                M.MAVLINK_MSG_ID_MISSION_CLEAR_ALL: self.on_mission_clear_all}

    def on_mission_request_list(self, msg: MAVMessage, link: MavlinkInstance) -> None:
        """A download: the plan is empty, MISSION_COUNT 0."""
        if not self.identity.is_addressed(int(msg.target_system), int(msg.target_component)):
            link.counters.rx_other_target += 1
            return
        link.send(link.encoder.mission_count_encode(msg.get_srcSystem(), msg.get_srcComponent(), 0,
                                                    _mission_type(msg)))

    def on_mission_count(self, msg: MAVMessage, link: MavlinkInstance) -> None:
        """An upload: refused honestly (UNSUPPORTED), so the client does not wait for MISSION_REQUEST_INTs that
        never come. Uploading an empty plan (count 0, how MAVLink clears one) is what the vehicle already
        holds: accepted."""
        if not self.identity.is_addressed(int(msg.target_system), int(msg.target_component)):
            link.counters.rx_other_target += 1
            return
        result = M.MAV_MISSION_ACCEPTED if int(msg.count) == 0 else M.MAV_MISSION_UNSUPPORTED
        if result != M.MAV_MISSION_ACCEPTED:
            link.counters.rx_rejected_commands += 1
        link.send(link.encoder.mission_ack_encode(msg.get_srcSystem(), msg.get_srcComponent(), result,
                                                  _mission_type(msg)))

    def on_mission_clear_all(self, msg: MAVMessage, link: MavlinkInstance) -> None:
        """Clearing the (always empty) plan succeeds; QGroundControl waits for this ACK."""
        if not self.identity.is_addressed(int(msg.target_system), int(msg.target_component)):
            link.counters.rx_other_target += 1
            return
        link.send(link.encoder.mission_ack_encode(msg.get_srcSystem(), msg.get_srcComponent(),
                                                  M.MAV_MISSION_ACCEPTED, _mission_type(msg)))
