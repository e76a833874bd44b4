"""Export a trained (or untrained) actor to one bundle file for the companion computer (uses torch).

The exporter is torch's TorchScript-based one (`torch.onnx.export(..., dynamo=False)`): on torch 2.13 it
turns `nn.LSTM` into a single ONNX `LSTM` node in well under a second, keeps the batch axis dynamic,
and needs no extra package. The torch.export-based exporter (the default since torch 2.9) needs
`onnxscript`, took about 7 s for a toy LSTM actor here and specialised a batch axis traced at size 1
to 1 (batch 5 was then refused by onnxruntime); its deprecation of the legacy path is a warning only.
Every export is checked: the written bundle is loaded with onnxruntime and must match the torch actor
to 1e-5 on random observations, or export fails.
"""

from __future__ import annotations

import copy
import io
import warnings
from collections.abc import Mapping
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime
import torch

from policy.action import ActionConfig
from policy.bundle import ActorBundle, build_manifest, write_bundle
from policy.config import RewardConfig
from policy.contract import CameraSpec, DeploymentSpec, deployment_spec
from policy.ddpg import DDPGAgent, DDPGConfig
from policy.networks import Actor
from sim.version import snakefly_version

ONNX_OPSET = 17
PARITY_TOLERANCE = 1e-5
_PARITY_SAMPLES = 8


