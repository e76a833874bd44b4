"""The paper's flight metrics, as pure functions over a time-stamped trajectory.

A `Trajectory` is what is measured: sample times and positions in the mission frame (metres, z up),
and the time of the first collision if there was one. Callers pass the route-following segment of a
flight (from the moment the policy takes over at the route start to arrival, collision or time-out);
takeoff and landing are not the policy's work and do not belong in it.

Per-flight metrics (formulas in each docstring, the why in docs/metrics.md):
`success`, `arrival_time_s`, `average_acceleration_mps2`, `average_curvature_per_m`, `cac_percent`,
`path_length_m`, `min_clearance_m`, `route_deviation_m`, and `compute_metrics`, which gathers them in a
`FlightMetrics`. Beside the paper's, snakefly measures the commanded velocity setpoints of the same segment
(`sim.world.setpoint_metrics`: `mean_setpoint_change_mps`, `p95_setpoint_change_mps` and
`lateral_power_above_1hz`), which see an actor's chatter that the vehicle's velocity loop filters out of the
flown path; `compute_metrics` takes them too. Aggregates over
many trials: `wilson_interval`, `mean_interval`, `success_rate`, `summarize`, each saying which trials it uses.

Sampling: positions are interpolated onto a uniform time grid (cubic spline) and smoothed with a
Savitzky-Golay filter, whose analytic derivatives give velocity and acceleration. Everything else works
on the samples as given, joined by straight lines. All constants are in `MetricsConfig`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.interpolate import CubicSpline
from scipy.signal import savgol_filter
from scipy.stats import t as student_t

from sim.validation import require_fields_positive, require_whole_number
from sim.world.frames import ned_to_mission
from sim.world.setpoint_metrics import SetpointSequence, setpoint_metrics
from sim.world.trials import arrived_before_collision, in_goal_ball

if TYPE_CHECKING:
    from sim.world.mission import Mission, Route

DistanceFn = Callable[[NDArray[np.float64]], float]


@dataclass(frozen=True)
class Trajectory:
    """A flown path: `t_s` (N,) strictly increasing seconds, `position_m` (N, 3) in the mission frame.

    `collision_time_s` is the time of the first collision (within the sampled span), None if none.
    The arrays are copied and made read-only, so a Trajectory cannot change after it is built.
    """

    t_s: NDArray[np.float64]
    position_m: NDArray[np.float64]
    collision_time_s: float | None = None

    def __post_init__(self) -> None:
        t = np.array(self.t_s, dtype=np.float64)
        p = np.array(self.position_m, dtype=np.float64)
        if t.ndim != 1:
            raise ValueError(f"Trajectory.t_s must be a 1-D array of times, got shape {t.shape}; "
                             f"pass one time per sample")
        if t.size < 2:
            raise ValueError(f"Trajectory.t_s has {t.size} sample(s); a trajectory needs at least 2")
        if p.shape != (t.size, 3):
            raise ValueError(f"Trajectory.position_m must have shape ({t.size}, 3) to match t_s, "
                             f"got {p.shape}; pass one (x, y, z) row per time sample")
        if not np.all(np.isfinite(t)):
            bad = int(np.flatnonzero(~np.isfinite(t))[0])
            raise ValueError(f"Trajectory.t_s[{bad}] = {t[bad]} is not finite; drop or repair that sample")
        if not np.all(np.isfinite(p)):
            bad = int(np.flatnonzero(~np.all(np.isfinite(p), axis=1))[0])
            raise ValueError(f"Trajectory.position_m[{bad}] = {p[bad].tolist()} is not finite; "
                             f"drop or repair that sample")
        steps = np.diff(t)
        if np.any(steps <= 0.0):
            bad = int(np.flatnonzero(steps <= 0.0)[0])
            raise ValueError(f"Trajectory.t_s must be strictly increasing, but t_s[{bad}] = {t[bad]} and "
                             f"t_s[{bad + 1}] = {t[bad + 1]}; sort the samples and drop duplicates")
        ct = self.collision_time_s
        if ct is not None:
            ct = float(ct)
            if not (math.isfinite(ct) and t[0] <= ct <= t[-1]):
                raise ValueError(f"Trajectory.collision_time_s = {ct} lies outside the sampled span "
                                 f"[{t[0]}, {t[-1]}] s; pass the samples up to the collision, or None "
                                 f"if there was no collision")
        t.setflags(write=False)
        p.setflags(write=False)
        object.__setattr__(self, "t_s", t)
        object.__setattr__(self, "position_m", p)
        object.__setattr__(self, "collision_time_s", ct)

    @classmethod
    def from_ned(cls, t_s: ArrayLike, position_ned_m: ArrayLike,
                 collision_time_s: float | None = None) -> Trajectory:
        """Build from positions in PX4's local NED frame (home at the mission origin), e.g. a log."""
        return cls(np.asarray(t_s, dtype=np.float64), ned_to_mission(position_ned_m), collision_time_s)

    @property
    def duration_s(self) -> float:
        """Time from the first to the last sample."""
        return float(self.t_s[-1] - self.t_s[0])

    @property
    def collided(self) -> bool:
        """Whether a collision is recorded."""
        return self.collision_time_s is not None

    def position_at(self, time_s: float) -> NDArray[np.float64]:
        """Position at `time_s`, linear between samples (the same path the other metrics use)."""
        return np.array([np.interp(time_s, self.t_s, self.position_m[:, k]) for k in range(3)])


