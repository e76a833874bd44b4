"""Actor bundles for tests that fly: tiny hand-built ONNX actors with a real bundle manifest.

`write_constant_bundle` builds the "fly forward" actor of tests/test_bridge_flight.py (the same graph and
manifest: action = 0 * velocity + constant); it lives here so that other tests can fly it without
importing that test module. The untrained LSTM actor comes from `policy.export.make_untrained_bundle`.
"""

from __future__ import annotations

from pathlib import Path

import onnx
from onnx import TensorProto, helper

from policy.action import ActionConfig
from policy.bundle import build_manifest, write_bundle
from policy.contract import CameraSpec, DeploymentSpec

TEST_CAMERA = CameraSpec(width_px=32, height_px=24, hfov_deg=90.0, max_range_m=20.0, depth_kind="planar")

OPEN_MISSION_YAML = """\
name: replay_test_open
description: Obstacle-free container for the replay and evaluation tests.
container: {length_m: 30.0, width_m: 12.0, height_m: 10.0}
route: {start: [2.0, 0.0, 3.0], goal: [12.0, 0.0, 3.0], goal_radius_m: 1.0}
obstacles: []
trials: {count: 4, start_jitter_m: [0.3, 0.5, 0.2], time_limit_s: 30.0}
"""
"""Flying straight forward reaches the goal; the start jitter gives every seeded trial its own start."""


def write_open_mission(directory: str | Path) -> Path:
    """Write OPEN_MISSION_YAML into `directory`; returns its path."""
    path = Path(directory) / "replay_test_open.yaml"
    path.write_text(OPEN_MISSION_YAML, encoding="utf-8")
    return path


def write_constant_bundle(path: str | Path, action: tuple[float, float], *, camera: CameraSpec = TEST_CAMERA,
                          stack_k: int = 4, policy_rate_hz: float = 10.0) -> Path:
    """A bundle whose actor always answers `action` (NaN allowed): action = 0 * velocity + constant."""
    batch = "batch"
    inputs = [
        helper.make_tensor_value_info("depth", TensorProto.UINT8, [batch, stack_k, camera.height_px, camera.width_px]),
        helper.make_tensor_value_info("velocity", TensorProto.FLOAT, [batch, 2]),
        helper.make_tensor_value_info("target", TensorProto.FLOAT, [batch, 2]),
    ]
    output = helper.make_tensor_value_info("action", TensorProto.FLOAT, [batch, 2])
    zero = helper.make_tensor("zero", TensorProto.FLOAT, [], [0.0])
    const = helper.make_tensor("const", TensorProto.FLOAT, [1, 2], [float(action[0]), float(action[1])])
    nodes = [helper.make_node("Mul", ["velocity", "zero"], ["scaled"]),
             helper.make_node("Add", ["scaled", "const"], ["action"])]
    graph = helper.make_graph(nodes, "constant_actor", inputs, [output], initializer=[zero, const])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx_bytes = model.SerializeToString()
    deployment = DeploymentSpec(camera=camera, depth_mode="shallow", shallow_truncate_m=3.0, depth_full_scale_m=3.0,
                                target_encoding="unit_vector", policy_rate_hz=policy_rate_hz,
                                action=ActionConfig(speed_limit_mps=2.0), stack_size=stack_k)
    manifest = build_manifest(deployment, velocity_scale_mps=2.0,
                              target_scale=1.0, onnx_bytes=onnx_bytes, onnx_opset=17,
                              versions={"snakefly": "test"},
                              training={"untrained": True, "note": f"test actor: constant action {action}"})
    return write_bundle(path, onnx_bytes, manifest)


def format_1_manifest(manifest: dict) -> dict:
    """A format-2 manifest as format 1 wrote it: the contract spread over camera, depth, target, action and
    policy_rate_hz, with no pipeline, altitude hold or bounds (bundles written before the contract was whole)."""
    contract = manifest["contract"]
    if contract["action"]["pipeline"] != "direct":
        raise ValueError("format 1 had the direct action pipeline only")
    legacy = {k: v for k, v in manifest.items() if k != "contract"}
    legacy["format_version"] = 1
    legacy["camera"] = dict(contract["camera"])
    legacy["depth"] = {"mode": contract["depth_mode"], "truncate_m": contract["shallow_truncate_m"],
                       "uint8_full_scale_m": contract["depth_full_scale_m"], "stack_k": contract["stack_size"],
                       "stack_stride": contract["stack_stride"]}
    dim = {"unit_vector": 2, "distance": 1}[contract["target_encoding"]]
    legacy["target"] = {"encoding": contract["target_encoding"], "dim": dim}
    legacy["action"] = {"speed_limit_mps": contract["action"]["speed_limit_mps"], "frame": contract["action_frame"],
                        "scaling": "velocity setpoint (m/s) = action * speed_limit_mps, per axis"}
    legacy["policy_rate_hz"] = contract["policy_rate_hz"]
    return legacy
