"""The paper's reward terms (section II-B) as pure functions of floats and numpy vectors.

    r_t = R_margin + R_towards + R_smooth + { R_g     if at destination
                                            { R_c     if collision
                                            { R_gf    if the geofence held the vehicle (not in the paper)
                                            { R_stall if the vehicle stalled (not in the paper; off by default)
                                            { R_f     if normal flight

Positions and velocities may be 2-D (the route plane) or 3-D; every vector argument of one call must
have the same length. The env decides arrival, collision, a geofence hold and a stall; `step_reward` only
combines the terms.
Constants come from `policy.config.RewardConfig`; the paper gives none of their values.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from policy.config import RewardConfig

Outcome = Literal["flying", "arrived", "collided", "geofence_hold", "stalled"]
OUTCOMES: tuple[Outcome, ...] = ("flying", "arrived", "collided", "geofence_hold", "stalled")


def _vector(name: str, value: ArrayLike) -> NDArray[np.float64]:
    v = np.asarray(value, dtype=np.float64)
    if v.ndim != 1 or v.shape[0] not in (2, 3) or not np.isfinite(v).all():
        raise ValueError(f"{name} = {value!r}: must be a finite 2- or 3-vector")
    return v


def margin_reward(d_obs_m: float, c1: float, c2_m: float, d_soft_m: float, d_hard_m: float,
                  d_obs_floor_m: float = 0.05) -> float:
    """R_margin, the two-zone obstacle margin penalty.

        R_margin = -C1 (d_soft - d_obs) / (d_soft - d_hard)   if d_hard < d_obs <= d_soft  (soft margin)
                   -C2 / max(d_obs, d_floor)                  if d_obs <= d_hard           (hard margin)
                   0                                          otherwise

    d_obs: minimum distance from the drone to the nearest obstacle surface, metres. d_obs <= 0 (touching
    or inside, i.e. a collision) is clamped to d_floor so the penalty stays finite (-C2 / d_floor).
    At d_obs = d_soft the soft term is 0, so R_margin is continuous there; at d_hard it jumps from -C1 to
    -C2 / d_hard, the hard zone's "rapidly increasing repulsive force".
    """
    if not 0.0 < d_hard_m < d_soft_m:
        raise ValueError(f"margin_reward: need 0 < d_hard_m < d_soft_m, got {d_hard_m}, {d_soft_m}")
    if not d_obs_floor_m > 0.0:
        raise ValueError(f"margin_reward: d_obs_floor_m = {d_obs_floor_m!r} must be > 0")
    if math.isnan(d_obs_m):
        raise ValueError("margin_reward: d_obs_m is NaN")
    if d_obs_m > d_soft_m:
        return 0.0
    if d_obs_m > d_hard_m:
        return -c1 * (d_soft_m - d_obs_m) / (d_soft_m - d_hard_m)
    return -c2_m / max(d_obs_m, d_obs_floor_m)


def towards_reward(v_d: ArrayLike, v_vel: ArrayLike, min_speed_mps: float = 0.05) -> float:
    """R_towards = cos(v_d, v_vel), the cosine between the way to the destination and the velocity.

    v_d: vector from the current position to the destination (any length; only its direction counts).
    v_vel: current velocity, m/s. If |v_vel| < min_speed_mps the velocity has no meaningful direction and
    the term is 0, the cosine's mean over all directions; likewise at the destination (|v_d| = 0).
    """
    d = _vector("towards_reward: v_d", v_d)
    v = _vector("towards_reward: v_vel", v_vel)
    if d.shape != v.shape:
        raise ValueError(f"towards_reward: v_d {d.shape} and v_vel {v.shape} must have the same length")
    d_norm = float(np.linalg.norm(d))
    v_norm = float(np.linalg.norm(v))
    if v_norm < min_speed_mps or d_norm == 0.0:
        return 0.0
    return float(np.clip(d @ v / (d_norm * v_norm), -1.0, 1.0))


def towards_distance_reward(d_t_m: float, k_per_m: float) -> float:
    """R_towards for the paper's "dist" ablation: the Euclidean distance as a negative reward.

        R_towards^dist = -k d_t

    d_t: distance from the current position to the destination, metres. This is the form the paper names
    as the alternative it rejects ("the Euclidean distance away from the destination can be used as a
    negative reward"); it is not scale invariant, which is what the ablation tests.
    """
    if not (math.isfinite(d_t_m) and d_t_m >= 0.0):
        raise ValueError(f"towards_distance_reward: d_t_m = {d_t_m!r} must be a finite distance >= 0")
    return -k_per_m * d_t_m


def smooth_reward(p_prev: ArrayLike, p_now: ArrayLike, p_next: ArrayLike, c3_per_m: float,
                  c4_per_m: float) -> float:
    """R_smooth, eq. 2: a first-order (collinearity) and a second-order smoothness penalty.

        R_smooth = -C3 (|p_t - p_{t-1}| + |p_{t+1} - p_t| - |p_{t+1} - p_{t-1}|)
                   -C4 |p_{t-1} - 2 p_t + p_{t+1}|

    p_prev, p_now, p_next: positions p_{t-1}, p_t, p_{t+1} in metres (p_{t+1} is where action a_t led).
    The first term is 0 exactly when the three points are collinear and in order (any spacing); the
    second is 0 when they are collinear and evenly spaced (constant velocity). (The paper's text writes
    the second-order term as |p_{t+1} + p_{t+1} - 2 p_t|, a typo; the equation above is what it uses.)
    """
    a = _vector("smooth_reward: p_prev", p_prev)
    b = _vector("smooth_reward: p_now", p_now)
    c = _vector("smooth_reward: p_next", p_next)
    if not a.shape == b.shape == c.shape:
        raise ValueError(f"smooth_reward: positions must have the same length, got {a.shape}, {b.shape}, "
                         f"{c.shape}")
    collinearity = float(np.linalg.norm(b - a) + np.linalg.norm(c - b) - np.linalg.norm(c - a))
    # The triangle inequality makes it >= 0; rounding can leave -1e-17.
    collinearity = max(collinearity, 0.0)
    second_order = float(np.linalg.norm(a - 2.0 * b + c))
    return -c3_per_m * collinearity - c4_per_m * second_order


def forward_reward(p_now: ArrayLike, p_next: ArrayLike, route_start: ArrayLike, route_end: ArrayLike,
                   forward_per_m: float, deviation_per_m: float) -> float:
    """R_f, normal flight: a reward for progress along the route minus a penalty for leaving it.

        R_f = k_fwd (s(p_{t+1}) - s(p_t)) - k_dev e(p_{t+1})

    s(p) = (p - A) . u is the arc length of p's projection on the route A -> B (u = (B - A)/|B - A|),
    e(p) = |(p - A) - s(p) u| the distance from the route line, both in metres. Progress backwards is
    negative. The route is the paper's "predefined path", the segment from start to destination.
    """
    p0 = _vector("forward_reward: p_now", p_now)
    p1 = _vector("forward_reward: p_next", p_next)
    a = _vector("forward_reward: route_start", route_start)
    b = _vector("forward_reward: route_end", route_end)
    if not p0.shape == p1.shape == a.shape == b.shape:
        raise ValueError("forward_reward: positions and route ends must have the same length")
    length = float(np.linalg.norm(b - a))
    if length == 0.0:
        raise ValueError(f"forward_reward: route_start == route_end = {a}: the route has no direction")
    u = (b - a) / length
    s0 = float((p0 - a) @ u)
    s1 = float((p1 - a) @ u)
    deviation = float(np.linalg.norm((p1 - a) - s1 * u))
    return forward_per_m * (s1 - s0) - deviation_per_m * deviation


@dataclass(frozen=True)
class RewardTerms:
    """One step's reward, term by term (for the env's `info`); terms not in play are 0.

    Exactly one of goal / collision / geofence / stall / forward is in play, by the step's outcome.
    """

    margin: float
    """R_margin."""
    towards: float
    """R_towards (cosine, or -k d_t in the distance ablation)."""
    smooth: float
    """R_smooth (0 when the smoothness ablation switches it off)."""
    goal: float
    """R_g if the vehicle arrived this step, else 0."""
    collision: float
    """R_c if the vehicle collided this step, else 0."""
    geofence: float
    """R_gf if the geofence took the vehicle out of OFFBOARD this step, else 0."""
    stall: float
    """R_stall if the env's stall termination ended the episode this step, else 0."""
    forward: float
    """R_f if this was normal flight, else 0."""

    @property
    def total(self) -> float:
        """r_t, the sum of all terms."""
        return (self.margin + self.towards + self.smooth + self.goal + self.collision + self.geofence + self.forward
                + self.stall)

    def as_info(self) -> dict[str, float]:
        """The terms and the total, keyed `reward_<term>`, for a Gymnasium `info` dict."""
        terms = {f"reward_{name}": value for name, value in asdict(self).items()}
        terms["reward_total"] = self.total
        return terms


