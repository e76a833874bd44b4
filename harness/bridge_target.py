"""The bridge's MAVLink link as a fuzz target: hostile datagrams into `MavlinkLink`'s receive path.

A real `MavlinkLink` listens on a free UDP port on 127.0.0.1 (`udpin`), as the bridge does for the
vehicle. The target first plays a PX4 autopilot's HEARTBEAT so that the link discovers an autopilot;
then, per input, it sends the input from the autopilot's address, then a sentinel PING, and calls
`poll()` until the sentinel comes back. `poll()` raising is a crash (the fuzzer reports it); no sentinel
within the timeout means the link stopped reading (`LinkUnresponsiveError`, a crash too).

Half of the fuzz inputs are re-addressed as sent by the discovered autopilot (`harness.fuzz_targets.as_sender`), so
that they reach the handlers the link runs only for its autopilot (COMMAND_ACK, TIMESYNC, HOME_POSITION,
restart detection), not only the parser.

The bundle loader is a target here too (`BundleLoaderTarget`): the bridge is what loads actor bundles.
Each input is written to a file and opened with `policy.bundle.ActorBundle.load`, as `snakefly bridge
--policy FILE` does, then asked for its camera; its contract is to succeed or raise `BundleError`.
"""

from __future__ import annotations

import socket
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from bridge.config import LinkConfig
from bridge.link import MavlinkLink
from harness.fuzz_documents import bundle_files
from harness.fuzz_targets import as_sender, frame_inputs

AUTOPILOT_SYSTEM_ID = 1
AUTOPILOT_COMPONENT_ID = mavlink2.MAV_COMP_ID_AUTOPILOT1
# The sentinel's sender: not the autopilot, so the link returns it without acting on it.
SENTINEL_SYSTEM_ID = 77
SENTINEL_COMPONENT_ID = 1


class LinkUnresponsiveError(Exception):
    """The link did not hand back the sentinel after an input: it stopped reading or lost datagrams."""


@dataclass(frozen=True)
class BridgeFuzzConfig:
    """How long the target waits for its sentinel after each input."""

    answer_timeout_s: float = 1.0


def bridge_link_inputs(rng: np.random.Generator, count: int) -> Iterator[bytes]:
    """`harness.fuzz_targets.frame_inputs`, every other one re-addressed as sent by the discovered autopilot."""
    for i, data in enumerate(frame_inputs(rng, count)):
        yield as_sender(data, AUTOPILOT_SYSTEM_ID, AUTOPILOT_COMPONENT_ID) if i % 2 else data


class BridgeLinkTarget:
    """A real `MavlinkLink` on a free port, fed through a real UDP socket; a context manager."""

    def __init__(self, config: BridgeFuzzConfig | None = None, link_config: LinkConfig | None = None) -> None:
        self.config = config or BridgeFuzzConfig()
        self._link_config = link_config or LinkConfig()
        self.link: MavlinkLink | None = None
        self.sock: socket.socket | None = None
        self._autopilot = mavlink2.MAVLink(None, AUTOPILOT_SYSTEM_ID, AUTOPILOT_COMPONENT_ID)
        self._sentinel = mavlink2.MAVLink(None, SENTINEL_SYSTEM_ID, SENTINEL_COMPONENT_ID)
        self._seq = 0
        self.address: tuple[str, int] | None = None

    def __enter__(self) -> BridgeLinkTarget:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            probe.bind(("127.0.0.1", 0))
            port = int(probe.getsockname()[1])
        self.link = MavlinkLink(f"udpin:127.0.0.1:{port}", self._link_config)
        self.address = ("127.0.0.1", port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        heartbeat = mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4,
                                                       mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0,
                                                       mavlink2.MAV_STATE_STANDBY, 3)
        self.sock.sendto(heartbeat.pack(self._autopilot), self.address)
        deadline = time.monotonic() + self.config.answer_timeout_s
        while self.link.autopilot is None:
            if time.monotonic() > deadline:
                raise LinkUnresponsiveError(f"the link on port {port} did not discover the autopilot HEARTBEAT")
            self.link.poll(0.05)
        return self

    def __call__(self, data: bytes) -> None:
        assert self.link is not None and self.sock is not None and self.address is not None, \
            "use BridgeLinkTarget as a context manager"
        self.sock.sendto(data, self.address)
        self._seq = (self._seq + 1) & 0xFFFFFFFF
        sentinel = mavlink2.MAVLink_ping_message(0, self._seq, SENTINEL_SYSTEM_ID, SENTINEL_COMPONENT_ID)
        self.sock.sendto(sentinel.pack(self._sentinel), self.address)
        self._drain()
        deadline = time.monotonic() + self.config.answer_timeout_s
        while True:
            for msg in self.link.poll(0.02):
                if msg.get_type() == "PING" and msg.get_srcSystem() == SENTINEL_SYSTEM_ID and msg.seq == self._seq:
                    return
            if time.monotonic() > deadline:
                raise LinkUnresponsiveError(f"the link did not return the sentinel PING within "
                                            f"{self.config.answer_timeout_s} s after the input")

    def _drain(self) -> None:
        """Throw away what the link sent us (heartbeats, TIMESYNC, command retries): only its reading matters."""
        assert self.sock is not None
        while True:
            try:
                self.sock.recv(65535)
            except (BlockingIOError, InterruptedError):
                return

    def still_tracks_autopilot(self) -> bool:
        """Whether the link still knows the autopilot it discovered at the start (ids unchanged)."""
        ap = self.link.autopilot if self.link is not None else None
        return ap is not None and (ap.system_id, ap.component_id) == (AUTOPILOT_SYSTEM_ID, AUTOPILOT_COMPONENT_ID)

    def after_run_problems(self) -> list[str]:
        """What is wrong with the link after the run."""
        return [] if self.still_tracks_autopilot() else ["the link lost or replaced its autopilot"]

    def __exit__(self, *exc: object) -> None:
        if self.sock is not None:
            self.sock.close()
        if self.link is not None:
            self.link.close()


