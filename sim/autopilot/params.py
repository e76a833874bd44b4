"""The PX4 parameters the simulated autopilot implements: PX4's names, types, defaults and ranges.

Every entry names its PX4 source file (PX4-Autopilot, `src/modules/...`). Where snakefly's default
differs from PX4's generic default, the entry says so and why (PX4 airframe files override the generic
defaults the same way; the tuning of this vehicle is in docs/vehicle.md). Where that difference is the
vehicle's tuning, the entry also carries PX4's generic default (`ParamSpec.px4_default`): those entries are
snakefly's airframe tuning (`airframe_tuning`), which snakefly also sets on real PX4 when it starts PX4 for
this vehicle (`sim.px4.simulator.px4_vehicle_params`), so both autopilots fly the same gains from one source.

`ParameterStore` is what the MAVLink parameter protocol reads and writes: a fixed order of names,
typed values (MAVLink's MAV_PARAM_TYPE), range checks, and a revision counter so that the controller
re-reads its gains only after a change.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

# MAVLink MAV_PARAM_TYPE values of the two types PX4 uses.
MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: PX4 name, MAVLink type, default, inclusive range (None: unbounded), unit, meaning.

    `allowed` (INT32 enums only) lists the values this simulator implements; others are refused.
    `px4_default` is PX4's generic default where `default` is this vehicle's tuning and deliberately
    differs from it (snakefly's airframe tuning, `airframe_tuning`); None where snakefly runs PX4's value or
    where the difference is not a tuning.
    """

    name: str
    mav_type: int
    default: float
    min: float | None
    max: float | None
    unit: str
    description: str
    allowed: tuple[int, ...] | None = None
    px4_default: float | None = None

    def check(self, value: float) -> str | None:
        """Why `value` is unacceptable, or None if it is fine."""
        if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
            return f"{self.name} = {value!r} is not a finite number"
        if self.mav_type == MAV_PARAM_TYPE_INT32 and value != int(value):
            return f"{self.name} = {value!r} must be an integer"
        if self.min is not None and value < self.min:
            return f"{self.name} = {value!r} is below its minimum {self.min} {self.unit}".rstrip()
        if self.max is not None and value > self.max:
            return f"{self.name} = {value!r} is above its maximum {self.max} {self.unit}".rstrip()
        if self.allowed is not None and int(value) not in self.allowed:
            return f"{self.name} = {int(value)} is not implemented here; use one of {list(self.allowed)}"
        return None


_F = MAV_PARAM_TYPE_REAL32
_I = MAV_PARAM_TYPE_INT32

# PX4 sources (PX4-Autopilot main, 2024-2025):
_POS_GAIN = "mc_pos_control/multicopter_position_control_gain_params.yaml"
_POS_LIM = "mc_pos_control/multicopter_position_control_limits_params.yaml"
_POS = "mc_pos_control/multicopter_position_control_params.yaml"
_AUTO = "mc_pos_control/multicopter_autonomous_params.yaml"
_TKO = "mc_pos_control/multicopter_takeoff_land_params.yaml"
_ATT = "mc_att_control/mc_att_control_params.yaml"
_RATE = "mc_rate_control/mc_rate_control_params.yaml"
_COM = "commander/commander_params.yaml"
_NAV = "navigator/mission_params.c"
_NAV_PARAMS = "navigator/navigator_params.c"
_GF = "navigator/geofence_params.c"

