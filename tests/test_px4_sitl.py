"""Real PX4 SITL (v1.16.1) flies snakefly's vehicle: `snakefly sitl --autopilot px4` (sim/px4, docs/px4.md).

PX4's own binary runs on snakefly's JSBSim vehicle and sensor models through PX4's simulator link (TCP
4560 + instance, lockstep); the clients speak to PX4's own MAVLink ports. The tests prove that PX4 boots on
snakefly's sensors with a healthy estimator and passes preflight, that the stock MAVSDK client flies it
(arm, take-off, offboard velocity, land, disarm), and that real PX4 leaves offboard within COM_OF_LOSS_T
+ 0.2 s of PX4 time when the setpoint stream stops.

The PX4 build: $SNAKEFLY_PX4_DIR if set, else the archive in ../shared/px4 (unpacked once per session into
a temporary folder). Without either the tests skip, saying what is missing. Every SITL (and with it PX4) is
a child process stopped in the fixture's teardown; PX4 also dies with its parent (PR_SET_PDEATHSIG), and
the teardown checks that its pid is gone.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import re
import signal
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from sitl_fixtures import WireClient, mavlink2, write_empty_mission

from sim.errors import UserInputError
from sim.mavlink.px4 import PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD, PX4_SUB_AUTO_LOITER
from sim.px4.build import PX4_DIR_ENV, Px4Build, find_px4_build, unpack_px4_archive
from sim.px4.process import free_instance, px4_ports
from sim.px4.simulator import Px4SimConfig, px4_vehicle_params
from sim.sitl.runner import SitlProcess
from sim.world.truth_log import read_truth_log

M = mavlink2
REPO = Path(__file__).resolve().parents[1]
PX4_ARCHIVE = REPO.parent / "shared" / "px4" / "px4-sitl-v1.16.1.tar.gz"
PX4_OFFBOARD = (PX4_MAIN_OFFBOARD, 0)
PX4_HOLD = (PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER)


@pytest.fixture(scope="session")
def px4_build(tmp_path_factory: pytest.TempPathFactory) -> Px4Build:
    """The PX4 SITL build the tests fly (skip, naming what is missing, without one)."""
    if os.environ.get(PX4_DIR_ENV):
        try:
            return find_px4_build(None)
        except UserInputError as exc:
            pytest.skip(f"{PX4_DIR_ENV} is set but unusable: {exc}")
    if not PX4_ARCHIVE.is_file():
        pytest.skip(f"no PX4 SITL build: set {PX4_DIR_ENV} to one (bin/px4, etc/) or put the archive at {PX4_ARCHIVE}")
    return unpack_px4_archive(PX4_ARCHIVE, tmp_path_factory.mktemp("px4"))


class Px4Sitl:
    """`python -m sim.sitl --autopilot px4` on a free PX4 instance, with its ports and the truth log folder."""

    def __init__(self, build: Px4Build, tmp_path: Path, *extra: str, speed: str = "2") -> None:
        self.instance = free_instance(1)  # instance 0 is what a user runs by hand
        self.ports = px4_ports(self.instance)
        self.system_id = self.instance + 1  # PX4's MAV_SYS_ID of an instance
        self.log_dir = tmp_path / "truth"
        mission = write_empty_mission(tmp_path)
        self.process = SitlProcess(["--autopilot", "px4", "--px4", str(build.root), "--px4-instance",
                                    str(self.instance), "--mission", str(mission), "--seed", "3",
                                    "--speed", speed, "--log", str(self.log_dir), *extra],
                                   startup_timeout_s=60.0)
        self.px4_pid: int | None = None

    def start(self) -> Px4Sitl:
        try:
            self.process.start()
        finally:
            found = re.search(r"PX4 pid (\d+) connected", self.output)
            self.px4_pid = int(found.group(1)) if found else None
        return self

    @property
    def output(self) -> str:
        return "".join(self.process.output)

    def stop(self) -> int:
        code = self.process.stop()
        if self.px4_pid is not None:
            deadline = time.monotonic() + 10.0
            while _alive(self.px4_pid) and time.monotonic() < deadline:
                time.sleep(0.1)
            if _alive(self.px4_pid):  # the SITL did not stop its PX4: end it (and fail)
                with contextlib.suppress(ProcessLookupError):
                    os.kill(self.px4_pid, signal.SIGKILL)
                raise AssertionError(f"PX4 (pid {self.px4_pid}) outlived its SITL")
        return code

    def truth(self) -> Any:
        (path,) = self.log_dir.glob("*.csv")
        return read_truth_log(path)


def _alive(pid: int) -> bool:
    """Whether process `pid` (a child of a child: not reaped by us) still runs (zombies count as gone)."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


