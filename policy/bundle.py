"""An exported actor on the companion computer: one bundle file run with onnxruntime alone.

A bundle (suffix `.snakefly` by convention) is a zip archive of exactly two members:
`actor.onnx`, the actor network, and `manifest.json`, what the actor expects: the deployment contract
whole (`policy.contract.DeploymentSpec`: camera, depth mode and truncation, stack, target encoding and
bounds, the action config with its pipeline, policy rate), the inputs' shapes and scaling, versions,
training info and the SHA-256 of the ONNX bytes. Format version 2 is described by `build_manifest`;
format 1 bundles (the contract spread over sections of their own) still load.

The actor is stateless across steps: each call runs the LSTM over the k-frame stack afresh (as in
the paper), so no recurrent state goes in or out.

This module imports only numpy, onnxruntime and the standard library (plus the project's error
class): never torch or jsbsim, so the bridge can run where neither is installed.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import zipfile
import zlib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

from policy.action import ActionConfig
from policy.contract import TARGET_DIMS, CameraSpec, ContractError, DeploymentSpec
from sim.errors import UserInputError

BUNDLE_FORMAT = "snakefly-actor-bundle"
BUNDLE_FORMAT_VERSION = 2
READABLE_FORMAT_VERSIONS = (1, 2)
"""Format 1 spread the contract over sections of its own (camera, depth, target, action, policy_rate_hz) and
recorded neither the action pipeline, the altitude hold nor the bounds; `manifest_deployment` reads both."""
BUNDLE_SUFFIX = ".snakefly"
ONNX_MEMBER = "actor.onnx"
MANIFEST_MEMBER = "manifest.json"
INPUT_NAMES = ("depth", "velocity", "target")
OUTPUT_NAME = "action"
ACTION_DIM = 2

# Largest members the loader reads (their declared, uncompressed size is checked first, so a compression
# bomb is refused before it is inflated). The shipped actors' ONNX is about 2 MB, its manifest 3 kB;
# the paper's largest actor is well under 64 MB.
MAX_MANIFEST_BYTES = 1024 * 1024
MAX_ONNX_BYTES = 64 * 1024 * 1024
# Exceptions zipfile and zlib raise for a damaged, truncated, encrypted or exotic archive.
_ZIP_ERRORS = (zipfile.BadZipFile, zlib.error, EOFError, OSError, NotImplementedError, RuntimeError, ValueError,
               OverflowError)

# Tolerances of check_camera: values a mission file may round differently without changing the images.
HFOV_TOLERANCE_DEG = 0.01
MOUNT_OFFSET_TOLERANCE_M = 0.005
MOUNT_ANGLE_TOLERANCE_DEG = 0.1
RANGE_TOLERANCE_M = 1e-6


class BundleError(UserInputError):
    """A bundle that cannot be used: the message names the file, the field, the value and the fix."""


def onnx_sha256(onnx_bytes: bytes) -> str:
    """Hex SHA-256 of the ONNX bytes, as the manifest records it."""
    return hashlib.sha256(onnx_bytes).hexdigest()


def build_manifest(deployment: DeploymentSpec, *, velocity_scale_mps: float, target_scale: float, onnx_bytes: bytes,
                   onnx_opset: int, versions: Mapping[str, str], training: Mapping[str, Any]) -> dict[str, Any]:
    """The manifest (format version 2) for an actor's ONNX bytes: the contract whole, the inputs described."""
    cam = deployment.camera
    velocity_components = ["estimate_vx", "estimate_vy"]
    if deployment.action.stateful:
        velocity_components += ["previous_setpoint_vx", "previous_setpoint_vy"]
    return {
        "format": BUNDLE_FORMAT,
        "format_version": BUNDLE_FORMAT_VERSION,
        "onnx": {"file": ONNX_MEMBER, "sha256": onnx_sha256(onnx_bytes), "opset": onnx_opset,
                 "inputs": list(INPUT_NAMES), "output": OUTPUT_NAME,
                 "batch_axis": "every input and the output have a leading batch axis; act() adds it"},
        "contract": deployment.as_dict(),
        "inputs": {
            "depth": {"shape": [deployment.stack_size, cam.height_px, cam.width_px], "dtype": "uint8",
                      "order": "oldest frame first, newest last",
                      "scaling": f"depth_m = code * {deployment.depth_full_scale_m} / 255; code 255 means "
                                 f"{deployment.depth_full_scale_m} m or further; the network divides by 255"},
            "velocity": {"shape": [deployment.velocity_dim], "dtype": "float32", "units": "m/s",
                         "frame": deployment.action_frame, "components": velocity_components,
                         "scaling": f"the network divides by {velocity_scale_mps}"},
            "target": {"shape": [deployment.target_dim], "dtype": "float32", "encoding": deployment.target_encoding,
                       "frame": deployment.action_frame,
                       "scaling": f"the network multiplies by {target_scale}"},
        },
        "output": {"name": OUTPUT_NAME, "shape": [ACTION_DIM], "dtype": "float32", "names": ["vx", "vy"],
                   "range": [-1.0, 1.0],
                   "meaning": f"the wanted route-frame velocity / speed limit; the '{deployment.action.pipeline}' "
                              f"action pipeline (contract.action) turns it into the setpoint"},
        "recurrent_state": "none: the LSTM runs over the k-frame stack at every step",
        "versions": dict(versions),
        "training": dict(training),
    }