PARAM_SPECS: tuple[ParamSpec, ...] = (
    # --- commander / navigator ---------------------------------------------------------------------
    ParamSpec("MIS_TAKEOFF_ALT", _F, 2.5, 0.0, None, "m",
              f"Default take-off altitude above home [{_NAV}]"),
    ParamSpec("NAV_MC_ALT_RAD", _F, 0.8, 0.05, 200.0, "m",
              f"Altitude acceptance radius: a take-off is complete this close to its altitude [{_NAV_PARAMS}]"),
    ParamSpec("COM_OF_LOSS_T", _F, 1.0, 0.0, 60.0, "s",
              f"Offboard setpoint loss timeout before COM_OBL_RC_ACT [{_COM}]"),
    ParamSpec("COM_OBL_RC_ACT", _I, 0, 0, 7, "",
              "Offboard loss action: 0 Position, 1 Altitude, 4 Land, 5 Hold, 6 Terminate, 7 Disarm "
              f"(2 Stabilized, 3 Return not implemented) [{_COM}]",
              allowed=(0, 1, 4, 5, 6, 7)),
    ParamSpec("COM_DISARM_LAND", _F, 2.0, None, None, "s",
              f"Auto-disarm this long after landing is detected; <= 0 disables [{_COM}]"),
    ParamSpec("COM_DISARM_PRFLT", _F, 10.0, None, None, "s",
              f"Auto-disarm if not taking off this long after arming; < 0 disables [{_COM}]"),
    ParamSpec("COM_SPOOLUP_TIME", _F, 1.0, 0.0, 30.0, "s",
              f"Motors stay at idle this long after arming before the position controller may lift off [{_COM}]"),
    ParamSpec("GF_ACTION", _I, 2, 0, 5, "",
              "Geofence (mission container) violation action: 0 None, 1 Warning, 2 Hold, 5 Land "
              f"(3 Return, 4 Terminate not implemented) [{_GF}]", allowed=(0, 1, 2, 5)),
    # --- position control limits -------------------------------------------------------------------
    ParamSpec("MPC_XY_VEL_MAX", _F, 12.0, 0.0, 20.0, "m/s", f"Maximum horizontal velocity [{_POS_LIM}]"),
    ParamSpec("MPC_Z_VEL_MAX_UP", _F, 3.0, 0.5, 8.0, "m/s", f"Maximum ascent velocity [{_POS_LIM}]"),
    ParamSpec("MPC_Z_VEL_MAX_DN", _F, 1.5, 0.5, 4.0, "m/s", f"Maximum descent velocity [{_POS_LIM}]"),
    ParamSpec("MPC_TILTMAX_AIR", _F, 45.0, 20.0, 89.0, "deg", f"Maximum tilt angle in air [{_POS_LIM}]"),
    ParamSpec("MPC_TILTMAX_LND", _F, 12.0, 5.0, 89.0, "deg",
              f"Maximum tilt during the initial take-off ramp and landing [{_POS_LIM}]"),
    ParamSpec("MPC_THR_MIN", _F, 0.12, 0.05, 0.5, "norm", f"Minimum collective thrust in air [{_POS_LIM}]"),
    ParamSpec("MPC_THR_MAX", _F, 1.0, 0.0, 1.0, "norm", f"Maximum collective thrust [{_POS_LIM}]"),
    ParamSpec("MPC_THR_HOVER", _F, 0.587, 0.1, 0.8, "norm",
              "Hover thrust. PX4 default 0.5; here the model's value m g / (4 T_max) = 0.5866 "
              f"[{_POS}]"),
    ParamSpec("MPC_THR_XY_MARG", _F, 0.3, 0.0, 0.5, "norm",
              f"Horizontal thrust margin kept when vertical thrust saturates [{_POS}]"),
    ParamSpec("MPC_ACC_HOR", _F, 3.0, 2.0, 15.0, "m/s^2",
              f"Horizontal acceleration of the auto modes' setpoint (hold braking, position mode) [{_AUTO}]"),
    ParamSpec("MPC_Z_V_AUTO_UP", _F, 3.0, 0.5, 8.0, "m/s", f"Ascent velocity in auto modes [{_AUTO}]"),
    ParamSpec("MPC_Z_V_AUTO_DN", _F, 1.5, 0.5, 4.0, "m/s", f"Descent velocity in auto modes [{_AUTO}]"),
    ParamSpec("MPC_YAWRAUTO_MAX", _F, 60.0, 5.0, 360.0, "deg/s", f"Maximum yaw rate in auto modes [{_AUTO}]"),
    ParamSpec("MPC_TKO_SPEED", _F, 1.5, 1.0, 5.0, "m/s", f"Take-off climb rate [{_TKO}]"),
    ParamSpec("MPC_TKO_RAMP_T", _F, 3.0, 0.0, 5.0, "s",
              "Take-off ramp: the upward velocity limit ramps from zero thrust to the climb rate in this time, "
              f"and the climb accelerates at MPC_TKO_SPEED / MPC_TKO_RAMP_T; 0 disables the ramp [{_TKO}]"),
    ParamSpec("MPC_JERK_AUTO", _F, 4.0, 1.0, 80.0, "m/s^3",
              "Jerk limit of the auto modes' trajectory (here: the take-off climb and Hold's climb to the "
              f"take-off height after it) [{_AUTO}]"),
    ParamSpec("MPC_LAND_SPEED", _F, 0.7, 0.6, None, "m/s", f"Landing descent rate [{_TKO}]"),
    ParamSpec("MPC_LAND_ALT1", _F, 10.0, 0.0, 122.0, "m",
              f"Below this height the descent slows from MPC_Z_V_AUTO_DN towards MPC_LAND_SPEED [{_TKO}]"),
    ParamSpec("MPC_LAND_ALT2", _F, 5.0, 0.0, 122.0, "m", f"Below this height descend at MPC_LAND_SPEED [{_TKO}]"),
    # --- position / velocity gains -------------------------------------------------------------------
    ParamSpec("MPC_XY_P", _F, 0.95, 0.0, 2.0, "1/s", f"Horizontal position P gain [{_POS_GAIN}]"),
    ParamSpec("MPC_Z_P", _F, 1.0, 0.1, 1.5, "1/s", f"Vertical position P gain [{_POS_GAIN}]"),
    ParamSpec("MPC_XY_VEL_P_ACC", _F, 2.5, 1.2, 5.0, "1/s",
              f"Horizontal velocity P gain. PX4 default 1.8; tuned here for <= 10 % overshoot [{_POS_GAIN}]",
              px4_default=1.8),
    ParamSpec("MPC_XY_VEL_I_ACC", _F, 0.3, 0.0, 60.0, "1/s^2",
              f"Horizontal velocity I gain. PX4 default 0.4; tuned here with the P gain [{_POS_GAIN}]",
              px4_default=0.4),
    ParamSpec("MPC_XY_VEL_D_ACC", _F, 0.2, 0.1, 2.0, "", f"Horizontal velocity D gain [{_POS_GAIN}]"),
    ParamSpec("MPC_Z_VEL_P_ACC", _F, 4.0, 2.0, 15.0, "1/s", f"Vertical velocity P gain [{_POS_GAIN}]"),
    ParamSpec("MPC_Z_VEL_I_ACC", _F, 2.0, 0.2, 3.0, "1/s^2", f"Vertical velocity I gain [{_POS_GAIN}]"),
    ParamSpec("MPC_Z_VEL_D_ACC", _F, 0.0, 0.0, 2.0, "", f"Vertical velocity D gain [{_POS_GAIN}]"),
    # --- attitude and rate control -------------------------------------------------------------------
    ParamSpec("MC_ROLL_P", _F, 6.5, 0.0, 12.0, "1/s",
              f"Roll attitude P gain (PX4 v1.12-1.15 default 6.5) [{_ATT}]"),
    ParamSpec("MC_PITCH_P", _F, 6.5, 0.0, 12.0, "1/s",
              f"Pitch attitude P gain (PX4 v1.12-1.15 default 6.5) [{_ATT}]"),
    ParamSpec("MC_YAW_P", _F, 2.8, 0.0, 5.0, "1/s", f"Yaw attitude P gain [{_ATT}]"),
    ParamSpec("MC_YAW_WEIGHT", _F, 0.4, 0.0, 1.0, "", f"Yaw de-prioritisation in attitude control [{_ATT}]"),
    ParamSpec("MC_ROLLRATE_MAX", _F, 220.0, 0.0, 1800.0, "deg/s", f"Maximum roll rate [{_ATT}]"),
    ParamSpec("MC_PITCHRATE_MAX", _F, 220.0, 0.0, 1800.0, "deg/s", f"Maximum pitch rate [{_ATT}]"),
    ParamSpec("MC_YAWRATE_MAX", _F, 200.0, 0.0, 1800.0, "deg/s", f"Maximum yaw rate [{_ATT}]"),
    ParamSpec("MC_ROLLRATE_P", _F, 0.15, 0.01, 0.5, "", f"Roll rate P gain [{_RATE}]"),
    ParamSpec("MC_ROLLRATE_I", _F, 0.2, 0.0, None, "", f"Roll rate I gain [{_RATE}]"),
    ParamSpec("MC_ROLLRATE_D", _F, 0.003, 0.0, 0.01, "", f"Roll rate D gain [{_RATE}]"),
    ParamSpec("MC_ROLLRATE_K", _F, 1.0, 0.01, 5.0, "", f"Roll rate controller gain scale [{_RATE}]"),
    ParamSpec("MC_RR_INT_LIM", _F, 0.3, 0.0, None, "", f"Roll rate integrator limit [{_RATE}]"),
    ParamSpec("MC_PITCHRATE_P", _F, 0.15, 0.01, 0.6, "", f"Pitch rate P gain [{_RATE}]"),
    ParamSpec("MC_PITCHRATE_I", _F, 0.2, 0.0, None, "", f"Pitch rate I gain [{_RATE}]"),
    ParamSpec("MC_PITCHRATE_D", _F, 0.003, 0.0, None, "", f"Pitch rate D gain [{_RATE}]"),
    ParamSpec("MC_PITCHRATE_K", _F, 1.0, 0.01, 5.0, "", f"Pitch rate controller gain scale [{_RATE}]"),
    ParamSpec("MC_PR_INT_LIM", _F, 0.3, 0.0, None, "", f"Pitch rate integrator limit [{_RATE}]"),
    ParamSpec("MC_YAWRATE_P", _F, 0.2, 0.0, 0.6, "", f"Yaw rate P gain [{_RATE}]"),
    ParamSpec("MC_YAWRATE_I", _F, 0.1, 0.0, None, "", f"Yaw rate I gain [{_RATE}]"),
    ParamSpec("MC_YAWRATE_D", _F, 0.0, 0.0, None, "", f"Yaw rate D gain [{_RATE}]"),
    ParamSpec("MC_YAWRATE_K", _F, 1.0, 0.01, 5.0, "", f"Yaw rate controller gain scale [{_RATE}]"),
    ParamSpec("MC_YR_INT_LIM", _F, 0.3, 0.0, None, "", f"Yaw rate integrator limit [{_RATE}]"),
)

