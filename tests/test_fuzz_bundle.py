"""Fuzzing the policy bundle loader: `ActorBundle.load` may only raise BundleError, promptly.

The seeded run mutates the shipped actor and a tiny bundle (`harness.bridge_target.example_bundles`):
manifests with fields deleted, retyped, extreme or nested 200,000 deep; ONNX bytes corrupted with the
checksum repaired; members missing, duplicated, renamed; compression bombs; truncated and flipped
archives. The regression inputs below are the ones the fuzzer found before policy/bundle.py was
hardened (docs/reliability.md): each raised something other than BundleError or took seconds.
"""

from __future__ import annotations

import hashlib
import io
import json
import warnings
import zipfile
from pathlib import Path

import numpy as np
import pytest

from harness.bridge_target import BundleLoaderTarget, bundle_inputs, example_bundles
from harness.fuzz import Outcome, fuzz_target
from policy.bundle import MANIFEST_MEMBER, MAX_MANIFEST_BYTES, MAX_ONNX_BYTES, ONNX_MEMBER, ActorBundle, BundleError

FUZZ_SEED = 7
FUZZ_INPUTS = 200
# Generous: a hang is an input that needs seconds; on the shared 2-core machine a valid 2 MB actor can
# take a few hundred ms to load while other tests run.
TIMEOUT_S = 5.0


def test_bundle_loader_survives_a_seeded_fuzz_run(tmp_path: Path) -> None:
    with BundleLoaderTarget() as target:
        report = fuzz_target(target, bundle_inputs(np.random.default_rng(FUZZ_SEED), FUZZ_INPUTS),
                             timeout_s=TIMEOUT_S, expected=(BundleError,), name="bundle", save_dir=tmp_path)
    assert report.inputs == FUZZ_INPUTS
    # Both the happy path and the errors must be reached, or the generator tests nothing.
    assert report.counts[Outcome.OK] > 10 and report.counts[Outcome.EXPECTED] > 120, report.summary()
    details = "\n".join(f"#{f.index} {f.outcome.value}: {f.error[:200]}" for f in report.findings)
    assert report.crashes == 0 and report.hangs == 0, f"{report.summary()} {report.error_types}\n{details}"


def _bundle_parts() -> tuple[dict, bytes]:
    with zipfile.ZipFile(io.BytesIO(example_bundles()[-1])) as zf:
        return json.loads(zf.read(MANIFEST_MEMBER)), zf.read(ONNX_MEMBER)


def _write(path: Path, members: list[tuple[str, bytes]]) -> Path:
    buf = io.BytesIO()
    with warnings.catch_warnings(), zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        warnings.simplefilter("ignore", UserWarning)  # "Duplicate name": on purpose in one test
        for name, data in members:
            zf.writestr(name, data)
    path.write_bytes(buf.getvalue())
    return path


def _manifest_text_variants(manifest: dict) -> dict[str, bytes]:
    text = json.dumps(manifest)
    bad_mount = json.loads(text)
    bad_mount["contract"]["camera"]["mount_rpy_deg"] = [[0.0], 0.0, 0.0]
    short_mount = json.loads(text)
    short_mount["contract"]["camera"]["mount_offset_frd_m"] = [0.0, 0.0]
    zero_width = json.loads(text)
    zero_width["contract"]["camera"]["width_px"] = 0
    return {
        "nesting": text.replace('"training": {', '"training": {"deep": ' + "[" * 200_000 + "]" * 200_000 + ", ", 1)
                       .encode(),
        "digits": text.replace('"format_version": 2', '"format_version": ' + "9" * 5000, 1).encode(),
        "mount type": json.dumps(bad_mount).encode(),
        "mount length": json.dumps(short_mount).encode(),
        "width 0": json.dumps(zero_width).encode(),
        "not utf-8": b"\xff\xfe" + text.encode(),
    }


@pytest.mark.parametrize("case, needle", [
    ("nesting", "not valid JSON"),
    ("digits", "not valid JSON"),
    ("mount type", "mount_rpy_deg"),
    ("mount length", "mount_offset_frd_m"),
    ("width 0", "camera.width_px"),
    ("not utf-8", "not valid JSON"),
])
def test_manifests_found_by_the_fuzzer_give_a_bundle_error(tmp_path: Path, case: str, needle: str) -> None:
    manifest, onnx_bytes = _bundle_parts()
    path = _write(tmp_path / "bad.snakefly", [(MANIFEST_MEMBER, _manifest_text_variants(manifest)[case]),
                                              (ONNX_MEMBER, onnx_bytes)])
    with pytest.raises(BundleError, match=r"bad\.snakefly") as info:
        ActorBundle.load(path)
    assert needle in str(info.value)
    assert len(str(info.value)) < 600  # the hostile content is not echoed back


