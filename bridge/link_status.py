"""What the link knows and reports: its events, the discovered autopilot, its counters, the vehicle's status."""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

from pymavlink.dialects.v20 import common as mavlink2

from sim.mavlink.px4 import px4_mode_name
from sim.world.frames import GeodeticPoint

M = mavlink2


class LinkEventKind(Enum):
    """What `MavlinkLink.pop_events()` reports."""

    AUTOPILOT_DISCOVERED = "autopilot_discovered"
    LINK_LOST = "link_lost"
    LINK_REGAINED = "link_regained"
    VEHICLE_RESTARTED = "vehicle_restarted"


@dataclass(frozen=True)
class LinkEvent:
    """A change of the link's state, at a local monotonic time, with a readable detail."""

    kind: LinkEventKind
    local_time_s: float
    detail: str


@dataclass(frozen=True)
class AutopilotInfo:
    """The discovered autopilot: its MAVLink ids and what its HEARTBEAT says it is."""

    system_id: int
    component_id: int
    mav_type: int
    autopilot: int


@dataclass
class LinkCounters:
    """What the link received and sent."""

    rx_messages: int = 0
    rx_bad_data: int = 0
    rx_unknown: int = 0
    rx_truncated: int = 0
    """UDP datagrams that ended inside a frame (the rest of that frame is dropped with the datagram)."""
    rx_unsigned_rejected: int = 0
    """With signing: unsigned (or MAVLink 1) packets not on the allow-list."""
    rx_bad_signature: int = 0
    """With signing: packets signed with another key or altered after signing."""
    rx_replay_rejected: int = 0
    """With signing: packets whose timestamp is not newer than their stream's newest (replays)."""
    tx_messages: int = 0
    tx_errors: int = 0
    heartbeats_sent: int = 0
    timesync_requests_sent: int = 0
    restarts: int = 0


@dataclass
class VehicleStatus:
    """The vehicle's status as its messages last said (None until the message arrives)."""

    base_mode: int | None = None
    custom_mode: int | None = None
    system_status: int | None = None
    landed_state: int | None = None
    home: GeodeticPoint | None = None
    latest_vehicle_time_s: float | None = None
    """The newest boot-time stamp of any vehicle message."""

    @property
    def armed(self) -> bool:
        """Whether the last HEARTBEAT had the safety-armed flag."""
        return self.base_mode is not None and bool(self.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)

    @property
    def mode_name(self) -> str:
        """PX4 mode of the last HEARTBEAT ("UNKNOWN" before one arrived)."""
        return "UNKNOWN" if self.custom_mode is None else px4_mode_name(self.custom_mode)