# (path in the manifest, accepted types) of every field this reader relies on, in both format versions.
_REQUIRED_COMMON: tuple[tuple[tuple[str, ...], tuple[type, ...]], ...] = (
    (("onnx", "file"), (str,)),
    (("onnx", "sha256"), (str,)),
    (("onnx", "opset"), (int,)),
    (("inputs", "depth", "shape"), (list,)),
    (("inputs", "depth", "dtype"), (str,)),
    (("inputs", "velocity", "shape"), (list,)),
    (("inputs", "target", "shape"), (list,)),
    (("versions", "snakefly"), (str,)),
    (("training",), (dict,)),
)
# ... and those of format version 1, which spread the contract over sections of its own.
_REQUIRED_V1: tuple[tuple[tuple[str, ...], tuple[type, ...]], ...] = (
    (("camera", "width_px"), (int,)),
    (("camera", "height_px"), (int,)),
    (("camera", "hfov_deg"), (int, float)),
    (("camera", "max_range_m"), (int, float)),
    (("camera", "depth_kind"), (str,)),
    (("camera", "mount_offset_frd_m"), (list,)),
    (("camera", "mount_rpy_deg"), (list,)),
    (("depth", "mode"), (str,)),
    (("depth", "truncate_m"), (int, float)),
    (("depth", "uint8_full_scale_m"), (int, float)),
    (("depth", "stack_k"), (int,)),
    (("target", "encoding"), (str,)),
    (("target", "dim"), (int,)),
    (("action", "speed_limit_mps"), (int, float)),
    (("action", "frame"), (str,)),
    (("policy_rate_hz",), (int, float)),
)


def _short(text: str, limit: int = 200) -> str:
    """`text` cut to `limit` characters, so an error never prints a hostile file's whole content."""
    return text if len(text) <= limit else text[:limit] + f"... ({len(text)} characters)"


def _field(manifest: Mapping[str, Any], path: tuple[str, ...], source: str) -> Any:
    node: Any = manifest
    for i, key in enumerate(path):
        if not isinstance(node, Mapping) or key not in node:
            raise BundleError(f"{source}: manifest field '{'.'.join(path[: i + 1])}' is missing; re-export the "
                              f"actor with `snakefly export`")
        node = node[key]
    return node


def _check_types(manifest: Mapping[str, Any], required: tuple[tuple[tuple[str, ...], tuple[type, ...]], ...],
                 source: str) -> None:
    for path, types in required:
        value = _field(manifest, path, source)
        if isinstance(value, bool) or not isinstance(value, types):
            raise BundleError(f"{source}: manifest field '{'.'.join(path)}' = {_short(repr(value))} must be of type "
                              f"{' or '.join(t.__name__ for t in types)}")


