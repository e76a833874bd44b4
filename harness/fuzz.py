"""Fuzzing: seeded input generators and a runner that classifies what a target does with each input.

A *target* is any callable that takes one input as bytes. The runner `fuzz_target` calls it with each
input and sorts the outcome into ok, expected error (the exception types the target is allowed to raise
on bad input, e.g. `MissionError`), crash (any other exception) or hang (longer than `timeout_s`), and
saves the first few crashing and hanging inputs to a folder so they can be replayed.

Generators (each takes a `numpy.random.Generator`, so a run is repeatable from its seed):

- `random_bytes`: unstructured bytes, some starting with a MAVLink start marker;
- `valid_frames`: MAVLink 2 frames of every message of the common dialect, in turn, with random field
  values (NaN, +-inf, extremes of every integer type, random strings) and a correct CRC;
- `mutated_frames`: valid frames with payload bytes flipped, lengths and ids changed, and the CRC
  *repaired* with the message's CRC_EXTRA (`repair_crc`), so they pass the CRC check and reach handlers;
- `mission_texts`: mission YAML mutated with knowledge of its structure (deleted, duplicated and
  unknown keys, swapped types, extreme numbers, unicode, deep nesting, YAML aliases and tags), plus
  line-level edits and random bytes;
- `mutated_files`: byte-level mutations of example files (bit flips, cuts, splices, truncation);
- `bundle_files`: policy bundles (zip of manifest.json + actor.onnx) mutated with knowledge of their
  structure: manifest fields deleted, retyped, made extreme or deeply nested, manifest text broken;
  ONNX bytes corrupted with the manifest's checksum repaired (so they reach onnxruntime); members
  missing, renamed, duplicated or added; compression bombs; and whole-file byte mutations.

Targets: `mission_target` (the mission loader) and `mavlink_parser_target` (pymavlink's robust parser),
the bundle loader is `harness.bridge_target.bundle_target` (policy code lives above sim),
fed by `mission_texts` and `frame_inputs`. Network endpoints plug in as `UdpPingTarget`: it sends
the input to the endpoint's UDP port, then a PING, and raises `EndpointUnresponsiveError` (a crash) unless
the endpoint answers; `SitlEndpointTarget` does that against a real SITL it starts on free ports and
reports whether the vehicle moved or armed. The bridge's link is `harness.bridge_target.BridgeLinkTarget`
(`as_sender` re-addresses inputs so they reach handlers that only trust one sender). Run everything with
`benchmarks/fuzz.py`.
"""

from __future__ import annotations

import copy
import hashlib
import io
import json
import math
import signal
import socket
import struct
import threading
import time
import traceback
import warnings
import zipfile
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from pymavlink.dialects.v20 import common as mavlink2

Target = Callable[[bytes], object]

MAVLINK2_MARKER = 0xFD
MAVLINK1_MARKER = 0xFE
MAVLINK2_HEADER_BYTES = 10
MAVLINK1_HEADER_BYTES = 6
CRC_BYTES = 2
SIGNATURE_BYTES = 13
MAX_FRAME_BYTES = MAVLINK2_HEADER_BYTES + 255 + CRC_BYTES + SIGNATURE_BYTES
INCOMPAT_SIGNED = 0x01


# ------------------------------------------------------------------------------------------ the runner


class Outcome(StrEnum):
    """How a target handled one input."""

    OK = "ok"
    EXPECTED = "expected_error"
    CRASH = "crash"
    HANG = "hang"


class _HangInterrupt(BaseException):
    """Raised into a target by the per-call timer; a BaseException so `except Exception` cannot swallow it."""


@dataclass(frozen=True)
class FuzzFinding:
    """One crashing or hanging input."""

    index: int
    outcome: Outcome
    error: str                 # exception type and message, or the time taken
    traceback: str
    data: bytes
    saved_to: Path | None


