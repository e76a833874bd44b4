"""MAVLink 2 framing of the high-rate streams without pymavlink's message objects.

`FramePacker` builds the same unsigned frame bytes as pymavlink's `MAVLink_message.pack` (and PX4's generated
`mavlink_finalize_message_chan`: payload, trailing-zero truncation, header, CRC-16/MCRF4XX with CRC_EXTRA) for
one message type; `FieldValues` is a message given as those field values, which `MavlinkInstance.send` frames.
The SITL sends ATTITUDE, HIGHRES_IMU, LOCAL_POSITION_NED, ODOMETRY and friends at 10-100 Hz, where pymavlink's
object, header and bytearray per frame would cost a third of the endpoint's time.
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Mapping, Sequence
from typing import Any, NamedTuple

from pymavlink.dialects.v20 import common as mavlink2

MAVMessage = mavlink2.MAVLink_message
"""A pymavlink message of the common dialect, as parsed from or built for the wire."""

_V2_HEADER = struct.Struct("<BBBBBBBHB")
_V2_LEN_FLAGS_SEQ = struct.Struct("<BBBB")  # the header bytes after the marker that change per frame
_V2_CRC = struct.Struct("<H")
# pymavlink's own CRC-16/MCRF4XX function (fastcrc's C code when installed, as pymavlink uses it).
_MCRF4XX: Callable[[bytes, int], int] | None = getattr(mavlink2, "mcrf4xx", None)


class FramePacker:
    """Unsigned MAVLink 2 frames of one message type, built from field values without a message object.

    The same bytes as pymavlink's `MAVLink_message.pack` (its payload struct, trailing-zero truncation,
    header, CRC with CRC_EXTRA; tests/test_fcu_kernels.py compares them), at about a quarter of the cost:
    pymavlink builds a message object, a header object and a bytearray per frame. For the streams sent
    at 10-100 Hz; anything signed goes through pymavlink (`MavlinkInstance.send` decides). Values are given
    in the message's field order (as pymavlink's constructor takes them); where MAVLink's wire order (fields
    sorted by size) differs, they are reordered for the payload.
    """

    def __init__(self, msg_cls: type[MAVMessage]) -> None:
        self.msg_cls = msg_cls
        self.msg_id = int(msg_cls.id)
        self._payload = msg_cls.unpacker
        self._crc_extra = bytes([msg_cls.crc_extra])
        names, wire = list(msg_cls.fieldnames), list(msg_cls.ordered_fieldnames)
        self._wire_order = None if names == wire else tuple(names.index(n) for n in wire)
        """Field-order index of each wire-order field, None where the orders are the same."""
        self._array_fields = tuple(i for i, n in enumerate(msg_cls.array_lengths) if n)  # wire positions
        lengths = dict(zip(wire, msg_cls.array_lengths, strict=True))
        self.field_array_lengths = tuple(lengths[n] for n in names)
        """The array length of each field in field order (0: not an array)."""
        # The header bytes after the sequence number (system, component, 24-bit id) per sender.
        self._header_tails: dict[tuple[int, int], bytes] = {}

    def message(self, values: Sequence[Any]) -> MAVMessage:
        """The pymavlink message of these field values (for signing, logging)."""
        return self.msg_cls(*values)

    def frame(self, values: Sequence[Any], seq: int, system_id: int, component_id: int) -> bytes:
        """The unsigned MAVLink 2 frame of these field values (in the message's field order)."""
        order = self._wire_order
        if order is not None:
            values = [values[i] for i in order]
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
    """A message given as its field values, for `MavlinkInstance.send` to frame with a `FramePacker`.

    (A NamedTuple: one is built per streamed message, and a frozen dataclass costs a microsecond.)
    """

    packer: FramePacker
    values: tuple[Any, ...]

    def get_type(self) -> str:
        """The message name (as MAVMessage.get_type)."""
        return str(self.packer.msg_cls.msgname)


STREAM_PACKERS: Mapping[int, FramePacker] = {m.id: FramePacker(m) for m in (
    mavlink2.MAVLink_attitude_message, mavlink2.MAVLink_attitude_quaternion_message,
    mavlink2.MAVLink_highres_imu_message, mavlink2.MAVLink_global_position_int_message,
    mavlink2.MAVLink_local_position_ned_message, mavlink2.MAVLink_timesync_message,
    mavlink2.MAVLink_odometry_message, mavlink2.MAVLink_altitude_message, mavlink2.MAVLink_vfr_hud_message,
    mavlink2.MAVLink_attitude_target_message, mavlink2.MAVLink_position_target_local_ned_message)}
"""The packers of the messages the SITL streams at 10 Hz and more, by message id."""