@dataclass(frozen=True)
class MetricsConfig:
    """Sampling constants of the metrics; the defaults are argued for in docs/metrics.md."""

    # Rate of the uniform time grid the positions are interpolated onto before differentiating.
    resample_rate_hz: float = 200.0
    # Length of the Savitzky-Golay window that smooths positions and gives their derivatives.
    smoothing_window_s: float = 1.0
    # Polynomial order of that filter: 4 keeps the curvature bias on a 1 rad/s turn below 3e-4.
    smoothing_polyorder: int = 4
    # Samples slower than this (hover, takeoff) are left out of the curvature average.
    min_speed_mps: float = 0.2
    # Largest spacing along the path at which a distance function is evaluated for min clearance.
    clearance_step_m: float = 0.05

    def __post_init__(self) -> None:
        require_fields_positive(self, ("resample_rate_hz", "smoothing_window_s", "min_speed_mps", "clearance_step_m"))
        # At least 2: acceleration is a second derivative.
        require_whole_number("MetricsConfig", "smoothing_polyorder", self.smoothing_polyorder, minimum=2)
        min_window_s = (self.smoothing_polyorder + 2) / self.resample_rate_hz
        if self.smoothing_window_s < min_window_s:
            raise ValueError(f"MetricsConfig.smoothing_window_s = {self.smoothing_window_s} s holds fewer "
                             f"than smoothing_polyorder + 2 samples at {self.resample_rate_hz} Hz; make it "
                             f"at least {min_window_s:.4f} s")


DEFAULT_CONFIG = MetricsConfig()


# --- smoothing -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SmoothedTrajectory:
    """Positions, velocities and accelerations on a uniform time grid (mission frame, SI units)."""

    t_s: NDArray[np.float64]
    position_m: NDArray[np.float64]
    velocity_mps: NDArray[np.float64]
    acceleration_mps2: NDArray[np.float64]

    def as_trajectory(self, collision_time_s: float | None = None) -> Trajectory:
        """The smoothed positions as a Trajectory, e.g. to measure the path length of a noisy log."""
        return Trajectory(self.t_s, self.position_m, collision_time_s)