@dataclass
class FuzzReport:
    """Counts per outcome and the first findings of one run."""

    target: str
    counts: dict[Outcome, int] = field(default_factory=lambda: dict.fromkeys(Outcome, 0))
    findings: list[FuzzFinding] = field(default_factory=list)
    error_types: dict[str, int] = field(default_factory=dict)  # crash exception types -> count
    elapsed_s: float = 0.0
    slowest_s: float = 0.0

    @property
    def inputs(self) -> int:
        """Inputs run."""
        return sum(self.counts.values())

    @property
    def crashes(self) -> int:
        """Inputs that raised an unexpected exception."""
        return self.counts[Outcome.CRASH]

    @property
    def hangs(self) -> int:
        """Inputs that took longer than the time limit."""
        return self.counts[Outcome.HANG]

    @property
    def inputs_per_s(self) -> float:
        """Throughput of the run."""
        return self.inputs / self.elapsed_s if self.elapsed_s > 0 else math.nan

    def summary(self) -> str:
        """One line: target, inputs, outcome counts, throughput."""
        counts = ", ".join(f"{o.value} {n}" for o, n in self.counts.items())
        return (f"{self.target}: {self.inputs} inputs, {counts}; {self.inputs_per_s:.0f} inputs/s, "
                f"slowest {self.slowest_s * 1000:.1f} ms")


def fuzz_target(fn: Target, inputs: Iterable[bytes], timeout_s: float = 1.0,
                expected: tuple[type[BaseException], ...] = (), name: str = "target",
                save_dir: str | Path | None = None, max_saved: int = 5) -> FuzzReport:
    """Call `fn` with every input and classify each outcome; save the first `max_saved` findings per kind.

    Hang detection: every call is timed, and one that takes longer than `timeout_s` is a hang. In the
    main thread a real-time interval timer (`signal.setitimer`, two system calls per input) also
    interrupts a call that runs past the limit, so an endless loop in pure Python cannot stall the run;
    elsewhere (or in C code that never returns to the interpreter) the call is only timed.
    """
    if not (math.isfinite(timeout_s) and timeout_s > 0):
        raise ValueError(f"timeout_s = {timeout_s!r}: give a positive number of seconds")
    out_dir = Path(save_dir) if save_dir is not None else None
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
    report = FuzzReport(target=name)
    saved = dict.fromkeys((Outcome.CRASH, Outcome.HANG), 0)
    use_timer = threading.current_thread() is threading.main_thread() and hasattr(signal, "setitimer")
    previous_handler = signal.signal(signal.SIGALRM, _raise_hang) if use_timer else None
    started = time.perf_counter()
    try:
        for index, data in enumerate(inputs):
            outcome, error, tb, took = _run_one(fn, data, timeout_s, expected, use_timer)
            report.counts[outcome] += 1
            report.slowest_s = max(report.slowest_s, took)
            if outcome is Outcome.CRASH:
                kind = error.split(":", 1)[0]
                report.error_types[kind] = report.error_types.get(kind, 0) + 1
            if outcome in saved and saved[outcome] < max_saved:
                saved[outcome] += 1
                path = None
                if out_dir is not None:
                    path = out_dir / f"{name}-{outcome.value}-{index:07d}.bin"
                    path.write_bytes(data)
                    path.with_suffix(".txt").write_text(f"{error}\n\n{tb}", encoding="utf-8")
                report.findings.append(FuzzFinding(index, outcome, error, tb, data, path))
    finally:
        report.elapsed_s = time.perf_counter() - started
        if use_timer:
            signal.setitimer(signal.ITIMER_REAL, 0.0)
            signal.signal(signal.SIGALRM, previous_handler)
    return report


def _raise_hang(signum: int, frame: Any) -> None:
    raise _HangInterrupt


def _run_one(fn: Target, data: bytes, timeout_s: float, expected: tuple[type[BaseException], ...],
             use_timer: bool) -> tuple[Outcome, str, str, float]:
    t0 = time.perf_counter()
    try:
        if use_timer:
            signal.setitimer(signal.ITIMER_REAL, timeout_s)
        try:
            fn(data)
        finally:
            if use_timer:
                signal.setitimer(signal.ITIMER_REAL, 0.0)
    except _HangInterrupt:
        took = time.perf_counter() - t0
        return Outcome.HANG, f"interrupted after {took:.3f} s (limit {timeout_s} s)", traceback.format_exc(), took
    except expected:
        outcome, error, tb = Outcome.EXPECTED, "", ""
    except Exception as exc:  # the point of fuzzing: any unexpected exception is a finding, not a failure here
        outcome, error, tb = Outcome.CRASH, f"{type(exc).__name__}: {exc}", traceback.format_exc()
    else:
        outcome, error, tb = Outcome.OK, "", ""
    took = time.perf_counter() - t0
    if took > timeout_s:
        return Outcome.HANG, f"took {took:.3f} s (limit {timeout_s} s)", tb, took
    return outcome, error, tb, took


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


