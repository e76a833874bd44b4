"""Who the SITL's vehicle is on the wire, and which addressed messages are meant for it.

The ids, vehicle type, autopilot, flight-software version and protocol capabilities that PX4 puts in
HEARTBEAT and AUTOPILOT_VERSION (src/modules/mavlink/mavlink_main.cpp, streams/AUTOPILOT_VERSION.hpp), and
PX4's target rule for addressed messages (MavlinkReceiver: ours when the target system is ours or 0, and the
target component ours or 0).
"""

from __future__ import annotations

from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

from sim.mavlink.px4 import px4_version_word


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

    def is_addressed(self, target_system: int, target_component: int | None = None) -> bool:
        """PX4's target rule: our system id or broadcast 0, and our component or broadcast 0 (None: the
        message names no component, as SET_MODE)."""
        if target_system not in (0, self.system_id):
            return False
        return target_component is None or target_component in (0, self.component_id)