def smooth(traj: Trajectory, config: MetricsConfig = DEFAULT_CONFIG) -> SmoothedTrajectory | None:
    """Resample `traj` uniformly in time and smooth it; None if it is too short to differentiate.

    The grid has n = ceil(duration * resample_rate_hz) + 1 points from the first to the last sample
    (spacing h <= 1 / resample_rate_hz). Positions on it come from a not-a-knot cubic spline through the
    samples, which reproduces straight constant-speed motion exactly and has O(h_in^4) error on smooth
    paths, so the grid adds no corner noise of its own. A Savitzky-Golay filter (window w =
    smoothing_window_s rounded to an odd number of grid points, at most n; order smoothing_polyorder)
    then fits a local polynomial around each point; its value and first two derivatives are the
    position, velocity and acceleration. Before filtering, the least-squares straight constant-velocity
    fit to the samples is subtracted (and added back after), so rounding in the filter cannot give a
    straight line a spurious acceleration. Too short means fewer than smoothing_polyorder + 2 grid points.
    """
    order = config.smoothing_polyorder
    n = math.ceil(traj.duration_s * config.resample_rate_hz - 1e-9) + 1
    window = round(config.smoothing_window_s * config.resample_rate_hz) | 1
    window = min(window, n if n % 2 == 1 else n - 1)
    if window < order + 2:
        return None
    t = np.linspace(traj.t_s[0], traj.t_s[-1], n)
    h = float(t[1] - t[0])
    # Filter only what a straight constant-velocity fit leaves over. The filter's derivative weights
    # sum to zero only up to rounding (about 1e-8 of the signal for a 1 s window), so filtering raw
    # positions gives a straight line 1e-7 m/s^2 of acceleration; the residual makes it 1e-13. The fit
    # itself is added back exactly: its velocity is constant and its acceleration zero.
    t_mid = 0.5 * (traj.t_s[0] + traj.t_s[-1])
    slope, offset = np.polyfit(traj.t_s - t_mid, traj.position_m, 1)
    residual = traj.position_m - (offset + np.outer(traj.t_s - t_mid, slope))
    rel = CubicSpline(traj.t_s, residual, axis=0)(t)
    pos, vel, acc = (savgol_filter(rel, window, order, deriv=d, delta=h, axis=0, mode="interp")
                     for d in (0, 1, 2))
    return SmoothedTrajectory(t, pos + offset + np.outer(t - t_mid, slope), vel + slope, acc)


# --- per-flight metrics ----------------------------------------------------------------------------


def _route_axis(route: Route) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
    start = np.asarray(route.start, dtype=np.float64)
    goal = np.asarray(route.goal, dtype=np.float64)
    length = float(np.linalg.norm(goal - start))
    return start, (goal - start) / length, length


def arrival_time_s(traj: Trajectory, route: Route) -> float | None:
    """First time the path enters the goal ball, or None if it never does.

    The path is the samples joined by straight lines, so a fast pass through the ball between two
    samples counts: on segment p_i -> p_i+1 (d = p_i+1 - p_i, f = p_i - goal) the entry is the smallest
    u in [0, 1] with |f + u d| = goal_radius_m, and the time is t_i + u (t_i+1 - t_i).
    """
    goal = np.asarray(route.goal, dtype=np.float64)
    r = route.goal_radius_m
    p = traj.position_m
    f = p[:-1] - goal
    d = np.diff(p, axis=0)
    a = np.einsum("ij,ij->i", d, d)
    b = 2.0 * np.einsum("ij,ij->i", f, d)
    c = np.einsum("ij,ij->i", f, f) - r * r
    inside_at_start = c <= 0.0
    disc = b * b - 4.0 * a * c
    moving = a > 0.0
    with np.errstate(invalid="ignore", divide="ignore"):
        u = np.where(moving & (disc >= 0.0), (-b - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * a), np.inf)
    u = np.where(inside_at_start, 0.0, u)
    hits = np.flatnonzero((u >= 0.0) & (u <= 1.0))
    if hits.size:
        i = int(hits[0])
        return float(traj.t_s[i] + u[i] * (traj.t_s[i + 1] - traj.t_s[i]))
    if in_goal_ball(p[-1], goal, r):
        return float(traj.t_s[-1])
    return None


