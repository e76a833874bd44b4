"""The SITL's ground truth of a flight: where its truth log is, and the route-following segment in it.

`snakefly fly`, the full-pipeline evaluation and the replay report measure a flight over the same
segment (docs/bridge.md): from the actor's first step to arrival, collision or stop.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bridge.flight_result import FlightResult

TRUTH_LOG_LINE = "truth log:"
"""How the SITL announces its truth log on its console ("  truth log: PATH")."""


def truth_log_from_output(sitl_output: Sequence[str], log_dir: Path) -> Path | None:
    """The truth log the SITL announced ("  truth log: PATH"), else the newest CSV in the log dir."""
    for line in sitl_output:
        if line.strip().startswith(TRUTH_LOG_LINE):
            return Path(line.split(TRUTH_LOG_LINE, 1)[1].strip())
    found = sorted(log_dir.glob("*.csv"), key=lambda p: p.stat().st_mtime)
    return found[-1] if found else None


def truth_segment(truth_path: Path, result: FlightResult, route: Any = None) -> tuple[Any, Any] | tuple[None, None]:
    """(route-following Trajectory, whole-flight mission-frame positions) from the SITL's truth log.

    The segment runs from the actor's first step to the end of the route phase, extended to a
    collision recorded in the truth log. With the mission's `route`, it ends where the truth first
    enters the goal ball, if that is before any collision (`sim.world.trials.arrived_before_collision`,
    the env's rule on a sampled path), as an env episode does: what the vehicle does after arriving
    (braking, holding) is not route following.
    """
    from sim.world.frames import ned_to_mission
    from sim.world.metrics import Trajectory, arrival_time_s
    from sim.world.trials import arrived_before_collision
    from sim.world.truth_log import read_truth_log

    truth = read_truth_log(truth_path)
    whole = ned_to_mission(truth.position_ned_m)
    t0, t1 = result.route_start_vehicle_s, result.route_end_vehicle_s
    if t0 is None or len(truth.t_s) < 2:
        return None, whole
    collision = truth.collision_time_s
    collision = collision if collision is not None and collision >= t0 else None
    end = t1 if t1 is not None else float(truth.t_s[-1])
    if collision is not None:
        end = max(end, collision)
    keep = (truth.t_s >= t0) & (truth.t_s <= end + 1e-9)
    t, p = truth.t_s[keep], truth.position_ned_m[keep]
    t, unique = np.unique(t, return_index=True)  # an event row repeats its time
    p = p[unique]
    if len(t) < 2:
        return None, whole
    if collision is not None:
        collision = min(max(collision, float(t[0])), float(t[-1]))
    trajectory = Trajectory.from_ned(t, p, collision)
    arrived_s = arrival_time_s(trajectory, route) if route is not None else None
    if arrived_before_collision(arrived_s, collision):
        last = min(int(np.searchsorted(t, arrived_s, side="left")), len(t) - 1)  # the first sample inside
        until = np.arange(len(t)) <= last
        if np.count_nonzero(until) >= 2:
            trajectory = Trajectory.from_ned(t[until], p[until], None)
    return trajectory, whole
