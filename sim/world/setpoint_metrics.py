"""The roughness of the commanded setpoints: snakefly's metrics beside the paper's, as pure functions.

The paper's metrics (`sim.world.metrics`) measure the flown path, which the vehicle's velocity loop smooths.
These measure what the actor commanded over the same segment, a `SetpointSequence` (one horizontal velocity
setpoint per policy step, mission frame): how far the command jumps from one step to the next
(`mean_setpoint_change_mps`, `p95_setpoint_change_mps`) and how much of the lateral command's power lies above
1 Hz (`lateral_power_above_1hz`). Formulas in each docstring, the why in docs/metrics.md ("Commanded setpoints").
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.signal import periodogram

from sim.world.frames import ned_to_mission

if TYPE_CHECKING:
    from sim.world.mission import Route

LATERAL_CUTOFF_HZ = 1.0
"""`lateral_power_above_1hz` counts the lateral setpoint's power above this frequency."""
SPECTRUM_MIN_DURATION_S = 4.0
"""Shortest setpoint record with a lateral spectrum: 4 s (40 steps at the 10 Hz policy rate). The Hann window's
main lobe is +-2 bins = +-2 f_s / N wide, so from N = 4 f_s / f_c steps on it spans at most half the 1 Hz cutoff:
a slow swerve cannot spill above the cutoff through the main lobe; shorter records give NaN."""
_STILL_MPS = 1e-9
"""A lateral setpoint that varies by less than this has no spectrum to share out: its share is 0."""


@dataclass(frozen=True)
class SetpointSequence:
    """The horizontal velocity setpoints a policy commanded, one per policy step, in the mission frame.

    `t_s` (N,) strictly increasing seconds: when each setpoint was commanded (the start of its step).
    `velocity_mps` (N, 2) the horizontal setpoint (x, y) in the mission frame, m/s; an (N, 3) array is taken
    and its z dropped (altitude is the controller's proportional hold, not the actor's choice). N may be 0 or
    1 (a flight cut short): the metrics are then NaN. The arrays are copied and made read-only.
    """

    t_s: NDArray[np.float64]
    velocity_mps: NDArray[np.float64]

    def __post_init__(self) -> None:
        t = np.array(self.t_s, dtype=np.float64)
        v = np.array(self.velocity_mps, dtype=np.float64)
        if t.size == 0:  # no step at all: any empty shape will do
            t, v = np.zeros(0), np.zeros((0, 2))
        if t.ndim != 1:
            raise ValueError(f"SetpointSequence.t_s must be a 1-D array of times, got shape {t.shape}; "
                             f"pass one time per policy step")
        if v.ndim != 2 or v.shape[0] != t.size or v.shape[1] not in (2, 3):
            raise ValueError(f"SetpointSequence.velocity_mps must have shape ({t.size}, 2) or ({t.size}, 3) to "
                             f"match t_s, got {v.shape}; pass one (vx, vy[, vz]) row per policy step")
        v = v[:, :2].copy()
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(v))):
            bad = int(np.flatnonzero(~(np.isfinite(t) & np.all(np.isfinite(v), axis=1)))[0])
            raise ValueError(f"SetpointSequence step {bad} (t_s = {t[bad]}, velocity {v[bad].tolist()}) is not "
                             f"finite; drop or repair that step")
        steps = np.diff(t)
        if np.any(steps <= 0.0):
            bad = int(np.flatnonzero(steps <= 0.0)[0])
            raise ValueError(f"SetpointSequence.t_s must be strictly increasing, but t_s[{bad}] = {t[bad]} and "
                             f"t_s[{bad + 1}] = {t[bad + 1]}; sort the steps and drop duplicates")
        t.setflags(write=False)
        v.setflags(write=False)
        object.__setattr__(self, "t_s", t)
        object.__setattr__(self, "velocity_mps", v)

    @classmethod
    def from_ned(cls, t_s: ArrayLike, velocity_ned_mps: ArrayLike) -> SetpointSequence:
        """Build from NED velocity setpoints (N, 3), as SET_POSITION_TARGET_LOCAL_NED carries them."""
        v = np.asarray(velocity_ned_mps, dtype=np.float64).reshape(-1, 3)
        return cls(np.asarray(t_s, dtype=np.float64).reshape(-1), ned_to_mission(v))

    @property
    def steps(self) -> int:
        """N, the number of setpoints."""
        return int(self.t_s.size)

    def until(self, end_s: float) -> SetpointSequence:
        """The setpoints commanded at or before `end_s` (e.g. the end of the measured segment)."""
        keep = self.t_s <= end_s + 1e-9
        return SetpointSequence(self.t_s[keep], self.velocity_mps[keep])


def setpoint_changes_mps(setpoints: SetpointSequence) -> NDArray[np.float64]:
    """Per-step change of the horizontal setpoint, m/s: dv_k = |v_k - v_{k-1}| for k = 1 .. N-1 ((N-1,) array).

    v_k is the horizontal setpoint vector; its norm of difference is the same in the mission frame, the route
    frame and NED (they differ by a rotation or a reflection of the horizontal plane).
    """
    return np.linalg.norm(np.diff(setpoints.velocity_mps, axis=0), axis=1)