def success(traj: Trajectory, route: Route, time_limit_s: float) -> bool:
    """Whether the flight reached the goal ball, without collision, within the time limit.

    success = t_arr exists  and  t_arr - t_0 <= time_limit_s  and  (no collision or t_col > t_arr),
    with t_arr from `arrival_time_s` and t_0 the first sample (the route start of the measured
    segment). A collision at the very moment of arrival counts as a failure.
    """
    t_arr = arrival_time_s(traj, route)
    if t_arr is not None and t_arr - traj.t_s[0] > time_limit_s:
        return False
    return arrived_before_collision(t_arr, traj.collision_time_s)


def average_acceleration_mps2(traj: Trajectory, config: MetricsConfig = DEFAULT_CONFIG) -> float:
    """Time average of the magnitude of the linear acceleration, m/s^2; NaN if too short.

    a_avg = (1/T) integral |a(t)| dt  ~  mean over the uniform grid of |a_k|,
    with a_k the second derivative of the smoothed positions (`smooth`). This is the kinematic
    acceleration of the path (gravity is not in it), over the whole measured segment.
    """
    return _average_acceleration(smooth(traj, config))


def _average_acceleration(sm: SmoothedTrajectory | None) -> float:
    if sm is None:
        return math.nan
    return float(np.mean(np.linalg.norm(sm.acceleration_mps2, axis=1)))


def average_curvature_per_m(traj: Trajectory, config: MetricsConfig = DEFAULT_CONFIG) -> float:
    """Arc-length average of the path curvature, 1/m; NaN if too short or never above the speed floor.

    kappa_k = |v_k x a_k| / |v_k|^3 on the smoothed grid, and with M the grid points where
    |v_k| >= min_speed_mps:  kappa_avg = sum_M kappa_k |v_k| / sum_M |v_k|
    (|v_k| h is the arc length of grid step k, so this is (1/S) integral kappa ds over the moving part).
    The speed floor drops hover and takeoff, where the direction of travel is noise.
    """
    return _average_curvature(smooth(traj, config), config.min_speed_mps)


def _average_curvature(sm: SmoothedTrajectory | None, min_speed_mps: float) -> float:
    if sm is None:
        return math.nan
    speed = np.linalg.norm(sm.velocity_mps, axis=1)
    moving = speed >= min_speed_mps
    if not np.any(moving):
        return math.nan
    v = sm.velocity_mps[moving]
    a = sm.acceleration_mps2[moving]
    s = speed[moving]
    kappa = np.linalg.norm(np.cross(v, a), axis=1) / s**3
    return float(np.sum(kappa * s) / np.sum(s))


def route_progress_m(traj: Trajectory, route: Route) -> NDArray[np.float64]:
    """Progress along the route of every sample: s_i = clip((p_i - start) . u, 0, L), u = unit route."""
    start, axis, length = _route_axis(route)
    return np.clip((traj.position_m - start) @ axis, 0.0, length)


def cac_percent(traj: Trajectory, route: Route) -> float:
    """Capability of collision avoidance: route length covered before the first collision, % of L.

    CAC = 100                                         without a collision, or if the goal ball was
                                                      entered before it (see `arrival_time_s`);
    CAC = 100 * max{ s(t) : t_0 <= t <= t_col } / L   otherwise,
    with s(t) = clip((p(t) - start) . u, 0, L) the progress along the route (u its unit direction,
    L its length), p(t) linear between samples; the maximum is the furthest progress reached.
    """
    ct = traj.collision_time_s
    if ct is None:
        return 100.0
    t_arr = arrival_time_s(traj, route)
    if t_arr is not None and t_arr < ct:
        return 100.0
    start, axis, length = _route_axis(route)
    before = traj.t_s <= ct
    progress = np.clip((traj.position_m[before] - start) @ axis, 0.0, length)
    at_collision = float(np.clip((traj.position_at(ct) - start) @ axis, 0.0, length))
    return 100.0 * max(float(np.max(progress)), at_collision) / length