@pytest.fixture
def px4_sitl(px4_build: Px4Build, tmp_path: Path, request: pytest.FixtureRequest) -> Iterator[Px4Sitl]:
    """A running SITL with real PX4; stopped (PX4 with it) whatever the test did."""
    extra = getattr(request, "param", ())
    sitl = Px4Sitl(px4_build, tmp_path, *extra)
    try:
        yield sitl.start()
    finally:
        sitl.stop()


def _client(sitl: Px4Sitl) -> WireClient:
    return WireClient(sitl.ports["offboard_remote"])


def _gcs_heartbeat(c: WireClient) -> None:
    c.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE)


def _wait_healthy(c: WireClient, sitl: Px4Sitl, timeout_s: float = 60.0) -> Any:
    """Wait for PX4's SYS_STATUS to say pre-arm checks pass with GPS and the estimator healthy."""
    need = M.MAV_SYS_STATUS_PREARM_CHECK | M.MAV_SYS_STATUS_SENSOR_GPS | M.MAV_SYS_STATUS_AHRS \
        | M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL | M.MAV_SYS_STATUS_SENSOR_3D_MAG \
        | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    next_hb = 0.0

    def healthy(m: Any) -> bool:
        nonlocal next_hb
        if time.monotonic() > next_hb:
            _gcs_heartbeat(c)
            next_hb = time.monotonic() + 1.0
        return m.get_type() == "SYS_STATUS" and m.get_srcSystem() == sitl.system_id \
            and (m.onboard_control_sensors_health & need) == need

    return c.wait_for(healthy, timeout_s, "SYS_STATUS with pre-arm checks, GPS, AHRS and sensors healthy")


