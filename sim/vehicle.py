"""The simulated quadrotor: JSBSim rigid-body dynamics plus a rotor model, ground truth in local NED.

JSBSim integrates the 6-DOF body (sim/models/snakefly_quad/snakefly_quad.xml: mass, inertia, body
drag, landing legs) on a non-rotating spherical planet (sim/models/planet/local_sphere.xml), so there
is no Coriolis drift and no Earth rate in the body rates. This module adds what JSBSim's engine models
would do less well (JSBSim issue #333 for the propeller model): for each rotor a first-order lag of the
rotor speed, thrust = k_T omega^2 and drag torque = k_Q omega^2, applied as one BODY-frame force per
rotor at its hub and one yaw moment (external_reactions). Numbers and sources: docs/vehicle.md.

Local frame: the JSBSim vehicle starts at latitude = longitude = 0 on the sphere; its ECEF position is
mapped to the tangent plane there (north = ECEF z, east = ECEF y, down = -height above the sphere) and
shifted by `start_ned_m`, so positions are PX4 local NED with home at the mission origin. The floor (mission
z = 0) is JSBSim's terrain at 0 ft. Over a 100 m container the tangent plane and the sphere differ by
less than 1 mm.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import jsbsim
import numpy as np
from numpy.typing import ArrayLike, NDArray

MODELS_DIR = Path(__file__).resolve().parent / "models"
AIRCRAFT_NAME = "snakefly_quad"
PLANET_FILE = MODELS_DIR / "planet" / "local_sphere.xml"

FT_M = 0.3048
LBF_N = 4.4482216152605
STANDARD_GRAVITY_MPS2 = 9.80665


@dataclass(frozen=True)
class VehicleConfig:
    """Physical parameters of the quadrotor that live outside the JSBSim file (rotors, geometry, step).

    The mass and inertia are in the aircraft file; `mass_kg` here must match it (used for hover thrust
    and tests). Sources: AirSim MultiRotorParams.hpp / RotorParams.hpp (docs/vehicle.md).
    """

    dt_s: float = 1.0 / 250.0
    """Physics step (JSBSim's dt) and the autopilot's inner-loop period."""
    mass_kg: float = 1.0
    arm_length_m: float = 0.2275
    rotor_height_m: float = 0.025
    """Rotor hubs above the centre of gravity."""
    propeller_diameter_m: float = 0.2286
    rotor_max_thrust_n: float = 4.179446268
    rotor_max_torque_nm: float = 0.055562
    rotor_max_speed_radps: float = 669.8574
    """6396.667 rpm."""
    motor_time_constant_s: float = 0.005
    """First-order lag of the rotor (AirSim's control_signal_filter_tc)."""
    rest_height_m: float = 0.055
    """Height of the centre of gravity above the floor when resting on the legs (0.06 m legs, 5 mm sag)."""
    collision_radius_m: float = 0.342
    """Sphere around the CG that encloses arms and propellers: arm 0.2275 m + propeller radius 0.1143 m."""

    @property
    def arm_projection_m(self) -> float:
        """Distance of each rotor hub from the body x and y axes (X layout: arm / sqrt 2)."""
        return self.arm_length_m / math.sqrt(2.0)

    @property
    def torque_to_thrust_m(self) -> float:
        """Rotor drag torque per newton of thrust (k_Q / k_T)."""
        return self.rotor_max_torque_nm / self.rotor_max_thrust_n

    @property
    def hover_thrust_fraction(self) -> float:
        """Collective thrust, as a fraction of the maximum, that balances the weight."""
        return self.mass_kg * STANDARD_GRAVITY_MPS2 / (4.0 * self.rotor_max_thrust_n)


# Rotor layout, PX4/AirSim quad X order: (x forward, y right) signs and spin direction.
# Spin +1: rotor turns counter-clockwise seen from above, its drag torque yaws the body right (+z FRD).
ROTOR_X_SIGN = (1.0, -1.0, 1.0, -1.0)
ROTOR_Y_SIGN = (1.0, -1.0, -1.0, 1.0)
ROTOR_SPIN = (1.0, 1.0, -1.0, -1.0)


@dataclass(frozen=True)
class VehicleTruth:
    """Ground truth of the vehicle (never what the autopilot publishes as its estimate).

    Local NED, home at the mission origin, SI units; the quaternion rotates body FRD into NED.
    """

    time_s: float
    position_ned_m: NDArray[np.float64]
    velocity_ned_mps: NDArray[np.float64]
    acceleration_ned_mps2: NDArray[np.float64]
    quaternion_wxyz: NDArray[np.float64]
    angular_velocity_frd_radps: NDArray[np.float64]
    specific_force_frd_mps2: NDArray[np.float64]
    rotor_commands: NDArray[np.float64]
    """Commanded thrust fraction of each rotor, 0..1, PX4 quad X order."""
    rotor_speeds_radps: NDArray[np.float64]
    on_ground: bool
    euler_rad: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    """(roll, pitch, yaw) of `quaternion_wxyz`."""


def euler_to_quaternion(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """Quaternion (w, x, y, z) of ZYX Euler angles (body FRD -> NED)."""
    cr, sr = math.cos(roll * 0.5), math.sin(roll * 0.5)
    cp, sp = math.cos(pitch * 0.5), math.sin(pitch * 0.5)
    cy, sy = math.cos(yaw * 0.5), math.sin(yaw * 0.5)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


class QuadrotorVehicle:
    """One JSBSim instance of the quadrotor with its rotor model. Not thread-safe; one per simulation.

    Use: `set_rotor_commands(u)` (thrust fractions 0..1), then `step()`; read `truth` or the fast
    scalar accessors below.
    """

    # Properties read every step, in this order (see _read_state).
    _STATE_PROPS = (
        "position/h-sl-ft", "position/ecef-y-ft", "position/ecef-z-ft",
        "velocities/v-north-fps", "velocities/v-east-fps", "velocities/v-down-fps",
        "attitude/phi-rad", "attitude/theta-rad", "attitude/psi-rad",
        "velocities/p-rad_sec", "velocities/q-rad_sec", "velocities/r-rad_sec",
        "accelerations/a-pilot-x-ft_sec2", "accelerations/a-pilot-y-ft_sec2", "accelerations/a-pilot-z-ft_sec2",
    )

    def __init__(self, config: VehicleConfig | None = None, start_ned_m: ArrayLike = (0.0, 0.0, 0.0),
                 yaw_rad: float = 0.0) -> None:
        """Load the model and place the vehicle with its CG at `start_ned_m` (on the legs if at the floor).

        A start point below the resting height is raised to it; one above the floor starts in the air.
        """
        self.config = config or VehicleConfig()
        start = np.asarray(start_ned_m, dtype=np.float64)
        if start.shape != (3,) or not np.all(np.isfinite(start)):
            raise ValueError(f"start_ned_m = {start_ned_m!r}: give three finite numbers (north, east, down, m)")
        if not math.isfinite(yaw_rad):
            raise ValueError(f"yaw_rad = {yaw_rad!r} must be finite")
        height_m = max(-float(start[2]), self.config.rest_height_m)
        self._origin_n = float(start[0])
        self._origin_e = float(start[1])

        # JSBSim's message level is a process-wide static; 0 keeps its banner out of our stdout.
        jsbsim.FGJSBBase().debug_lvl = 0
        fdm = jsbsim.FGFDMExec(str(MODELS_DIR))
        fdm.set_debug_level(0)
        fdm.set_aircraft_path(".")
        if not fdm.load_planet(str(PLANET_FILE), False):
            raise RuntimeError(f"JSBSim could not load the planet file {PLANET_FILE}")
        if not fdm.load_model(AIRCRAFT_NAME):
            raise RuntimeError(f"JSBSim could not load {MODELS_DIR / AIRCRAFT_NAME / (AIRCRAFT_NAME + '.xml')}")
        fdm.set_dt(self.config.dt_s)
        fdm["simulation/gravity-model"] = 0  # spherical GM / r^2 (the planet has no J2 anyway)
        fdm["ic/lat-gc-deg"] = 0.0
        fdm["ic/long-gc-deg"] = 0.0
        fdm["ic/terrain-elevation-ft"] = 0.0
        fdm["ic/h-agl-ft"] = height_m / FT_M
        fdm["ic/psi-true-deg"] = math.degrees(yaw_rad)
        for name in ("ic/u-fps", "ic/v-fps", "ic/w-fps", "ic/p-rad_sec", "ic/q-rad_sec", "ic/r-rad_sec",
                     "ic/phi-deg", "ic/theta-deg"):
            fdm[name] = 0.0
        pm = fdm.get_property_manager()
        self._force_nodes = [pm.get_node(f"external_reactions/rotor{i}/magnitude") for i in range(4)]
        self._yaw_node = pm.get_node("external_reactions/rotor_yaw/magnitude-lbsft")
        self._state_nodes = [pm.get_node(p) for p in self._STATE_PROPS]
        if any(n is None for n in (*self._force_nodes, self._yaw_node, *self._state_nodes)):
            raise RuntimeError("JSBSim model lacks an expected property; check snakefly_quad.xml")
        self._wow_nodes = [pm.get_node(f"contact/unit[{i}]/WOW") for i in range(9)]
        if any(n is None for n in self._wow_nodes):
            raise RuntimeError("JSBSim model lacks the 9 contact points; check snakefly_quad.xml")
        self._fdm = fdm

        # Rotor state. Forces are set before run_ic(): JSBSim's multistep integrators keep the
        # derivatives of the first step, so they must see the real (zero) thrust from the start.
        self._u = [0.0, 0.0, 0.0, 0.0]
        self._omega = [0.0, 0.0, 0.0, 0.0]
        self._alpha = 1.0 - math.exp(-self.config.dt_s / self.config.motor_time_constant_s)
        self._apply_rotor_forces()
        if not fdm.run_ic():
            raise RuntimeError("JSBSim run_ic() failed")
        self.time_s = 0.0
        self._s = [0.0] * len(self._STATE_PROPS)
        self._read_state()

    # ------------------------------------------------------------------------------------------------
    @property
    def dt_s(self) -> float:
        """Physics step in seconds."""
        return self.config.dt_s

    def set_rotor_commands(self, commands: ArrayLike) -> None:
        """Commanded thrust fraction (0..1) of rotors 0..3; values are clipped, NaN counts as 0."""
        u = self._u
        for i, c in enumerate(commands):
            c = float(c)
            u[i] = 0.0 if not c > 0.0 else (1.0 if c > 1.0 else c)

    def step(self) -> None:
        """Advance rotors and rigid body by one `dt_s`."""
        cfg = self.config
        w_max = cfg.rotor_max_speed_radps
        a = self._alpha
        for i in range(4):
            # Commanded speed for a thrust fraction: T/T_max = (omega / omega_max)^2.
            w_cmd = math.sqrt(self._u[i]) * w_max
            self._omega[i] += (w_cmd - self._omega[i]) * a
        self._apply_rotor_forces()
        self._fdm.run()
        self.time_s += cfg.dt_s
        self._read_state()

    def _apply_rotor_forces(self) -> None:
        cfg = self.config
        k_t = cfg.rotor_max_thrust_n / (cfg.rotor_max_speed_radps ** 2)
        q_per_t = cfg.torque_to_thrust_m
        yaw_nm = 0.0
        for i in range(4):
            thrust_n = k_t * self._omega[i] * self._omega[i]
            self._force_nodes[i].set_double_value(thrust_n / LBF_N)
            yaw_nm += ROTOR_SPIN[i] * q_per_t * thrust_n
        self._yaw_node.set_double_value(yaw_nm / (LBF_N * FT_M))

    def _read_state(self) -> None:
        s = self._s
        for i, node in enumerate(self._state_nodes):
            s[i] = node.get_double_value()
        self.px_m = self._origin_n + s[2] * FT_M
        self.py_m = self._origin_e + s[1] * FT_M
        self.pz_m = -s[0] * FT_M
        self.vx_mps, self.vy_mps, self.vz_mps = s[3] * FT_M, s[4] * FT_M, s[5] * FT_M
        self.roll_rad, self.pitch_rad = s[6], s[7]
        self.yaw_rad = s[8] - 2.0 * math.pi if s[8] > math.pi else s[8]  # JSBSim gives psi in [0, 2 pi)
        self.p_radps, self.q_radps, self.r_radps = s[9], s[10], s[11]
        self.fx_mps2, self.fy_mps2, self.fz_mps2 = s[12] * FT_M, s[13] * FT_M, s[14] * FT_M

    # ------------------------------------------------------------------------------------------------
    def quaternion_wxyz(self) -> tuple[float, float, float, float]:
        """True attitude as a quaternion (w, x, y, z), body FRD -> NED."""
        return euler_to_quaternion(self.roll_rad, self.pitch_rad, self.yaw_rad)

    def acceleration_ned(self) -> tuple[float, float, float]:
        """True acceleration in NED (specific force rotated to NED plus gravity)."""
        w, x, y, z = self.quaternion_wxyz()
        fx, fy, fz = self.fx_mps2, self.fy_mps2, self.fz_mps2
        ax = (1 - 2 * (y * y + z * z)) * fx + 2 * (x * y - w * z) * fy + 2 * (x * z + w * y) * fz
        ay = 2 * (x * y + w * z) * fx + (1 - 2 * (x * x + z * z)) * fy + 2 * (y * z - w * x) * fz
        az = 2 * (x * z - w * y) * fx + 2 * (y * z + w * x) * fy + (1 - 2 * (x * x + y * y)) * fz
        return ax, ay, az + STANDARD_GRAVITY_MPS2

    def on_ground(self) -> bool:
        """True while any contact point (leg, rotor tip, top) touches the floor."""
        return any(n.get_double_value() > 0.5 for n in self._wow_nodes)

    @property
    def rotor_commands(self) -> tuple[float, ...]:
        """The current commanded thrust fractions."""
        return tuple(self._u)

    @property
    def rotor_speeds_radps(self) -> tuple[float, ...]:
        """The current rotor speeds (after the motor lag)."""
        return tuple(self._omega)

    @property
    def truth(self) -> VehicleTruth:
        """A snapshot of the ground truth now."""
        q = self.quaternion_wxyz()
        return VehicleTruth(
            time_s=self.time_s,
            position_ned_m=np.array([self.px_m, self.py_m, self.pz_m]),
            velocity_ned_mps=np.array([self.vx_mps, self.vy_mps, self.vz_mps]),
            acceleration_ned_mps2=np.array(self.acceleration_ned()),
            quaternion_wxyz=np.array(q),
            angular_velocity_frd_radps=np.array([self.p_radps, self.q_radps, self.r_radps]),
            specific_force_frd_mps2=np.array([self.fx_mps2, self.fy_mps2, self.fz_mps2]),
            rotor_commands=np.array(self._u),
            rotor_speeds_radps=np.array(self._omega),
            on_ground=self.on_ground(),
            euler_rad=np.array([self.roll_rad, self.pitch_rad, self.yaw_rad]),
        )
