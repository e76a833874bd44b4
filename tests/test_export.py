"""Exported actor bundles: onnxruntime-vs-torch parity, clear errors for bad bundles and cameras, no torch."""

from __future__ import annotations

import json
import subprocess
import sys
import zipfile
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import pytest
import torch

from policy.action import ActionConfig
from policy.bundle import ActorBundle, BundleError, onnx_sha256
from policy.config import PAPER_VARIANTS, RewardConfig
from policy.contract import CameraSpec, DeploymentSpec, deployment_spec
from policy.ddpg import DDPGAgent, DDPGConfig
from policy.export import export_actor, make_untrained_bundle, random_observation
from tests.bundles import format_1_manifest

REPO = Path(__file__).resolve().parent.parent
CAMERA = CameraSpec(width_px=16, height_px=12, hfov_deg=90.0, max_range_m=20.0, depth_kind="planar")
SMALL = DDPGConfig(stack_k=3, depth_height_px=12, depth_width_px=16, lstm_hidden=32, head_hidden=64, seed=5)


def small_contract(rewards: RewardConfig, camera: CameraSpec, speed_limit_mps: float, policy_rate_hz: float,
                   **fields: int) -> DeploymentSpec:
    """The contract of SMALL's three-frame stack."""
    return deployment_spec(rewards, camera, speed_limit_mps, policy_rate_hz, stack_size=SMALL.stack_k, **fields)


def spread_actor(agent: DDPGAgent, seed: int) -> None:
    """Give the actor's last layer full-size weights: a fresh actor's actions sit near 0 (small init), and
    parity on near-zero outputs would prove little."""
    gen = torch.Generator().manual_seed(seed)
    last = agent.actor.head.mlp[-1]
    with torch.no_grad():
        last.weight.copy_(torch.randn(last.weight.shape, generator=gen) * 2.0)
        last.bias.copy_(torch.randn(last.bias.shape, generator=gen) * 0.3)


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> tuple[DDPGAgent, Path]:
    agent = DDPGAgent(SMALL)
    spread_actor(agent, 0)
    path = tmp_path_factory.mktemp("bundle") / "actor.snakefly"
    export_actor(agent, path, small_contract(RewardConfig(), CAMERA, 2.0, 10.0), training={"command": "test"})
    return agent, path


