"""The land detector, as PX4's land_detector module (MulticopterLandDetector) decides it, simplified.

`LandDetector.state` is MAVLink's MAV_LANDED_STATE (EXTENDED_SYS_STATE.landed_state): on the ground, taking
off (motors spun up, not yet 0.3 m up), in the air, landing (descending in AUTO_LAND). Touchdown is the
estimate slow (vertical below `landed_speed_mps`, horizontal below twice that) with the collective thrust
below `landed_thrust_ratio` of MPC_THR_HOVER for `landed_time_s`. PX4's detector also looks at the
vertical acceleration and has "maybe landed" stages; this one goes straight to landed. The commander runs
it every cycle (`update`) and disarms COM_DISARM_LAND after `landed_since_s`.
"""

from __future__ import annotations

import math
from enum import IntEnum

from sim.autopilot.config import AutopilotConfig
from sim.autopilot.estimator import StateEstimator
from sim.autopilot.mavlink_log import Severity, StatusLog
from sim.autopilot.params import ParameterStore

LIFT_OFF_HEIGHT_M = 0.3
"""A take-off is in the air once the estimate is this far above the resting height."""


class LandedState(IntEnum):
    """MAVLink MAV_LANDED_STATE."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


class LandDetector:
    """Landed state of the vehicle from its estimate and the thrust it is commanded."""

    def __init__(self, config: AutopilotConfig, params: ParameterStore, log: StatusLog, ground_z_m: float) -> None:
        """`ground_z_m`: estimated down-coordinate of the vehicle's CG resting on the floor."""
        self.config = config
        self.params = params
        self.log = log
        self.ground_z_m = ground_z_m
        self.reset()

    def reset(self) -> None:
        """On the ground, as at boot."""
        self.state = LandedState.ON_GROUND
        self.landed_since_s = 0.0
        """Simulated time of the last touchdown (0 before any)."""
        self._landed_timer_s = 0.0

    def set_in_air(self) -> None:
        """Flying already (a flight started in the air)."""
        self.state = LandedState.IN_AIR

    def motors_spun_up(self) -> None:
        """The motors left idle on the ground: the take-off has begun."""
        if self.state == LandedState.ON_GROUND:
            self.state = LandedState.TAKEOFF

    @property
    def on_ground(self) -> bool:
        """Landed, or taking off and not yet up (where PX4 limits tilt and freezes integrators)."""
        return self.state in (LandedState.ON_GROUND, LandedState.TAKEOFF)

    def update(self, estimator: StateEstimator, landing: bool, collective_thrust: float, now_s: float,
               period_s: float) -> bool:
        """One commander cycle of `period_s`; True when touchdown was detected in it.

        `landing`: the vehicle is in AUTO_LAND; `collective_thrust`: the thrust of the attitude setpoint.
        """
        cfg = self.config
        hover = self.params.get("MPC_THR_HOVER")
        # Landing while still on the floor (a take-off stopped before lift-off) is a landing too: PX4's land
        # detector never left "landed", so the vehicle disarms COM_DISARM_LAND after it, as after any landing.
        spooling_down = self.state == LandedState.TAKEOFF and landing
        if self.state in (LandedState.IN_AIR, LandedState.LANDING) or spooling_down:
            vel = estimator.vel
            slow = abs(vel[2]) < cfg.landed_speed_mps and math.hypot(vel[0], vel[1]) < 2 * cfg.landed_speed_mps
            low_thrust = collective_thrust < cfg.landed_thrust_ratio * hover
            if slow and low_thrust:
                self._landed_timer_s += period_s
            else:
                self._landed_timer_s = 0.0
            if self._landed_timer_s >= cfg.landed_time_s:
                self.state = LandedState.ON_GROUND
                self.landed_since_s = now_s
                self._landed_timer_s = 0.0
                self.log.say(Severity.INFO, "Landing detected")
                return True
            if landing:
                self.state = LandedState.LANDING
            elif self.state == LandedState.LANDING:
                self.state = LandedState.IN_AIR
        elif self.state == LandedState.TAKEOFF and estimator.pos[2] < self.ground_z_m - LIFT_OFF_HEIGHT_M:
            self.state = LandedState.IN_AIR
        return False
