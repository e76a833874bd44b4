"""Crash detection from the ground truth: what PX4's failure detector and land detector would see of a crash.

A real vehicle learns of a collision from its own sensors (PX4: the failure detector's attitude limits,
the land detector's free-fall and ground contact); the simulator knows the exact geometry, so it decides
from the truth, every physics step: touching an obstacle, a wall or the ceiling (the mission's `Scene`,
sim.world.geometry), hitting the floor faster than `floor_crash_speed_mps`, or lying on it tilted more
than `floor_crash_tilt_rad`. `CrashDetector.check` only says what happened; the commander disarms
(`Commander.crash`) and the autopilot logs it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

from sim.autopilot.config import AutopilotConfig
from sim.vehicle.quadrotor import QuadrotorVehicle
from sim.world.mission import Mission

if TYPE_CHECKING:
    from sim.world.geometry import Scene

FLOOR_QUERY_CLEARANCE_M = 1e-3
"""The obstacle query raises the sphere this far above touching the floor (the floor is checked apart)."""


@dataclass(frozen=True)
class Crash:
    """What a crash was: `event` for the truth log (its first word), `detail` for the status listener."""

    event: str
    detail: str


def load_scene(mission: Mission) -> Scene | None:
    """The mission's exact geometry (sim.world.geometry, written separately); None if it is not available."""
    try:
        from sim.world.geometry import Scene
    except ImportError:  # pragma: no cover - geometry is part of the package; guard for partial checkouts
        return None
    return Scene.from_mission(mission)


class CrashDetector:
    """Floor, obstacle, wall and ceiling contact of the true vehicle, checked every physics step."""

    def __init__(self, config: AutopilotConfig, scene: Scene | None) -> None:
        self.config = config
        self.scene = scene
        """The mission's geometry (None: obstacles and walls are not checked)."""
        self.reset(on_ground=True)

    def reset(self, on_ground: bool) -> None:
        """Forget the previous step (a new flight starts, on the floor or in the air)."""
        self._clear_m = -1.0
        self._reference = (0.0, 0.0, 0.0)
        self._was_on_ground = on_ground
        self._last_descent_mps = 0.0

    def check(self, vehicle: QuadrotorVehicle) -> Crash | None:
        """The crash of this physics step, or None."""
        v = vehicle
        radius = v.config.collision_radius_m
        # Floor: touching down is normal; hard or sideways contact is a crash.
        on_ground = v.on_ground()
        if on_ground and not self._was_on_ground and self._last_descent_mps > self.config.floor_crash_speed_mps:
            return Crash(f"crash_floor impact {self._last_descent_mps:.1f} m/s",
                         f"floor impact at {self._last_descent_mps:.1f} m/s")
        if on_ground:
            tilt = math.acos(max(-1.0, min(1.0, math.cos(v.roll_rad) * math.cos(v.pitch_rad))))
            if tilt > self.config.floor_crash_tilt_rad:
                return Crash("crash_floor tipped over", "tipped over on the floor")
        self._was_on_ground = on_ground
        self._last_descent_mps = v.vz_mps
        if self.scene is None:
            return None
        # Obstacles, walls and ceiling: exact distance, queried only when the vehicle may have moved
        # close enough (the distance changes by at most the distance travelled).
        x, y, z = v.px_m, -v.py_m, -v.pz_m
        rx, ry, rz = self._reference
        moved = math.sqrt((x - rx) ** 2 + (y - ry) ** 2 + (z - rz) ** 2)
        if moved < self._clear_m:
            return None
        zq = max(z, radius + FLOOR_QUERY_CLEARANCE_M)
        d = self.scene.distance((x, y, zq))
        self._reference = (x, y, z)
        self._clear_m = d - radius
        if d <= radius:
            return Crash("collision", f"collision with {self.what_was_hit((x, y, zq))}")
        return None

    def what_was_hit(self, point: tuple[float, float, float]) -> str:
        """What a collision at `point` (mission frame) touched: the mission's obstacle, as its file names it
        (`obstacles[1] (cylinder)`), or the container's "wall" or "ceiling" (the floor is checked apart)."""
        assert self.scene is not None
        _, index = self.scene.distance_and_obstacle(point)
        if index >= 0:
            return f"obstacles[{index}] ({self.scene.mission.obstacles[index].shape})"
        c = self.scene.mission.container
        x, y, z = point
        wall_gap = min(x, c.length_m - x, c.width_m / 2 - y, c.width_m / 2 + y)
        return "ceiling" if c.height_m - z < wall_gap else "wall"