def path_length_m(traj: Trajectory) -> float:
    """Length of the sampled path, metres: L = sum_i |p_i+1 - p_i| over the raw samples.

    Exact for a polyline and for noiseless logs. White position noise inflates it, the more the finer
    the sampling (docs/metrics.md has measured figures); for such logs measure
    `smooth(traj).as_trajectory()` instead.
    """
    return float(np.sum(np.linalg.norm(np.diff(traj.position_m, axis=0), axis=1)))


def _points_along(traj: Trajectory, step_m: float) -> NDArray[np.float64]:
    """Points on the sampled polyline no further apart (along it) than `step_m`, both ends included."""
    p = traj.position_m
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    s = np.concatenate(([0.0], np.cumsum(seg)))
    total = float(s[-1])
    if total == 0.0:
        return p[:1].copy()
    n = math.ceil(total / step_m) + 1
    s_query = np.linspace(0.0, total, n)
    # Interpolating over cumulative length skips zero-length steps (hover) cleanly.
    keep = np.concatenate(([True], seg > 0.0))
    return np.column_stack([np.interp(s_query, s[keep], p[keep, k]) for k in range(3)])


def min_clearance_m(traj: Trajectory, clearance: DistanceFn | ArrayLike,
                    config: MetricsConfig = DEFAULT_CONFIG) -> float:
    """Smallest distance from the vehicle's centre to an obstacle surface over the flight, metres.

    `clearance` is either the per-sample values (N,) already computed, giving min_i c_i; or a function
    of a mission-frame point (3,) such as `Scene.distance`, evaluated at points spaced at most
    clearance_step_m apart along the sampled path: min_j d(q_j). For a 1-Lipschitz distance (every exact
    distance field) the true minimum over the path is then within clearance_step_m / 2 below the
    result. Subtract the vehicle's radius yourself if you want surface-to-surface clearance.
    """
    if callable(clearance):
        points = _points_along(traj, config.clearance_step_m)
        return float(min(float(clearance(q)) for q in points))
    values = np.asarray(clearance, dtype=np.float64)
    if values.shape != traj.t_s.shape:
        raise ValueError(f"clearance values must have shape {traj.t_s.shape} (one per trajectory sample), "
                         f"got {values.shape}; or pass a distance function of a point")
    return float(np.min(values))


def route_deviation_m(traj: Trajectory, route: Route) -> tuple[float, float]:
    """Mean and maximum distance from the route segment, metres: (mean, max).

    e_i = |p_i - (start + s_i u)| with s_i the clipped progress (`route_progress_m`), the distance to
    the segment. max = max_i e_i, exact for the polyline (distance to a segment is convex along a
    straight piece). mean = arc-length average, trapezoidal: sum (e_i + e_i+1)/2 l_i / sum l_i with
    l_i = |p_i+1 - p_i|, so hovering and the logging rate do not weight it; a path that never moves
    gives the plain mean of e_i.
    """
    start, axis, _ = _route_axis(route)
    s = route_progress_m(traj, route)
    e = np.linalg.norm(traj.position_m - (start + s[:, None] * axis), axis=1)
    seg = np.linalg.norm(np.diff(traj.position_m, axis=0), axis=1)
    total = float(np.sum(seg))
    mean = float(np.sum(0.5 * (e[:-1] + e[1:]) * seg) / total) if total > 0.0 else float(np.mean(e))
    return mean, float(np.max(e))


@dataclass(frozen=True)
class FlightMetrics:
    """All per-flight metrics of one trial; NaN marks a value that is undefined for this flight."""

    success: bool
    collided: bool
    arrival_time_s: float  # NaN if the goal was never reached; relative to the first sample
    avg_acceleration_mps2: float
    avg_curvature_per_m: float
    cac_percent: float
    path_length_m: float
    min_clearance_m: float  # NaN if no distance function was given
    mean_route_deviation_m: float
    max_route_deviation_m: float
    duration_s: float
    # snakefly's additions, of the commanded setpoints (NaN when the flight's setpoints were not given):
    mean_setpoint_change_mps: float = math.nan
    p95_setpoint_change_mps: float = math.nan
    lateral_power_above_1hz: float = math.nan

    def as_dict(self) -> dict[str, bool | float | None]:
        """Plain dict keyed by field name (units in the names); NaN becomes None so it is valid JSON."""
        out: dict[str, bool | float | None] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            out[f.name] = None if isinstance(value, float) and math.isnan(value) else value
        return out