def test_px4_build_is_found_or_refused_clearly(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(PX4_DIR_ENV, raising=False)
    with pytest.raises(UserInputError, match="SNAKEFLY_PX4_DIR"):
        find_px4_build(None)
    with pytest.raises(UserInputError, match=r"bin/px4 is missing"):
        find_px4_build(tmp_path)
    with pytest.raises(UserInputError, match="real PX4 needs noisy sensors"):
        Px4SimConfig(noise_scale=0.0)
    from sim.sitl.cli import main as sitl_main

    assert sitl_main(["--autopilot", "px4", "--px4", str(tmp_path), "--duration", "1"]) == 2
    assert sitl_main(["--autopilot", "px4", "--px4", str(tmp_path), "--lockstep"]) == 2


def test_px4_control_allocation_is_snakeflys_vehicle() -> None:
    p = px4_vehicle_params()
    arm = 0.2275 / math.sqrt(2.0)
    # PX4's quad X order (front right, rear left, front left, rear right; CCW, CCW, CW, CW) is snakefly's.
    assert [p[f"CA_ROTOR{i}_P{a}"] for i in range(4) for a in "XY"] == pytest.approx(
        [arm, arm, -arm, -arm, arm, -arm, -arm, arm], abs=1e-6)
    assert [p[f"CA_ROTOR{i}_KM"] for i in range(4)] == pytest.approx([0.013294, 0.013294, -0.013294, -0.013294],
                                                                      abs=1e-6)
    assert p["COM_RC_IN_MODE"] == 4 and p["MPC_THR_HOVER"] == pytest.approx(0.587, abs=1e-3)
    # snakefly's airframe tuning, from the built-in autopilot's own defaults (one source).
    from sim.autopilot.params import ParameterStore

    store = ParameterStore()
    assert p["MPC_XY_VEL_P_ACC"] == store.get("MPC_XY_VEL_P_ACC") == 2.5
    assert p["MPC_XY_VEL_I_ACC"] == store.get("MPC_XY_VEL_I_ACC") == 0.3


@pytest.mark.parametrize("px4_sitl", [("--speed", "max")], indirect=True)
def test_real_px4_boots_on_snakefly_sensors_is_healthy_and_arms(px4_sitl: Px4Sitl) -> None:
    c = _client(px4_sitl)
    try:
        hb = c.wait_for(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == px4_sitl.system_id, 30,
                        "PX4's HEARTBEAT")
        assert (hb.type, hb.autopilot) == (M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4)
        _wait_healthy(c, px4_sitl)
        ready_s = c.sim_time_s
        est = c.wait_for(lambda m: m.get_type() == "ESTIMATOR_STATUS", 20, "ESTIMATOR_STATUS")
        good = M.ESTIMATOR_ATTITUDE | M.ESTIMATOR_VELOCITY_HORIZ | M.ESTIMATOR_VELOCITY_VERT \
            | M.ESTIMATOR_POS_HORIZ_ABS | M.ESTIMATOR_POS_VERT_ABS
        assert est.flags & good == good, f"EKF2 flags {est.flags:#x}"
        assert not est.flags & (M.ESTIMATOR_GPS_GLITCH | M.ESTIMATOR_ACCEL_ERROR), f"EKF2 flags {est.flags:#x}"
        assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, target_system=px4_sitl.system_id) \
            == M.MAV_RESULT_ACCEPTED
        c.wait_for(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == px4_sitl.system_id
                   and m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED, 10, "armed HEARTBEAT")
        assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0, target_system=px4_sitl.system_id) \
            == M.MAV_RESULT_ACCEPTED
    finally:
        c.close()
    print(f"real PX4: pre-arm checks pass at t = {ready_s:.2f} s (PX4 time)")
    assert ready_s < 20.0
    out = px4_sitl.output
    assert "Ready for takeoff!" in out, out[-3000:]
    assert "Armed by external command" in out
    assert px4_sitl.stop() == 0
    m = re.search(r"PX4 answered (\d+) steps, missed (\d+)", px4_sitl.output)
    assert m is not None and int(m.group(1)) > 1000 and int(m.group(2)) == 0, px4_sitl.output[-2000:]


USER_I_GAIN = 0.35  # a user's --param over snakefly's airframe tuning


def _read_param(c: WireClient, sitl: Px4Sitl, name: str, timeout_s: float = 10.0) -> float:
    """PX4's value of `name` (PARAM_REQUEST_READ by name, asked again every second until PX4 answers)."""
    from sim.mavlink.param_protocol import decode_param_value

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        _gcs_heartbeat(c)
        c.mav.param_request_read_send(sitl.system_id, 1, name.encode("ascii"), -1)
        try:
            m = c.wait_for(lambda m: m.get_type() == "PARAM_VALUE" and m.get_srcSystem() == sitl.system_id
                           and m.param_id.rstrip("\x00") == name, 1.0, f"PARAM_VALUE {name}")
        except AssertionError:
            continue
        return decode_param_value(m.param_value, m.param_type)
    raise AssertionError(f"PX4 did not answer PARAM_REQUEST_READ {name} within {timeout_s} s")


@pytest.mark.parametrize("px4_sitl", [("--speed", "max", "--param", f"MPC_XY_VEL_I_ACC={USER_I_GAIN}")],
                         indirect=True)