def manifest_deployment(manifest: Any, source: str) -> DeploymentSpec:
    """The deployment contract of a manifest (format 2: its `contract`; format 1: rebuilt from its sections),
    after every check `validate_manifest` makes; BundleError names `source`, the field and the value."""
    if not isinstance(manifest, Mapping):
        raise BundleError(f"{source}: {MANIFEST_MEMBER} must hold a JSON object, got {type(manifest).__name__}")
    if manifest.get("format") != BUNDLE_FORMAT:
        raise BundleError(f"{source}: manifest field 'format' = {_short(repr(manifest.get('format')))}, expected "
                          f"{BUNDLE_FORMAT!r}: this is not a snakefly actor bundle")
    version = manifest.get("format_version")
    if isinstance(version, bool) or version not in READABLE_FORMAT_VERSIONS:
        raise BundleError(f"{source}: manifest field 'format_version' = {_short(repr(version))} is not supported; "
                          f"this snakefly reads versions {', '.join(map(str, READABLE_FORMAT_VERSIONS))}: re-export "
                          f"the actor with this snakefly or upgrade snakefly")
    _check_types(manifest, _REQUIRED_COMMON, source)
    if version == 1:
        deployment = _v1_deployment(manifest, source)
    else:
        try:
            deployment = DeploymentSpec.from_mapping(_field(manifest, ("contract",), source))
        except ContractError as exc:
            raise BundleError(f"{source}: manifest field {exc}; re-export the actor with `snakefly export`") from None
    _check_inputs(manifest, deployment, source)
    if manifest["onnx"]["file"] != ONNX_MEMBER:
        raise BundleError(f"{source}: manifest field 'onnx.file' = {_short(repr(manifest['onnx']['file']))}, "
                          f"expected {ONNX_MEMBER!r}")
    return deployment


def validate_manifest(manifest: Any, source: str) -> None:
    """Raise BundleError naming `source`, the field and the value if the manifest cannot be used."""
    manifest_deployment(manifest, source)


def _check_inputs(manifest: Mapping[str, Any], deployment: DeploymentSpec, source: str) -> None:
    """The inputs' shapes must be what the contract says."""
    cam = deployment.camera
    expected = {"depth": [deployment.stack_size, cam.height_px, cam.width_px],
                "velocity": [deployment.velocity_dim], "target": [deployment.target_dim]}
    why = {"depth": "the contract's stack size x camera height x width", "velocity": "the contract's velocity "
           "input (2, or 4 with an action pipeline that keeps the previous setpoint)",
           "target": "the contract's target encoding (unit_vector: 2, distance: 1)"}
    for name, shape in expected.items():
        have = manifest["inputs"][name]["shape"]
        if have != shape:
            raise BundleError(f"{source}: manifest field 'inputs.{name}.shape' = {_short(repr(have))} does not fit "
                              f"{why[name]}: {shape}")


def _v1_deployment(manifest: Mapping[str, Any], source: str) -> DeploymentSpec:
    """The contract of a format-1 manifest: the direct action pipeline, the default altitude hold, the bounds
    by the contract's rules (these bundles recorded none of them)."""
    _check_types(manifest, _REQUIRED_V1, source)
    for path in (("camera", "hfov_deg"), ("camera", "max_range_m"), ("depth", "truncate_m"),
                 ("depth", "uint8_full_scale_m"), ("action", "speed_limit_mps"), ("policy_rate_hz",)):
        value = _field(manifest, path, source)
        if not (math.isfinite(value) and value > 0):
            raise BundleError(f"{source}: manifest field '{'.'.join(path)}' = {value!r} must be a finite number > 0")
    for path in (("camera", "mount_offset_frd_m"), ("camera", "mount_rpy_deg")):
        value = _field(manifest, path, source)
        if len(value) != 3 or not all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
                                      for v in value):
            raise BundleError(f"{source}: manifest field '{'.'.join(path)}' = {_short(repr(value))} must be three "
                              f"finite numbers")
    for path in (("camera", "width_px"), ("camera", "height_px"), ("depth", "stack_k"), ("target", "dim")):
        value = _field(manifest, path, source)
        if value < 1:
            raise BundleError(f"{source}: manifest field '{'.'.join(path)}' = {value!r} must be a whole number >= 1")
    stride = manifest["depth"].get("stack_stride", 1)  # optional: bundles before it was recorded used 1
    if isinstance(stride, bool) or not isinstance(stride, int) or stride < 1:
        raise BundleError(f"{source}: manifest field 'depth.stack_stride' = {_short(repr(stride))} must be a whole "
                          f"number >= 1 (policy steps between the stacked frames)")
    if manifest["depth"]["mode"] not in ("shallow", "deep"):
        raise BundleError(f"{source}: manifest field 'depth.mode' = {_short(repr(manifest['depth']['mode']))}: "
                          f"expected 'shallow' or 'deep'")
    expected_dim = TARGET_DIMS.get(manifest["target"]["encoding"])
    if expected_dim is None or manifest["target"]["dim"] != expected_dim:
        raise BundleError(f"{source}: manifest fields 'target.encoding' = "
                          f"{_short(repr(manifest['target']['encoding']))} and 'target.dim' = "
                          f"{manifest['target']['dim']!r} do not fit (unit_vector: 2, distance: 1)")
    if manifest["action"]["frame"] != "route":
        raise BundleError(f"{source}: manifest field 'action.frame' = {_short(repr(manifest['action']['frame']))}: "
                          f"this snakefly flies 'route' only")
    try:
        return DeploymentSpec(camera=CameraSpec.from_any(manifest["camera"]), depth_mode=manifest["depth"]["mode"],
                              shallow_truncate_m=float(manifest["depth"]["truncate_m"]),
                              depth_full_scale_m=float(manifest["depth"]["uint8_full_scale_m"]),
                              target_encoding=manifest["target"]["encoding"],
                              policy_rate_hz=float(manifest["policy_rate_hz"]),
                              action=ActionConfig(speed_limit_mps=float(manifest["action"]["speed_limit_mps"])),
                              stack_size=manifest["depth"]["stack_k"], stack_stride=stride)
    except ContractError as exc:
        raise BundleError(f"{source}: manifest: {exc}") from None


