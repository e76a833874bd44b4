"""The paper's Tables I and II as published: their scenes, models, titles and numbers (pure data).

*Smooth Trajectory Collision Avoidance through Deep Reinforcement Learning*: Table I compares `wo_smooth`
and `w_smooth` on the test scenes ts1, ts2, ts3 (average acceleration and curvature over the successful
trials, success rate); Table II compares `deep_dist`, `shallow_dist`, `deep_vec` and `shallow_vec` by
success rate and CAC pooled over the three scenes (the paper's 63.67 % is 191 of 300 trials). The model
names are `policy.config.PAPER_VARIANTS` entries.
"""

from __future__ import annotations

from dataclasses import dataclass

TABLES: dict[str, tuple[str, ...]] = {"paper": ("table1", "table2"), "table1": ("table1",), "table2": ("table2",)}
"""What `snakefly reproduce TABLE` makes: both tables, or one."""
SCENES: tuple[str, ...] = ("ts1", "ts2", "ts3")
"""The paper's three unseen test scenes (bundled missions)."""
TABLE1_MODELS: tuple[str, ...] = ("wo_smooth", "w_smooth")
"""Table I's models, in the paper's column order."""
TABLE2_MODELS: tuple[str, ...] = ("deep_dist", "shallow_dist", "deep_vec", "shallow_vec")
"""Table II's models, in the paper's column order."""
MODEL_TITLES: dict[str, str] = {"wo_smooth": "WO_smooth", "w_smooth": "W_smooth", "deep_dist": "deep + dist",
                                "shallow_dist": "shallow + dist", "deep_vec": "deep + vec",
                                "shallow_vec": "shallow + vec"}
"""Each model's name as the paper writes it."""
SCENE_TITLES: dict[str, str] = {"ts1": "TS1", "ts2": "TS2", "ts3": "TS3"}
"""Each test scene's name as the paper writes it."""


@dataclass(frozen=True)
class PaperTable1Cell:
    """One scene and model of the paper's Table I (None: the paper's NA)."""

    avg_acceleration_mps2: float | None
    """Mean average acceleration over the successful trials (m/s²)."""
    avg_curvature_per_m: float | None
    """Mean average curvature over the successful trials (1/m)."""
    success_percent: float
    """Success rate over all trials (%)."""
    trials: int
    """Trials the paper ran in this scene."""


@dataclass(frozen=True)
class PaperTable2Cell:
    """One model of the paper's Table II, pooled over TS1-TS3."""

    success_percent: float
    """Success rate over all pooled trials (%)."""
    cac_percent: float
    """Mean CAC over all pooled trials (%)."""
    trials: int
    """Trials the paper pooled."""


PAPER_TABLE1: dict[tuple[str, str], PaperTable1Cell] = {
    ("wo_smooth", "ts1"): PaperTable1Cell(0.07, 0.08, 99.0, 100),
    ("wo_smooth", "ts2"): PaperTable1Cell(0.04, 0.08, 45.0, 50),
    ("wo_smooth", "ts3"): PaperTable1Cell(None, None, 0.0, 100),
    ("w_smooth", "ts1"): PaperTable1Cell(0.03, 0.06, 90.0, 100),
    ("w_smooth", "ts2"): PaperTable1Cell(0.03, 0.05, 57.0, 50),
    ("w_smooth", "ts3"): PaperTable1Cell(0.04, 0.06, 100.0, 100),
}
"""Table I of the paper; trials per scene 100 / 50 / 100 as its text says."""
PAPER_TABLE2: dict[str, PaperTable2Cell] = {
    "deep_dist": PaperTable2Cell(3.0, 50.18, 300),
    "shallow_dist": PaperTable2Cell(18.33, 55.10, 300),
    "deep_vec": PaperTable2Cell(3.0, 57.25, 300),
    "shallow_vec": PaperTable2Cell(63.67, 87.33, 300),
}
"""Table II of the paper: 100 trials in each of TS1, TS2, TS3, pooled."""