def test_real_px4_runs_snakeflys_airframe_tuning_and_a_users_param_overrides_it(px4_sitl: Px4Sitl) -> None:
    """snakefly sets its airframe tuning (the built-in autopilot's gains where they deliberately differ from
    PX4's generic defaults) on the PX4 it starts; read back from the running PX4 over MAVLink."""
    from sim.autopilot.params import PARAM_SPECS, airframe_tuning

    tuning = airframe_tuning()
    assert {"MPC_XY_VEL_P_ACC", "MPC_XY_VEL_I_ACC"} <= set(tuning)
    assert all(s.default != s.px4_default for s in PARAM_SPECS if s.px4_default is not None)
    c = _client(px4_sitl)
    try:
        got = {name: _read_param(c, px4_sitl, name) for name in [*tuning, "MPC_XY_VEL_D_ACC", "CA_ROTOR0_PX"]}
    finally:
        c.close()
    print(f"real PX4's parameters: {got}")
    for name, value in tuning.items():
        want = USER_I_GAIN if name == "MPC_XY_VEL_I_ACC" else value
        assert got[name] == pytest.approx(want, abs=1e-6), (name, got)
    assert got["MPC_XY_VEL_D_ACC"] == pytest.approx(0.2, abs=1e-6)  # PX4's default, the same on both
    assert got["CA_ROTOR0_PX"] == pytest.approx(px4_vehicle_params()["CA_ROTOR0_PX"], abs=1e-6)
    assert f"MPC_XY_VEL_I_ACC={USER_I_GAIN:g}" in px4_sitl.output and "MPC_XY_VEL_P_ACC=2.5" in px4_sitl.output


# ------------------------------------------------------------------------------------------------------
# The stock MAVSDK client (native binding, as tests/test_sitl_mavsdk_native.py flies the built-in autopilot)
# ------------------------------------------------------------------------------------------------------

TAKEOFF_ALT_M = 2.5  # PX4's MIS_TAKEOFF_ALT default
CRUISE_EAST_MPS = 1.0
CRUISE_S = 4.0


async def _mavsdk_flight(port: int) -> dict[str, Any]:
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import OffboardAsync, VelocityNedYaw
    from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync
    from mavsdk_streams import first_item

    configuration = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(configuration) as mavsdk:
        await mavsdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        print("-- Waiting for the drone to connect")
        drone = await mavsdk.first_autopilot(timeout_s=30.0)
        assert drone is not None, "MAVSDK: no autopilot discovered within 30 s"
        action, telemetry, offboard = ActionAsync(drone), TelemetryAsync(drone), OffboardAsync(drone)
        print("-- Waiting for global position, home position and armable")
        await first_item(telemetry.subscribe_health(),
                         lambda h: h.is_global_position_ok and h.is_home_position_ok and h.is_armable, 60, "health")
        takeoff_alt = await action.get_takeoff_altitude()
        print("-- Arming")
        await action.arm()
        await first_item(telemetry.subscribe_armed(), lambda armed: armed, 10, "armed")
        print("-- Taking off")
        await action.takeoff()
        await first_item(telemetry.subscribe_position(), lambda p: p.relative_altitude_m > takeoff_alt - 0.3, 40,
                         "take-off altitude")
        await first_item(telemetry.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD, 20, "HOLD after take-off")
        print("-- Offboard: 1 m/s east")
        await offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
        await offboard.start()
        await first_item(telemetry.subscribe_flight_mode(), lambda m: m == FlightMode.OFFBOARD, 10, "OFFBOARD")
        start = await first_item(telemetry.subscribe_position_velocity_ned(), lambda _: True, 5, "position")
        await offboard.set_velocity_ned(VelocityNedYaw(0.0, CRUISE_EAST_MPS, 0.0, 0.0))
        t0 = await first_item(telemetry.subscribe_odometry(), lambda _: True, 5, "odometry")
        while True:  # CRUISE_S of PX4 time (the SITL may run faster than the wall clock)
            now = await first_item(telemetry.subscribe_odometry(), lambda _: True, 5, "odometry")
            if (now.time_usec - t0.time_usec) * 1e-6 >= CRUISE_S:
                break
            await asyncio.sleep(0.1)
        cruise = await first_item(telemetry.subscribe_position_velocity_ned(), lambda _: True, 5, "position")
        print("-- Braking, stopping offboard")
        await offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
        await asyncio.sleep(0.5)
        await offboard.stop()
        await first_item(telemetry.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD, 10, "HOLD after offboard")
        print("-- Landing")
        await action.land()
        await first_item(telemetry.subscribe_in_air(), lambda in_air: not in_air, 60, "touchdown")
        await first_item(telemetry.subscribe_armed(), lambda armed: not armed, 30, "auto-disarm")
        print("-- Landed and disarmed")
        return {"takeoff_alt_m": takeoff_alt,
                "moved_north_m": cruise.position.north_m - start.position.north_m,
                "moved_east_m": cruise.position.east_m - start.position.east_m,
                "cruise_ve_mps": cruise.velocity.east_m_s, "altitude_m": -cruise.position.down_m}


