"""snakefly's vehicle and world as PX4 SITL's simulator: PX4's simulator MAVLink interface, in lockstep.

PX4's `simulator_mavlink` module (src/modules/simulation/simulator_mavlink/SimulatorMavlink.cpp) is a TCP
client of 127.0.0.1:4560 + instance, as with jMAVSim and Gazebo Classic. This module is the server:

* to PX4, every physics step of 4 ms: HIL_SENSOR (id 0) from snakefly's sensor models with their noise
  (`sim.vehicle.sensors`): accelerometer (specific force, body FRD, m/s^2) and gyro (rad/s) every step,
  magnetometer (gauss) and barometer (hPa, pressure altitude, temperature) at their 50 Hz, each flagged in
  `fields_updated` only when new. Its `time_usec` is PX4's clock (PX4 time = snakefly's simulated time).
  HIL_GPS at the GPS model's 10 Hz (lat/lon degE7, alt mm AMSL, eph/epv cm, velocities cm/s), and
  HIL_STATE_QUATERNION, the ground truth (PX4 asks for it every 5 ms; it publishes it as its *_groundtruth
  topics and uses it for nothing else).
* from PX4: HIL_ACTUATOR_CONTROLS, one per HIL_SENSOR once PX4 runs, time_usec = the step it answers;
  controls[0..3] are the four motors in [0, 1], mode bit 128 = armed. They become the rotor commands of the
  JSBSim vehicle (`QuadrotorVehicle.set_rotor_commands`, a thrust fraction: PX4's THR_MDL_FAC 0 assumes
  thrust linear in the command, which is what snakefly's rotor model does with it).

Motor order: PX4's quad X (airframe none_iris, CA_ROTOR0..3) is front right, rear left, front left, rear
right, spinning CCW, CCW, CW, CW; snakefly's rotors are in the same order and spin (`ROTOR_X_SIGN`,
`ROTOR_Y_SIGN`, `ROTOR_SPIN`), so controls[i] drives rotor i. The geometry differs (Iris arms, yaw moment
ratio KM 0.05), so snakefly sets PX4's control allocation parameters to its own vehicle (`px4_vehicle_params`):
PX4 then allocates for the vehicle it flies, as an integrator configures PX4 for a new frame. The same
function sets the vehicle's velocity-loop tuning (the built-in autopilot's defaults), as an airframe file would.

Lockstep (as Gazebo's and jMAVSim's plugins do it): send the sensors of step k, wait for PX4's actuator
controls answering step k, apply them, advance physics one step, repeat. Before PX4's first answer (it
boots on the first HIL_SENSOR) the vehicle stands disarmed and steps after a short wait. A step PX4 does not
answer within `answer_timeout_s` of wall time is stepped with the last controls and counted.

The world stays snakefly's: the mission's home and start point, the JSBSim body, collisions and crash
detection (`sim.autopilot.crash`), the truth log. On a crash the rotors stop (the vehicle is wrecked; PX4
learns of it only from its sensors, as a real one would).
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import select
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink2

from sim.errors import UserInputError
from sim.px4.process import SIMULATOR_TCP_PORT, px4_ports
from sim.vehicle.faults import Fault, FaultSchedule

log = logging.getLogger(__name__)

HIL_SENSOR_ACCEL = 0b111
HIL_SENSOR_GYRO = 0b111 << 3
HIL_SENSOR_MAG = 0b111 << 6
HIL_SENSOR_BARO = (1 << 9) | (1 << 11) | (1 << 12)
"""abs_pressure, pressure_alt, temperature (bit 10, diff_pressure, would be an airspeed sensor)."""
ARMED_FLAG = 128
"""HIL_ACTUATOR_CONTROLS.mode bit: PX4 is armed."""
STANDARD_GRAVITY = 9.80665
GPS_COG_UNKNOWN = 65535
BOOT_WAIT_S = 0.05
"""Wall seconds each step waits for PX4 before its first answer (PX4 boots on the first HIL_SENSOR)."""


def px4_vehicle_params(vehicle_config: Any | None = None) -> dict[str, float]:
    """The PX4 parameters that make PX4 fly snakefly's vehicle without RC (applied as PX4_PARAM_*).

    * CA_ROTOR0..3_PX/PY/KM: snakefly's rotor positions (X layout, arm / sqrt 2 from each axis) and drag
      torque per thrust (k_Q / k_T, m), in PX4's and snakefly's common motor order.
    * MPC_THR_HOVER: the vehicle's hover thrust fraction (PX4's hover thrust estimator refines it in flight).
    * COM_RC_IN_MODE 4: no stick input (no RC-loss failsafe, no manual-control arming check), as snakefly's
      built-in autopilot, which has no RC either.
    * snakefly's airframe tuning (`sim.autopilot.params.airframe_tuning`: MPC_XY_VEL_P_ACC 2.5 and
      MPC_XY_VEL_I_ACC 0.3 instead of PX4's generic 1.8 and 0.4), the built-in autopilot's own defaults,
      as an integrator's airframe file sets PX4's gains for a frame.
    """
    from sim._fcu_kernels import ROTOR_SPIN
    from sim.autopilot.params import airframe_tuning
    from sim.vehicle.quadrotor import ROTOR_X_SIGN, ROTOR_Y_SIGN, VehicleConfig

    cfg = vehicle_config or VehicleConfig()
    arm = cfg.arm_projection_m
    params: dict[str, float] = {"CA_ROTOR_COUNT": 4}
    for i in range(4):
        params[f"CA_ROTOR{i}_PX"] = round(ROTOR_X_SIGN[i] * arm, 6)
        params[f"CA_ROTOR{i}_PY"] = round(ROTOR_Y_SIGN[i] * arm, 6)
        params[f"CA_ROTOR{i}_KM"] = round(ROTOR_SPIN[i] * cfg.torque_to_thrust_m, 6)
    params["MPC_THR_HOVER"] = round(cfg.hover_thrust_fraction, 4)
    params["COM_RC_IN_MODE"] = 4
    params.update(airframe_tuning())
    return params


@dataclass(frozen=True)
class Px4SimConfig:
    """What the PX4 simulator takes (`snakefly sitl --autopilot px4`)."""

    mission: str = "train"
    seed: int = 0
    noise_scale: float = 1.0
    """Multiplies every sensor noise level; must be > 0 (PX4 flags bit-identical sensor values as stale)."""
    speed: float = 1.0
    """Simulated seconds per wall second; math.inf = as fast as PX4 and the physics go."""
    instance: int = 0
    log_dir: Path | None = None
    duration_s: float | None = None
    faults: tuple[Fault, ...] = ()
    answer_timeout_s: float = 1.0
    """Wall seconds to wait for PX4's actuator controls of a step before stepping without them."""
    connect_timeout_s: float = 30.0
    host: str = "127.0.0.1"

    def __post_init__(self) -> None:
        if not (self.noise_scale > 0 and math.isfinite(self.noise_scale)):
            raise UserInputError(f"--noise {self.noise_scale:g}: real PX4 needs noisy sensors (it flags constant "
                                 f"values as stale and refuses to arm); give a scale > 0, e.g. --noise 1")
        if not (self.speed > 0):
            raise UserInputError(f"--speed {self.speed}: give a positive factor or max")
        if not 0 <= self.instance <= 9:
            raise UserInputError(f"--px4-instance {self.instance}: give 0..9")