def step_reward(cfg: RewardConfig, outcome: Outcome, d_obs_m: float, to_target_m: ArrayLike,
                velocity_mps: ArrayLike, p_prev: ArrayLike, p_now: ArrayLike, p_next: ArrayLike,
                route_start: ArrayLike, route_end: ArrayLike) -> RewardTerms:
    """r_t for the transition p_t -> p_{t+1}, every term on its own.

    outcome: "arrived", "collided", "geofence_hold", "stalled" or "flying" (the env decides; a time-out is
    "flying").
    d_obs_m: distance from p_{t+1} to the nearest obstacle surface, metres.
    to_target_m: destination minus p_{t+1} (its norm is d_t for the distance ablation).
    velocity_mps: the velocity at t+1. p_prev, p_now, p_next: p_{t-1}, p_t, p_{t+1} (at an episode's first
    step pass p_prev = p_now: no history, and R_smooth sees a start from rest).
    """
    if outcome not in OUTCOMES:
        raise ValueError(f"step_reward: outcome = {outcome!r}: use one of {', '.join(OUTCOMES)}")
    margin = margin_reward(d_obs_m, cfg.c1_margin_soft, cfg.c2_margin_hard_m, cfg.d_soft_m, cfg.d_hard_m,
                           cfg.d_obs_floor_m)
    if cfg.target_encoding == "unit_vector":
        towards = towards_reward(to_target_m, velocity_mps, cfg.min_speed_mps)
    else:
        towards = towards_distance_reward(float(np.linalg.norm(_vector("to_target_m", to_target_m))),
                                          cfg.towards_distance_per_m)
    smooth = smooth_reward(p_prev, p_now, p_next, cfg.c3_collinearity_per_m, cfg.c4_second_order_per_m) \
        if cfg.use_smoothness else 0.0
    goal = cfg.r_goal if outcome == "arrived" else 0.0
    collision = cfg.r_collision if outcome == "collided" else 0.0
    geofence = cfg.r_geofence_hold if outcome == "geofence_hold" else 0.0
    stall = cfg.r_stall if outcome == "stalled" else 0.0
    forward = forward_reward(p_now, p_next, route_start, route_end, cfg.forward_per_m, cfg.deviation_per_m) \
        if outcome == "flying" else 0.0
    return RewardTerms(margin=margin, towards=towards, smooth=smooth, goal=goal, collision=collision,
                       geofence=geofence, stall=stall, forward=forward)
