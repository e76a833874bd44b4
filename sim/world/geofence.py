"""The vehicle's geofence, derived from the mission's container, and the room a route needs inside it.

The simulated autopilot keeps the vehicle inside the container shrunk by `GEOFENCE_MARGIN_M` on its
four walls and its ceiling (the floor is for landing): leaving it triggers PX4's geofence action
(GF_ACTION), and arming outside it is denied. A mission is only flyable when its route start (with
every start its trials may draw) and its goal lie at least `ROUTE_FENCE_CLEARANCE_M` inside that
fence: a vehicle hovering right on the fence breaches it with the first centimetre of drift, and the
fence's prediction of where a braking vehicle stops adds its speed's stopping distance. The mission
checker (`sim.world.mission`) enforces that rule, so every mission `snakefly scene check` accepts can be
armed, taken off and flown. Coordinates are in the mission frame (metres, z up; docs/conventions.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

from numpy.typing import ArrayLike

if TYPE_CHECKING:
    from sim.world.mission_model import Container

GEOFENCE_MARGIN_M = 1.0
"""The fence is the container less this on its walls and ceiling: more than the vehicle's collision radius
(0.34 m), so that a vehicle held at the fence does not touch the wall."""
ROUTE_FENCE_CLEARANCE_M = 0.5
"""Least distance of the route start (every jittered start) and goal from the fence: GPS-level drift of a
hovering vehicle and the fence's predicted stopping point at the speeds of the start phase stay inside."""


@dataclass(frozen=True)
class Geofence:
    """An axis-aligned box fence in the mission frame: x and y limits and a ceiling (no floor)."""

    x_min_m: float
    x_max_m: float
    y_min_m: float
    y_max_m: float
    z_max_m: float

    @classmethod
    def of_container(cls, container: Container, margin_m: float = GEOFENCE_MARGIN_M) -> Geofence:
        """The container shrunk by `margin_m` on its walls and ceiling."""
        half = container.width_m / 2.0
        return cls(margin_m, container.length_m - margin_m, -half + margin_m, half - margin_m,
                   container.height_m - margin_m)

    def contains(self, point_m: ArrayLike) -> bool:
        """Whether a mission-frame point is inside (on the boundary counts as inside)."""
        return self.inside_distance_m(point_m) >= 0.0

    def inside_distance_m(self, point_m: ArrayLike) -> float:
        """Distance from the point to the nearest fence face, negative outside (the floor is no face)."""
        x, y, z = (float(v) for v in point_m)  # type: ignore[union-attr]
        return min(x - self.x_min_m, self.x_max_m - x, y - self.y_min_m, self.y_max_m - y, self.z_max_m - z)

    def predicted_stop_m(self, point_m: ArrayLike, velocity_mps: ArrayLike, braking_mps2: float) \
            -> tuple[float, float, float]:
        """Where a vehicle at `point_m` flying `velocity_mps` (mission frame) stops braking at `braking_mps2`
        horizontally and climbing no further: the point PX4's predicted fence (GF_PREDICT) checks."""
        x, y, z = (float(v) for v in point_m)  # type: ignore[union-attr]
        vx, vy, vz = (float(v) for v in velocity_mps)  # type: ignore[union-attr]
        t_stop_s = math.hypot(vx, vy) / (2.0 * braking_mps2)
        vz_up = max(0.0, vz)
        return x + vx * t_stop_s, y + vy * t_stop_s, z + vz_up * vz_up / (2.0 * braking_mps2)

    def clamp(self, point_m: ArrayLike) -> tuple[float, float, float]:
        """The nearest point inside the fence."""
        x, y, z = (float(v) for v in point_m)  # type: ignore[union-attr]
        return (min(max(x, self.x_min_m), self.x_max_m), min(max(y, self.y_min_m), self.y_max_m),
                min(z, self.z_max_m))

    def describe(self) -> str:
        """The limits, for messages: 'x in [1, 19], y in [-6.5, 6.5], z <= 14 m'."""
        return (f"x in [{self.x_min_m:g}, {self.x_max_m:g}], y in [{self.y_min_m:g}, {self.y_max_m:g}], "
                f"z <= {self.z_max_m:g} m")


def start_box_corners(start_m: ArrayLike, jitter_m: ArrayLike) -> list[tuple[float, float, float]]:
    """The 8 corners of the box of starts a mission's trials may draw (start +- jitter per axis)."""
    sx, sy, sz = (float(v) for v in start_m)  # type: ignore[union-attr]
    jx, jy, jz = (float(v) for v in jitter_m)  # type: ignore[union-attr]
    return [(sx + a * jx, sy + b * jy, sz + c * jz) for a in (-1, 1) for b in (-1, 1) for c in (-1, 1)]