# ---------------------------------------------------------------------------------------------------
# The bundle loader
# ---------------------------------------------------------------------------------------------------


def tiny_bundle_bytes() -> bytes | None:
    """A valid bundle with a two-node ONNX graph (a constant action), or None without the `onnx` package.

    Mutations of a small bundle are cheap to load, so most fuzz inputs can afford to reach the manifest
    checks and onnxruntime; the shipped actor (2 MB, an LSTM) keeps the real structure in the mix.
    """
    try:
        from onnx import TensorProto, helper
    except ImportError:
        return None
    from policy.action import ActionConfig
    from policy.bundle import build_manifest, write_bundle
    from policy.contract import CameraSpec, DeploymentSpec

    camera = CameraSpec(width_px=8, height_px=6, hfov_deg=90.0, max_range_m=20.0, depth_kind="planar")
    inputs = [helper.make_tensor_value_info("depth", TensorProto.UINT8, ["batch", 2, 6, 8]),
              helper.make_tensor_value_info("velocity", TensorProto.FLOAT, ["batch", 2]),
              helper.make_tensor_value_info("target", TensorProto.FLOAT, ["batch", 2])]
    output = helper.make_tensor_value_info("action", TensorProto.FLOAT, ["batch", 2])
    zero = helper.make_tensor("zero", TensorProto.FLOAT, [], [0.0])
    const = helper.make_tensor("const", TensorProto.FLOAT, [1, 2], [0.5, 0.0])
    nodes = [helper.make_node("Mul", ["velocity", "zero"], ["scaled"]),
             helper.make_node("Add", ["scaled", "const"], ["action"])]
    model = helper.make_model(helper.make_graph(nodes, "fuzz_actor", inputs, [output], initializer=[zero, const]),
                              opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx_bytes = model.SerializeToString()
    deployment = DeploymentSpec(camera=camera, depth_mode="shallow", shallow_truncate_m=3.0, depth_full_scale_m=3.0,
                                target_encoding="unit_vector", policy_rate_hz=10.0,
                                action=ActionConfig(speed_limit_mps=2.0), stack_size=2)
    manifest = build_manifest(deployment, velocity_scale_mps=2.0,
                              target_scale=1.0, onnx_bytes=onnx_bytes, onnx_opset=17, versions={"snakefly": "fuzz"},
                              training={"note": "fuzz example"})
    with tempfile.TemporaryDirectory() as tmp:
        return write_bundle(Path(tmp) / "tiny.snakefly", onnx_bytes, manifest).read_bytes()


def example_bundles() -> list[bytes]:
    """The valid bundles the mutations start from: every shipped actor (policy/actors), then the tiny one
    (`tiny_bundle_bytes`) three times, so that three in four inputs are cheap."""
    from policy.shipped import ACTORS_DIR

    found = sorted(Path(ACTORS_DIR).glob("*.snakefly"))
    if not found:
        raise FileNotFoundError(f"no shipped actor bundle in {ACTORS_DIR} to mutate")
    examples = [p.read_bytes() for p in found]
    tiny = tiny_bundle_bytes()
    return examples + ([tiny] * 3 * len(examples) if tiny is not None else [])


def bundle_inputs(rng: np.random.Generator, count: int) -> Iterator[bytes]:
    """`harness.fuzz_documents.bundle_files` from the shipped actors."""
    return bundle_files(rng, count, example_bundles())


class BundleLoaderTarget:
    """`ActorBundle.load` on each input written to one file in a private temporary folder; a context manager."""

    def __init__(self) -> None:
        self._dir: tempfile.TemporaryDirectory[str] | None = None
        self.path: Path | None = None

    def __enter__(self) -> BundleLoaderTarget:
        import onnxruntime as ort

        # onnxruntime logs every model it refuses to stderr; the loader turns each into a BundleError anyway.
        ort.set_default_logger_severity(4)
        self._dir = tempfile.TemporaryDirectory(prefix="snakefly-bundle-fuzz-")
        self.path = Path(self._dir.name) / "fuzz.snakefly"
        return self

    def __call__(self, data: bytes) -> None:
        from policy.bundle import ActorBundle  # onnxruntime only when this target runs

        assert self.path is not None, "use BundleLoaderTarget as a context manager"
        self.path.write_bytes(data)
        bundle = ActorBundle.load(self.path)
        _ = bundle.camera, bundle.depth_shape, bundle.policy_rate_hz, bundle.speed_limit_mps
        bundle.check_camera(bundle.camera)

    def __exit__(self, *exc: object) -> None:
        if self._dir is not None:
            self._dir.cleanup()