def write_bundle(path: str | Path, onnx_bytes: bytes, manifest: Mapping[str, Any]) -> Path:
    """Write the bundle zip (manifest validated first, so a bad one is never written)."""
    path = Path(path)
    validate_manifest(manifest, str(path))
    if manifest["onnx"]["sha256"] != onnx_sha256(onnx_bytes):
        raise BundleError(f"{path}: manifest field 'onnx.sha256' does not match the ONNX bytes being written")
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        zf.writestr(MANIFEST_MEMBER, json.dumps(manifest, indent=2, sort_keys=True))
        zf.writestr(ONNX_MEMBER, onnx_bytes)
    path.write_bytes(buf.getvalue())
    return path


def read_bundle(path: str | Path) -> tuple[bytes, dict[str, Any]]:
    """(ONNX bytes, manifest) of a bundle file, after checking the manifest and the checksum."""
    path = Path(path)
    source = str(path)
    if not path.is_file():
        raise BundleError(f"{source}: no such bundle file; give the path of a file written by `snakefly export`")
    if not zipfile.is_zipfile(path):
        raise BundleError(f"{source}: not a snakefly actor bundle (not a zip archive holding {ONNX_MEMBER} and "
                          f"{MANIFEST_MEMBER})")
    try:
        with zipfile.ZipFile(path) as zf:
            infos = zf.infolist()
            names = [i.filename for i in infos]
            for member in (MANIFEST_MEMBER, ONNX_MEMBER):
                if member not in names:
                    listed = ", ".join(sorted(set(names))[:10]) or "none"
                    raise BundleError(f"{source}: not a snakefly actor bundle: it has no {member} (members: "
                                      f"{_short(listed)})")
                if names.count(member) > 1:
                    raise BundleError(f"{source}: the archive holds {member} {names.count(member)} times; a bundle "
                                      f"holds each member once: re-export the actor")
            for member, limit in ((MANIFEST_MEMBER, MAX_MANIFEST_BYTES), (ONNX_MEMBER, MAX_ONNX_BYTES)):
                size = zf.getinfo(member).file_size
                if size > limit:
                    raise BundleError(f"{source}: {member} would unpack to {size} bytes, more than the {limit} "
                                      f"a bundle may hold: this is not an exported actor")
            manifest_text = zf.read(MANIFEST_MEMBER)
            onnx_bytes = zf.read(ONNX_MEMBER)
    except BundleError:
        raise
    except _ZIP_ERRORS as exc:
        raise BundleError(f"{source}: the bundle archive is damaged ({_short(str(exc))}); re-export or copy it "
                          f"again") from exc
    try:
        manifest = json.loads(manifest_text)
    except (ValueError, RecursionError) as exc:  # JSONDecodeError, UnicodeDecodeError, too many digits, nesting
        raise BundleError(f"{source}: {MANIFEST_MEMBER} is not valid JSON ({_short(str(exc))})") from exc
    validate_manifest(manifest, source)
    digest = onnx_sha256(onnx_bytes)
    if digest != manifest["onnx"]["sha256"]:
        raise BundleError(f"{source}: checksum mismatch: {ONNX_MEMBER} has SHA-256 {digest}, manifest field "
                          f"'onnx.sha256' says {manifest['onnx']['sha256']}; the file is damaged or was edited, "
                          f"re-export it")
    return onnx_bytes, manifest


