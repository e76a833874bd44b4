"""The paper's reward constants and ablation switches (section II-B), in one frozen dataclass.

The paper gives no numeric value for any constant; every default below is our choice, sized for the
shipped scenes (20 m routes, prisms 2.55 m across, 10 Hz policy rate, speed limit near 2 m/s, so the
vehicle moves about 0.2 m per step). Each field's docstring says why it has its value.

Kept free of heavy imports: the companion-computer runtime and the env both read it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from sim.validation import is_finite_number, require_fields_positive, require_non_negative
from sim.world.margins import DEFAULT_MARGINS

DepthMode = Literal["shallow", "deep"]
DEPTH_MODES: tuple[DepthMode, ...] = ("shallow", "deep")
TargetEncoding = Literal["unit_vector", "distance"]
TARGET_ENCODINGS: tuple[TargetEncoding, ...] = ("unit_vector", "distance")


@dataclass(frozen=True)
class RewardConfig:
    """Constants of r_t = R_margin + R_towards + R_smooth + (R_g | R_c | R_f) and the paper's ablations.

    The ablation switches live here because `target_encoding` changes both the state and the reward
    (the paper's "dist" variants); `depth_mode` and `shallow_truncate_m` change only the state, and are
    kept beside it so one object names a paper variant (see `PAPER_VARIANTS`).
    """

    c1_margin_soft: float = 1.0
    """C1: soft-zone margin penalty reached at the hard edge (reward units); R_margin goes 0 -> -C1 across the zone."""
    c2_margin_hard_m: float = 1.2
    """C2: hard-zone penalty scale (reward * m); -C2/d_obs is -2 at d_hard = 0.6 m, twice the soft zone's worst."""
    d_soft_m: float = DEFAULT_MARGINS.d_soft_m
    """Outer edge of the soft margin zone, metres from the nearest obstacle surface (sim.world.margins)."""
    d_hard_m: float = DEFAULT_MARGINS.d_hard_m
    """Outer edge of the hard margin zone, metres from the nearest obstacle surface (sim.world.margins)."""
    d_obs_floor_m: float = 0.05
    """d_obs is clamped to at least this in -C2/d_obs, so a touch or collision (d_obs <= 0) scores -C2/floor = -24."""
    c3_collinearity_per_m: float = 20.0
    """C3: weight of the collinearity defect (metres); a 30 deg turn between 0.2 m steps costs about -0.27."""
    c4_second_order_per_m: float = 20.0
    """C4: weight of |p_{t-1} - 2 p_t + p_{t+1}| (metres); 1 m/s^2 at 10 Hz costs -0.2 per step, on the scale of
    R_towards, so jitter costs more than it gains (5 was too weak to matter: paths stayed rough)."""
    r_goal: float = 50.0
    """R_g: reward on arrival at the destination."""
    r_collision: float = -100.0
    """R_c: reward on collision (negative); about the whole return of a flight, so no shortcut pays for a crash."""
    r_geofence_hold: float = -50.0
    """R_gf (not in the paper): reward when the geofence holds the vehicle, which ends the flight as a failure (as in
    the bridge); half R_c, so that beside a wall the fence still costs less than a crash."""
    r_stall: float = -50.0
    """R_stall (not in the paper, experimental): reward when the env's stall termination (EnvConfig.stall_window_s,
    off by default) ends a hovering flight as a failure; -50 as R_gf, half R_c, so a hover costs less than a crash."""
    forward_per_m: float = 2.0
    """R_f forward weight: reward per metre of progress along the route (0.4 per step at 2 m/s, 10 Hz)."""
    deviation_per_m: float = 0.1
    """R_f deviation weight: penalty per metre of distance from the route line, each step (-0.2 at 2 m off)."""
    towards_distance_per_m: float = 0.05
    """'distance' ablation: R_towards = -k d_t with this k per metre (about -1 at the 20 m training start)."""
    min_speed_mps: float = 0.05
    """Below this speed the velocity has no direction: R_towards is 0 (neither towards nor away)."""
    use_smoothness: bool = True
    """Ablation: include R_smooth (the paper's W_smooth) or not (WO_smooth)."""
    depth_mode: DepthMode = "shallow"
    """Ablation: 'shallow' depth truncated at shallow_truncate_m, or the camera's full 'deep' depth."""
    target_encoding: TargetEncoding = "unit_vector"
    """Ablation: the state's and R_towards' target term: 'unit_vector' to the destination, or 'distance' to it."""
    shallow_truncate_m: float = 5.0
    """Shallow depth truncation, metres: 2.5 s ahead at 2 m/s, time for a gentle detour (3 m forced sharp ones)."""

    def __post_init__(self) -> None:
        if not 0.0 < self.d_hard_m < self.d_soft_m:
            raise ValueError(f"RewardConfig: need 0 < d_hard_m < d_soft_m, got d_hard_m={self.d_hard_m}, "
                             f"d_soft_m={self.d_soft_m}")
        positive = ("c1_margin_soft", "c2_margin_hard_m", "d_obs_floor_m", "shallow_truncate_m", "min_speed_mps")
        non_negative = ("c3_collinearity_per_m", "c4_second_order_per_m", "forward_per_m", "deviation_per_m",
                        "towards_distance_per_m", "r_goal")
        require_fields_positive(self, positive)
        for name in non_negative:  # the sign is built into the reward
            require_non_negative("RewardConfig", name, getattr(self, name))
        for name in ("r_collision", "r_geofence_hold", "r_stall"):
            value = getattr(self, name)
            if not (is_finite_number(value) and value <= 0.0):
                raise ValueError(f"RewardConfig.{name} = {value!r}: must be a finite number <= 0 "
                                 f"(a failure's reward is a penalty)")
        if self.depth_mode not in DEPTH_MODES:
            raise ValueError(f"RewardConfig.depth_mode = {self.depth_mode!r}: use one of {', '.join(DEPTH_MODES)}")
        if self.target_encoding not in TARGET_ENCODINGS:
            raise ValueError(f"RewardConfig.target_encoding = {self.target_encoding!r}: use one of "
                             f"{', '.join(TARGET_ENCODINGS)}")

    @property
    def target_dim(self) -> int:
        """Length of the state's target vector: 2 for the route-frame unit vector, 1 for the distance."""
        return 2 if self.target_encoding == "unit_vector" else 1

    def depth_full_scale_m(self, camera_max_range_m: float) -> float:
        """The depth that the stored uint8 code 255 means (0 means 0 m), as `sim.world.render.depth_to_uint8`'s max_m.

        Shallow depth spends all 256 codes on [0, shallow_truncate_m] (1.2 cm steps at 3 m); deep depth on
        the camera's whole range. The env encodes with it, the bundle's manifest records it, the bridge
        must encode the same way.
        """
        if self.depth_mode == "shallow":
            return min(self.shallow_truncate_m, camera_max_range_m)
        return camera_max_range_m


PAPER_VARIANTS: dict[str, RewardConfig] = {
    "w_smooth": RewardConfig(),
    "wo_smooth": RewardConfig(use_smoothness=False),
    "shallow_vec": RewardConfig(use_smoothness=False, depth_mode="shallow", target_encoding="unit_vector"),
    "shallow_dist": RewardConfig(use_smoothness=False, depth_mode="shallow", target_encoding="distance"),
    "deep_vec": RewardConfig(use_smoothness=False, depth_mode="deep", target_encoding="unit_vector"),
    "deep_dist": RewardConfig(use_smoothness=False, depth_mode="deep", target_encoding="distance"),
}
"""The paper's models: Table 1 (with / without R_smooth) and Table 2's four generalization variants."""


def field_docs(cls: type) -> dict[str, str]:
    """The attribute docstrings (the string literal under each field) of a dataclass, by field name.

    For turning a config dataclass into `--help` text: the docs stay beside the fields they describe.
    """
    import ast
    import inspect
    import itertools
    import textwrap

    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
    docs: dict[str, str] = {}
    for field_node, doc_node in itertools.pairwise(body):
        if (isinstance(field_node, ast.AnnAssign) and isinstance(field_node.target, ast.Name)
                and isinstance(doc_node, ast.Expr) and isinstance(doc_node.value, ast.Constant)
                and isinstance(doc_node.value.value, str)):
            docs[field_node.target.id] = " ".join(doc_node.value.value.split())
    return docs