def compute_metrics(traj: Trajectory, mission: Mission, distance_fn: DistanceFn | None = None,
                    config: MetricsConfig = DEFAULT_CONFIG, setpoints: SetpointSequence | None = None) -> FlightMetrics:
    """Every per-flight metric of `traj` against `mission.route` and `mission.trials.time_limit_s`.

    `distance_fn` (e.g. `Scene.from_mission(mission).distance`) gives the minimum clearance; without
    it that field is NaN. `setpoints`, the velocity setpoints commanded over the same segment, give the
    three setpoint metrics (`setpoint_metrics`); without them those are NaN. The trajectory is measured
    as given: pass the route-following segment.
    """
    route = mission.route
    t_arr = arrival_time_s(traj, route)
    sm = smooth(traj, config)
    mean_dev, max_dev = route_deviation_m(traj, route)
    return FlightMetrics(
        success=success(traj, route, mission.trials.time_limit_s),
        collided=traj.collided,
        arrival_time_s=math.nan if t_arr is None else t_arr - float(traj.t_s[0]),
        avg_acceleration_mps2=_average_acceleration(sm),
        avg_curvature_per_m=_average_curvature(sm, config.min_speed_mps),
        cac_percent=cac_percent(traj, route),
        path_length_m=path_length_m(traj),
        min_clearance_m=math.nan if distance_fn is None else min_clearance_m(traj, distance_fn, config),
        mean_route_deviation_m=mean_dev,
        max_route_deviation_m=max_dev,
        duration_s=traj.duration_s,
        **setpoint_metrics(setpoints, route),
    )