def test_mavsdk_flies_real_px4_offboard_velocity_and_lands(px4_sitl: Px4Sitl) -> None:
    result = asyncio.run(asyncio.wait_for(_mavsdk_flight(px4_sitl.ports["offboard_remote"]), 240.0))
    assert px4_sitl.stop() == 0, px4_sitl.output[-3000:]
    print(f"MAVSDK on real PX4: {result}")
    assert result["takeoff_alt_m"] == pytest.approx(TAKEOFF_ALT_M), result
    assert 2.8 < result["moved_east_m"] < 4.8, result
    assert abs(result["moved_north_m"]) < 0.5, result
    assert result["cruise_ve_mps"] == pytest.approx(CRUISE_EAST_MPS, abs=0.25), result
    assert result["altitude_m"] == pytest.approx(TAKEOFF_ALT_M, abs=0.5), result
    truth = px4_sitl.truth()  # snakefly's ground truth agrees
    assert truth.armed.any() and not truth.armed[-1] and not truth.crashed.any()
    assert -truth.position_ned_m[:, 2].min() == pytest.approx(TAKEOFF_ALT_M, abs=0.4)
    assert -truth.position_ned_m[-1, 2] < 0.3
    assert truth.position_ned_m[-1, 1] - truth.position_ned_m[0, 1] > 2.8


# ------------------------------------------------------------------------------------------------------
# Offboard loss (pymavlink, measured in PX4 time)
# ------------------------------------------------------------------------------------------------------

COM_OF_LOSS_T_S = 1.0  # PX4's default


