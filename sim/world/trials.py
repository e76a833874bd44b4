"""The trial rules, written once: where a trial starts, when it has reached the goal, and when it has stalled.

The env (`policy.env.NavEnv`), the full pipeline (`lab.evaluate_full`, `lab.truth`) and the bridge
(`bridge.step.GoalAcceptance`) all call these functions, so that "trial i starts here" and "the vehicle
arrived" mean one thing everywhere (docs/missions.md, docs/metrics.md).

Start. Trial i of an evaluation seeded S uses the seed s = S + i (`trial_seed`). Its start is the route
start plus a uniform draw in the mission's jitter box (`draw_start`):

    p_0 = start + u,   u_k ~ U(-j_k, j_k) for k = x, y, z   (j = trials.start_jitter_m)

drawn as one `Generator.uniform(-j, j)` call, the first draw from the trial's generator. The env draws
it from its `np_random`, which `reset(seed=s)` builds as `numpy.random.default_rng(s)` builds its
generator (both PCG64 on `SeedSequence(s)`), so `trial_start(mission, s)` is the start of
`NavEnv.reset(seed=s)` on the same mission and of the full pipeline's trial seeded s.

Arrival, on the truth. The paper's reward pays R_g "if at destination" and R_c "if collision", and its
success rate (SR) counts the trials that reached the destination without a collision. Here the
destination is the goal ball of the route:

    arrived at a step  <=>  not crashed  and  |p - g| <= r_g      (`step_outcome`, `in_goal_ball`)

with p the TRUE position (mission frame), g = route.goal and r_g = route.goal_radius_m; exactly on the
radius counts as arrived, and a crash in the same step wins (the step is a collision). On a sampled
trajectory the arrival time t_arr is the first entry into the same ball along the samples joined by
straight lines (`sim.world.metrics.arrival_time_s`); it counts only strictly before the first collision
t_col (`arrived_before_collision`).

The companion computer has only its estimate; its rule, `bridge.step.GoalAcceptance`, is the estimate-side
counterpart (a smaller acceptance radius, and "passed the goal") built on `within_radius`.

Stall, on the truth. A vehicle has stalled over a window of samples when every sample lies within
STALL_DISTANCE_M of the newest one (`stalled`):

    stalled  <=>  max_i |p_i - p_n| < d_stall      (i over the window's samples, p_n the newest; d_stall = 0.5 m)

Which samples make the window is the caller's: the evaluation's stall window (`policy.evaluate.run_trial`,
the newest sample at least the window's seconds old onwards) and the env's training-time stall termination
(`policy.env.EnvConfig.stall_window_s`, the last window's worth of policy steps).

Pure functions of numpy arrays; nothing here imports more than numpy, so the companion install can use it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

if TYPE_CHECKING:
    from sim.world.mission import Mission

__all__ = ["ARRIVED", "COLLIDED", "FLYING", "STALL_DISTANCE_M", "TruthOutcome", "arrived_before_collision",
           "draw_start", "in_goal_ball", "stalled", "step_outcome", "trial_seed", "trial_start", "within_radius"]

TruthOutcome = Literal["flying", "arrived", "collided"]
"""What the truth says of one step: still flying, at the destination, or a collision."""
FLYING: TruthOutcome = "flying"
ARRIVED: TruthOutcome = "arrived"
COLLIDED: TruthOutcome = "collided"


# --- where a trial starts ---------------------------------------------------------------------------


def trial_seed(seed: int, index: int) -> int:
    """The seed of trial `index` (0-based) of an evaluation seeded `seed`: s = S + i."""
    return seed + index


def draw_start(start_m: ArrayLike, jitter_m: ArrayLike, rng: np.random.Generator) -> NDArray[np.float64]:
    """The jittered start p_0 = start + u, u_k ~ U(-j_k, j_k) per mission axis; one draw of three from `rng`.

    `start_m` is the route start and `jitter_m` the half-widths j (x, y, z; metres, >= 0), both in the
    mission frame. The draw is a single `rng.uniform(-j, j)`: its order and size are part of the rule, since
    whatever the caller draws next (the env's sensor seed) comes after it.
    """
    jitter = np.asarray(jitter_m, dtype=np.float64)
    return np.asarray(start_m, dtype=np.float64) + rng.uniform(-jitter, jitter)


def trial_start(mission: Mission, seed: int) -> tuple[float, float, float]:
    """The start of the trial seeded `seed` (mission frame): `draw_start` from `numpy.random.default_rng(seed)`.

    The route start and `trials.start_jitter_m` are the mission's; this is where `NavEnv.reset(seed=seed)` puts
    the vehicle on that mission, and where the full pipeline's bridge flies to before the actor starts.
    """
    start = draw_start(mission.route.start, mission.trials.start_jitter_m, np.random.default_rng(seed))
    return float(start[0]), float(start[1]), float(start[2])


# --- when a trial has arrived -----------------------------------------------------------------------


def within_radius(offset_m: ArrayLike, radius_m: float) -> bool:
    """Whether |d| <= r for an offset d (metres, any frame); the boundary counts as within."""
    return float(np.linalg.norm(offset_m)) <= radius_m


def in_goal_ball(position_m: ArrayLike, goal_m: ArrayLike, goal_radius_m: float) -> bool:
    """Whether the point p lies in the goal ball: |p - g| <= r_g (mission frame, metres; on the radius: yes)."""
    return within_radius(np.asarray(position_m, dtype=np.float64) - np.asarray(goal_m, dtype=np.float64),
                         goal_radius_m)


def step_outcome(true_position_m: ArrayLike, goal_m: ArrayLike, goal_radius_m: float,
                 crashed: bool) -> TruthOutcome:
    """The truth rule at one step: COLLIDED if crashed, else ARRIVED if |p - g| <= r_g, else FLYING.

    p is the true position after the step (where the vehicle hit, on a crash). A crash wins over arrival
    in the same step: the paper's R_c "if collision" then, not R_g "if at destination".
    """
    if crashed:
        return COLLIDED
    return ARRIVED if in_goal_ball(true_position_m, goal_m, goal_radius_m) else FLYING


def arrived_before_collision(arrival_time_s: float | None, collision_time_s: float | None) -> bool:
    """The truth rule on a trajectory: t_arr exists and (no collision or t_col > t_arr).

    t_arr is the first entry into the goal ball (`sim.world.metrics.arrival_time_s`), t_col the first
    collision. A collision at the very moment of arrival wins, as in a step; one after arrival does not undo it.
    """
    return arrival_time_s is not None and (collision_time_s is None or collision_time_s > arrival_time_s)


# --- when a trial has stalled -----------------------------------------------------------------------

STALL_DISTANCE_M = 0.5
"""A vehicle has stalled over a window when it moved less than this (metres) in it: `stalled`."""


def stalled(positions_m: ArrayLike, distance_m: float = STALL_DISTANCE_M) -> bool:
    """Whether a window of positions shows a stall: every one lies less than `distance_m` from the newest.

    `positions_m` is the window's samples, oldest first, shape (n, 2 or 3), metres in any one frame; the
    caller chooses the window (its length in seconds or steps). An empty window is no stall.
    """
    recent = np.asarray(positions_m, dtype=np.float64)
    if recent.size == 0:
        return False
    if recent.ndim != 2:
        raise ValueError(f"stalled: positions_m has shape {recent.shape}; give (n, 2) or (n, 3) positions")
    return float(np.max(np.linalg.norm(recent - recent[-1], axis=1))) < distance_m