def _frame_layout(frame: bytes | bytearray) -> tuple[int, int, int]:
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
    header, length, msg_id = _frame_layout(frame)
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


# ------------------------------------------------------------------------------------------ mission YAML

_MISSIONS_DIR = Path(__file__).resolve().parent.parent / "missions"
_EXTREME_NUMBERS: tuple[Any, ...] = (
    0, -0.0, 1e308, -1e308, 5e-324, math.inf, -math.inf, math.nan, 2 ** 63, -(2 ** 63), 2 ** 64 + 1,
    10 ** 30, -1, 1e-12, True, False, None)
_UNICODE = ("", " ", "\u202e\u202dtrain", "é" * 40, "\U0001f681" * 10, "a\u0301\u0302\u0303", "\u0000",
            "\ufeff", "\u2028", "\ud7ff\ue000", "名前", "x" * 5000, "!!python/name:os.system", "*alias",
            "&anchor", "'", '"', "- - -", "{a: [", "%YAML 1.1")
_SPECIAL_TEXTS = (
    "", "\n", "---\n...\n", "~", "[]", "{}", "0", "-", ":", "? ", "!!binary AAAA", "!!set {a, b}",
    "!!python/object/apply:os.system ['true']", "name: !!timestamp 2001-12-14t21:59:43.10-05:00",
    "%TAG ! tag:example.com,2000:\n--- !foo 1", "a: &x 1\nb: *x\n", "a: *undefined\n",
    "<<: {name: x}\n", "name: x\n" * 3, "\t- a", "\x00\x01\x02", "\xff\xfe", "a: b: c",
)


def bundled_mission_documents() -> list[Any]:
    """The bundled missions as YAML data (the seeds the structure-aware mutator starts from)."""
    return [yaml.safe_load(p.read_text(encoding="utf-8")) for p in sorted(_MISSIONS_DIR.glob("*.yaml"))]


def _paths(node: Any, prefix: tuple = ()) -> list[tuple]:
    out = [prefix]
    if isinstance(node, dict):
        for k, v in node.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out += _paths(v, (*prefix, i))
    return out


def _get(node: Any, path: tuple) -> Any:
    for k in path:
        node = node[k]
    return node


def _random_value(rng: np.random.Generator, depth: int = 0) -> Any:
    kind = int(rng.integers(7 if depth < 3 else 4))
    if kind == 0:
        return _EXTREME_NUMBERS[int(rng.integers(len(_EXTREME_NUMBERS)))]
    if kind == 1:
        return _UNICODE[int(rng.integers(len(_UNICODE)))]
    if kind == 2:
        return float(rng.normal() * 10.0 ** float(rng.uniform(-3, 6)))
    if kind == 3:
        return int(rng.integers(-1000, 1000))
    if kind == 4:
        return [_random_value(rng, depth + 1) for _ in range(int(rng.integers(0, 5)))]
    if kind == 5:
        return {str(_random_value(rng, depth + 1))[:20]: _random_value(rng, depth + 1)
                for _ in range(int(rng.integers(0, 4)))}
    return {"shape": ("hex_prism", "box", "cylinder", "sphere", "door", "cone")[int(rng.integers(6))]}


_DEEP_PLACEHOLDER = "__fuzz_deep_nesting__"
# Nesting inside a mutated document stays shallow; Python's recursion limit (1000) is reached by PyYAML at
# a few hundred levels, and such an input costs about 0.2 s to reject, so the deep ones come from the rarer
# special inputs of `mission_texts` (about 1 % of the inputs) to keep a run fast.
_NESTING_DEPTHS = (2, 5, 20, 50)
_NESTING_WEIGHTS = (0.3, 0.3, 0.2, 0.2)
# An alias bomb expands to fanout**levels leaves; past about a million a loader that expands aliases needs
# gigabytes, so the generator stays below that (it must find the problem, not exhaust the machine).
ALIAS_BOMB_MAX_LEAVES = 600_000


def _deep_text(depth: int, as_list: bool) -> str:
    """A flow-style YAML value nested `depth` levels deep (written by hand: PyYAML's emitter recurses)."""
    return "[" * depth + "1" + "]" * depth if as_list else "{k: " * depth + "1" + "}" * depth


