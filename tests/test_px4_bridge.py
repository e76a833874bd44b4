"""The bridge flies real PX4 SITL unchanged: `snakefly fly --autopilot px4` (lab/local_flight.py, docs/px4.md).

One short flight (the open corridor of tests/bundles.py, the constant forward actor, PX4 v1.16.1 at twice real
time): the bridge connects to PX4's offboard port on a claimed PX4 instance, waits for health, arms, takes off,
flies to the route start on position setpoints, lets the actor fly, holds and lands. It arrives, and the ground
truth shows the vehicle where the mission frame says: real PX4's local origin is where the vehicle had its first
GPS fix (the route start), not the mission's origin, and the bridge converts through the origin PX4 reports
(HOME_POSITION, GPS_GLOBAL_ORIGIN). The ULog PX4 wrote in that flight replays (`snakefly replay --ulog`) with the
same outcome and metrics close to the flight's own. Without a PX4 build (or pyulog for the replay) the tests
skip, naming what is missing.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from bundles import write_constant_bundle, write_open_mission
from test_px4_sitl import px4_build  # noqa: F401 -- the session's PX4 build (or a skip naming what is missing)

from bridge.mission_log import read_policy_log
from sim.px4.build import Px4Build
from sim.world.frames import ned_to_mission
from sim.world.mission import load_mission
from sim.world.truth_log import read_truth_log

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def px4_flight(px4_build: Px4Build, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:  # noqa: F811
    """One `fly --autopilot px4 --json` of the open corridor: its summary, log dir and mission."""
    tmp = tmp_path_factory.mktemp("px4_bridge")
    mission = write_open_mission(tmp)
    bundle = write_constant_bundle(tmp / "forward.snakefly", (1.0, 0.0))
    log_dir = tmp / "log"
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH", "")) if p)
    proc = subprocess.run([sys.executable, "-m", "lab.cli", "fly", "--json", "--autopilot", "px4", "--px4",
                           str(px4_build.root), "--mission", str(mission), "--policy", str(bundle), "--log-dir",
                           str(log_dir), "--speed", "2", "--seed", "3"],
                          capture_output=True, text=True, cwd=ROOT, env=env, timeout=400)
    output = (log_dir / "sitl_output.txt").read_text(encoding="utf-8") if (log_dir / "sitl_output.txt").exists() \
        else ""
    assert proc.returncode == 0, proc.stderr[-3000:] + "\n" + output[-3000:]
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    return {"summary": summary, "log_dir": log_dir, "mission": mission, "sitl_output": output}


def test_the_bridge_flies_real_px4_to_the_goal_in_the_mission_frame(px4_flight: dict[str, Any]) -> None:
    summary = px4_flight["summary"]
    print(f"real PX4 flight: {summary['bridge']['outcome']}, {summary['bridge']['steps']} steps, arrival "
          f"{summary['arrival_time_s']:.2f} s, acceleration {summary['avg_acceleration_mps2']:.3f}, curvature "
          f"{summary['avg_curvature_per_m']:.3f}, wall {summary['wall_time_s']:.1f} s")
    assert summary["autopilot"] == "px4"
    assert summary["success"] and not summary["collided"]
    assert summary["bridge"]["outcome"] == "arrived"
    assert summary["bridge"]["final_state"] == "landed and disarmed"
    assert "real PX4" in px4_flight["sitl_output"] or "autopilot: real PX4" in px4_flight["sitl_output"]
    # Where the actor took over, the truth is at the mission's route start (not offset by PX4's local origin).
    mission = load_mission(px4_flight["mission"])
    log = read_policy_log(px4_flight["log_dir"])
    (route_start,) = [e for e in log.events if e["event"] == "route_start"]
    truth = read_truth_log(summary["truth_log"])
    i = int(np.searchsorted(truth.t_s, float(route_start["t_vehicle_s"])))
    at_start = ned_to_mission(truth.position_ned_m[i])
    assert np.linalg.norm(at_start - np.array(mission.route.start)) < 0.6, at_start
    # ... and the bridge's estimate agrees with the truth along the route.
    steps = log.steps
    t = np.array([s["t_vehicle_s"] for s in steps])
    estimate = np.array([s["ekf"]["position_ned_m"] for s in steps])
    true = np.stack([np.interp(t, truth.t_s, truth.position_ned_m[:, k]) for k in range(3)], axis=1)
    assert float(np.max(np.linalg.norm(estimate - true, axis=1))) < 0.5


def test_the_ulog_px4_wrote_in_that_flight_replays(px4_flight: dict[str, Any], tmp_path: Path) -> None:
    pytest.importorskip("pyulog", reason="replay --ulog needs pyulog: pip install 'snakefly[px4]'")
    from lab.cli import main as lab_main
    from lab.ulog_replay import find_ulogs, read_ulog

    summary = px4_flight["summary"]
    (ulog,) = find_ulogs(px4_flight["log_dir"])
    assert Path(summary["px4_workdir"]) in ulog.parents
    mission = load_mission(px4_flight["mission"])
    flight = read_ulog(ulog, mission)
    assert flight.segment_kind == "offboard velocity setpoints" and flight.truth is not None
    assert [name for _, name in flight.mode_changes].count("OFFBOARD") == 1
    assert np.linalg.norm(flight.origin_ned_m[:2] - np.array(mission.route.start)[:2] * (1, -1)) < 0.6
    out = tmp_path / "report"
    assert lab_main(["replay", "--ulog", str(ulog), "--mission", str(px4_flight["mission"]), "-o", str(out)]) == 0
    metrics = json.loads((out / "metrics.json").read_text(encoding="utf-8"))["metrics"]
    print(f"ULog replay: {metrics}")
    assert metrics["success"] and not metrics["collided"]
    assert metrics["arrival_time_s"] == pytest.approx(summary["arrival_time_s"], abs=0.3)
    assert metrics["path_length_m"] == pytest.approx(summary["path_length_m"], abs=0.5)
    assert metrics["avg_acceleration_mps2"] == pytest.approx(summary["avg_acceleration_mps2"], rel=0.25, abs=0.05)
    for name in ("top_view.png", "timeseries.png", "ulog_setpoints.png", "report.md"):
        assert (out / name).is_file(), name


# ------------------------------------------------------------------------------------------------------
# Without PX4: the frame conversion, the local flight's PX4 arguments and instance claims
# ------------------------------------------------------------------------------------------------------

def _home_position(enc: Any, home: Any, local: tuple[float, float, float]) -> Any:
    from pymavlink.dialects.v20 import common as mavlink2

    parser = mavlink2.MAVLink(None, 0, 0)
    msg = enc.home_position_encode(round(home.lat_deg * 1e7), round(home.lon_deg * 1e7), round(home.alt_m * 1000),
                                   *local, [1, 0, 0, 0], 0, 0, 0, 0)
    return parser.parse_buffer(msg.pack(enc))[0]


def test_fusion_moves_px4_local_positions_into_the_mission_frame() -> None:
    """PX4's local origin 2 m north of the mission's origin (its first GPS fix at the route start): HOME_POSITION
    (home in geodetic and local coordinates) tells it; LOCAL_POSITION_NED is fused 2 m further north, and a
    position setpoint goes out 2 m further south."""
    from pymavlink.dialects.v20 import common as mavlink2

    from bridge.ekf import TelemetryFusion
    from sim.world.frames import ned_to_geodetic

    mission_home = load_mission("ts1").home.geodetic()
    enc = mavlink2.MAVLink(None, 1, 1)
    origin_ned = np.array([2.0, 0.0, -0.1])  # PX4's origin in the mission frame
    home_local = (0.07, -0.04, -0.01)  # where PX4 armed, in its own frame
    home = ned_to_geodetic(origin_ned + np.array(home_local), mission_home)
    fusion = TelemetryFusion(home=mission_home)
    assert not fusion.origin_known
    # A local position before the origin is known is taken in the mission frame; when the origin then turns out
    # elsewhere, that estimate is dropped (before arming: the bridge waits for HOME_POSITION).
    fusion.handle(mavlink2.MAVLink_local_position_ned_message(1000, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    assert fusion.ekf.initialized
    fusion.handle(_home_position(enc, home, home_local))
    assert fusion.origin_known and fusion.origin_resets == 1 and not fusion.ekf.initialized
    assert fusion.local_offset_ned_m == pytest.approx(origin_ned, abs=0.02)
    fusion.handle(mavlink2.MAVLink_local_position_ned_message(1100, 0.5, 0.0, -3.0, 0.0, 0.0, 0.0))
    assert fusion.ekf.state.position_ned_m == pytest.approx(origin_ned + np.array([0.5, 0.0, -3.0]), abs=0.02)
    assert fusion.to_vehicle_local([2.0, 0.0, -5.0]) == pytest.approx([0.0, 0.0, -4.9], abs=0.02)
    # GPS_GLOBAL_ORIGIN says the same more directly; the estimate is kept (the origin was known).
    origin = ned_to_geodetic(origin_ned, mission_home)
    fusion.handle(mavlink2.MAVLink_gps_global_origin_message(round(origin.lat_deg * 1e7), round(origin.lon_deg * 1e7),
                                                             round(origin.alt_m * 1000), 0))
    assert fusion.origin_resets == 1 and fusion.ekf.initialized
    assert fusion.local_offset_ned_m == pytest.approx(origin_ned, abs=0.02)
    fusion.reset()
    assert not fusion.origin_known and fusion.local_offset_ned_m.tolist() == [0.0, 0.0, 0.0]


def test_fusion_keeps_the_builtin_autopilots_frame_bit_for_bit() -> None:
    """The built-in autopilot's local origin is the mission's home (HOME_POSITION there, x = y = z = 0): the
    offset is exactly zero, so every flight and replay of it is unchanged."""
    from pymavlink.dialects.v20 import common as mavlink2

    from bridge.ekf import TelemetryFusion

    mission_home = load_mission("ts1").home.geodetic()
    fusion = TelemetryFusion(home=mission_home)
    fusion.handle(mavlink2.MAVLink_local_position_ned_message(1000, 1.25, -0.5, -3.0, 0.0, 0.0, 0.0))
    fusion.handle(_home_position(mavlink2.MAVLink(None, 1, 1), mission_home, (0.0, 0.0, 0.0)))
    assert fusion.origin_resets == 0 and fusion.ekf.initialized
    assert np.abs(fusion.local_offset_ned_m).max() < 1e-6
    assert fusion.ekf.state.position_ned_m.tolist() == [1.25, -0.5, -3.0]


def test_local_flight_on_px4_claims_an_instance_and_points_the_bridge_at_it(tmp_path: Path,
                                                                           monkeypatch: pytest.MonkeyPatch) -> None:
    from lab.local_flight import LocalSitlConfig, claim_px4_instance, px4_sitl_arguments
    from sim.errors import UserInputError
    from sim.px4.build import PX4_DIR_ENV

    config = LocalSitlConfig(mission="ts1", log_dir=tmp_path, speed=2.0, seed=4, autopilot="px4", px4_dir="/px4",
                             px4_instance=3, bridge_port=14543)
    assert px4_sitl_arguments(config) == ["--autopilot", "px4", "--px4-instance", "3", "--px4", "/px4", "--mission",
                                          "ts1", "--speed", "2.0", "--seed", "4", "--log", str(tmp_path.resolve())]
    with pytest.raises(UserInputError, match="--speed max"):
        LocalSitlConfig(mission="ts1", log_dir=tmp_path, autopilot="px4")
    with pytest.raises(UserInputError, match="--autopilot"):
        LocalSitlConfig(mission="ts1", log_dir=tmp_path, autopilot="ardupilot")
    first, fd1 = claim_px4_instance(5)
    second, fd2 = claim_px4_instance(5)
    try:
        assert first != second  # a claimed instance is not handed out twice
    finally:
        os.close(fd1)
        os.close(fd2)
    # No build: exit code 2 naming what is missing, before anything starts.
    monkeypatch.delenv(PX4_DIR_ENV, raising=False)
    from lab.cli import main as lab_main

    assert lab_main(["fly", "--autopilot", "px4", "--mission", "ts1", "--policy", "untrained", "--log-dir",
                     str(tmp_path / "log")]) == 2


def test_ulog_collision_radius_is_the_vehicles() -> None:
    from lab.ulog_replay import COLLISION_RADIUS_M
    from sim.vehicle.quadrotor import VehicleConfig

    assert VehicleConfig().collision_radius_m == COLLISION_RADIUS_M


def test_full_pipeline_trials_carry_the_autopilot(tmp_path: Path) -> None:
    from lab.evaluate_full import FullEvalConfig, trial_specs

    config = FullEvalConfig(autopilot="px4", px4_dir="/px4")
    specs = trial_specs({"ts1": "ts1"}, 2, 0, tmp_path / "actor.snakefly", tmp_path, config)
    assert [(s.autopilot, s.px4_dir, s.px4_speed) for s in specs] == [("px4", "/px4", 1.0)] * 2
