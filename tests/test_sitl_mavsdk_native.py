"""The native MAVSDK-Python binding (PyPI `mavsdk` 4.x, `mavsdk.asyncio`) flies `python -m sim.sitl`.

`mavsdk` 4.x calls the MAVSDK C++ library in this process through its C wrapper (`libcmavsdk.so`): no
`mavsdk_server`, no gRPC. This proves that a user's app written against today's `pip install mavsdk`
flies the SITL as it would fly PX4 SITL: it discovers the autopilot on the offboard-API link, sees it
healthy (global position, home, armable), arms, takes off to MIS_TAKEOFF_ALT and holds, flies an
offboard NED velocity setpoint (1 m/s east) and really moves east (its own telemetry and the SITL's
ground truth agree), stops offboard back into Hold, lands and sees the vehicle disarm by itself.

The flight reads like MAVSDK's examples (`py/mavsdk/examples/asyncio/` in the MAVSDK repository): a
checklist of `-- step` lines, which pytest shows on a failure, so the log says how far the vehicle got.
Real parts only: the SITL is a child process in real time (MAVSDK's timeouts are wall-clock), the link is
UDP on 127.0.0.1 with free ports. Every wait is bounded; the whole flight is cut at FLIGHT_TIMEOUT_S.
The gRPC wrapper (`mavsdk_grpc`) flies the same SITL in tests/test_sitl_mavsdk.py.
"""

from __future__ import annotations

import asyncio
import math
from pathlib import Path
from typing import Any

import pytest

# A test requirement (pip install 'mavsdk>=4'): missing, this test fails instead of skipping.
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync, VelocityNedYaw
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync
from mavsdk_streams import first_item
from sitl_fixtures import free_udp_port, write_empty_mission

from sim.sitl.runner import SitlProcess
from sim.world.truth_log import read_truth_log

FLIGHT_TIMEOUT_S = 80.0
TAKEOFF_ALT_M = 2.5  # MIS_TAKEOFF_ALT's default (sim/autopilot/params.py), what action.takeoff() climbs to
CRUISE_EAST_MPS = 1.0
CRUISE_S = 4.0


async def _fly(sitl_remote_port: int, log: list[str]) -> dict[str, Any]:
    configuration = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(configuration) as mavsdk:
        log.append(f"MAVSDK {await mavsdk.version()}")
        await mavsdk.add_any_connection(f"udpin://127.0.0.1:{sitl_remote_port}")

        print("-- Waiting for the drone to connect")
        drone = await mavsdk.first_autopilot(timeout_s=20.0)
        assert drone is not None, "MAVSDK: no autopilot discovered within 20 s"
        assert await drone.is_connected()
        action, telemetry, offboard = ActionAsync(drone), TelemetryAsync(drone), OffboardAsync(drone)

        print("-- Waiting for global position, home position and armable")
        await first_item(telemetry.subscribe_health(),
                     lambda h: h.is_global_position_ok and h.is_home_position_ok and h.is_armable, 30, "health")
        takeoff_alt = await action.get_takeoff_altitude()

        print("-- Arming")
        await action.arm()
        await first_item(telemetry.subscribe_armed(), lambda armed: armed, 5, "armed")

        print("-- Taking off")
        await action.takeoff()
        await first_item(telemetry.subscribe_position(), lambda p: p.relative_altitude_m > takeoff_alt - 0.3, 20,
                     "take-off altitude")
        await first_item(telemetry.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD, 15, "HOLD after take-off")

        print("-- Setting the initial setpoint")
        await offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))

        print("-- Starting offboard")
        await offboard.start()
        await first_item(telemetry.subscribe_flight_mode(), lambda m: m == FlightMode.OFFBOARD, 5, "OFFBOARD")
        start = await first_item(telemetry.subscribe_position_velocity_ned(), lambda _: True, 5, "position")

        print(f"-- Flying {CRUISE_EAST_MPS} m/s east for {CRUISE_S} s")
        await offboard.set_velocity_ned(VelocityNedYaw(0.0, CRUISE_EAST_MPS, 0.0, 0.0))
        await asyncio.sleep(CRUISE_S)
        cruise = await first_item(telemetry.subscribe_position_velocity_ned(), lambda _: True, 5, "position")

        print("-- Braking")
        await offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
        await asyncio.sleep(1.0)

        print("-- Stopping offboard")
        await offboard.stop()
        await first_item(telemetry.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD, 5, "HOLD after offboard")

        print("-- Landing")
        await action.land()
        await first_item(telemetry.subscribe_in_air(), lambda in_air: not in_air, 30, "touchdown")
        await first_item(telemetry.subscribe_armed(), lambda armed: not armed, 15, "auto-disarm")
        print("-- Landed and disarmed")
        return {
            "takeoff_alt_m": takeoff_alt,
            "moved_north_m": cruise.position.north_m - start.position.north_m,
            "moved_east_m": cruise.position.east_m - start.position.east_m,
            "cruise_ve_mps": cruise.velocity.east_m_s,
            "altitude_m": -cruise.position.down_m,
            "east_m": cruise.position.east_m,
        }


def test_native_mavsdk_flies_offboard_velocity_and_lands(tmp_path: Path) -> None:
    mission = write_empty_mission(tmp_path)
    remote = free_udp_port()
    log_dir = tmp_path / "truth"
    args = ["--mission", str(mission), "--speed", "1", "--seed", "5", "--log", str(log_dir),
            "--offboard-port", str(free_udp_port()), "--offboard-remote-port", str(remote),
            "--gcs-port", str(free_udp_port()), "--gcs-remote-port", str(free_udp_port())]
    log: list[str] = []
    with SitlProcess(args) as sitl:
        result = asyncio.run(asyncio.wait_for(_fly(remote, log), FLIGHT_TIMEOUT_S))
        code = sitl.stop()
    out = "".join(sitl.output)
    assert code == 0, out
    assert log[0].startswith("MAVSDK v4"), log
    assert result["takeoff_alt_m"] == pytest.approx(TAKEOFF_ALT_M), result
    # 1 m/s east for 4 s after a short acceleration: 3..4.5 m east, little north, at take-off altitude.
    assert 2.8 < result["moved_east_m"] < 4.6, result
    assert abs(result["moved_north_m"]) < 0.5, result
    assert result["cruise_ve_mps"] == pytest.approx(CRUISE_EAST_MPS, abs=0.25), result
    assert result["altitude_m"] == pytest.approx(TAKEOFF_ALT_M, abs=0.5), result
    # The ground truth agrees: it climbed to the take-off altitude, went east, came down and disarmed.
    (log_path,) = log_dir.glob("*.csv")
    truth = read_truth_log(log_path)
    assert truth.armed.any() and not truth.armed[-1] and not truth.crashed.any()
    assert -truth.position_ned_m[:, 2].min() == pytest.approx(TAKEOFF_ALT_M, abs=0.4)
    assert -truth.position_ned_m[-1, 2] < 0.3
    assert truth.position_ned_m[-1, 1] - truth.position_ned_m[0, 1] > 2.8
    assert math.isclose(truth.position_ned_m[-1, 1], result["east_m"], abs_tol=1.5)
