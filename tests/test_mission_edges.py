"""The mission check and the vehicle's geofence agree: what `snakefly scene check` accepts, `snakefly fly` flies.

Routes whose start and goal sit right at the allowed room by each wall and the ceiling (1.5 m: the fence's
1 m margin plus the 0.5 m the route needs inside it, sim.world.geofence), and a route 1 m over the floor, are
accepted and flown end to end by the real `snakefly fly` (SITL process, MAVLink on 127.0.0.1, the bridge,
a constant forward ONNX actor); 5 cm closer, the check refuses them, naming the field. A vehicle placed
outside the fence anyway is denied arming by the SITL's pre-arm check, and the bridge reports PX4's reason
rather than a time-out.
"""

from __future__ import annotations

import json
import math
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from bundles import write_constant_bundle

from bridge.depth_source import RenderedDepthSource
from bridge.mission_log import MissionLog
from bridge.runtime import PolicyRuntime, bundle_camera, load_policy
from bridge.sequence import MissionFlight, PreflightError
from sim.autopilot.stack import Autopilot
from sim.sitl.runner import LockstepConfig, SitlConfig, SitlServer
from sim.world.frames import mission_to_ned
from sim.world.mission import MissionError, load_mission, parse_mission

ROOT = Path(__file__).resolve().parent.parent
LENGTH_M, WIDTH_M, HEIGHT_M = 20.0, 8.0, 6.0
EDGE_M = 1.5
"""Room to every wall and the ceiling that the check demands (fence margin 1 m + route clearance 0.5 m)."""

# (name, start, goal) at the edge of what the check allows; trials without jitter, so the start is the start.
EDGE_ROUTES = {
    "start_and_goal_at_the_end_walls": ((EDGE_M, 0.0, 3.0), (LENGTH_M - EDGE_M, 0.0, 3.0)),
    "along_the_left_wall": ((2.0, WIDTH_M / 2 - EDGE_M, 3.0), (16.0, WIDTH_M / 2 - EDGE_M, 3.0)),
    "along_the_right_wall": ((2.0, -WIDTH_M / 2 + EDGE_M, 3.0), (16.0, -WIDTH_M / 2 + EDGE_M, 3.0)),
    "under_the_ceiling": ((2.0, 0.0, HEIGHT_M - EDGE_M), (16.0, 0.0, HEIGHT_M - EDGE_M)),
}


def _mission_yaml(name: str, start: tuple[float, float, float], goal: tuple[float, float, float]) -> str:
    return (f"name: {name}\n"
            f"container: {{length_m: {LENGTH_M}, width_m: {WIDTH_M}, height_m: {HEIGHT_M}}}\n"
            f"route: {{start: {list(start)}, goal: {list(goal)}, goal_radius_m: 1.0}}\n"
            f"obstacles: []\n"
            f"trials: {{count: 1, time_limit_s: 40.0}}\n")


@pytest.fixture(scope="module")
def forward_bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_constant_bundle(tmp_path_factory.mktemp("bundles") / "forward.snakefly", (0.75, 0.0))


LOW_ROUTE = ((2.0, 0.0, 1.0), (16.0, 0.0, 1.0))
"""A route 1 m over the floor: below PX4's MIS_TAKEOFF_ALT (2.5 m), to which the take-off is raised; the bridge
then descends to the start in OFFBOARD."""


@pytest.mark.parametrize("name", [*sorted(EDGE_ROUTES), "low_over_the_floor"])
def test_a_route_at_the_edge_is_accepted_and_flies(name: str, tmp_path: Path, forward_bundle: Path) -> None:
    start, goal = EDGE_ROUTES.get(name, LOW_ROUTE)
    path = tmp_path / f"{name}.yaml"
    path.write_text(_mission_yaml(name, start, goal), encoding="utf-8")
    check = subprocess.run([sys.executable, "-m", "snakefly", "scene", "check", str(path)], capture_output=True,
                           text=True, cwd=ROOT, timeout=120)
    assert check.returncode == 0, check.stderr
    fly = subprocess.run([sys.executable, "-m", "snakefly", "fly", "--json", "--mission", str(path), "--policy",
                          str(forward_bundle), "--log-dir", str(tmp_path / "fly")], capture_output=True, text=True,
                         cwd=ROOT, timeout=180)
    summary = json.loads(fly.stdout.strip().splitlines()[-1])
    assert fly.returncode == 0 and summary["success"], (summary["bridge"], fly.stderr[-2000:])
    assert summary["bridge"]["landed"] and summary["bridge"]["disarmed"]


@pytest.mark.parametrize("name", sorted(EDGE_ROUTES))
@pytest.mark.parametrize("end", ["start", "goal"])
def test_five_centimetres_closer_is_refused_naming_the_field(name: str, end: str) -> None:
    start, goal = EDGE_ROUTES[name]
    point = list(start if end == "start" else goal)
    x, y, z = point
    # Move the point 5 cm towards the nearest wall or the ceiling.
    gaps = {0: (x, -1.0), 1: (WIDTH_M / 2 - abs(y), math.copysign(1.0, y) if y else 1.0), 2: (HEIGHT_M - z, 1.0)}
    if end == "goal":
        gaps[0] = (LENGTH_M - x, 1.0)
    axis = min(gaps, key=lambda a: gaps[a][0])
    point[axis] += 0.05 * gaps[axis][1]
    moved = (tuple(point), goal) if end == "start" else (start, tuple(point))
    with pytest.raises(MissionError, match=rf"route\.{end} = .* leaves 0\.45 m to the vehicle's geofence"):
        parse_mission(_mission_yaml(name, *moved), source=f"{name}.yaml")


def test_arming_outside_the_fence_is_reported_with_px4s_reason(tmp_path: Path, forward_bundle: Path) -> None:
    """A vehicle set down outside the fence (the SITL placed it there: no mission file can): PX4's STATUSTEXT."""
    path = tmp_path / "edge.yaml"
    path.write_text(_mission_yaml("edge", *EDGE_ROUTES["start_and_goal_at_the_end_walls"]), encoding="utf-8")
    mission = load_mission(path)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = int(s.getsockname()[1])
    autopilot = Autopilot(mission, start_ned_m=mission_to_ned((0.6, 0.0, 0.055)))  # 0.4 m outside the fence
    server = SitlServer(SitlConfig(mission=str(path), speed=math.inf, lockstep=LockstepConfig(),
                                   offboard_local_port=0, offboard_remote_port=port, gcs_local_port=None), autopilot)
    bundle = load_policy(str(forward_bundle))
    runtime = PolicyRuntime(bundle, mission, bundle_camera(bundle))
    log = MissionLog(tmp_path / "bridge")
    log.start_policy_log({"test": "arming outside the fence"}, runtime.spec.depth_shape)
    flight = MissionFlight(f"udpin:127.0.0.1:{port}", mission, runtime, RenderedDepthSource(mission, runtime.camera),
                           log)
    flight.open_link()
    server.start()
    try:
        with pytest.raises(PreflightError, match=r"arming denied by the vehicle .*Arming denied: vehicle outside "
                                                 r"geofence"):
            flight.run()
    finally:
        server.stop()
        log.close()
    assert not server.runner.autopilot.armed