def mutate_document(rng: np.random.Generator, doc: Any) -> str:
    """One to four structure-aware mutations of a YAML document; returns the mutated YAML text."""
    doc = copy.deepcopy(doc)
    deep: tuple[int, bool] | None = None
    for _ in range(int(rng.integers(1, 5))):
        paths = _paths(doc)
        path = paths[int(rng.integers(len(paths)))]
        op = int(rng.integers(7))
        if not path:
            if op < 2:
                doc = _random_value(rng)
            continue
        parent, key = _get(doc, path[:-1]), path[-1]
        value = parent[key]
        if op == 0:          # delete the key or list item
            del parent[key]
        elif op == 1:        # duplicate: the same list item twice, or the value under a second (unknown) key
            if isinstance(parent, list):
                parent.insert(key, value)
            else:
                parent[f"{key}_copy"] = value
        elif op == 2:        # swap the type
            swaps = (str(value), [value], {"value": value}, None, len(str(value)))
            parent[key] = swaps[int(rng.integers(len(swaps)))]
        elif op == 3:        # an extreme number
            parent[key] = _EXTREME_NUMBERS[int(rng.integers(len(_EXTREME_NUMBERS)))]
        elif op == 4:        # unicode
            parent[key] = _UNICODE[int(rng.integers(len(_UNICODE)))]
        elif op == 5:        # deep nesting: the last mutation, spliced into the text below
            parent[key] = _DEEP_PLACEHOLDER
            deep = (int(rng.choice(_NESTING_DEPTHS, p=_NESTING_WEIGHTS)), bool(rng.random() < 0.5))
            break
        else:                # a random replacement
            parent[key] = _random_value(rng)
    text = _dump(doc)
    if deep is not None:
        text = text.replace(_DEEP_PLACEHOLDER, _deep_text(*deep), 1)
    return text


def _alias_bomb(levels: int, fanout: int) -> str:
    """YAML in which each level is a list of `fanout` aliases of the previous one: fanout**levels leaves."""
    lines = ["a0: &a0 [1.0, 2.0]"]
    for i in range(1, levels + 1):
        lines.append(f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * fanout) + "]")
    lines.append(f"name: bomb\nobstacles: *a{levels}")
    return "\n".join(lines) + "\n"


def _line_mutation(rng: np.random.Generator, text: str) -> str:
    lines = text.splitlines()
    if not lines:
        return text
    k = int(rng.integers(len(lines)))
    op = int(rng.integers(6))
    if op == 0:
        del lines[k]
    elif op == 1:
        lines.insert(k, lines[k])                      # a duplicated key (YAML keeps the last one)
    elif op == 2:
        lines[k] = "  " * int(rng.integers(0, 4)) + lines[k].lstrip()
    elif op == 3:
        cut = int(rng.integers(len(lines[k]) + 1))
        lines[k] = lines[k][:cut]                      # a truncated line
    elif op == 4:
        lines[k] = lines[k] + _SPECIAL_TEXTS[int(rng.integers(len(_SPECIAL_TEXTS)))]
    else:
        pos = int(rng.integers(len(lines[k]) + 1))
        ch = chr(int(rng.integers(0, 0x3000)))
        lines[k] = lines[k][:pos] + ch + lines[k][pos:]
    return "\n".join(lines) + "\n"


def _dump(doc: Any) -> str:
    return yaml.safe_dump(doc, allow_unicode=True, sort_keys=False, width=1 << 16)