@dataclass
class Px4SimStats:
    """What a run did."""

    steps: int = 0
    answered_steps: int = 0
    unanswered_steps: int = 0
    """Steps after PX4's first answer that PX4 did not answer within `answer_timeout_s`."""
    unanswered_at_s: list[float] = field(default_factory=list)
    """Simulated times of the first ten of them."""
    sim_time_s: float = 0.0
    wall_time_s: float = 0.0
    overruns: int = 0
    first_answer_s: float | None = None
    armed_time_s: float | None = None
    messages: dict[str, int] = field(default_factory=dict)

    @property
    def realtime_factor(self) -> float:
        """Simulated seconds per wall second."""
        return self.sim_time_s / self.wall_time_s if self.wall_time_s > 0 else math.nan


class Px4LinkError(RuntimeError):
    """PX4 went away (closed the simulator link or exited)."""


def _sensor_noise(scale: float) -> Any:
    from sim.vehicle.sensors import SensorNoise

    base = SensorNoise()
    return replace(base, **{f.name: getattr(base, f.name) * scale
                            for f in fields(base) if not f.name.endswith("_time_s")})


StatusCallback = Callable[[float, int, str], None]


class Px4Simulator:
    """The vehicle, its sensors and the world, serving PX4's simulator link. Build it (it binds the TCP
    port), start PX4, `wait_for_px4()`, then `run()`; `request_stop()` from any thread ends the run."""

    def __init__(self, config: Px4SimConfig, status_listener: StatusCallback | None = None) -> None:
        from sim.autopilot.config import AutopilotConfig
        from sim.autopilot.crash import CrashDetector, load_scene
        from sim.vehicle.quadrotor import QuadrotorVehicle
        from sim.vehicle.sensors import SensorSuite
        from sim.world.frames import mission_to_ned
        from sim.world.mission import load_mission

        self.config = config
        self.status_listener = status_listener
        self.mission = load_mission(config.mission)
        sx, sy, _ = self.mission.route.start
        self.vehicle = QuadrotorVehicle(None, mission_to_ned((sx, sy, 0.0)), 0.0)
        self.home = self.mission.home.geodetic()
        self.sensors = SensorSuite(self.vehicle, self.home, int(config.seed), _sensor_noise(config.noise_scale))
        if config.faults:
            self.sensors.set_faults(FaultSchedule(config.faults))
        self._ap_config = AutopilotConfig()
        self.crash_detector = CrashDetector(self._ap_config, load_scene(self.mission))
        self.dt_s = self.vehicle.dt_s
        sc = self.sensors.config
        self._mag_period = max(1, round(1.0 / (sc.mag_rate_hz * self.dt_s)))
        self._baro_period = max(1, round(1.0 / (sc.baro_rate_hz * self.dt_s)))
        self._log_period = max(1, round(1.0 / (self._ap_config.truth_log_rate_hz * self.dt_s)))
        self.truth_log: Any | None = None
        self.truth_log_path: Path | None = None
        if config.log_dir is not None:
            self._open_truth_log(Path(config.log_dir))

        self.stats = Px4SimStats()
        self.controls = np.zeros(4)
        self.armed = False
        self.crashed = False
        self.nav_state = 0
        """PX4's nav_state from its HEARTBEAT on the onboard payload link (0 until one is heard)."""
        self.status_texts: list[tuple[float, int, str]] = []
        self._last_answer_us = -1
        self._step = 0
        self._stop = threading.Event()
        self._mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=51)
        self._mav.robust_parsing = True
        self._conn: socket.socket | None = None
        self._server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.port = SIMULATOR_TCP_PORT + config.instance
        try:
            self._server.bind((config.host, self.port))
        except OSError as exc:
            self._server.close()
            self._close_truth_log()
            raise UserInputError(f"cannot serve PX4's simulator link on TCP {config.host}:{self.port} "
                                 f"({exc.strerror}): another simulator of PX4 instance {config.instance} runs; "
                                 f"stop it or use --px4-instance N") from None
        self._server.listen(1)
        self._monitor = self._open_monitor()
        self._monitor_mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=51)
        self._monitor_mav.robust_parsing = True

    # -- setup ----------------------------------------------------------------------------------------

    def _open_truth_log(self, log_dir: Path) -> None:
        from sim.world.truth_log import TruthLogWriter

        stem = Path(self.config.mission).stem
        path = log_dir / f"{stem}_seed{self.config.seed}_px4_{time.strftime('%Y%m%d-%H%M%S')}.csv"
        try:
            log_dir.mkdir(parents=True, exist_ok=True)
            self.truth_log = TruthLogWriter(path, self._ap_config.truth_log_rate_hz)
        except OSError as exc:
            raise UserInputError(f"--log {log_dir}: cannot write the truth log there ({exc}); give a writable "
                                 f"directory") from None
        self.truth_log_path = path

    def _open_monitor(self) -> socket.socket | None:
        """Listen where PX4's onboard payload link sends (UDP 14030 + instance), without ever speaking on it (so
        PX4 sees no partner): its HEARTBEAT gives the mode for the truth log. Without it (port taken) the truth
        log's nav_state stays 0, nothing else changes."""
        port = px4_ports(self.config.instance)["onboard_remote"]
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.bind(("127.0.0.1", port))
        except OSError as exc:
            s.close()
            log.warning("PX4 monitor: UDP %d is taken (%s); the truth log has no nav_state", port, exc)
            return None
        s.setblocking(False)
        return s

    def wait_for_px4(self, alive: Callable[[], str | None] | None = None) -> None:
        """Accept PX4's connection; `alive()` says why PX4 cannot come (it exited) or None. Raises Px4LinkError."""
        deadline = time.monotonic() + self.config.connect_timeout_s
        self._server.settimeout(0.2)
        while True:
            if self._stop.is_set():
                raise Px4LinkError("stopped before PX4 connected")
            why = alive() if alive is not None else None
            if why is not None:
                raise Px4LinkError(why)
            if time.monotonic() > deadline:
                raise Px4LinkError(f"PX4 did not connect to TCP {self.config.host}:{self.port} within "
                                   f"{self.config.connect_timeout_s:g} s")
            try:
                conn, _ = self._server.accept()
                break
            except TimeoutError:
                continue
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        conn.setblocking(True)
        self._conn = conn

    # -- control --------------------------------------------------------------------------------------

    def request_stop(self) -> None:
        """End `run()` (and `wait_for_px4()`) at the next step; thread- and signal-safe."""
        self._stop.set()

    @property
    def time_s(self) -> float:
        """Simulated time = PX4's clock."""
        return self.vehicle.time_s

    def close(self) -> None:
        """Close the sockets and the truth log; idempotent."""
        for s in (self._conn, self._server, self._monitor):
            if s is not None:
                with contextlib.suppress(OSError):
                    s.close()
        self._conn = None
        self._monitor = None
        self._close_truth_log()

    def _close_truth_log(self) -> None:
        if self.truth_log is not None:
            self.truth_log.close()
            self.truth_log = None

    # -- the loop -------------------------------------------------------------------------------------

    def run(self) -> Px4SimStats:
        """Step in lockstep with PX4 until stopped, `duration_s` or PX4 goes away (Px4LinkError)."""
        if self._conn is None:
            raise RuntimeError("run() before wait_for_px4()")
        cfg = self.config
        v = self.vehicle
        dt = self.dt_s
        real_time = math.isfinite(cfg.speed)
        end_s = math.inf if cfg.duration_s is None else v.time_s + cfg.duration_s
        wall_start = time.monotonic()
        wall_ref, sim_ref = wall_start, v.time_s
        steps = 0
        try:
            if self._step == 0:
                self._physics_step()  # PX4's clock starts at the first step (time 0 means "never" to PX4)
                steps += 1
            while not self._stop.is_set() and v.time_s + 0.5 * dt < end_s:
                if real_time:
                    now = time.monotonic()
                    due = wall_ref + (v.time_s - sim_ref) / cfg.speed
                    if now < due:
                        time.sleep(due - now)
                    elif now - due > 0.25:
                        self.stats.overruns += 1
                        wall_ref, sim_ref = now, v.time_s
                t_us = round(v.time_s * 1e6)
                self._send_step(t_us)
                self._await_answer(t_us)
                if self._step % 10 == 0:
                    self._poll_monitor()
                self._physics_step()
                steps += 1
        finally:
            self.stats.steps += steps
            self.stats.sim_time_s = v.time_s
            self.stats.wall_time_s += time.monotonic() - wall_start
        return self.stats

    def _physics_step(self) -> None:
        v = self.vehicle
        v.set_rotor_commands(self.controls if (self.armed and not self.crashed) else (0.0, 0.0, 0.0, 0.0))
        v.step()
        self.sensors.update(self.armed)
        self._step += 1
        if not self.crashed:
            crash = self.crash_detector.check(v)
            if crash is not None:
                self.crashed = True
                self._say(2, f"Crash detected: {crash.detail}")
                self._log_row(crash.event.split(" ")[0])
        if self._step % self._log_period == 0:
            self._log_row("")

    def _log_row(self, event: str) -> None:
        if self.truth_log is None:
            return
        v = self.vehicle
        self.truth_log.write(v.time_s, (v.px_m, v.py_m, v.pz_m), (v.vx_mps, v.vy_mps, v.vz_mps),
                             v.acceleration_ned(), v.quaternion_wxyz(), v.rotor_commands, self.nav_state,
                             self.armed, self.crashed, event)

    def _say(self, severity: int, text: str) -> None:
        self.status_texts.append((self.time_s, severity, text))
        if self.status_listener is not None:
            self.status_listener(self.time_s, severity, text)

    # -- to PX4 ---------------------------------------------------------------------------------------

    def _send_step(self, t_us: int) -> None:
        """HIL_SENSOR (and HIL_GPS when a fix is new, HIL_STATE_QUATERNION) of the current state."""
        s = self.sensors
        mav = self._mav
        acc = s.accel
        gyro = s.gyro
        mag = s.mag
        flags = HIL_SENSOR_ACCEL | HIL_SENSOR_GYRO
        if self._step % self._mag_period == 0:
            flags |= HIL_SENSOR_MAG
        if self._step % self._baro_period == 0:
            flags |= HIL_SENSOR_BARO
        temp = s.config.temperature_degc
        out = [mavlink2.MAVLink_hil_sensor_message(
            t_us, acc[0], acc[1], acc[2], gyro[0], gyro[1], gyro[2], mag[0], mag[1], mag[2],
            s.pressure_hpa, 0.0, s.pressure_altitude_m, temp, flags, 0).pack(mav)]
        if s.gps_updated and s.gps is not None:
            out.append(self._gps_message(t_us).pack(mav))
        out.append(self._truth_message(t_us).pack(mav))
        assert self._conn is not None
        try:
            self._conn.sendall(b"".join(out))
        except OSError as exc:
            raise Px4LinkError(f"PX4 closed the simulator link ({exc})") from None

    def _gps_message(self, t_us: int) -> Any:
        g = self.sensors.gps
        assert g is not None
        vn, ve, vd = (float(c) for c in g.velocity_ned_mps)
        ground = math.hypot(vn, ve)
        cog = GPS_COG_UNKNOWN if ground < 0.2 else round(math.degrees(math.atan2(ve, vn)) % 360.0 * 100) % 36000
        return mavlink2.MAVLink_hil_gps_message(
            t_us, int(g.fix_type), round(g.lat_deg * 1e7), round(g.lon_deg * 1e7), round(g.alt_m * 1000),
            min(65535, round(g.eph_m * 100)), min(65535, round(g.epv_m * 100)), min(65535, round(ground * 100)),
            _i16(vn * 100), _i16(ve * 100), _i16(vd * 100), cog, int(g.satellites_visible), 0, 0)

    def _truth_message(self, t_us: int) -> Any:
        from sim.world.frames import ned_to_geodetic

        v = self.vehicle
        geo = ned_to_geodetic((v.px_m, v.py_m, v.pz_m), self.home)
        ax, ay, az = v.acceleration_ned()
        mg = 1000.0 / STANDARD_GRAVITY
        speed = math.sqrt(v.vx_mps ** 2 + v.vy_mps ** 2 + v.vz_mps ** 2)
        return mavlink2.MAVLink_hil_state_quaternion_message(
            t_us, list(v.quaternion_wxyz()), v.p_radps, v.q_radps, v.r_radps, round(geo.lat_deg * 1e7),
            round(geo.lon_deg * 1e7), round(geo.alt_m * 1000), _i16(v.vx_mps * 100), _i16(v.vy_mps * 100),
            _i16(v.vz_mps * 100), min(65535, round(speed * 100)), min(65535, round(speed * 100)),
            _i16(ax * mg), _i16(ay * mg), _i16(az * mg))

    # -- from PX4 -------------------------------------------------------------------------------------

    def _await_answer(self, t_us: int) -> None:
        """Wait for PX4's HIL_ACTUATOR_CONTROLS answering the step at `t_us`."""
        if self.stats.first_answer_s is None:
            self._receive(BOOT_WAIT_S, t_us)
            return
        deadline = time.monotonic() + self.config.answer_timeout_s
        while self._last_answer_us < t_us:
            if self._stop.is_set():
                return
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                self.stats.unanswered_steps += 1
                if len(self.stats.unanswered_at_s) < 10:
                    self.stats.unanswered_at_s.append(self.time_s)
                log.warning("PX4 did not answer the step at t = %.3f s within %.2f s", self.time_s,
                            self.config.answer_timeout_s)
                return
            self._receive(min(remaining, 0.1), t_us)
        self.stats.answered_steps += 1

    def _receive(self, timeout_s: float, t_us: int) -> None:
        """Read what PX4 sent within `timeout_s` (returning as soon as the answer to `t_us` is in)."""
        conn = self._conn
        assert conn is not None
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = max(0.0, deadline - time.monotonic())
            readable, _, _ = select.select([conn], [], [], remaining)
            if not readable:
                return
            try:
                data = conn.recv(65536)
            except OSError as exc:
                raise Px4LinkError(f"PX4's simulator link failed ({exc})") from None
            if not data:
                raise Px4LinkError("PX4 closed the simulator link")
            for msg in self._mav.parse_buffer(data) or []:
                self._handle(msg)
            if self._last_answer_us >= t_us:
                return

    def _handle(self, msg: Any) -> None:
        kind = msg.get_type()
        self.stats.messages[kind] = self.stats.messages.get(kind, 0) + 1
        if kind != "HIL_ACTUATOR_CONTROLS":
            return  # HEARTBEAT, and the COMMAND_LONG asking for HIL_STATE_QUATERNION (always sent)
        controls = msg.controls
        self.controls[:] = [c if c == c else 0.0 for c in controls[:4]]
        armed = bool(msg.mode & ARMED_FLAG)
        if armed and not self.armed and self.stats.armed_time_s is None:
            self.stats.armed_time_s = self.time_s
        self.armed = armed
        self._last_answer_us = max(self._last_answer_us, int(msg.time_usec))
        if self.stats.first_answer_s is None:
            self.stats.first_answer_s = self.time_s

    def _poll_monitor(self) -> None:
        if self._monitor is None:
            return
        from sim.autopilot.commander import PX4_MODES
        from sim.mavlink.px4 import PX4_MAIN_AUTO, px4_mode_parts

        while True:
            try:
                data = self._monitor.recv(65536)
            except (BlockingIOError, OSError):
                return
            for msg in self._monitor_mav.parse_buffer(data) or []:
                kind = msg.get_type()
                key = "onboard link " + kind
                self.stats.messages[key] = self.stats.messages.get(key, 0) + 1
                if kind == "HEARTBEAT" and msg.get_srcComponent() == 1:
                    main, sub = px4_mode_parts(msg.custom_mode)
                    for state, (m, s_) in PX4_MODES.items():
                        if m == main and (m != PX4_MAIN_AUTO or s_ == sub):
                            self.nav_state = int(state)
                            break

    def describe(self) -> list[str]:
        """Where PX4's links are (they are PX4's, not snakefly's)."""
        ports = px4_ports(self.config.instance)
        return [f"  simulator link: TCP {self.config.host}:{self.port} (PX4 connects here)",
                f"  offboard link (PX4): udp 127.0.0.1:{ports['offboard_local']} -> "
                f"127.0.0.1:{ports['offboard_remote']}   MAVSDK: udpin://0.0.0.0:{ports['offboard_remote']}",
                f"  gcs link (PX4): udp 127.0.0.1:{ports['gcs_local']} -> 127.0.0.1:{ports['gcs_remote']}"
                f"   QGroundControl: UDP {ports['gcs_remote']}"]


def _i16(value: float) -> int:
    return max(-32768, min(32767, round(value)))