# --- aggregates over trials ------------------------------------------------------------------------


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a binomial rate, as fractions (low, high).

    With p = k/n:  centre = (p + z^2/(2n)) / (1 + z^2/n),
                   half   = z sqrt(p(1-p)/n + z^2/(4n^2)) / (1 + z^2/n).
    Unlike p +- z sqrt(p(1-p)/n) it stays inside [0, 1] and is not empty at 0 % or 100 %.
    """
    if n <= 0:
        raise ValueError(f"wilson_interval needs at least one trial, got n = {n}")
    if not 0 <= successes <= n:
        raise ValueError(f"wilson_interval: successes = {successes} must lie in 0..n = {n}")
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2.0 * n)) / denom
    half = z * math.sqrt(p * (1.0 - p) / n + z * z / (4.0 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


@dataclass(frozen=True)
class RateEstimate:
    """A rate over trials: `count` of `n` trials, with its Wilson 95 % interval (fractions)."""

    count: int
    n: int
    rate: float
    ci_low: float
    ci_high: float
    trials: str  # which trials it counts, e.g. "all"


@dataclass(frozen=True)
class MeanEstimate:
    """A mean over the `n` trials with a finite value, with a Student-t interval; NaN when n = 0 ("NA")."""

    mean: float
    ci_low: float
    ci_high: float
    n: int
    trials: str  # which trials it averages, e.g. "successful"


def mean_interval(values: ArrayLike, confidence: float = 0.95, trials: str = "given") -> MeanEstimate:
    """Mean of the finite `values` with a Student-t confidence interval.

    mean +- t_{(1+c)/2, n-1} s / sqrt(n), s the sample standard deviation (ddof = 1). Non-finite values
    (metrics undefined for a trial) are left out and `n` counts the rest. n = 0 gives a NaN mean
    (the paper's "NA"); n = 1 a mean with a NaN interval.
    """
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"mean_interval: confidence = {confidence} must lie strictly between 0 and 1")
    v = np.asarray(values, dtype=np.float64).ravel()
    v = v[np.isfinite(v)]
    n = int(v.size)
    if n == 0:
        return MeanEstimate(math.nan, math.nan, math.nan, 0, trials)
    mean = float(np.mean(v))
    if n == 1:
        return MeanEstimate(mean, math.nan, math.nan, 1, trials)
    half = float(student_t.ppf(0.5 + confidence / 2.0, n - 1)) * float(np.std(v, ddof=1)) / math.sqrt(n)
    return MeanEstimate(mean, mean - half, mean + half, n, trials)


def success_rate(metrics: Sequence[FlightMetrics], z: float = 1.96) -> RateEstimate:
    """Fraction of all trials that succeeded, with its Wilson interval (the paper's SR / Succ.)."""
    if not metrics:
        raise ValueError("success_rate needs at least one trial's metrics, got none")
    k = sum(1 for m in metrics if m.success)
    low, high = wilson_interval(k, len(metrics), z)
    return RateEstimate(k, len(metrics), k / len(metrics), low, high, "all")


# Which trials each aggregate of `summarize` uses. The smoothness metrics follow the paper's Table I,
# which reports NA for acceleration and curvature where no trial succeeded: they describe the paths
# that reached the goal, whose lengths are comparable. CAC follows Table II: every trial. The setpoint
# metrics (snakefly's additions) use every trial too: roughness is a property of the actor's commands, which
# a collision or a time-out does not change, and over all trials two actors are compared on the same seeds.
AGGREGATE_TRIALS: dict[str, str] = {
    "avg_acceleration_mps2": "successful",
    "avg_curvature_per_m": "successful",
    "cac_percent": "all",
    "path_length_m": "successful",
    "min_clearance_m": "all",
    "mean_route_deviation_m": "successful",
    "max_route_deviation_m": "successful",
    "arrival_time_s": "successful",
    "duration_s": "all",
    "mean_setpoint_change_mps": "all",
    "p95_setpoint_change_mps": "all",
    "lateral_power_above_1hz": "all",
}


@dataclass(frozen=True)
class MetricsSummary:
    """Aggregates of many trials of one policy in one scene (or pooled scenes, as Table II pools)."""

    n_trials: int
    success: RateEstimate
    collision: RateEstimate
    means: dict[str, MeanEstimate]  # keyed by FlightMetrics field; trials used in AGGREGATE_TRIALS

    def as_dict(self) -> dict[str, float | int | None]:
        """Flat dict: `<name>`, `<name>_ci95_low`, `<name>_ci95_high`, `<name>_n`; NaN becomes None."""

        def clean(x: float) -> float | None:
            return None if math.isnan(x) else x

        out: dict[str, float | int | None] = {"n_trials": self.n_trials}
        for name, r in (("success_rate", self.success), ("collision_rate", self.collision)):
            out[name] = r.rate
            out[f"{name}_ci95_low"] = r.ci_low
            out[f"{name}_ci95_high"] = r.ci_high
            out[f"{name}_n"] = r.n
        for name, m in self.means.items():
            out[name] = clean(m.mean)
            out[f"{name}_ci95_low"] = clean(m.ci_low)
            out[f"{name}_ci95_high"] = clean(m.ci_high)
            out[f"{name}_n"] = m.n
        return out


def summarize(metrics: Sequence[FlightMetrics]) -> MetricsSummary:
    """Success and collision rates over all trials, and the means of `AGGREGATE_TRIALS` (95 % CIs)."""
    success = success_rate(metrics)
    k_col = sum(1 for m in metrics if m.collided)
    low, high = wilson_interval(k_col, len(metrics))
    collision = RateEstimate(k_col, len(metrics), k_col / len(metrics), low, high, "all")
    means = {}
    for name, which in AGGREGATE_TRIALS.items():
        chosen = [m for m in metrics if m.success] if which == "successful" else list(metrics)
        means[name] = mean_interval([getattr(m, name) for m in chosen], trials=which)
    return MetricsSummary(len(metrics), success, collision, means)