def mission_texts(rng: np.random.Generator, count: int) -> Iterator[bytes]:
    """Mutated mission files as UTF-8 bytes (and some random bytes), seeded from the bundled missions."""
    seeds = bundled_mission_documents()
    texts = [_dump(d) for d in seeds]
    for _ in range(count):
        pick = rng.random()
        if pick < 0.55:
            text = mutate_document(rng, seeds[int(rng.integers(len(seeds)))])
        elif pick < 0.85:
            text = texts[int(rng.integers(len(texts)))]
            for _ in range(int(rng.integers(1, 4))):
                text = _line_mutation(rng, text)
        elif pick < 0.93:
            yield next(random_bytes(rng, 1, max_len=400))
            continue
        else:
            fanout = int(rng.integers(2, 10))
            levels = min(int(rng.integers(2, 10)), int(math.log(ALIAS_BOMB_MAX_LEAVES) / math.log(fanout)))
            specials = (*_SPECIAL_TEXTS,
                        _alias_bomb(levels, fanout),
                        "name: x\ncontainer: {length_m: " + "9" * int(rng.choice([100, 4300, 5000])) + "}\n",
                        "[" * int(rng.choice([100, 1000, 3000])),
                        "name: x\nroute: " + _deep_text(int(rng.choice([200, 400, 1500])), as_list=False) + "\n",
                        "name: x\nobstacles: " + _deep_text(int(rng.choice([200, 400, 1500])), as_list=True) + "\n")
            text = specials[int(rng.integers(len(specials)))]
        yield text.encode("utf-8", errors="surrogatepass")


# ------------------------------------------------------------------------------------------ files (bundles)


def mutated_files(rng: np.random.Generator, count: int, examples: Sequence[bytes]) -> Iterator[bytes]:
    """Byte-level mutations (bit flips, deletions, insertions, truncation, splices) of example files.

    The generic generator for binary inputs such as policy bundles: pass the bytes of a few valid files.
    """
    if not examples:
        raise ValueError("mutated_files needs at least one example file")
    for _ in range(count):
        data = bytearray(examples[int(rng.integers(len(examples)))])
        for _ in range(int(rng.integers(1, 6))):
            op = int(rng.integers(5))
            pos = int(rng.integers(len(data) + 1))
            if op == 0 and data:
                k = min(pos, len(data) - 1)
                data[k] ^= 1 << int(rng.integers(8))
            elif op == 1:
                del data[pos:pos + int(rng.integers(1, 64))]
            elif op == 2:
                data[pos:pos] = rng.bytes(int(rng.integers(1, 64)))
            elif op == 3:
                data = data[:pos]
            else:
                other = examples[int(rng.integers(len(examples)))]
                cut = int(rng.integers(len(other) + 1))
                data = data[:pos] + bytearray(other[cut:])
        yield bytes(data)


BUNDLE_MANIFEST_MEMBER = "manifest.json"
BUNDLE_ONNX_MEMBER = "actor.onnx"
# Larger than any member the loader accepts (policy.bundle.MAX_*_BYTES), yet it deflates to about 100 kB:
# a loader that reads members without looking at their declared size spends its memory and time on it.
BUNDLE_BOMB_BYTES = 100 * 1024 * 1024


_STORE_ABOVE_BYTES = 64 * 1024


def _zip(members: Sequence[tuple[str, bytes]], compression: int = zipfile.ZIP_DEFLATED,
         store_large: bool = True) -> bytes:
    """A zip of the members; with store_large, members over 64 kB (the ONNX) are stored, not deflated.

    Deflating the megabytes of ONNX took 70 % of the fuzzer's time, and the loader reads stored and
    deflated members through the same code; deflated ONNX still comes from the mutated example files.
    """
    buf = io.BytesIO()
    with warnings.catch_warnings(), zipfile.ZipFile(buf, "w", compression=compression) as zf:
        warnings.simplefilter("ignore", UserWarning)  # "Duplicate name": duplicated members are on purpose
        for name, data in members:
            large = store_large and len(data) > _STORE_ABOVE_BYTES
            zf.writestr(name, data, compress_type=zipfile.ZIP_STORED if large else compression)
    return buf.getvalue()


def _unzip_bundle(data: bytes) -> tuple[dict[str, Any], bytes]:
    with zipfile.ZipFile(io.BytesIO(data)) as zf:
        return json.loads(zf.read(BUNDLE_MANIFEST_MEMBER)), zf.read(BUNDLE_ONNX_MEMBER)


