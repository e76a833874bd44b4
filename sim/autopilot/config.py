"""Settings of the simulated autopilot that are not PX4 parameters (PX4 keeps the like in code or in its boards).

`AutopilotConfig` is read by the commander (`commander`), the navigator (`navigator`), the land detector
(`land_detector`), the offboard intake (`offboard`, through its setpoint limits) and the crash detector
(`crash`); `stack.Autopilot` takes one and hands each part what it reads. PX4 parameters proper
(MPC_*, COM_*, GF_*, MIS_*) are `sim.autopilot.params`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from sim.autopilot.setpoints import SetpointLimits
from sim.world.geofence import GEOFENCE_MARGIN_M


@dataclass(frozen=True)
class AutopilotConfig:
    """Commander settings that are not PX4 parameters (units in the names)."""

    position_loop_divider: int = 5
    """Position control and commander logic run every this many physics steps (50 Hz at 250 Hz)."""
    idle_thrust: float = 0.05
    """Rotor thrust fraction while armed on the ground (PX4 spins armed motors at idle)."""
    geofence_margin_m: float = GEOFENCE_MARGIN_M
    """The fence is the container shrunk by this much on its walls and ceiling (sim.world.geofence, where the
    mission checker takes the room a route needs inside it from)."""
    setpoint_limits: SetpointLimits = field(default_factory=SetpointLimits)
    """The largest offboard setpoint components taken (sim.autopilot.setpoints); larger ones are refused."""
    landed_speed_mps: float = 0.25
    """Land detector: vertical speed below this ..."""
    landed_thrust_ratio: float = 0.8
    """... and collective thrust below this fraction of hover thrust ..."""
    landed_time_s: float = 0.5
    """... for this long means landed."""
    floor_crash_speed_mps: float = 3.0
    """Touching the floor faster than this (vertical) is a crash."""
    floor_crash_tilt_rad: float = math.radians(60.0)
    """Resting on the floor tilted more than this is a crash (tipped over)."""
    truth_log_rate_hz: float = 50.0
    airborne_reset_time_s: float = 1.0
    """Time since boot at which `reset_airborne` puts the vehicle in the air: after the first GPS fix,
    as if it had taken off earlier, so that GPS fixes arrive at their normal cadence from the start."""
    reposition_speed_mps: float = 5.0
    """Horizontal speed of a DO_REPOSITION that gives none (PX4's MPC_XY_CRUISE default, 5 m/s)."""
    reposition_brake_fraction: float = 0.5
    """A reposition ramps up at MPC_ACC_HOR and brakes at this fraction of it (tuned: the goal is
    overshot by under 0.2 m after a 5 m/s glide; PX4 shapes the same move with its jerk limit)."""