def test_compression_bomb_is_refused_before_it_is_inflated(tmp_path: Path) -> None:
    _, onnx_bytes = _bundle_parts()
    path = _write(tmp_path / "bomb.snakefly", [(MANIFEST_MEMBER, b" " * (MAX_MANIFEST_BYTES + 1)),
                                               (ONNX_MEMBER, onnx_bytes)])
    with pytest.raises(BundleError, match=r"manifest\.json would unpack to 1048577 bytes"):
        ActorBundle.load(path)


def test_onnx_compression_bomb_is_refused_before_it_is_inflated(tmp_path: Path) -> None:
    """The fuzzer's 37 "hangs" of its first run: 200 MB of zeros as actor.onnx (200 kB in the archive) was read,
    hashed and only then refused; now the declared size is checked first."""
    manifest, _ = _bundle_parts()
    path = _write(tmp_path / "onnx-bomb.snakefly", [(MANIFEST_MEMBER, json.dumps(manifest).encode()),
                                                    (ONNX_MEMBER, b"\0" * (MAX_ONNX_BYTES + 1))])
    with pytest.raises(BundleError, match=rf"actor\.onnx would unpack to {MAX_ONNX_BYTES + 1} bytes"):
        ActorBundle.load(path)


def test_duplicated_member_is_refused(tmp_path: Path) -> None:
    manifest, onnx_bytes = _bundle_parts()
    path = _write(tmp_path / "dup.snakefly", [(MANIFEST_MEMBER, json.dumps(manifest).encode()),
                                              (ONNX_MEMBER, b"junk"), (ONNX_MEMBER, onnx_bytes)])
    with pytest.raises(BundleError, match=r"holds actor\.onnx 2 times"):
        ActorBundle.load(path)


def test_corrupt_deflate_stream_is_a_damaged_archive(tmp_path: Path) -> None:
    manifest, onnx_bytes = _bundle_parts()
    good = _write(tmp_path / "good.snakefly", [(MANIFEST_MEMBER, json.dumps(manifest).encode()),
                                               (ONNX_MEMBER, onnx_bytes)]).read_bytes()
    with zipfile.ZipFile(io.BytesIO(good)) as zf:
        info = zf.getinfo(ONNX_MEMBER)
    data = bytearray(good)
    start = info.header_offset + 30 + len(info.filename) + len(info.extra)
    data[start:start + 8] = b"\xff" * 8  # the compressed bytes of actor.onnx, headers and sizes intact
    bad = tmp_path / "deflate.snakefly"
    bad.write_bytes(bytes(data))
    with pytest.raises(BundleError, match=r"deflate\.snakefly: the bundle archive is damaged"):
        ActorBundle.load(bad)


def test_onnx_with_names_that_are_not_utf8_gives_a_bundle_error(tmp_path: Path) -> None:
    """Found by the 100,000-input run: onnxruntime loads such a graph, then raises UnicodeDecodeError on `.name`."""
    from harness.bridge_target import tiny_bundle_bytes

    data = tiny_bundle_bytes()
    if data is None:
        pytest.fail("the onnx package (in the test extra) is needed to build the tiny bundle")
    with zipfile.ZipFile(io.BytesIO(data)) as zf:
        manifest, onnx_bytes = json.loads(zf.read(MANIFEST_MEMBER)), zf.read(ONNX_MEMBER)
    assert onnx_bytes.count(b"depth") >= 1
    broken = onnx_bytes.replace(b"depth", b"\xe1\x80pth")  # same length: the protobuf framing stays intact
    manifest["onnx"]["sha256"] = hashlib.sha256(broken).hexdigest()
    path = tmp_path / "names.snakefly"
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr(MANIFEST_MEMBER, json.dumps(manifest))
        zf.writestr(ONNX_MEMBER, broken)
    with pytest.raises(BundleError, match="not UTF-8"):
        ActorBundle.load(path)
