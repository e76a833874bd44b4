"""The statistics of a table cell, from its trial rows: rates with Wilson 95 % intervals, means with Student t.

Pure functions over the rows of trials.csv (either pipeline); the intervals are `sim.world.metrics`'s
(`summarize`). Success rate is over all trials; average acceleration and curvature are means over the
successful trials (NA when none succeeded, as the paper writes NA); CAC is the mean over all trials, and
so are snakefly's setpoint metrics (mean and p95 change per step, lateral power above 1 Hz), which the paper
does not have.
Hung or failed trials (full pipeline) count as unsuccessful; having no metrics, they leave the means.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from lab.evaluate_full import outcome_counts, row_metrics
from sim.world.metrics import summarize
from sim.world.setpoint_metrics import SETPOINT_METRICS

MEAN_FIELDS = ("avg_acceleration_mps2", "avg_curvature_per_m", "cac_percent", *SETPOINT_METRICS)
"""The metrics whose means the tables show: the paper's, then snakefly's setpoint metrics (means over all trials)."""


def finite_or_none(x: float) -> float | None:
    """x as a float, or None for NaN (JSON has no NaN)."""
    return None if math.isnan(x) else float(x)


def cell_stats(rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Success rate (Wilson 95 %), means of acceleration and curvature (successful trials), CAC and the setpoint
    metrics (all trials, Student-t 95 %), and the outcome counts of some trial rows (one scene, or pooled scenes)."""
    s = summarize([row_metrics(r) for r in rows])
    out: dict[str, Any] = {
        "trials": s.n_trials,
        "success_rate": {"value": s.success.rate, "ci95_low": s.success.ci_low, "ci95_high": s.success.ci_high,
                         "count": s.success.count, "n": s.success.n, "interval": "Wilson"},
    }
    for name in MEAN_FIELDS:
        m = s.means[name]
        out[name] = {"value": finite_or_none(m.mean), "ci95_low": finite_or_none(m.ci_low),
                     "ci95_high": finite_or_none(m.ci_high), "n": m.n, "trials_used": m.trials,
                     "interval": "Student t"}
    out["outcomes"] = outcome_counts(rows)
    return out