def _offboard_loss_delay_s(c: WireClient, sitl: Px4Sitl) -> float:
    """Take off, fly offboard on a 20 Hz (PX4 time) setpoint stream, stop it; the PX4 time until PX4's
    HEARTBEAT leaves OFFBOARD. PX4 sends HEARTBEAT at 1 Hz (and refuses another interval), so the client asks
    for one (MAV_CMD_REQUEST_MESSAGE) every 20 ms of PX4 time, as a ground station polls."""
    sysid = sitl.system_id
    _wait_healthy(c, sitl)
    assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, target_system=sysid) == M.MAV_RESULT_ACCEPTED
    nan = math.nan
    assert c.command(M.MAV_CMD_NAV_TAKEOFF, nan, nan, nan, nan, nan, nan, nan, target_system=sysid) \
        == M.MAV_RESULT_ACCEPTED
    c.wait_for(lambda m: m.get_type() == "LOCAL_POSITION_NED" and m.z < -2.2, 60, "take-off to 2.5 m")

    def hb(m: Any) -> bool:
        return m.get_type() == "HEARTBEAT" and m.get_srcSystem() == sysid and m.get_srcComponent() == 1

    def stream_until(end_s: float, stop: Any = None) -> Any:
        next_s = 0.0
        while c.sim_time_s < end_s:
            if c.sim_time_s >= next_s:
                c.send_velocity_ned(0.0, 0.0, 0.0, target_system=sysid)
                next_s = c.sim_time_s + 0.05
            m = c.poll(0.005)
            if m is not None and stop is not None and stop(m):
                return m
        return None

    stream_until(c.sim_time_s + 0.5)
    c.mav.command_long_send(sysid, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, PX4_MAIN_OFFBOARD, 0, 0, 0, 0, 0)
    assert stream_until(c.sim_time_s + 5.0, lambda m: hb(m) and _mode(m) == PX4_OFFBOARD) is not None, \
        "PX4 did not enter OFFBOARD"
    stream_until(c.sim_time_s + 2.0)
    while c.poll(0.0005) is not None:  # read the backlog: the newest time seen is PX4's time now
        pass
    c.send_velocity_ned(0.0, 0.0, 0.0, target_system=sysid)
    t_last = c.sim_time_s  # PX4 time of the newest message seen when the last setpoint went out
    next_request_s = 0.0
    deadline = time.monotonic() + 30.0
    while True:
        if c.sim_time_s >= next_request_s:
            c.mav.command_long_send(sysid, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, M.MAVLINK_MSG_ID_HEARTBEAT,
                                    0, 0, 0, 0, 0, 0)
            next_request_s = c.sim_time_s + 0.02
        m = c.poll(0.005)
        if m is not None and hb(m) and _mode(m) != PX4_OFFBOARD:
            left = m
            break
        assert time.monotonic() < deadline, "PX4 never left OFFBOARD"
    delay = c.sim_time_s - t_last
    print(f"real PX4 left OFFBOARD for mode {_mode(left)} {delay:.3f} s (PX4 time) after the last setpoint")
    return delay


def _mode(hb: Any) -> tuple[int, int]:
    return (hb.custom_mode >> 16) & 0xFF, (hb.custom_mode >> 24) & 0xFF


def test_real_px4_leaves_offboard_within_com_of_loss_t(px4_sitl: Px4Sitl) -> None:
    c = _client(px4_sitl)
    try:
        delay = _offboard_loss_delay_s(c, px4_sitl)
        texts = list(c.status_texts)
    finally:
        c.close()
    # Setpoint arrival and the mode's HEARTBEAT are seen to within a message period (20 ms) or so.
    assert COM_OF_LOSS_T_S - 0.05 <= delay <= COM_OF_LOSS_T_S + 0.2, delay
    assert any("ffboard" in t or "ailsafe" in t for t in texts) or "ffboard" in px4_sitl.output, texts


# ---------------------------------------------------------------------------------------------------
# The fidelity client script (sim.px4.fidelity): its figures, and a whole run on the built-in autopilot
# ---------------------------------------------------------------------------------------------------


def test_fidelity_step_response_and_hold_error_figures() -> None:
    from sim.px4.fidelity import hold_error, step_response

    # A first-order step 0 -> 2 m/s (tau 0.5 s) that jumps to 2.2 m/s for 0.1 s at 1.5 s: 10-90 % rise = tau ln 9.
    times = [i * 0.01 for i in range(800)]
    values = [2.2 if 1.5 <= t < 1.6 else 2.0 * (1 - math.exp(-t / 0.5)) for t in times]
    fig = step_response(times, values, 0.0, 0.0, 2.0)
    assert fig["rise_s"] == pytest.approx(0.5 * math.log(9), abs=0.02)
    assert fig["delay_s"] == pytest.approx(0.5 * math.log(1 / 0.9), abs=0.02)
    assert fig["overshoot_pct"] == pytest.approx(10.0, abs=0.5)
    assert fig["settling_s"] == pytest.approx(1.59, abs=0.02)  # the bump is the last excursion beyond 5 %
    down = step_response(times, [2.0 - v for v in values], 0.0, 2.0, 0.0)  # the same step downwards
    assert down["rise_s"] == fig["rise_s"] and down["overshoot_pct"] == fig["overshoot_pct"]
    assert step_response(times, [v * 0.9 for v in values], 0.0, 0.0, 2.0)["settling_s"] is None  # never within 5 %
    samples = [(t, 0.3 * math.sin(t), 0.4 * math.sin(t), -0.1 * math.sin(t), 0.0, 0.0, 0.0) for t in times]
    hold = hold_error(samples)
    assert hold["horiz_max_m"] == pytest.approx(0.5, abs=1e-3) and hold["vert_max_m"] == pytest.approx(0.1, abs=1e-3)
    assert 0.3 < hold["horiz_rms_m"] < 0.5 and hold["samples"] == len(times)