def mean_setpoint_change_mps(setpoints: SetpointSequence) -> float:
    """Mean per-step change of the commanded horizontal velocity, m/s; NaN with fewer than 2 setpoints.

    mean_dv = (1/(N-1)) sum_{k=1}^{N-1} |v_k - v_{k-1}|,  v_k the horizontal setpoint of policy step k (mission
    frame, m/s), over the steps of the route-following segment. A constant command gives 0; an actor that
    swings its command by 0.4 m/s every 0.1 s step gives 0.4, however much the velocity loop smooths the path.
    """
    dv = setpoint_changes_mps(setpoints)
    return float(np.mean(dv)) if dv.size else math.nan


def p95_setpoint_change_mps(setpoints: SetpointSequence) -> float:
    """95th percentile of the per-step setpoint changes dv_k = |v_k - v_{k-1}|, m/s; NaN with fewer than 2.

    p95_dv = the 95th percentile of {dv_k : k = 1 .. N-1}, linear between order statistics (numpy's default:
    position 0.95 (N-2) in the sorted changes). It says how large the big swings are, which a mean of mostly
    small changes hides.
    """
    dv = setpoint_changes_mps(setpoints)
    return float(np.percentile(dv, 95.0)) if dv.size else math.nan


def lateral_setpoint_mps(setpoints: SetpointSequence, route: Route) -> NDArray[np.float64]:
    """The setpoints' lateral component, m/s: v_lat,k = v_k . n, n the unit vector left of the route's course.

    n = (-u_y, u_x) with u the unit horizontal direction start -> goal: the route frame's y axis (x along
    start -> goal, y to its left; sim/world/route.py). Raises ValueError for a vertical route (no course).
    """
    d = np.asarray(route.goal, dtype=np.float64)[:2] - np.asarray(route.start, dtype=np.float64)[:2]
    length = float(np.hypot(d[0], d[1]))
    if length < 1e-6:
        raise ValueError("route start and goal are vertically above each other: the route has no lateral axis")
    left = np.array([-d[1], d[0]]) / length
    return setpoints.velocity_mps @ left


def lateral_power_above_1hz(setpoints: SetpointSequence, route: Route) -> float:
    """Share (0 to 1) of the commanded lateral velocity's power above 1 Hz; NaN for a record under 4 s.

    x_k = v_lat,k (`lateral_setpoint_mps`, route frame y), sampled at the policy rate f_s = 1 / median(t_k+1 - t_k)
    and taken as uniform. P(f_j) = scipy.signal.periodogram(x, f_s, window="hann", detrend="constant",
    scaling="spectrum"): the mean is removed, a Hann window applied, the one-sided power of each bin
    f_j = j f_s / N. Then

        share = sum_{f_j > 1 Hz} P(f_j) / sum_j P(f_j)

    A command that only follows obstacles (swerves of a few seconds) has most of its power below 1 Hz and a
    share near 0; chatter from step to step (f_s / 2 = 5 Hz at 10 Hz) pushes it towards 1. A lateral command
    that does not vary (by less than 1e-9 m/s) has no power to share and gives 0. NaN when the record is
    shorter than SPECTRUM_MIN_DURATION_S: fewer than N = 4 f_s / 1 Hz steps (40 at 10 Hz).
    """
    n = setpoints.steps
    if n < 2:
        return math.nan
    rate_hz = 1.0 / float(np.median(np.diff(setpoints.t_s)))
    if n < math.ceil(SPECTRUM_MIN_DURATION_S * rate_hz - 1e-9):
        return math.nan
    x = lateral_setpoint_mps(setpoints, route)
    if float(np.max(np.abs(x - np.mean(x)))) < _STILL_MPS:
        return 0.0
    f, power = periodogram(x, fs=rate_hz, window="hann", detrend="constant", scaling="spectrum")
    total = float(np.sum(power))
    if total <= 0.0:
        return 0.0
    # Strictly above the cutoff: a bin that falls on 1 Hz itself (N a multiple of f_s) counts below.
    return float(np.sum(power[f > LATERAL_CUTOFF_HZ * (1.0 + 1e-9)]) / total)


SETPOINT_METRICS = ("mean_setpoint_change_mps", "p95_setpoint_change_mps", "lateral_power_above_1hz")
"""The FlightMetrics fields measured from the commanded setpoints, not the flown path."""


def setpoint_metrics(setpoints: SetpointSequence | None, route: Route) -> dict[str, float]:
    """The three setpoint metrics of a flight, keyed as in FlightMetrics; NaN for each without setpoints."""
    if setpoints is None:
        return dict.fromkeys(SETPOINT_METRICS, math.nan)
    return {"mean_setpoint_change_mps": mean_setpoint_change_mps(setpoints),
            "p95_setpoint_change_mps": p95_setpoint_change_mps(setpoints),
            "lateral_power_above_1hz": lateral_power_above_1hz(setpoints, route)}
