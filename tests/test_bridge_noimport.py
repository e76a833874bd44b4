"""The companion-computer path never imports torch or jsbsim (nor the SITL, the env, the trainer or the lab).

Checked in a fresh interpreter, so nothing another test imported can hide an import: every module of
`bridge/` is imported (found on disk, so a new one is checked too), a bundle is loaded and the actor runs
one step through `PolicyRuntime`, a `MissionFlight` is built, and then `sys.modules` is inspected.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from test_bridge_flight import write_constant_bundle

ROOT = Path(__file__).resolve().parent.parent
FORBIDDEN_PACKAGES = ("torch", "jsbsim", "gymnasium", "lab", "harness", "rerun")
# The simulated vehicle and its firmware, the SITL and its MAVLink side, and the trainer: with each its
# sub-modules. Of sim.mavlink the companion computer may use the PX4 vocabulary and signing only.
FORBIDDEN_MODULES = ("sim.vehicle", "sim.autopilot", "sim.sitl", "sim.sitl.cli", "sim.warmup", "policy.env",
                     "policy.export", "policy.ddpg", "policy.networks", "policy.train", "policy.run_config")
ALLOWED_MAVLINK = ("sim.mavlink", "sim.mavlink.px4", "sim.mavlink.signing")


def _forbidden(module: str) -> bool:
    if module.split(".")[0] in FORBIDDEN_PACKAGES:
        return True
    if module.startswith("sim.mavlink") and module not in ALLOWED_MAVLINK:
        return True
    return any(module == f or module.startswith(f + ".") for f in FORBIDDEN_MODULES)

_PROGRAM = """
import importlib, json, pkgutil, sys
import numpy as np
import bridge
imported = []
for info in pkgutil.iter_modules(bridge.__path__, "bridge."):
    importlib.import_module(info.name)
    imported.append(info.name)
from bridge.depth_source import RenderedDepthSource
from bridge.mission_log import MissionLog
from bridge.runtime import PolicyRuntime, bundle_camera, load_policy
from bridge.sequence import MissionFlight
from sim.world.frames import mission_to_ned
from sim.world.mission import load_mission

bundle = load_policy(sys.argv[1])
mission = load_mission("ts1")
rt = PolicyRuntime(bundle, mission, bundle_camera(bundle))
depth = RenderedDepthSource(mission, rt.camera)
start = mission_to_ned(rt.route.start_m)
frame = depth.frame(0.0, start, (1.0, 0.0, 0.0, 0.0))
out = rt.act(rt.observe(frame.depth_m, start, np.zeros(3)))
log = MissionLog(sys.argv[2])
flight = MissionFlight("udpin:127.0.0.1:14999", mission, rt, depth, log)
log.close()
print(json.dumps({"action": out.action.tolist(), "imported": imported, "modules": sorted(sys.modules)}))
"""


def test_bridge_path_imports_neither_torch_nor_jsbsim(tmp_path: Path) -> None:
    bundle = write_constant_bundle(tmp_path / "a.snakefly", (0.25, -0.5))
    proc = subprocess.run([sys.executable, "-c", _PROGRAM, str(bundle), str(tmp_path / "log")], capture_output=True,
                          text=True, cwd=ROOT, timeout=120)
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["action"] == [0.25, -0.5]  # the actor really ran
    modules = set(result["modules"])
    assert "onnxruntime" in modules and "bridge.sequence" in modules
    bridge_modules = sorted(f"bridge.{p.stem}" for p in (ROOT / "bridge").glob("*.py") if p.stem != "__init__")
    assert result["imported"] == bridge_modules  # every module of bridge/, the command line included
    assert "bridge.cli" in bridge_modules
    leaked = sorted(m for m in modules if _forbidden(m))
    assert leaked == [], f"the bridge path imported {leaked}"
