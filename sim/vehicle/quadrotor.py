"""The simulated quadrotor: JSBSim rigid-body dynamics plus a rotor model, ground truth in local NED.

JSBSim integrates the 6-DOF body (sim/vehicle/models/snakefly_quad/snakefly_quad.xml: mass, inertia, body
drag, landing legs) on a non-rotating spherical planet (sim/vehicle/models/planet/local_sphere.xml), so there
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

from sim import _fcu_kernels as _k
from sim._fcu_kernels import FT_M, LBF_N, ROTOR_SPIN, STANDARD_GRAVITY_MPS2

MODELS_DIR = Path(__file__).resolve().parent / "models"
AIRCRAFT_NAME = "snakefly_quad"
PLANET_FILE = MODELS_DIR / "planet" / "local_sphere.xml"

__all__ = ["AIRCRAFT_NAME", "FT_M", "LBF_N", "MODELS_DIR", "PLANET_FILE", "ROTOR_SPIN", "ROTOR_X_SIGN",
           "ROTOR_Y_SIGN", "STANDARD_GRAVITY_MPS2", "QuadrotorVehicle", "VehicleConfig", "VehicleTruth",
           "euler_to_quaternion"]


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


# Rotor layout, PX4/AirSim quad X order: (x forward, y right) signs and spin direction (ROTOR_SPIN, from
# the rotor kernel). Spin +1: rotor turns counter-clockwise seen from above, its drag torque yaws the body
# right (+z FRD).
ROTOR_X_SIGN = (1.0, -1.0, 1.0, -1.0)
ROTOR_Y_SIGN = (1.0, -1.0, -1.0, 1.0)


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
    return _k.euler_to_quaternion(float(roll), float(pitch), float(yaw))


_FLOAT64 = np.dtype(np.float64)

# Initial conditions of a level, motionless start.
_IC_ZERO_PROPS = ("ic/u-fps", "ic/v-fps", "ic/w-fps", "ic/p-rad_sec", "ic/q-rad_sec", "ic/r-rad_sec",
                  "ic/phi-deg", "ic/theta-deg")


def _state_value(index: int, doc: str) -> property:
    """A read-only float accessor of one entry of `QuadrotorVehicle.kernel_state`."""
    return property(lambda self: self.kernel_state.item(index), doc=doc)


class QuadrotorVehicle:
    """One JSBSim instance of the quadrotor with its rotor model. Not thread-safe; one per simulation.

    Use: `set_rotor_commands(u)` (thrust fractions 0..1), then `step()`; read `truth` or the fast
    scalar accessors below (`px_m`, `vx_mps`, `roll_rad`, `p_radps`, `fx_mps2`, ...). The per-step
    arithmetic is in `sim._fcu_kernels`; the truth lives in `kernel_state` (layout `VEH_*` there).
    """

    # Properties read every step, in this order (the arguments of _fcu_kernels.vehicle_state_from_jsbsim).
    _STATE_PROPS = (
        "position/h-sl-ft", "position/ecef-y-ft", "position/ecef-z-ft",
        "velocities/v-north-fps", "velocities/v-east-fps", "velocities/v-down-fps",
        "attitude/phi-rad", "attitude/theta-rad", "attitude/psi-rad",
        "velocities/p-rad_sec", "velocities/q-rad_sec", "velocities/r-rad_sec",
        "accelerations/a-pilot-x-ft_sec2", "accelerations/a-pilot-y-ft_sec2", "accelerations/a-pilot-z-ft_sec2",
    )
    _CONTACT_COUNT = 9
    _CONTACT_CHECK_MARGIN_M = 0.05
    """`on_ground` reads the contacts only when the lowest contact point could be this close to the floor."""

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
        for name in _IC_ZERO_PROPS:
            fdm[name] = 0.0
        self._fdm = fdm
        pm = fdm.get_property_manager()
        self._force_nodes = [pm.get_node(f"external_reactions/rotor{i}/magnitude") for i in range(4)]
        self._yaw_node = pm.get_node("external_reactions/rotor_yaw/magnitude-lbsft")
        self._state_nodes = [pm.get_node(p) for p in self._STATE_PROPS]
        if any(n is None for n in (*self._force_nodes, self._yaw_node, *self._state_nodes)):
            raise RuntimeError("JSBSim model lacks an expected property; check snakefly_quad.xml")
        self._wow_nodes = [pm.get_node(f"contact/unit[{i}]/WOW") for i in range(self._CONTACT_COUNT)]
        if any(n is None for n in self._wow_nodes):
            raise RuntimeError("JSBSim model lacks the 9 contact points; check snakefly_quad.xml")
        # Bound methods, called every step (cached property nodes: no name lookups at run time).
        self._set_force = [n.set_double_value for n in (*self._force_nodes, self._yaw_node)]
        self._get_state = [n.get_double_value for n in self._state_nodes]
        self._wow = [n.get_double_value for n in self._wow_nodes]
        self._contact_radius_m = self._contact_points_radius_m(pm)

        cfg = self.config
        self._alpha = 1.0 - math.exp(-cfg.dt_s / cfg.motor_time_constant_s)
        self._k_t = cfg.rotor_max_thrust_n / (cfg.rotor_max_speed_radps ** 2)
        self._q_per_t = cfg.torque_to_thrust_m
        # Rotor state. Forces are set before run_ic(): JSBSim's multistep integrators keep the
        # derivatives of the first step, so they must see the real (zero) thrust from the start.
        self._u = np.zeros(4)
        self._omega = np.zeros(4)
        self._forces = np.zeros(_k.ROTOR_FORCES_SIZE)
        self.kernel_state = np.zeros(_k.VEH_SIZE)
        """The truth (layout `sim._fcu_kernels.VEH_*`), rewritten every step; read it, never write it."""
        self._apply_rotor_forces()
        if not fdm.run_ic():
            raise RuntimeError("JSBSim run_ic() failed")
        self.time_s = 0.0
        self._read_state()

    def _contact_points_radius_m(self, pm: jsbsim.FGPropertyManager) -> float:
        """Largest distance of a contact point from the CG (what bounds when `on_ground` can be true)."""
        inch_m = 0.0254
        cg = [pm.get_node(f"inertia/cg-{a}-in").get_double_value() for a in "xyz"]
        radius = 0.0
        for i in range(self._CONTACT_COUNT):
            d = [pm.get_node(f"contact/unit[{i}]/{a}-position").get_double_value() - c
                 for a, c in zip("xyz", cg, strict=True)]
            radius = max(radius, math.sqrt(sum(c * c for c in d)) * inch_m)
        return radius

    # ------------------------------------------------------------------------------------------------
    @property
    def dt_s(self) -> float:
        """Physics step in seconds."""
        return self.config.dt_s

    def set_rotor_commands(self, commands: ArrayLike) -> None:
        """Commanded thrust fraction (0..1) of rotors 0..3; values are clipped, NaN counts as 0."""
        if type(commands) is np.ndarray and commands.dtype is _FLOAT64 and commands.shape == (4,):
            _k.clip_rotor_commands(commands, self._u)  # the autopilot's inner loop, every step
            return
        u = self._u
        for i, c in enumerate(commands):
            c = float(c)
            u[i] = 0.0 if not c > 0.0 else (1.0 if c > 1.0 else c)

    def step(self) -> None:
        """Advance rotors and rigid body by one `dt_s`."""
        _k.rotor_step(self._u, self._omega, self._forces, self._alpha, self.config.rotor_max_speed_radps,
                      self._k_t, self._q_per_t)
        f0, f1, f2, f3, yaw = self._forces.tolist()
        s0, s1, s2, s3, s_yaw = self._set_force
        s0(f0)
        s1(f1)
        s2(f2)
        s3(f3)
        s_yaw(yaw)
        self._fdm.run()
        self.time_s += self.config.dt_s
        self._read_state()

    def reset_hovering(self, position_ned_m: ArrayLike, yaw_rad: float, time_s: float) -> None:
        """Put this JSBSim instance level and motionless at a NED position, rotors at hover speed.

        Reuses the instance (a reset takes about 12 us; creating one about 0.9 ms). The rotor forces are
        set before the reset, whose run_ic() seeds JSBSim's multistep integrators with them (a
        zero-thrust seed would make the first steps fall). The clock is set to `time_s`.
        Raises ValueError for a position that is not three finite numbers above the floor.
        """
        p = [float(c) for c in position_ned_m]
        if len(p) != 3 or not all(math.isfinite(c) for c in p) or not math.isfinite(yaw_rad):
            raise ValueError(f"reset_hovering: position_ned_m = {position_ned_m!r}, yaw_rad = {yaw_rad!r}: give "
                             f"three finite numbers (north, east, down, m) and a finite heading")
        if -p[2] < self.config.rest_height_m:
            raise ValueError(f"reset_hovering: down = {p[2]} m is below the resting height "
                             f"{self.config.rest_height_m} m above the floor; start higher")
        cfg = self.config
        hover = cfg.hover_thrust_fraction
        self._u[:] = hover
        self._omega[:] = math.sqrt(hover) * cfg.rotor_max_speed_radps
        self._apply_rotor_forces()
        # The local frame is the tangent plane at lat = lon = 0, shifted by the vehicle's origin.
        self._origin_n, self._origin_e = p[0], p[1]
        fdm = self._fdm
        fdm["ic/lat-gc-deg"] = 0.0
        fdm["ic/long-gc-deg"] = 0.0
        fdm["ic/h-agl-ft"] = -p[2] / FT_M
        fdm["ic/psi-true-deg"] = math.degrees(yaw_rad)
        for name in _IC_ZERO_PROPS:
            fdm[name] = 0.0
        fdm.reset_to_initial_conditions(0)
        self.time_s = float(time_s)
        self._read_state()

    def _apply_rotor_forces(self) -> None:
        _k.rotor_forces(self._omega, self._forces, self._k_t, self._q_per_t)
        for set_force, value in zip(self._set_force, self._forces.tolist(), strict=True):
            set_force(value)

    def _read_state(self) -> None:
        _k.vehicle_state_from_jsbsim(self.kernel_state, self._origin_n, self._origin_e,
                                     *[get() for get in self._get_state])

    # ------------------------------------------------------------------------------------------------
    px_m = _state_value(_k.VEH_PX, "True north position, m (local NED, home at the mission origin).")
    py_m = _state_value(_k.VEH_PY, "True east position, m.")
    pz_m = _state_value(_k.VEH_PZ, "True down position, m (minus the height above the floor).")
    vx_mps = _state_value(_k.VEH_VX, "True north velocity, m/s.")
    vy_mps = _state_value(_k.VEH_VY, "True east velocity, m/s.")
    vz_mps = _state_value(_k.VEH_VZ, "True down velocity, m/s.")
    roll_rad = _state_value(_k.VEH_ROLL, "True roll, rad.")
    pitch_rad = _state_value(_k.VEH_PITCH, "True pitch, rad.")
    yaw_rad = _state_value(_k.VEH_YAW, "True yaw (heading from north), rad in (-pi, pi].")
    p_radps = _state_value(_k.VEH_P, "True body roll rate (FRD), rad/s.")
    q_radps = _state_value(_k.VEH_Q, "True body pitch rate, rad/s.")
    r_radps = _state_value(_k.VEH_R, "True body yaw rate, rad/s.")
    fx_mps2 = _state_value(_k.VEH_FX, "True specific force along body x (what an accelerometer feels), m/s^2.")
    fy_mps2 = _state_value(_k.VEH_FY, "True specific force along body y, m/s^2.")
    fz_mps2 = _state_value(_k.VEH_FZ, "True specific force along body z (-g resting level), m/s^2.")

    def quaternion_wxyz(self) -> tuple[float, float, float, float]:
        """True attitude as a quaternion (w, x, y, z), body FRD -> NED."""
        return tuple(self.kernel_state[_k.VEH_QW:_k.VEH_QZ + 1].tolist())

    def acceleration_ned(self) -> tuple[float, float, float]:
        """True acceleration in NED (specific force rotated to NED plus gravity)."""
        s = self.kernel_state.tolist()
        w, x, y, z = s[_k.VEH_QW:_k.VEH_QZ + 1]
        fx, fy, fz = s[_k.VEH_FX:_k.VEH_FZ + 1]
        ax = (1 - 2 * (y * y + z * z)) * fx + 2 * (x * y - w * z) * fy + 2 * (x * z + w * y) * fz
        ay = 2 * (x * y + w * z) * fx + (1 - 2 * (x * x + z * z)) * fy + 2 * (y * z - w * x) * fz
        az = 2 * (x * z - w * y) * fx + 2 * (y * z + w * x) * fy + (1 - 2 * (x * x + y * y)) * fz
        return ax, ay, az + STANDARD_GRAVITY_MPS2

    def on_ground(self) -> bool:
        """True while any contact point (leg, rotor tip, top) touches the floor."""
        # JSBSim decides contact from the state at the start of its last step: allow two steps of travel.
        s = self.kernel_state
        clearance_m = -s.item(_k.VEH_PZ) - self._contact_radius_m
        if clearance_m > self._CONTACT_CHECK_MARGIN_M + 2.0 * self.config.dt_s * abs(s.item(_k.VEH_VZ)):
            return False
        return any(wow() > 0.5 for wow in self._wow)

    @property
    def rotor_commands(self) -> tuple[float, ...]:
        """The current commanded thrust fractions."""
        return tuple(self._u.tolist())

    @property
    def rotor_command_array(self) -> NDArray[np.float64]:
        """The commanded thrust fractions as the live float64[4] that the kernels read; do not write it."""
        return self._u

    @property
    def rotor_speeds_radps(self) -> tuple[float, ...]:
        """The current rotor speeds (after the motor lag)."""
        return tuple(self._omega.tolist())

    @property
    def truth(self) -> VehicleTruth:
        """A snapshot of the ground truth now."""
        s = self.kernel_state
        return VehicleTruth(
            time_s=self.time_s,
            position_ned_m=s[_k.VEH_PX:_k.VEH_PZ + 1].copy(),
            velocity_ned_mps=s[_k.VEH_VX:_k.VEH_VZ + 1].copy(),
            acceleration_ned_mps2=np.array(self.acceleration_ned()),
            quaternion_wxyz=s[_k.VEH_QW:_k.VEH_QZ + 1].copy(),
            angular_velocity_frd_radps=s[_k.VEH_P:_k.VEH_R + 1].copy(),
            specific_force_frd_mps2=s[_k.VEH_FX:_k.VEH_FZ + 1].copy(),
            rotor_commands=self._u.copy(),
            rotor_speeds_radps=self._omega.copy(),
            on_ground=self.on_ground(),
            euler_rad=s[_k.VEH_ROLL:_k.VEH_YAW + 1].copy(),
        )
