"""Fuzz inputs for MAVLink: unstructured bytes and frames of the common dialect, valid or mutated.

- `random_bytes`: unstructured bytes, some starting with a MAVLink start marker;
- `valid_frames`: MAVLink 2 frames of every message of the common dialect, in turn, with random field
  values (NaN, +-inf, extremes of every integer type, random strings) and a correct CRC;
- `mutated_frames`: valid frames with payload bytes flipped, lengths and ids changed, and the CRC
  *repaired* with the message's CRC_EXTRA (`repair_crc`), so they pass the CRC check and reach handlers.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterator
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

MAVLINK2_MARKER = 0xFD
MAVLINK1_MARKER = 0xFE
MAVLINK2_HEADER_BYTES = 10
MAVLINK1_HEADER_BYTES = 6
CRC_BYTES = 2
SIGNATURE_BYTES = 13
MAX_FRAME_BYTES = MAVLINK2_HEADER_BYTES + 255 + CRC_BYTES + SIGNATURE_BYTES
INCOMPAT_SIGNED = 0x01


# ------------------------------------------------------------------------------------------ bytes


def random_bytes(rng: np.random.Generator, count: int, max_len: int = 300) -> Iterator[bytes]:
    """Unstructured inputs; a quarter start with a MAVLink 1 or 2 start marker to get past the first check."""
    for _ in range(count):
        n = int(rng.integers(0, max_len + 1))
        data = bytearray(rng.bytes(n))
        if n and rng.random() < 0.25:
            data[0] = MAVLINK2_MARKER if rng.random() < 0.8 else MAVLINK1_MARKER
        yield bytes(data)


# ------------------------------------------------------------------------------------------ MAVLink frames

_INT_RANGES = {
    "int8_t": (-(1 << 7), (1 << 7) - 1), "uint8_t": (0, (1 << 8) - 1),
    "int16_t": (-(1 << 15), (1 << 15) - 1), "uint16_t": (0, (1 << 16) - 1),
    "int32_t": (-(1 << 31), (1 << 31) - 1), "uint32_t": (0, (1 << 32) - 1),
    "int64_t": (-(1 << 63), (1 << 63) - 1), "uint64_t": (0, (1 << 64) - 1),
}
_FLOAT32_MAX = float(np.finfo(np.float32).max)
_FLOAT_SPECIALS = (math.nan, math.inf, -math.inf, 0.0, -0.0, _FLOAT32_MAX, -_FLOAT32_MAX,
                   float(np.finfo(np.float32).tiny), 1e-45, 1.0, -1.0)
_DOUBLE_SPECIALS = (*_FLOAT_SPECIALS, 1.7976931348623157e308, -1.7976931348623157e308, 5e-324)


def _random_scalar(rng: np.random.Generator, ctype: str) -> int | float:
    if ctype in _INT_RANGES:
        lo, hi = _INT_RANGES[ctype]
        pick = rng.random()
        if pick < 0.3:
            return (lo, hi, 0, 1, hi // 2 + 1)[int(rng.integers(5))]
        # Python ints, because numpy cannot draw the full uint64 range with integers(lo, hi + 1).
        return lo + int.from_bytes(rng.bytes(8), "little") % (hi - lo + 1)
    specials = _DOUBLE_SPECIALS if ctype == "double" else _FLOAT_SPECIALS
    if rng.random() < 0.3:
        return specials[int(rng.integers(len(specials)))]
    scale = 10.0 ** float(rng.uniform(-6, 6))
    return float(rng.normal() * scale)


def _random_field(rng: np.random.Generator, ctype: str, length: int) -> Any:
    if ctype == "char":
        n = int(rng.integers(0, max(length, 1) + 1))
        return rng.bytes(n)
    if length:
        return [_random_scalar(rng, ctype) for _ in range(length)]
    return _random_scalar(rng, ctype)


def random_message(rng: np.random.Generator, cls: type[mavlink2.MAVLink_message]) -> mavlink2.MAVLink_message:
    """An instance of a common-dialect message class with random values in every field."""
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    values = [_random_field(rng, ctype, lengths[name]) for name, ctype in zip(cls.fieldnames, cls.fieldtypes,
                                                                              strict=True)]
    return cls(*values)


def message_classes() -> list[type[mavlink2.MAVLink_message]]:
    """Every message of pymavlink's common dialect, by id."""
    return [mavlink2.mavlink_map[k] for k in sorted(mavlink2.mavlink_map)]


