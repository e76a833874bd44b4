"""The Parameter microservice: PARAM_REQUEST_LIST / PARAM_REQUEST_READ / PARAM_SET on the Autopilot's parameters.

Mirrors PX4's MavlinkParametersManager (src/modules/mavlink/mavlink_parameters.cpp): every request is answered
with PARAM_VALUE (a set with the value the vehicle now holds, so a refused set shows the old value); a read
of an unknown name gets no answer (the client times out), a set of one a STATUSTEXT. Integer parameters are
encoded bytewise in the float field (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE), as PX4 and MAVSDK do.
"""

from __future__ import annotations

import math
import struct
from typing import TYPE_CHECKING, Any

from pymavlink.dialects.v20 import common as mavlink2

from sim.mavlink.framing import MAVMessage
from sim.mavlink.identity import VehicleIdentity
from sim.mavlink.instance import MavlinkInstance, MessageHandler

if TYPE_CHECKING:  # only duck-typed here; importing it would load JSBSim
    from sim.autopilot.stack import Autopilot

M = mavlink2

_INT_PARAM_TYPES = {
    M.MAV_PARAM_TYPE_UINT8: "<B", M.MAV_PARAM_TYPE_INT8: "<b",
    M.MAV_PARAM_TYPE_UINT16: "<H", M.MAV_PARAM_TYPE_INT16: "<h",
    M.MAV_PARAM_TYPE_UINT32: "<I", M.MAV_PARAM_TYPE_INT32: "<i",
}


def encode_param_value(value: float, param_type: int) -> float:
    """The float that goes into PARAM_VALUE.param_value / PARAM_SET.param_value.

    PX4 encodes integer parameters bytewise: the int's little-endian bytes are reinterpreted as the
    float32 field (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE); MAVSDK decodes them that way.
    """
    if param_type == M.MAV_PARAM_TYPE_REAL32:
        return float(value)
    fmt = _INT_PARAM_TYPES.get(param_type)
    if fmt is None:
        raise ValueError(f"parameter type {param_type} is not an int or REAL32 MAV_PARAM_TYPE")
    raw = struct.pack(fmt, int(value)).ljust(4, b"\x00")
    return struct.unpack("<f", raw)[0]


def decode_param_value(wire_value: float, param_type: int) -> float:
    """Inverse of `encode_param_value`: the parameter's value from the float on the wire."""
    if param_type == M.MAV_PARAM_TYPE_REAL32:
        return float(wire_value)
    fmt = _INT_PARAM_TYPES.get(param_type)
    if fmt is None:
        raise ValueError(f"parameter type {param_type} is not an int or REAL32 MAV_PARAM_TYPE")
    raw = struct.pack("<f", wire_value)[: struct.calcsize(fmt)]
    return float(struct.unpack(fmt, raw)[0])


def _param_name(raw: Any) -> str:
    """A param_id field as text (pymavlink gives str or bytes, NUL-padded to 16)."""
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    return str(raw).rstrip("\x00")


class ParamProtocol:
    """The parameter handlers of an Autopilot (its `params` store). `handlers()` are its dispatch entries."""

    def __init__(self, autopilot: Autopilot, identity: VehicleIdentity) -> None:
        self.autopilot = autopilot
        self.identity = identity

    def handlers(self) -> dict[int, MessageHandler]:
        """Message id -> handler of the messages this microservice answers."""
        return {M.MAVLINK_MSG_ID_PARAM_REQUEST_LIST: self.on_param_request_list,
                M.MAVLINK_MSG_ID_PARAM_REQUEST_READ: self.on_param_request_read,
                M.MAVLINK_MSG_ID_PARAM_SET: self.on_param_set}

    def _param_value_message(self, link: MavlinkInstance, name: str, index: int, count: int) -> MAVMessage:
        params = self.autopilot.params
        ptype = int(params.type(name))  # MAV_PARAM_TYPE (sim.autopilot.params)
        wire = encode_param_value(params.get(name), ptype)
        return link.encoder.param_value_encode(name.encode("ascii"), wire, ptype, count, index)

    def on_param_request_list(self, msg: MAVMessage, link: MavlinkInstance) -> None:
        """Every parameter, one PARAM_VALUE each."""
        if not self.identity.is_addressed(int(msg.target_system), int(msg.target_component)):
            link.counters.rx_other_target += 1
            return
        names = list(self.autopilot.params.names())
        for index, name in enumerate(names):
            link.send(self._param_value_message(link, name, index, len(names)))

    def on_param_request_read(self, msg: MAVMessage, link: MavlinkInstance) -> None:
        """One parameter by index (>= 0) or by name; silence for one that does not exist, as PX4."""
        if not self.identity.is_addressed(int(msg.target_system), int(msg.target_component)):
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

    def on_param_set(self, msg: MAVMessage, link: MavlinkInstance) -> None:
        """Set a parameter (the store checks its range) and answer with the value it now holds."""
        if not self.identity.is_addressed(int(msg.target_system), int(msg.target_component)):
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