def _manifest_text(rng: np.random.Generator, manifest: dict[str, Any]) -> bytes:
    """The manifest with one to four structure-aware mutations, or its text broken."""
    doc = copy.deepcopy(manifest)
    deep: int | None = None
    for _ in range(int(rng.integers(1, 5))):
        paths = [p for p in _paths(doc) if p]
        path = paths[int(rng.integers(len(paths)))]
        parent, key = _get(doc, path[:-1]), path[-1]
        value = parent[key]
        op = int(rng.integers(8))
        if op == 0:
            del parent[key]
        elif op == 1:
            swaps = (str(value), [value], {"value": value}, None, True, len(str(value)), [])
            parent[key] = swaps[int(rng.integers(len(swaps)))]
        elif op == 2:
            parent[key] = _EXTREME_NUMBERS[int(rng.integers(len(_EXTREME_NUMBERS)))]
        elif op == 3:
            parent[key] = _UNICODE[int(rng.integers(len(_UNICODE)))]
        elif op == 4 and isinstance(value, list):   # shapes and mounts: wrong lengths, wrong element types
            options = ([], value[:-1], [*value, value[-1] if value else 1], ["1"] * len(value), [None] * len(value),
                       [10 ** 9] * len(value), [-1] * len(value), [1.5] * len(value))
            parent[key] = options[int(rng.integers(len(options)))]
        elif op == 5:
            parent[key] = _DEEP_PLACEHOLDER
            deep = int(rng.choice((5, 50, 2000, 200_000)))
            break
        elif op == 6 and isinstance(parent, dict):
            parent[f"{key}\u0000extra"] = _random_value(rng)
        else:
            parent[key] = _random_value(rng)
    text = json.dumps(doc, default=str)
    if deep is not None:
        text = text.replace(f'"{_DEEP_PLACEHOLDER}"', "[" * deep + "1" + "]" * deep, 1)
    raw = text.encode("utf-8", errors="surrogatepass")
    cut = int(rng.integers(6))
    if cut == 0:
        raw = raw[: int(rng.integers(len(raw) + 1))]
    elif cut == 1:
        raw = raw.replace(b'"format_version": 1', b'"format_version": ' + b"9" * int(rng.choice((20, 5000))), 1)
    elif cut == 2:
        raw = b"\xff\xfe" + raw
    return raw


def _mutated_onnx(rng: np.random.Generator, onnx_bytes: bytes) -> bytes:
    data = next(mutated_files(rng, 1, [onnx_bytes]))
    if rng.random() < 0.1:
        data = b""
    return data


def bundle_files(rng: np.random.Generator, count: int, examples: Sequence[bytes]) -> Iterator[bytes]:
    """Mutated policy bundles for the bundle loader (see the module docstring); `examples` are valid bundles."""
    if not examples:
        raise ValueError("bundle_files needs at least one valid bundle")
    parsed = [_unzip_bundle(e) for e in examples]
    bombs: dict[tuple[int, str], bytes] = {}  # built once each: deflating 200 MB takes a second

    def bomb(k: int, member: str) -> bytes:
        if (k, member) not in bombs:
            manifest_text = json.dumps(parsed[k][0]).encode()
            members = {BUNDLE_MANIFEST_MEMBER: manifest_text, BUNDLE_ONNX_MEMBER: parsed[k][1]}
            members[member] = (b" " if member == BUNDLE_MANIFEST_MEMBER else b"\0") * BUNDLE_BOMB_BYTES
            bombs[k, member] = _zip(list(members.items()), store_large=False)
        return bombs[k, member]

    for _ in range(count):
        k = int(rng.integers(len(examples)))
        manifest, onnx_bytes = parsed[k]
        mode = float(rng.random())
        if mode < 0.15:            # whole-file byte mutations: truncated, corrupt archives
            yield next(mutated_files(rng, 1, examples))
        elif mode < 0.50:          # mutated manifest; the checksum usually still right
            yield _zip([(BUNDLE_MANIFEST_MEMBER, _manifest_text(rng, manifest)), (BUNDLE_ONNX_MEMBER, onnx_bytes)])
        elif mode < 0.80:          # corrupt ONNX, checksum repaired (mostly) so that onnxruntime sees it
            bad = _mutated_onnx(rng, onnx_bytes)
            m = copy.deepcopy(manifest)
            if rng.random() < 0.85:
                m["onnx"]["sha256"] = hashlib.sha256(bad).hexdigest()
            yield _zip([(BUNDLE_MANIFEST_MEMBER, json.dumps(m).encode()), (BUNDLE_ONNX_MEMBER, bad)])
        else:                      # the archive's members
            text = json.dumps(manifest).encode()
            op = int(rng.integers(7))
            if op == 0:
                yield _zip([(BUNDLE_ONNX_MEMBER, onnx_bytes)])
            elif op == 1:
                yield _zip([(BUNDLE_MANIFEST_MEMBER, text)])
            elif op == 2:
                yield _zip([(BUNDLE_MANIFEST_MEMBER, text), (BUNDLE_ONNX_MEMBER, b"x"),
                            (BUNDLE_ONNX_MEMBER, onnx_bytes)])
            elif op == 3:
                yield _zip([("MANIFEST.JSON", text), ("actor.ONNX", onnx_bytes), ("../evil", b"x")])
            elif op == 4:
                yield _zip([(BUNDLE_MANIFEST_MEMBER, text), (BUNDLE_ONNX_MEMBER, onnx_bytes)], zipfile.ZIP_STORED)
            elif op == 5:
                yield bomb(k, BUNDLE_MANIFEST_MEMBER)
            else:
                yield bomb(k, BUNDLE_ONNX_MEMBER)