def assert_parity(agent: DDPGAgent, bundle: ActorBundle, n: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    observations = [random_observation(agent.cfg, rng) for _ in range(n)]
    torch_actions = np.array([agent.act(o) for o in observations])
    bundle_actions = np.array([bundle.act(o) for o in observations])
    assert torch_actions.std() > 0.2  # actions span the range: the comparison is not between zeros
    assert np.abs(bundle_actions - torch_actions).max() <= 1e-5


def test_bundle_carries_the_averaged_actor_when_it_is_on(tmp_path: Path) -> None:
    agent = DDPGAgent(replace(SMALL, actor_average_tau=0.01))
    spread_actor(agent, 1)  # the online actor now differs from its average, which kept the small init
    path = export_actor(agent, tmp_path / "actor.snakefly", small_contract(RewardConfig(), CAMERA, 2.0, 10.0))
    bundle = ActorBundle.load(path)
    rng = np.random.default_rng(2)
    observations = [random_observation(agent.cfg, rng) for _ in range(20)]
    with torch.no_grad():
        online = np.array([agent.actor(*(torch.from_numpy(o[k])[None] for k in ("depth", "velocity", "target")))[0]
                           .numpy() for o in observations])
    bundle_actions = np.array([bundle.act(o) for o in observations])
    np.testing.assert_allclose(bundle_actions, np.array([agent.act(o) for o in observations]), atol=1e-5)
    assert np.abs(bundle_actions - online).max() > 0.1  # the bundle is the average, not the online actor


def test_bundle_matches_the_torch_actor(exported: tuple[DDPGAgent, Path]) -> None:
    agent, path = exported
    bundle = ActorBundle.load(path)
    assert_parity(agent, bundle, n=60, seed=10)
    m = bundle.manifest
    assert bundle.depth_shape == (3, 12, 16)
    assert m["inputs"]["depth"]["dtype"] == "uint8"
    contract = m["contract"]
    assert m["format_version"] == 2
    assert contract["camera"]["width_px"] == 16 and contract["camera"]["hfov_deg"] == 90.0
    assert {k: contract[k] for k in ("depth_mode", "shallow_truncate_m", "depth_full_scale_m", "stack_size",
                                     "stack_stride", "target_encoding")} == {
        "depth_mode": "shallow", "shallow_truncate_m": 5.0, "depth_full_scale_m": 5.0, "stack_size": 3,
        "stack_stride": 1, "target_encoding": "unit_vector"}
    assert contract["action"] == asdict(ActionConfig())  # the action config whole: pipeline and altitude hold
    assert DeploymentSpec.from_mapping(contract) == bundle.deployment
    assert m["inputs"]["velocity"]["components"] == ["estimate_vx", "estimate_vy"]
    assert bundle.speed_limit_mps == 2.0 and bundle.policy_rate_hz == 10.0
    assert m["versions"]["torch"] == torch.__version__ and m["onnx"]["opset"] == 17
    assert m["training"]["command"] == "test" and m["training"]["seed"] == 5
    with zipfile.ZipFile(path) as zf:
        assert sorted(zf.namelist()) == ["actor.onnx", "manifest.json"]
        assert onnx_sha256(zf.read("actor.onnx")) == m["onnx"]["sha256"]


def test_parity_for_the_other_network_variants(tmp_path: Path) -> None:
    # Distance target, conv encoder, separate LSTMs, from a checkpoint file rather than an agent.
    rewards = PAPER_VARIANTS["deep_dist"]
    cfg = DDPGConfig.for_rewards(rewards, **{k: getattr(SMALL, k) for k in ("stack_k", "depth_height_px",
                                                                          "depth_width_px", "lstm_hidden",
                                                                          "head_hidden")},
                                 encoder="conv", shared_encoder=False, seed=6)
    agent = DDPGAgent(cfg)
    spread_actor(agent, 1)
    checkpoint = tmp_path / "agent.pt"
    agent.save(checkpoint)
    path = export_actor(checkpoint, tmp_path / "dist.snakefly", small_contract(rewards, CAMERA, 1.5, 5.0))
    bundle = ActorBundle.load(path)
    assert bundle.target_encoding == "distance" and bundle.depth_mode == "deep"
    assert bundle.depth_full_scale_m == 20.0
    assert_parity(agent, bundle, n=50, seed=11)


def test_export_refuses_fields_that_do_not_fit_the_network(tmp_path: Path) -> None:
    agent = DDPGAgent(SMALL)
    wide = replace(CAMERA, width_px=32)
    with pytest.raises(ValueError, match="32x12 px does not fit"):
        export_actor(agent, tmp_path / "x.snakefly", small_contract(RewardConfig(), wide, 2.0, 10.0))
    with pytest.raises(ValueError, match="target_encoding 'distance'"):
        export_actor(agent, tmp_path / "x.snakefly", small_contract(PAPER_VARIANTS["deep_dist"], CAMERA, 2.0, 10.0))
    assert not (tmp_path / "x.snakefly").exists()


def test_untrained_bundle_is_one_call(tmp_path: Path) -> None:
    from sim.world.render import CameraConfig

    camera = CameraConfig(width_px=16, height_px=12)
    path = make_untrained_bundle(tmp_path / "untrained.snakefly", seed=3, camera=camera)
    bundle = ActorBundle.load(path)
    bundle.check_camera(camera)
    obs = {"depth": np.zeros((4, 12, 16), np.uint8), "velocity": np.zeros(2, np.float32),
           "target": np.array([1.0, 0.0], np.float32)}
    action = bundle.act(obs)
    assert action.shape == (2,) and action.dtype == np.float32 and np.all(np.abs(action) <= 1.0)
    assert bundle.manifest["training"]["untrained"] is True


# ---- bad bundles -----------------------------------------------------------------------------------

def rewrite(src: Path, dst: Path, manifest_edit=None, onnx_bytes: bytes | None = None, fix_checksum: bool = False,
            drop: str | None = None) -> Path:
    with zipfile.ZipFile(src) as zf:
        manifest = json.loads(zf.read("manifest.json"))
        onnx = zf.read("actor.onnx")
    if onnx_bytes is not None:
        onnx = onnx_bytes
    if fix_checksum:
        manifest["onnx"]["sha256"] = onnx_sha256(onnx)
    if manifest_edit:
        manifest_edit(manifest)
    with zipfile.ZipFile(dst, "w") as zf:
        if drop != "manifest.json":
            zf.writestr("manifest.json", json.dumps(manifest))
        if drop != "actor.onnx":
            zf.writestr("actor.onnx", onnx)
    return dst


def test_bad_bundles_fail_with_clear_errors(exported: tuple[DDPGAgent, Path], tmp_path: Path) -> None:
    _, good = exported
    text = tmp_path / "notes.snakefly"
    text.write_text("not a bundle")
    with pytest.raises(BundleError, match=r"notes\.snakefly: not a snakefly actor bundle"):
        ActorBundle.load(text)
    with pytest.raises(BundleError, match="no such bundle file"):
        ActorBundle.load(tmp_path / "absent.snakefly")
    with pytest.raises(BundleError, match=r"it has no manifest\.json"):
        ActorBundle.load(rewrite(good, tmp_path / "nomanifest.snakefly", drop="manifest.json"))

    onnx = zipfile.ZipFile(good).read("actor.onnx")
    tampered = onnx[:-8] + bytes(8)
    with pytest.raises(BundleError, match=r"tampered\.snakefly: checksum mismatch.*onnx\.sha256"):
        ActorBundle.load(rewrite(good, tmp_path / "tampered.snakefly", onnx_bytes=tampered))
    with pytest.raises(BundleError, match=r"corrupt\.snakefly: actor\.onnx is not a loadable ONNX model"):
        ActorBundle.load(rewrite(good, tmp_path / "corrupt.snakefly", onnx_bytes=b"\x08garbage" * 50,
                                 fix_checksum=True))

    def drop_hfov(m: dict) -> None:
        del m["contract"]["camera"]["hfov_deg"]

    with pytest.raises(BundleError, match=r"nohfov\.snakefly: manifest field contract\.camera\.hfov_deg is missing"):
        ActorBundle.load(rewrite(good, tmp_path / "nohfov.snakefly", manifest_edit=drop_hfov))

    def future(m: dict) -> None:
        m["format_version"] = 3

    with pytest.raises(BundleError, match=r"future\.snakefly: manifest field 'format_version' = 3 is not supported"):
        ActorBundle.load(rewrite(good, tmp_path / "future.snakefly", manifest_edit=future))

    def bad_rate(m: dict) -> None:
        m["contract"]["policy_rate_hz"] = -10

    with pytest.raises(BundleError, match=r"policy_rate_hz = -10"):
        ActorBundle.load(rewrite(good, tmp_path / "rate.snakefly", manifest_edit=bad_rate))

    def bad_pipeline(m: dict) -> None:
        m["contract"]["action"]["pipeline"] = "teleport"

    with pytest.raises(BundleError, match=r"contract\.action.*pipeline = 'teleport'"):
        ActorBundle.load(rewrite(good, tmp_path / "pipeline.snakefly", manifest_edit=bad_pipeline))

    def v1_bad_rate(m: dict) -> None:  # the format-1 reader checks its own sections
        m.clear()
        m.update(format_1_manifest(ActorBundle.load(good).manifest), policy_rate_hz=-10)

    with pytest.raises(BundleError, match=r"manifest field 'policy_rate_hz' = -10"):
        ActorBundle.load(rewrite(good, tmp_path / "rate1.snakefly", manifest_edit=v1_bad_rate))

    def bad_shape(m: dict) -> None:
        m["inputs"]["depth"]["shape"] = [3, 12, 17]

    with pytest.raises(BundleError, match=r"inputs\.depth\.shape"):
        ActorBundle.load(rewrite(good, tmp_path / "shape.snakefly", manifest_edit=bad_shape))


def test_check_camera(exported: tuple[DDPGAgent, Path]) -> None:
    from sim.world.render import CameraConfig

    bundle = ActorBundle.load(exported[1])
    bundle.check_camera(CameraConfig(width_px=16, height_px=12))
    bundle.check_camera({"width_px": 16, "height_px": 12, "hfov_deg": 90.004, "max_range_m": 5.0,
                         "depth_kind": "planar"})  # shallow depth: any range >= the 3 m truncation fits
    with pytest.raises(BundleError, match=r"width_px = 16, the mission's camera has width_px = 64"):
        bundle.check_camera(CameraConfig())
    with pytest.raises(BundleError, match="hfov_deg"):
        bundle.check_camera(CameraConfig(width_px=16, height_px=12, hfov_deg=80.0))
    with pytest.raises(BundleError, match="depth_kind"):
        bundle.check_camera(CameraConfig(width_px=16, height_px=12, depth_kind="range"))
    with pytest.raises(BundleError, match="mount_rpy_deg"):
        bundle.check_camera(CameraConfig(width_px=16, height_px=12, mount_rpy_deg=(0.0, -10.0, 0.0)))
    with pytest.raises(BundleError, match="shorter than the bundle's shallow depth truncation"):
        bundle.check_camera(CameraConfig(width_px=16, height_px=12, max_range_m=2.0))
    with pytest.raises(BundleError, match="lacks hfov_deg"):
        bundle.check_camera({"width_px": 16, "height_px": 12, "max_range_m": 5.0, "depth_kind": "planar"})


def test_check_camera_deep_depth_needs_the_same_range(tmp_path: Path) -> None:
    from sim.world.render import CameraConfig

    path = make_untrained_bundle(tmp_path / "deep.snakefly", camera=CameraConfig(width_px=16, height_px=12),
                                 rewards=PAPER_VARIANTS["deep_vec"], stack_k=2)
    bundle = ActorBundle.load(path)
    bundle.check_camera(CameraConfig(width_px=16, height_px=12))
    with pytest.raises(BundleError, match=r"max_range_m = 20\.0, the mission's camera has max_range_m = 15\.0"):
        bundle.check_camera(CameraConfig(width_px=16, height_px=12, max_range_m=15.0))


def test_act_checks_the_observation(exported: tuple[DDPGAgent, Path]) -> None:
    bundle = ActorBundle.load(exported[1])
    obs = random_observation(SMALL, np.random.default_rng(0))
    with pytest.raises(ValueError, match="uint8"):
        bundle.act({**obs, "depth": obs["depth"].astype(np.float32)})
    with pytest.raises(ValueError, match=r"'depth' has shape \(2, 12, 16\)"):
        bundle.act({**obs, "depth": obs["depth"][:2]})
    with pytest.raises(ValueError, match="lacks 'target'"):
        bundle.act({"depth": obs["depth"], "velocity": obs["velocity"]})
    with pytest.raises(ValueError, match="not finite"):
        bundle.act({**obs, "velocity": np.array([np.nan, 0.0], np.float32)})


def test_bundle_runtime_imports_neither_torch_nor_jsbsim(exported: tuple[DDPGAgent, Path]) -> None:
    agent, path = exported
    obs = random_observation(SMALL, np.random.default_rng(42))
    np.savez(path.parent / "obs.npz", **obs)
    script = f"""
import json, sys
import numpy as np
from policy.bundle import ActorBundle
bundle = ActorBundle.load({str(path)!r})
obs = dict(np.load({str(path.parent / 'obs.npz')!r}))
action = bundle.act(obs)
heavy = ("torch", "jsbsim", "numba", "scipy", "pydantic", "onnx", "sim.world.render", "sim.world.mission", "matplotlib")
print(json.dumps({{"action": action.tolist(), "loaded": [m for m in heavy if m in sys.modules]}}))
"""
    out = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, timeout=60,
                         check=True)
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["loaded"] == []
    np.testing.assert_allclose(result["action"], agent.act(obs), atol=1e-5)


