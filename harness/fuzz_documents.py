"""Fuzz inputs for files a user gives: mission YAML and policy bundles, mutated with knowledge of their structure.

- `mission_texts`: mission YAML mutated structurally (deleted, duplicated and unknown keys, swapped types,
  extreme numbers, unicode, deep nesting, YAML aliases and tags), plus line-level edits and random bytes;
- `mutated_files`: byte-level mutations of example files (bit flips, cuts, splices, truncation);
- `bundle_files`: policy bundles (zip of manifest.json + actor.onnx): manifest fields deleted, retyped,
  made extreme or deeply nested, manifest text broken; ONNX bytes corrupted with the manifest's checksum
  repaired (so they reach onnxruntime); members missing, renamed, duplicated or added; compression bombs;
  and whole-file byte mutations.
"""

from __future__ import annotations

import copy
import hashlib
import io
import json
import math
import warnings
import zipfile
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from harness.fuzz_frames import random_bytes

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