def random_observation(cfg: DDPGConfig, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """An observation of the agent's shapes with random contents (parity checks, benchmarks)."""
    target = rng.standard_normal(cfg.target_dim)
    target = target / np.linalg.norm(target) if cfg.target_dim > 1 else np.abs(target) * 10.0
    return {"depth": rng.integers(0, 256, cfg.depth_shape, dtype=np.uint8),
            "velocity": rng.uniform(-2.5, 2.5, cfg.velocity_dim).astype(np.float32),
            "target": target.astype(np.float32)}


def actor_to_onnx(actor: Actor, cfg: DDPGConfig, opset: int = ONNX_OPSET) -> bytes:
    """The actor as ONNX bytes with inputs depth (B, k, H, W) uint8, velocity, target and output action (B, 2)."""
    model = copy.deepcopy(actor).eval()
    rng = np.random.default_rng(0)
    example = random_observation(cfg, rng)
    args = tuple(torch.from_numpy(example[name])[None] for name in ("depth", "velocity", "target"))
    buf = io.BytesIO()
    with warnings.catch_warnings():
        # Known and accepted: the legacy exporter's deprecation notice (chosen on purpose, see above), the
        # tracer's notes from inside nn.LSTM, and its caution about a variable batch with default zero
        # initial states -- the parity check in export_actor runs at batch sizes other than 1.
        warnings.filterwarnings("ignore", message=".*legacy TorchScript-based ONNX export.*")
        warnings.filterwarnings("ignore", message=".*The feature will be removed.*", category=DeprecationWarning)
        warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
        warnings.filterwarnings("ignore", message=".*batch_size other than 1.*LSTM.*")
        torch.onnx.export(model, args, buf, dynamo=False, opset_version=opset,
                          input_names=["depth", "velocity", "target"], output_names=["action"],
                          dynamic_axes={"depth": {0: "batch"}, "velocity": {0: "batch"}, "target": {0: "batch"},
                                        "action": {0: "batch"}})
    return buf.getvalue()


def export_actor(source: DDPGAgent | str | Path, out_path: str | Path, manifest_fields: DeploymentSpec,
                 training: Mapping[str, Any] | None = None) -> Path:
    """Write the actor of an agent (or of a checkpoint file) and its manifest as one bundle file.

    manifest_fields: camera, depth mode and truncation, target encoding, action scaling and policy rate
    (build them with `deployment_spec`). training: free-form facts for the manifest (command, mission,
    wall clock, ...); the agent's counters, seed and config are always added.
    Raises ValueError when the fields do not fit the network, RuntimeError when the ONNX actor does not
    reproduce the torch actor.
    """
    agent = source if isinstance(source, DDPGAgent) else DDPGAgent.load(source)
    cfg = agent.cfg
    cam = manifest_fields.camera
    if (cam.height_px, cam.width_px) != (cfg.depth_height_px, cfg.depth_width_px):
        raise ValueError(f"export_actor: camera {cam.width_px}x{cam.height_px} px does not fit the network's depth "
                         f"input {cfg.depth_width_px}x{cfg.depth_height_px} px; export with the training camera")
    if manifest_fields.target_dim != cfg.target_dim:
        raise ValueError(f"export_actor: target_encoding {manifest_fields.target_encoding!r} does not fit the "
                         f"network's target input of length {cfg.target_dim}")
    if manifest_fields.stack_size != cfg.stack_k:
        raise ValueError(f"export_actor: the contract's stack_size {manifest_fields.stack_size} does not fit the "
                         f"network's {cfg.stack_k} depth frames")
    if manifest_fields.velocity_dim != cfg.velocity_dim:
        raise ValueError(f"export_actor: the contract's velocity input has {manifest_fields.velocity_dim} components "
                         f"(action pipeline {manifest_fields.action.pipeline!r}), the network's {cfg.velocity_dim}")
    onnx_bytes = actor_to_onnx(agent.deployed_actor, cfg)
    versions = {"snakefly": snakefly_version(), "torch": torch.__version__, "onnx_opset": str(ONNX_OPSET),
                "onnxruntime_at_export": onnxruntime.__version__, "exporter": "torch.onnx.export(dynamo=False)"}
    info = {"env_steps": agent.env_steps, "update_steps": agent.update_steps, "seed": cfg.seed,
            "ddpg_config": asdict(cfg), **(dict(training) if training else {})}
    manifest = build_manifest(manifest_fields, velocity_scale_mps=cfg.velocity_scale_mps,
                              target_scale=cfg.target_scale, onnx_bytes=onnx_bytes, onnx_opset=ONNX_OPSET,
                              versions=versions, training=info)
    path = write_bundle(out_path, onnx_bytes, manifest)
    bundle = ActorBundle.load(path)
    rng = np.random.default_rng(1)
    worst = max(float(np.abs(bundle.act(obs) - agent.act(obs)).max())
                for obs in (random_observation(cfg, rng) for _ in range(_PARITY_SAMPLES)))
    if worst > PARITY_TOLERANCE:
        path.unlink()
        raise RuntimeError(f"export_actor: the ONNX actor differs from the torch actor by {worst:.3g} "
                           f"(> {PARITY_TOLERANCE}); bundle not written")
    return path


def make_untrained_bundle(path: str | Path, seed: int = 0, camera: Any = None, rewards: RewardConfig | None = None,
                          stack_k: int = 4, speed_limit_mps: float = 2.0, policy_rate_hz: float = 10.0,
                          action: ActionConfig | None = None) -> Path:
    """A bundle of a freshly initialised actor, to test the bridge before a trained actor exists.

    camera: a mapping or `CameraConfig` (the network's input size follows it); default 32x24 px, 90 deg,
    20 m, planar depth. rewards: the variant (default the full model, shallow depth, unit vector).
    action: the action config and pipeline (default: direct, at `speed_limit_mps`).
    """
    rewards = rewards if rewards is not None else RewardConfig()
    if camera is None:
        camera = CameraSpec(width_px=32, height_px=24, hfov_deg=90.0, max_range_m=20.0, depth_kind="planar")
    action = action if action is not None else ActionConfig(speed_limit_mps=speed_limit_mps)
    spec = deployment_spec(rewards, camera, action, policy_rate_hz, stack_size=stack_k)
    cfg = DDPGConfig.for_rewards(rewards, seed=seed, stack_k=stack_k, depth_height_px=spec.camera.height_px,
                                 depth_width_px=spec.camera.width_px, velocity_scale_mps=action.speed_limit_mps,
                                 velocity_dim=spec.velocity_dim)
    return export_actor(DDPGAgent(cfg), path, spec, training={"untrained": True})
