"""Stock MAVSDK-Python's gRPC wrapper (`mavsdk_grpc`) flies `python -m sim.sitl` (the `snakefly sitl` command line).

The client is PyPI `mavsdk-grpc` 4.x, imported as `mavsdk_grpc`: the gRPC generation of MAVSDK-Python
(called `mavsdk` up to 3.x), which ships `mavsdk_server`, the C++ MAVSDK core, and talks to it over gRPC,
so this test runs the real MAVSDK C++ implementation that ground tools and companion computers use, as
a separate process with its own UDP socket. The native binding (PyPI `mavsdk` 4.x, no `mavsdk_server`)
flies the same SITL in tests/test_sitl_mavsdk_native.py. The SITL runs in real time: MAVSDK's timeouts
are wall-clock timeouts.

The flight: connect, wait for health (global position, home position, armable), check the parameter
protocol (MIS_TAKEOFF_ALT, the INT32 COM_OBL_RC_ACT) and the mission-protocol minimum (an empty plan
downloads, an upload is refused as UNSUPPORTED), arm, take off, start offboard, fly 1 m/s north (and read
`telemetry.odometry()` and `telemetry.altitude()`, which MAVSDK fills from ODOMETRY and ALTITUDE), stop
offboard (hold), `action.goto_location` 3 m east (MAV_CMD_DO_REPOSITION), land and see the vehicle
disarm by itself.
"""

from __future__ import annotations

import asyncio
import math
from pathlib import Path
from typing import Any

import pytest

# A test requirement (pip install 'mavsdk-grpc>=4'): missing, this test fails instead of skipping.
from mavsdk_grpc import System
from mavsdk_grpc.mission_raw import MissionItem, MissionRawError, MissionRawResult
from mavsdk_grpc.offboard import VelocityNedYaw
from mavsdk_grpc.telemetry import FlightMode
from mavsdk_streams import first_item
from sitl_fixtures import free_tcp_port, free_udp_port, write_empty_mission

from sim.sitl.runner import SitlProcess
from sim.world.frames import GeodeticPoint, ned_to_geodetic
from sim.world.truth_log import read_truth_log

# mavsdk_grpc 4.0.5 finds mavsdk_server with importlib.resources.path(), deprecated in Python 3.11: not ours.
pytestmark = pytest.mark.filterwarnings("ignore:path is deprecated:DeprecationWarning")

FLIGHT_TIMEOUT_S = 80.0
CRUISE_NORTH_MPS = 1.0
CRUISE_S = 4.0
GOTO_EAST_M = 3.0
MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, MAV_CMD_NAV_WAYPOINT = 6, 16


async def _fly(drone: System, sitl_remote_port: int) -> dict[str, float]:
    print("-- Waiting for the drone to connect")
    await drone.connect(system_address=f"udpin://127.0.0.1:{sitl_remote_port}")
    await first_item(drone.core.connection_state(), lambda s: s.is_connected, 20, "connection")

    print("-- Waiting for global position, home position and armable")
    await first_item(drone.telemetry.health(),
                 lambda h: h.is_global_position_ok and h.is_home_position_ok and h.is_armable, 30, "health")

    print("-- Parameters: a float read, write, read back; an INT32 read (bytewise encoding)")
    assert await drone.param.get_param_float("MIS_TAKEOFF_ALT") == pytest.approx(2.5)
    await drone.param.set_param_float("MIS_TAKEOFF_ALT", 3.0)
    assert await drone.param.get_param_float("MIS_TAKEOFF_ALT") == pytest.approx(3.0)
    assert await drone.param.get_param_int("COM_OBL_RC_ACT") == 0  # PX4's default: Position mode

    print("-- Mission protocol: the (empty) plan downloads; an upload is refused at once, not timed out")
    home = await first_item(drone.telemetry.home(), lambda _: True, 5, "home")
    assert await drone.mission_raw.download_mission() == []
    waypoint = MissionItem(0, MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, MAV_CMD_NAV_WAYPOINT, 1, 1, 0.0, 0.0, 0.0,
                           math.nan, round(home.latitude_deg * 1e7), round(home.longitude_deg * 1e7), 3.0, 0)
    with pytest.raises(MissionRawError) as refused:
        await drone.mission_raw.upload_mission([waypoint])
    upload_result = refused.value._result.result

    print("-- Arming")
    await drone.action.arm()

    print("-- Taking off")
    await drone.action.takeoff()
    await first_item(drone.telemetry.position(), lambda p: p.relative_altitude_m > 2.7, 20, "take-off altitude")
    await first_item(drone.telemetry.flight_mode(), lambda m: m == FlightMode.HOLD, 15, "HOLD after take-off")

    print("-- Setting the initial setpoint")
    await drone.offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))

    print("-- Starting offboard")
    await drone.offboard.start()
    await first_item(drone.telemetry.flight_mode(), lambda m: m == FlightMode.OFFBOARD, 5, "OFFBOARD")
    start = await first_item(drone.telemetry.position_velocity_ned(), lambda _: True, 5, "position")

    print(f"-- Flying {CRUISE_NORTH_MPS} m/s north for {CRUISE_S} s")
    await drone.offboard.set_velocity_ned(VelocityNedYaw(CRUISE_NORTH_MPS, 0.0, 0.0, 0.0))
    await asyncio.sleep(CRUISE_S)
    cruise = await first_item(drone.telemetry.position_velocity_ned(), lambda _: True, 5, "position")
    print("-- Odometry and altitude (ODOMETRY, ALTITUDE)")
    odometry = await first_item(drone.telemetry.odometry(), lambda _: True, 5, "odometry")
    altitude = await first_item(drone.telemetry.altitude(), lambda _: True, 5, "altitude")

    print("-- Braking")
    await drone.offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
    await asyncio.sleep(1.0)

    print("-- Stopping offboard")
    await drone.offboard.stop()
    await first_item(drone.telemetry.flight_mode(), lambda m: m == FlightMode.HOLD, 5, "HOLD after offboard")

    print(f"-- Going to {GOTO_EAST_M} m east (action.goto_location: MAV_CMD_DO_REPOSITION), same altitude")
    here = await first_item(drone.telemetry.position_velocity_ned(), lambda _: True, 5, "position")
    target_ned = (here.position.north_m, here.position.east_m + GOTO_EAST_M, here.position.down_m)
    target = ned_to_geodetic(target_ned, GeodeticPoint(home.latitude_deg, home.longitude_deg, home.absolute_altitude_m))
    await drone.action.goto_location(target.lat_deg, target.lon_deg, target.alt_m, 0.0)

    def arrived(pv: Any) -> bool:
        p = pv.position
        return math.dist((p.north_m, p.east_m, p.down_m), target_ned) < 0.3 and abs(pv.velocity.east_m_s) < 0.2

    await first_item(drone.telemetry.position_velocity_ned(), arrived, 15, "goto_location target")
    goto_mode = await first_item(drone.telemetry.flight_mode(), lambda _: True, 5, "flight mode")

    print("-- Landing")
    await drone.action.land()
    await first_item(drone.telemetry.in_air(), lambda in_air: not in_air, 30, "touchdown")
    await first_item(drone.telemetry.armed(), lambda armed: not armed, 15, "auto-disarm")
    print("-- Landed and disarmed")
    return {
        "moved_north_m": cruise.position.north_m - start.position.north_m,
        "moved_east_m": cruise.position.east_m - start.position.east_m,
        "cruise_vn_mps": cruise.velocity.north_m_s,
        "altitude_m": -cruise.position.down_m,
        "cruise_ned": (cruise.position.north_m, cruise.position.east_m, cruise.position.down_m),
        "odometry": odometry,
        "altitude": altitude,
        "home_amsl_m": home.absolute_altitude_m,
        "upload_result": upload_result,
        "goto_mode": goto_mode,
    }