# ------------------------------------------------------------------------------------------ targets


def mission_target(data: bytes) -> None:
    """The mission loader: `parse_mission` on the input decoded as UTF-8 (undecodable bytes replaced).

    Its contract: return a `Mission` or raise `sim.world.mission.MissionError`, nothing else, quickly.
    """
    from sim.world.mission import parse_mission  # late: the fuzz module must not need pydantic to import

    parse_mission(data.decode("utf-8", errors="replace"), source="<fuzz>")


def mavlink_parser_target(data: bytes) -> None:
    """pymavlink's common-dialect MAVLink 2 parser in robust mode, as the SITL endpoint and the bridge use it.

    Its contract: never raise, whatever the bytes (bad frames come back as BAD_DATA messages). A fresh
    parser per input, so one input's leftover bytes cannot hide the next one's effect.
    """
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    parser.parse_buffer(data)


def frame_inputs(rng: np.random.Generator, count: int) -> Iterator[bytes]:
    """A mix for MAVLink targets: a third each of random bytes, valid frames and CRC-repaired mutated frames."""
    sources = (random_bytes(rng, count), valid_frames(rng, count), mutated_frames(rng, count))
    for i in range(count):
        yield next(sources[i % 3])


class EndpointUnresponsiveError(Exception):
    """The endpoint did not answer a PING after an input: it died or hangs (a crash for the fuzzer)."""


@dataclass(frozen=True)
class UdpPingConfig:
    """Where the endpoint listens and how long to wait for its PING answer."""

    address: tuple[str, int]
    answer_timeout_s: float = 1.0
    system_id: int = 245      # as MAVSDK, a ground-station-like client
    component_id: int = 190


class UdpPingTarget:
    """A target that sends each input to a UDP endpoint, then a MAVLink 2 PING, and waits for the answer.

    A MAVLink PING with target_system/component 0 asks every system to answer with a PING addressed
    back to the sender carrying the same `seq` (the ping protocol); anything else the endpoint sends
    meanwhile is skipped. Use as `fuzz_target(UdpPingTarget(cfg), ..., expected=())`; close it after.
    """

    def __init__(self, config: UdpPingConfig) -> None:
        self.config = config
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self._mav = mavlink2.MAVLink(None, srcSystem=config.system_id, srcComponent=config.component_id)
        self._mav.robust_parsing = True
        self._ping_seq = 0

    def __call__(self, data: bytes) -> None:
        self.sock.sendto(data, self.config.address)
        # A parser that keeps state across datagrams (as PX4's does) may be inside a frame the input began:
        # a frame's worth of zero bytes completes that frame (it fails its CRC), so the PING parses cleanly.
        self.sock.sendto(bytes(MAX_FRAME_BYTES), self.config.address)
        self._ping_seq = (self._ping_seq + 1) & 0xFFFFFFFF
        ping = mavlink2.MAVLink_ping_message(int(time.time() * 1e6), self._ping_seq, 0, 0)
        self.sock.sendto(ping.pack(self._mav), self.config.address)
        deadline = time.monotonic() + self.config.answer_timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                host, port = self.config.address
                raise EndpointUnresponsiveError(f"no PING answer from {host}:{port} within "
                                                f"{self.config.answer_timeout_s} s after the input")
            self.sock.settimeout(remaining)
            try:
                reply, _ = self.sock.recvfrom(65536)
            except TimeoutError:
                continue
            for m in self._mav.parse_buffer(reply) or []:
                if (m.get_type() == "PING" and m.seq == self._ping_seq and m.target_system == self.config.system_id):
                    return

    def close(self) -> None:
        """Close the socket."""
        self.sock.close()