def test_fidelity_script_measures_the_builtin_autopilot(capsys: pytest.CaptureFixture[str]) -> None:
    """`python -m sim.px4.fidelity --autopilot builtin` at --speed 4 (about 25 s): every measurement is there."""
    import json

    from sim.px4.fidelity import main

    assert main(["--autopilot", "builtin", "--seed", "5", "--speed", "4"]) == 0
    r = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert r["crash"] is None
    assert r["params"]["MPC_XY_VEL_P_ACC"] == 2.5 and "MPC_ACC_HOR_MAX" not in r["params"]  # not the built-in's
    assert r["params"]["COM_SPOOLUP_TIME"] == 1.0 and r["params"]["MPC_TKO_RAMP_T"] == 3.0
    # PX4 v1.16.1: 4.5-4.6 s to 0.2 m, 8.3-8.9 s to 90 % (docs/px4.md). Hold's trajectory closes the last
    # decimetres at about 0.1 m/s, so a vertical estimate a few centimetres low moves the 90 % by seconds.
    takeoff = r["takeoff"]
    assert 4.0 < takeoff["liftoff_s"] < 5.3 and 7.5 < takeoff["rise_s"] < 12.0, takeoff
    assert takeoff["mode"] == "AUTO.LOITER" and abs(takeoff["alt_m"] - 2.5) < 0.3, takeoff
    step, stop, hover = r["velocity_step"], r["velocity_stop"], r["hover"]
    assert step["offboard"] and stop["offboard"] and hover["offboard"]
    assert 0.3 < step["rise_s"] < 1.5 and step["overshoot_pct"] < 20 and step["settling_s"] < 8, step
    assert 0.3 < stop["rise_s"] < 1.5 and 0.5 < stop["stop_distance_m"] < 2.0, stop
    assert hover["samples"] > 250 and hover["horiz_max_m"] < 1.0 and hover["vert_max_m"] < 0.5, hover
    rates = r["rates_hz"]
    for name, hz in {"HEARTBEAT": 1, "ATTITUDE": 100, "LOCAL_POSITION_NED": 30, "GLOBAL_POSITION_INT": 50,
                     "SYS_STATUS": 5, "EXTENDED_SYS_STATE": 5, "HOME_POSITION": 0.5, "BATTERY_STATUS": 0.5,
                     "ALTITUDE": 10, "VFR_HUD": 10, "ATTITUDE_TARGET": 10, "POSITION_TARGET_LOCAL_NED": 10,
                     "ODOMETRY": 30}.items():
        assert rates[name] == pytest.approx(hz, rel=0.15), (name, rates)
    assert r["offboard_loss"]["mode"] == "POSCTL" and 0.95 < r["offboard_loss"]["loss_s"] < 1.2  # as PX4
    fence = r["geofence"]
    # The built-in's predictive fence (GF_ACTION 2) switches to Hold before the fence line; it stops short
    # of the wall.
    assert fence["reaction"]["by"] == "autopilot" and fence["reaction"]["mode"] == "AUTO.LOITER", fence
    assert fence["reaction"]["dist_m"] > 0 and "Geofence violated" in fence["texts"], fence
    assert fence["wall_clearance_m"] > 0.34 and fence["crash_s"] is None, fence