_SPEC_BY_NAME = {s.name: s for s in PARAM_SPECS}


def airframe_tuning() -> dict[str, float]:
    """snakefly's airframe tuning: name -> value of every parameter whose default here is this vehicle's
    tuning and deliberately differs from PX4's generic default (`ParamSpec.px4_default`).

    The built-in autopilot runs these as its defaults; snakefly sets them on real PX4 too, as a PX4
    airframe file would (`sim.px4.simulator.px4_vehicle_params`), so that both fly the same gains.
    """
    return {s.name: float(s.default) for s in PARAM_SPECS if s.px4_default is not None}


class ParameterStore:
    """Typed PX4 parameters with range checks; `revision` increments on every accepted change."""

    def __init__(self, overrides: dict[str, float] | None = None) -> None:
        """Start from the defaults; `overrides` (name -> value) must name known parameters in range.

        Raises ValueError naming the parameter, the value and the accepted range.
        """
        self._values: dict[str, float] = {s.name: float(s.default) for s in PARAM_SPECS}
        self.revision = 0
        for name, value in (overrides or {}).items():
            spec = _SPEC_BY_NAME.get(name)
            if spec is None:
                raise ValueError(f"unknown parameter {name!r}; known parameters: {', '.join(self.names())}")
            problem = spec.check(value)
            if problem is not None:
                raise ValueError(f"parameter override: {problem}")
            self._values[name] = float(value)

    def names(self) -> list[str]:
        """All parameter names in a fixed order (the MAVLink param_index order)."""
        return [s.name for s in PARAM_SPECS]

    def __contains__(self, name: object) -> bool:
        return name in self._values

    def get(self, name: str) -> float:
        """Current value (INT32 parameters come back as whole floats). KeyError for an unknown name."""
        try:
            return self._values[name]
        except KeyError:
            raise KeyError(f"unknown parameter {name!r}") from None

    def set(self, name: str, value: float) -> bool:
        """Set `name` to `value`; False (nothing changes) if the name is unknown or the value refused."""
        spec = _SPEC_BY_NAME.get(name)
        if spec is None or spec.check(value) is not None:
            return False
        self._values[name] = float(value)
        self.revision += 1
        return True

    def why_refused(self, name: str, value: float) -> str | None:
        """The reason `set(name, value)` would return False, or None if it would be accepted."""
        spec = _SPEC_BY_NAME.get(name)
        if spec is None:
            return f"unknown parameter {name!r}"
        return spec.check(value)

    def type(self, name: str) -> int:
        """MAVLink MAV_PARAM_TYPE of `name`: 6 (INT32) or 9 (REAL32)."""
        return self.spec(name).mav_type

    def spec(self, name: str) -> ParamSpec:
        """The `ParamSpec` of `name`; KeyError for an unknown name."""
        try:
            return _SPEC_BY_NAME[name]
        except KeyError:
            raise KeyError(f"unknown parameter {name!r}") from None

    def index(self, name: str) -> int:
        """Position of `name` in `names()` (MAVLink param_index)."""
        return self.names().index(name)