def valid_frames(rng: np.random.Generator, count: int) -> Iterator[bytes]:
    """MAVLink 2 frames cycling through every common message id, random fields, correct CRC, unsigned."""
    classes = message_classes()
    packer = mavlink2.MAVLink(None)
    for i in range(count):
        packer.srcSystem = int(rng.integers(0, 256))
        packer.srcComponent = int(rng.integers(0, 256))
        packer.seq = int(rng.integers(0, 256))
        yield bytes(random_message(rng, classes[i % len(classes)]).pack(packer))


def frame_layout(frame: bytes | bytearray) -> tuple[int, int, int]:
    """(header length, payload length, message id) of a MAVLink 1 or 2 frame; ValueError if it is neither."""
    if len(frame) >= MAVLINK2_HEADER_BYTES + CRC_BYTES and frame[0] == MAVLINK2_MARKER:
        msg_id = frame[7] | frame[8] << 8 | frame[9] << 16
        return MAVLINK2_HEADER_BYTES, frame[1], msg_id
    if len(frame) >= MAVLINK1_HEADER_BYTES + CRC_BYTES and frame[0] == MAVLINK1_MARKER:
        return MAVLINK1_HEADER_BYTES, frame[1], frame[5]
    raise ValueError("not a MAVLink 1 or 2 frame (no start marker or too short)")


def repair_crc(frame: bytes) -> bytes:
    """The frame with its CRC recomputed (x25 over header and payload, then the message's CRC_EXTRA).

    A signature block, if present, is kept unchanged (so an altered signed frame fails the signature
    check, not the CRC check). Frames of unknown message ids are returned unchanged: there is no
    CRC_EXTRA to repair them with, and pymavlink passes them on as unknown without checking.
    """
    header, length, msg_id = frame_layout(frame)
    cls = mavlink2.mavlink_map.get(msg_id)
    end = header + length
    if cls is None or len(frame) < end + CRC_BYTES:
        return frame
    crc = mavlink2.x25crc(bytes(frame[1:end]) + bytes([cls.crc_extra])).crc
    return bytes(frame[:end]) + struct.pack("<H", crc) + bytes(frame[end + CRC_BYTES:])


def mutated_frames(rng: np.random.Generator, count: int) -> Iterator[bytes]:
    """Valid frames, mutated (payload bytes, payload length, message id, flags), with the CRC repaired."""
    known_ids = sorted(mavlink2.mavlink_map)
    for frame in valid_frames(rng, count):
        buf = bytearray(frame)
        length = buf[1]
        payload = bytearray(buf[MAVLINK2_HEADER_BYTES:MAVLINK2_HEADER_BYTES + length])
        choice = rng.random()
        if choice < 0.5 and payload:
            for _ in range(int(rng.integers(1, 5))):  # flip a few bits
                k = int(rng.integers(len(payload)))
                payload[k] ^= 1 << int(rng.integers(8))
        elif choice < 0.65 and payload:
            k = int(rng.integers(len(payload)))  # an extreme byte pattern (NaN, 0xFF.., 0x00..)
            pattern = (b"\xff\xff\xff\x7f", b"\x00\x00\xc0\x7f", b"\xff" * 8, b"\x00" * 8)[int(rng.integers(4))]
            payload[k:k + len(pattern)] = pattern[:len(payload) - k]  # overwrite only: a payload has <= 255 bytes
        elif choice < 0.8:
            new_len = int(rng.integers(0, 256))  # truncated (pymavlink zero-fills) or over-long payload
            payload = (payload + bytearray(rng.bytes(max(0, new_len - len(payload)))))[:new_len]
        elif choice < 0.9:
            new_id = known_ids[int(rng.integers(len(known_ids)))]  # another message's id on this payload
            buf[7:10] = new_id.to_bytes(3, "little")
        else:
            # incompat flags: mostly the signed bit alone (then a random signature block follows), else junk
            buf[2] = INCOMPAT_SIGNED if rng.random() < 0.7 else int(rng.integers(0, 256))
            buf[3] = int(rng.integers(0, 256))  # compat flags
        buf[1] = len(payload)
        out = bytes(buf[:MAVLINK2_HEADER_BYTES]) + bytes(payload) + b"\x00\x00"
        if buf[2] & INCOMPAT_SIGNED:
            out += rng.bytes(SIGNATURE_BYTES)  # a (wrong) signature block, so the frame is well formed
        yield repair_crc(out)