class ActorBundle:
    """A loaded bundle: `act` maps one observation to an action in [-1, 1]^2 with onnxruntime."""

    def __init__(self, onnx_bytes: bytes, manifest: dict[str, Any], source: str) -> None:
        self.manifest = manifest
        self.source = source
        self._deployment = manifest_deployment(manifest, source)
        options = ort.SessionOptions()
        options.intra_op_num_threads = 1  # batch-1 inference: more threads only add overhead
        options.inter_op_num_threads = 1
        try:
            self._session = ort.InferenceSession(onnx_bytes, options, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own (private) exception types for a bad model
            raise BundleError(f"{source}: {ONNX_MEMBER} is not a loadable ONNX model ({exc}); re-export the "
                              f"actor") from exc
        self._check_session()
        inputs = manifest["inputs"]
        self._shapes = {name: tuple(inputs[name]["shape"]) for name in INPUT_NAMES}

    @classmethod
    def load(cls, path: str | Path) -> ActorBundle:
        """Open a bundle file, verifying its manifest, its checksum and the ONNX model's inputs."""
        onnx_bytes, manifest = read_bundle(path)
        return cls(onnx_bytes, manifest, str(path))

    def _check_session(self) -> None:
        try:
            self._check_graph()
        except UnicodeDecodeError as exc:  # onnxruntime decodes names, shapes and types only when they are read
            raise BundleError(f"{self.source}: {ONNX_MEMBER} describes its inputs or outputs with bytes that are "
                              f"not UTF-8 ({exc.reason}); the model is damaged: re-export the actor") from None

    def _check_graph(self) -> None:
        inputs = {i.name: i for i in self._session.get_inputs()}
        outputs = [o.name for o in self._session.get_outputs()]
        if set(inputs) != set(INPUT_NAMES):
            raise BundleError(f"{self.source}: {ONNX_MEMBER} has inputs {sorted(inputs)}, expected "
                              f"{list(INPUT_NAMES)}")
        for name in INPUT_NAMES:
            spec = self.manifest["inputs"][name]
            onnx_shape = list(inputs[name].shape[1:])
            if onnx_shape != spec["shape"]:
                raise BundleError(f"{self.source}: {ONNX_MEMBER} input '{name}' has shape {onnx_shape} after the "
                                  f"batch axis, manifest field 'inputs.{name}.shape' says {spec['shape']}")
        if inputs["depth"].type != "tensor(uint8)":
            raise BundleError(f"{self.source}: {ONNX_MEMBER} input 'depth' is {inputs['depth'].type}, expected "
                              f"tensor(uint8)")
        if outputs != [OUTPUT_NAME]:
            raise BundleError(f"{self.source}: {ONNX_MEMBER} has outputs {outputs}, expected ['{OUTPUT_NAME}']")

    # ---- what the bundle expects ----------------------------------------------------------------------

    @property
    def deployment(self) -> DeploymentSpec:
        """The deployment contract the manifest records (`policy.contract`)."""
        return self._deployment

    @property
    def camera(self) -> CameraSpec:
        """The camera the actor was trained with."""
        return self._deployment.camera

    @property
    def depth_shape(self) -> tuple[int, int, int]:
        """(k, H, W) of the depth input."""
        return self._shapes["depth"]  # type: ignore[return-value]

    @property
    def stack_stride(self) -> int:
        """Policy steps between the stacked frames; 1 for bundles written before the field existed."""
        return self._deployment.stack_stride

    @property
    def depth_mode(self) -> str:
        """'shallow' or 'deep'."""
        return self._deployment.depth_mode

    @property
    def shallow_truncate_m(self) -> float:
        """Shallow depth truncation, metres."""
        return self._deployment.shallow_truncate_m

    @property
    def depth_full_scale_m(self) -> float:
        """Depth (m) of uint8 code 255: encode images with `sim.world.render.depth_to_uint8(depth, this)`."""
        return self._deployment.depth_full_scale_m

    @property
    def target_encoding(self) -> str:
        """'unit_vector' or 'distance'."""
        return self._deployment.target_encoding

    @property
    def speed_limit_mps(self) -> float:
        """The wanted velocity is action * this, per axis, in the route frame."""
        return self._deployment.speed_limit_mps

    @property
    def policy_rate_hz(self) -> float:
        """How often to ask for an action."""
        return self._deployment.policy_rate_hz

    # ---- use ------------------------------------------------------------------------------------------

    def act(self, observation: Mapping[str, np.ndarray]) -> np.ndarray:
        """The action (2,) float32 in [-1, 1] for one observation {"depth", "velocity", "target"}."""
        feed = {}
        for name in INPUT_NAMES:
            if name not in observation:
                raise ValueError(f"{self.source}: observation lacks '{name}' (needs {', '.join(INPUT_NAMES)})")
            value = np.asarray(observation[name])
            dtype = np.uint8 if name == "depth" else np.float32
            if value.shape != self._shapes[name]:
                raise ValueError(f"{self.source}: observation '{name}' has shape {value.shape}, the bundle "
                                 f"expects {self._shapes[name]}")
            if name == "depth":
                if value.dtype != np.uint8:
                    raise ValueError(f"{self.source}: observation 'depth' is {value.dtype}, the bundle expects "
                                     f"uint8 codes (encode with depth_to_uint8(depth, {self.depth_full_scale_m}))")
            elif not np.isfinite(value).all():
                raise ValueError(f"{self.source}: observation '{name}' = {value} is not finite")
            feed[name] = np.ascontiguousarray(value, dtype=dtype)[None]
        action = self._session.run([OUTPUT_NAME], feed)[0][0]
        if action.shape != (ACTION_DIM,) or not np.isfinite(action).all():
            raise ValueError(f"{self.source}: the actor returned {action!r}, not {ACTION_DIM} finite numbers")
        return action.astype(np.float32)

    def check_camera(self, camera: Any) -> None:
        """Raise BundleError if a mission's camera (a mapping or a `CameraConfig`) does not fit this bundle.

        Resolution, field of view, depth kind and mount must match; the range must match for deep depth,
        and reach at least the truncation distance for shallow depth (beyond it the images agree anyway).
        """
        try:
            have = CameraSpec.from_any(camera)
        except ContractError as exc:
            raise BundleError(f"{self.source}: {exc}") from None
        want = self.camera

        def mismatch(name: str, fix: str) -> BundleError:
            return BundleError(f"{self.source}: the actor was trained with camera {name} = {getattr(want, name)!r}, "
                               f"the mission's camera has {name} = {getattr(have, name)!r}; {fix}")

        for name in ("width_px", "height_px", "depth_kind"):
            if getattr(have, name) != getattr(want, name):
                raise mismatch(name, "set the mission's camera to match, or use an actor trained for that camera")
        if abs(have.hfov_deg - want.hfov_deg) > HFOV_TOLERANCE_DEG:
            raise mismatch("hfov_deg", "set the mission's camera to match, or use an actor trained for it")
        if any(abs(a - b) > MOUNT_OFFSET_TOLERANCE_M for a, b in zip(have.mount_offset_frd_m, want.mount_offset_frd_m,
                                                                     strict=True)):
            raise mismatch("mount_offset_frd_m", "mount the camera as in training")
        if any(abs(a - b) > MOUNT_ANGLE_TOLERANCE_DEG for a, b in zip(have.mount_rpy_deg, want.mount_rpy_deg,
                                                                      strict=True)):
            raise mismatch("mount_rpy_deg", "mount the camera as in training")
        if self.depth_mode == "deep":
            if abs(have.max_range_m - want.max_range_m) > RANGE_TOLERANCE_M:
                raise mismatch("max_range_m", "deep depth needs the same range as in training")
        elif have.max_range_m < self.shallow_truncate_m:
            raise BundleError(f"{self.source}: the mission's camera max_range_m = {have.max_range_m} is shorter than "
                              f"the bundle's shallow depth truncation {self.shallow_truncate_m} m; use a camera "
                              f"that sees at least {self.shallow_truncate_m} m")