# ------------------------------------------------------------------------------------------ endpoint targets


def as_sender(frame: bytes, system_id: int, component_id: int) -> bytes:
    """The frame re-addressed as sent by (system_id, component_id), CRC repaired; other bytes unchanged.

    Receivers act only on some senders (the bridge on the autopilot it discovered): re-addressed frames
    reach those handlers. Inputs that are not MAVLink frames come back unchanged.
    """
    try:
        header, _length, _msg_id = _frame_layout(frame)
    except ValueError:
        return frame
    buf = bytearray(frame)
    # v2 header: marker, len, incompat, compat, seq, SYS, COMP, id; v1: marker, len, seq, SYS, COMP, id.
    at = 5 if header == MAVLINK2_HEADER_BYTES else 3
    buf[at], buf[at + 1] = system_id & 0xFF, component_id & 0xFF
    return repair_crc(bytes(buf))


@dataclass(frozen=True)
class SitlFuzzConfig:
    """The SITL a `SitlEndpointTarget` starts: a bundled mission, real time, on free ports on 127.0.0.1."""

    mission: str = "train"
    seed: int = 0
    speed: float = 1.0            # real time: the vehicle sits on the ground, the loop waits on its sockets
    answer_timeout_s: float = 1.0


class SitlEndpointTarget:
    """The SITL's MAVLink endpoint (`sim.sitl.runner.SitlServer`, the real one) behind a `UdpPingTarget`.

    Each input goes to the offboard link's port, then a PING; no answer within the timeout is a crash
    (`EndpointUnresponsiveError`). `vehicle_state()` tells whether the inputs moved or armed the vehicle.
    A context manager: the SITL starts on enter and stops (re-raising any error of its loop) on exit.
    """

    def __init__(self, config: SitlFuzzConfig | None = None) -> None:
        self.config = config or SitlFuzzConfig()
        self.server: Any = None
        self.ping: UdpPingTarget | None = None
        self.start_position_ned_m: tuple[float, float, float] | None = None

    def __enter__(self) -> SitlEndpointTarget:
        from sim.sitl.runner import SitlConfig, SitlServer  # late: JSBSim loads only for this target

        cfg = self.config
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:  # a port nobody listens on until the
            probe.bind(("127.0.0.1", 0))                                  # fuzzer speaks (then the SITL learns it)
            remote = int(probe.getsockname()[1])
        self.server = SitlServer(SitlConfig(mission=cfg.mission, speed=cfg.speed, seed=cfg.seed, offboard_local_port=0,
                                            offboard_remote_port=remote, gcs_local_port=None)).start()
        self.ping = UdpPingTarget(UdpPingConfig(("127.0.0.1", self.server.offboard_port), cfg.answer_timeout_s))
        self.start_position_ned_m = self._position()
        return self

    def _position(self) -> tuple[float, float, float]:
        p = self.server.runner.autopilot.truth.position_ned_m  # read-only, from the loop thread's last step
        return float(p[0]), float(p[1]), float(p[2])

    def __call__(self, data: bytes) -> None:
        assert self.ping is not None, "use SitlEndpointTarget as a context manager"
        self.ping(data)

    def vehicle_state(self) -> tuple[float, bool]:
        """(metres the vehicle moved since the start, whether it is armed) by the simulation's ground truth."""
        assert self.start_position_ned_m is not None
        return math.dist(self.start_position_ned_m, self._position()), bool(self.server.runner.autopilot.armed)

    def counters(self) -> dict[str, int]:
        """The endpoint's receive and send counters."""
        return self.server.runner.endpoint.counters()

    def after_run_problems(self, max_move_m: float = 0.1) -> list[str]:
        """What is wrong with the vehicle after the run: moved more than `max_move_m`, armed."""
        moved_m, armed = self.vehicle_state()
        problems = []
        if moved_m > max_move_m:
            problems.append(f"the vehicle moved {moved_m:.3f} m (limit {max_move_m} m)")
        if armed:
            problems.append("the vehicle is armed")
        return problems

    def __exit__(self, *exc: object) -> None:
        if self.ping is not None:
            self.ping.close()
        if self.server is not None:
            self.server.stop()
