"""The route frame: x along the predefined route (start -> goal), y to its left, z up.

The policy acts and observes in this frame, so that a route running in any direction looks the same
to it. It is the mission frame turned about z by the route's heading; see docs/conventions.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from sim.world.mission import Route


@dataclass(frozen=True)
class RouteFrame:
    """Route geometry in the mission frame and the rotation between mission and route frames."""

    start_m: NDArray[np.float64]
    goal_m: NDArray[np.float64]
    heading_rad: float
    """Heading of the route's horizontal direction, counter-clockwise from mission +x."""

    @classmethod
    def from_route(cls, route: Route) -> RouteFrame:
        """The frame of a mission's route; a vertical route has no heading and is refused."""
        start = np.asarray(route.start, dtype=np.float64)
        goal = np.asarray(route.goal, dtype=np.float64)
        dx, dy = goal[0] - start[0], goal[1] - start[1]
        if math.hypot(dx, dy) < 1e-6:
            raise ValueError("route start and goal are vertically above each other: the route has no heading")
        return cls(start_m=start, goal_m=goal, heading_rad=math.atan2(dy, dx))

    @property
    def length_m(self) -> float:
        """Length of the route segment."""
        return float(np.linalg.norm(self.goal_m - self.start_m))

    def mission_to_route(self, v: ArrayLike) -> NDArray[np.float64]:
        """A mission-frame vector (..., 2 or 3) in route-frame axes (x along, y left)."""
        v = np.asarray(v, dtype=np.float64)
        c, s = math.cos(self.heading_rad), math.sin(self.heading_rad)
        out = v.copy()
        out[..., 0] = c * v[..., 0] + s * v[..., 1]
        out[..., 1] = -s * v[..., 0] + c * v[..., 1]
        return out

    def route_to_mission(self, v: ArrayLike) -> NDArray[np.float64]:
        """A route-frame vector (..., 2 or 3) in mission-frame axes."""
        v = np.asarray(v, dtype=np.float64)
        c, s = math.cos(self.heading_rad), math.sin(self.heading_rad)
        out = v.copy()
        out[..., 0] = c * v[..., 0] - s * v[..., 1]
        out[..., 1] = s * v[..., 0] + c * v[..., 1]
        return out

    def progress_m(self, position_m: ArrayLike) -> float:
        """Distance along the route of the point's projection, clipped to [0, length]."""
        axis = (self.goal_m - self.start_m) / self.length_m
        s = float((np.asarray(position_m, dtype=np.float64) - self.start_m) @ axis)
        return min(max(s, 0.0), self.length_m)

    def point_at(self, progress_m: float) -> NDArray[np.float64]:
        """The route point at a given progress (clipped to the segment)."""
        s = min(max(progress_m, 0.0), self.length_m)
        return self.start_m + (self.goal_m - self.start_m) * (s / self.length_m)

    def deviation_m(self, position_m: ArrayLike) -> float:
        """Distance from the point to the route segment."""
        p = np.asarray(position_m, dtype=np.float64)
        return float(np.linalg.norm(p - self.point_at(self.progress_m(p))))
