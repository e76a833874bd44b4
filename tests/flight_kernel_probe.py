"""Fly one mission in this fresh process and list the numba kernels that were first loaded during the flight.

Run by tests/test_no_compile_in_flight.py as `python tests/flight_kernel_probe.py MISSION BUNDLE LOG_DIR
[--skip-sitl-warm-up]`; prints one JSON object. The SITL (`sim.sitl.runner.SitlServer`, lockstep, as fast as
possible) and the bridge (`MissionFlight` with the runtime and depth source `snakefly fly` builds) share
this process, so every numba dispatcher of `sim._fcu_kernels` and `sim.world._raycast` is the same object for
both: a dispatcher that gains an overload (compiled, or loaded from numba's disk cache) between the end
of construction and the end of the flight is work done in flight. `--skip-sitl-warm-up` replaces the
SITL's warm-up with nothing, to show that the probe sees what the warm-up prevents.
"""

from __future__ import annotations

import json
import math
import socket
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def _dispatchers() -> dict[str, object]:
    from numba.core.registry import CPUDispatcher

    from sim import _fcu_kernels
    from sim.world import _raycast

    out = {}
    for module in (_fcu_kernels, _raycast):
        for name, value in vars(module).items():
            if isinstance(value, CPUDispatcher):
                out[f"{module.__name__}.{name}"] = value
    return out


def _overloads(dispatchers: dict[str, object]) -> dict[str, int]:
    return {name: len(d.overloads) for name, d in dispatchers.items()}  # type: ignore[attr-defined]


def main(argv: list[str]) -> int:
    mission_arg, bundle_arg, log_dir = argv[0], argv[1], Path(argv[2])
    dispatchers = _dispatchers()
    if "--skip-sitl-warm-up" in argv:
        import sim.sitl.runner

        sim.sitl.runner.warm_up_flight_kernels = lambda: 0.0

    from bridge.depth_source import RenderedDepthSource
    from bridge.mission_log import MissionLog
    from bridge.runtime import PolicyRuntime, bundle_camera, load_policy
    from bridge.sequence import MissionFlight
    from sim.sitl.runner import LockstepConfig, SitlConfig, SitlServer
    from sim.world.mission import load_mission, resolve_mission_path

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = int(s.getsockname()[1])
    mission = load_mission(mission_arg)
    bundle = load_policy(bundle_arg)
    runtime = PolicyRuntime(bundle, mission, bundle_camera(bundle))
    depth = RenderedDepthSource(mission, runtime.camera)
    log = MissionLog(log_dir)
    log.start_policy_log({"probe": True}, runtime.spec.depth_shape)
    flight = MissionFlight(f"udpin:127.0.0.1:{port}", mission, runtime, depth, log)
    server = SitlServer(SitlConfig(mission=str(resolve_mission_path(mission_arg)), speed=math.inf,
                                   lockstep=LockstepConfig(), offboard_local_port=0, offboard_remote_port=port,
                                   gcs_local_port=None))
    before = _overloads(dispatchers)
    flight.open_link()
    server.start()
    try:
        result = flight.run()
    finally:
        server.stop()
        log.close()
    after = _overloads(dispatchers)
    gained = sorted(name for name in after if after[name] > before[name])
    print(json.dumps({"outcome": result.outcome, "reason": result.reason, "steps": result.steps,
                      "final_state": result.final_state, "loaded_in_flight": gained,
                      "ready_before_flight": sum(1 for n in before.values() if n > 0)}))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