def test_stack_stride_travels_in_the_manifest_to_env_and_runtime(tmp_path: Path) -> None:
    from bridge.runtime import PolicyRuntime, bundle_camera
    from policy.bundle import write_bundle
    from policy.evaluate import env_config_for_bundle
    from sim.world.mission import load_mission

    agent = DDPGAgent(SMALL)
    path = tmp_path / "strided.snakefly"
    export_actor(agent, path, small_contract(RewardConfig(), CAMERA, 2.0, 10.0, stack_stride=3), training={})
    bundle = ActorBundle.load(path)
    assert bundle.manifest["contract"]["stack_stride"] == 3 and bundle.stack_stride == 3
    assert env_config_for_bundle(bundle, "ts1").stack_stride == 3
    assert PolicyRuntime(bundle, load_mission("ts1"), bundle_camera(bundle)).spec.stack_stride == 3
    # A bundle written before the field existed reads as stride 1; a bad stride is refused by name.
    with zipfile.ZipFile(path) as zf:
        onnx_bytes = zf.read("actor.onnx")
    v1 = format_1_manifest(bundle.manifest)
    depth = {k: v for k, v in v1["depth"].items() if k != "stack_stride"}
    old = write_bundle(tmp_path / "old.snakefly", onnx_bytes, dict(v1, depth=depth))
    assert ActorBundle.load(old).stack_stride == 1
    with pytest.raises(BundleError, match=r"depth\.stack_stride"):
        write_bundle(tmp_path / "bad.snakefly", onnx_bytes, dict(v1, depth=dict(depth, stack_stride=0)))