def test_mavsdk_grpc_flies_the_sitl_command_line(tmp_path: Path) -> None:
    mission = write_empty_mission(tmp_path)
    remote = free_udp_port()
    log_dir = tmp_path / "truth"
    args = ["--mission", str(mission), "--speed", "1", "--seed", "3", "--log", str(log_dir),
            "--offboard-port", str(free_udp_port()), "--offboard-remote-port", str(remote),
            "--gcs-port", str(free_udp_port()), "--gcs-remote-port", str(free_udp_port())]
    drone = System(port=free_tcp_port())
    with SitlProcess(args) as sitl:
        try:
            result = asyncio.run(asyncio.wait_for(_fly(drone, remote), FLIGHT_TIMEOUT_S))
        finally:
            drone._stop_mavsdk_server()  # mavsdk_grpc has no public close; this is what its __del__ calls
        code = sitl.stop()
    out = "".join(sitl.output)
    assert code == 0, out
    assert "stopped at t =" in out, out
    # 1 m/s for 4 s after a short acceleration: 3..4.5 m north, little sideways.
    assert 2.8 < result["moved_north_m"] < 4.6, result
    assert abs(result["moved_east_m"]) < 0.5, result
    assert result["cruise_vn_mps"] == pytest.approx(CRUISE_NORTH_MPS, abs=0.25), result
    assert result["altitude_m"] == pytest.approx(3.0, abs=0.5), result
    # MAVSDK's odometry: position and velocity in the local NED frame (ODOMETRY's frame_id and child_frame_id,
    # MAV_FRAME_LOCAL_NED as PX4 sends them; MAVSDK's MavFrame has no value for it: UNDEF), a unit quaternion.
    odo, alt = result["odometry"], result["altitude"]
    p, v = odo.position_body, odo.velocity_body
    assert math.dist((p.x_m, p.y_m, p.z_m), result["cruise_ned"]) < 0.5, (odo, result["cruise_ned"])
    assert v.x_m_s == pytest.approx(CRUISE_NORTH_MPS, abs=0.25) and abs(v.y_m_s) < 0.25 and abs(v.z_m_s) < 0.25, odo
    assert math.hypot(odo.q.w, odo.q.x, odo.q.y, odo.q.z) == pytest.approx(1.0, abs=1e-4), odo
    assert odo.pose_covariance.covariance_matrix[0] > 0.0, odo
    # MAVSDK's altitude: the local and relative altitude of the estimate, AMSL = home + local, the barometer's.
    assert alt.altitude_local_m == pytest.approx(-result["cruise_ned"][2], abs=0.3), alt
    assert alt.altitude_relative_m == pytest.approx(alt.altitude_local_m), alt
    assert alt.altitude_amsl_m == pytest.approx(result["home_amsl_m"] + alt.altitude_local_m, abs=0.01), alt
    assert abs(alt.altitude_monotonic_m - alt.altitude_amsl_m) < 1.0 and math.isnan(alt.bottom_clearance_m), alt
    assert result["upload_result"] == MissionRawResult.Result.UNSUPPORTED, result
    assert result["goto_mode"] == FlightMode.HOLD, result
    # The command line closed a complete ground-truth log of the flight.
    (log_path,) = log_dir.glob("*.csv")
    truth = read_truth_log(log_path)
    assert truth.armed.any() and not truth.armed[-1] and not truth.crashed.any()
    assert -truth.position_ned_m[:, 2].min() == pytest.approx(3.0, abs=0.4)
