"""The paper's reward terms against values computed by hand, zone by zone and edge by edge."""

from __future__ import annotations

import math

import numpy as np
import pytest

from policy.config import PAPER_VARIANTS, RewardConfig, field_docs
from policy.rewards import (
    RewardTerms,
    forward_reward,
    margin_reward,
    smooth_reward,
    step_reward,
    towards_distance_reward,
    towards_reward,
)

C1, C2, D_SOFT, D_HARD, FLOOR = 1.0, 1.2, 1.5, 0.6, 0.05


def margin(d: float) -> float:
    return margin_reward(d, C1, C2, D_SOFT, D_HARD, FLOOR)


# ---- R_margin ----------------------------------------------------------------------------------------

def test_margin_is_zero_outside_the_soft_zone() -> None:
    assert margin(1.51) == 0.0
    assert margin(10.0) == 0.0


def test_margin_at_the_soft_edge_is_zero_and_linear_inside() -> None:
    assert margin(D_SOFT) == 0.0  # d_obs = d_soft belongs to the soft zone, where the term is 0
    # Halfway through the soft zone: -C1 (1.5 - 1.05) / 0.9 = -0.5.
    assert margin(1.05) == pytest.approx(-0.5)
    # Just outside the hard edge: -C1 (1.5 - 0.6000001) / 0.9 ~ -1.
    assert margin(0.6 + 1e-9) == pytest.approx(-1.0)


def test_margin_at_and_inside_the_hard_edge_is_minus_c2_over_d() -> None:
    assert margin(D_HARD) == pytest.approx(-C2 / 0.6)  # d_obs = d_hard is in the hard zone: -2
    assert margin(0.3) == pytest.approx(-4.0)
    assert margin(0.1) == pytest.approx(-12.0)


def test_margin_of_a_collision_is_clamped_finite() -> None:
    assert margin(0.0) == pytest.approx(-C2 / FLOOR)
    assert margin(-0.2) == pytest.approx(-C2 / FLOOR)
    assert margin(0.01) == pytest.approx(-C2 / FLOOR)
    with pytest.raises(ValueError, match="NaN"):
        margin(float("nan"))


def test_margin_uses_the_constants_it_is_given() -> None:
    # C1 = 3 in a soft zone 2 m .. 1 m: at 1.25 m, -3 * 0.75 / 1 = -2.25.
    assert margin_reward(1.25, 3.0, 1.0, 2.0, 1.0) == pytest.approx(-2.25)
    with pytest.raises(ValueError, match="d_hard_m < d_soft_m"):
        margin_reward(1.0, 1.0, 1.0, 0.5, 0.6)


# ---- R_towards ---------------------------------------------------------------------------------------

def test_towards_is_the_cosine() -> None:
    assert towards_reward([5.0, 0.0], [2.0, 0.0]) == pytest.approx(1.0)  # aligned
    assert towards_reward([5.0, 0.0], [-1.0, 0.0]) == pytest.approx(-1.0)  # opposite
    assert towards_reward([5.0, 0.0], [0.0, 1.5]) == pytest.approx(0.0, abs=1e-12)  # perpendicular
    assert towards_reward([1.0, 1.0], [1.0, 0.0]) == pytest.approx(math.cos(math.pi / 4))
    assert towards_reward([3.0, 0.0, 0.0], [1.0, 1.0, 0.0]) == pytest.approx(1.0 / math.sqrt(2.0))


def test_towards_without_a_direction_is_zero() -> None:
    assert towards_reward([5.0, 0.0], [0.0, 0.0]) == 0.0
    assert towards_reward([5.0, 0.0], [0.01, 0.0], min_speed_mps=0.05) == 0.0
    assert towards_reward([0.0, 0.0], [1.0, 0.0]) == 0.0  # at the destination


def test_towards_distance_ablation_is_minus_k_d() -> None:
    assert towards_distance_reward(20.0, 0.05) == pytest.approx(-1.0)
    assert towards_distance_reward(0.0, 0.05) == 0.0
    with pytest.raises(ValueError, match="d_t_m"):
        towards_distance_reward(-1.0, 0.05)


# ---- R_smooth (eq. 2) --------------------------------------------------------------------------------

def test_smooth_is_zero_for_collinear_evenly_spaced_points() -> None:
    assert smooth_reward([0, 0], [0.2, 0.1], [0.4, 0.2], 5.0, 5.0) == pytest.approx(0.0, abs=1e-12)


def test_smooth_right_angle_turn() -> None:
    # p = (0,0), (1,0), (1,1): collinearity 1 + 1 - sqrt(2); second order |(0,0) - 2(1,0) + (1,1)| = sqrt(2).
    value = smooth_reward([0, 0], [1, 0], [1, 1], 2.0, 3.0)
    assert value == pytest.approx(-2.0 * (2.0 - math.sqrt(2.0)) - 3.0 * math.sqrt(2.0))


def test_smooth_uneven_spacing_on_a_line_costs_only_the_second_order_term() -> None:
    # Collinear and in order, so the first-order term is 0; |0 - 2*1 + 3| = 1 -> -C4 * 1.
    assert smooth_reward([0, 0], [1, 0], [3, 0], 2.0, 3.0) == pytest.approx(-3.0)
    # Turning back on the line: first term 1 + 1 - 0 = 2, second |0 - 2 + 0| = 2.
    assert smooth_reward([0, 0], [1, 0], [0, 0], 2.0, 3.0) == pytest.approx(-2.0 * 2.0 - 3.0 * 2.0)


def test_smooth_terms_switch_separately() -> None:
    assert smooth_reward([0, 0], [1, 0], [1, 1], 1.0, 0.0) == pytest.approx(-(2.0 - math.sqrt(2.0)))
    assert smooth_reward([0, 0], [1, 0], [1, 1], 0.0, 1.0) == pytest.approx(-math.sqrt(2.0))
    with pytest.raises(ValueError, match="same length"):
        smooth_reward([0, 0], [1, 0, 0], [1, 1], 1.0, 1.0)


# ---- R_f ---------------------------------------------------------------------------------------------

def test_forward_rewards_progress_and_penalises_deviation() -> None:
    start, end = [0.0, 0.0], [10.0, 0.0]
    # On the route, 0.5 m of progress: 2 * 0.5.
    assert forward_reward([1.0, 0.0], [1.5, 0.0], start, end, 2.0, 0.1) == pytest.approx(1.0)
    # 0.3 m progress, ending 2 m off the route: 2 * 0.3 - 0.1 * 2.
    assert forward_reward([1.0, 1.0], [1.3, 2.0], start, end, 2.0, 0.1) == pytest.approx(0.6 - 0.2)
    # Backwards is negative.
    assert forward_reward([2.0, 0.0], [1.0, 0.0], start, end, 2.0, 0.1) == pytest.approx(-2.0)
    # A diagonal route: progress and deviation measured along and across it.
    d = 1.0 / math.sqrt(2.0)
    assert forward_reward([0.0, 0.0], [1.0, 0.0], [0, 0], [5, 5], 1.0, 1.0) == pytest.approx(d - d)
    with pytest.raises(ValueError, match="no direction"):
        forward_reward([0, 0], [1, 0], [1, 1], [1, 1], 1.0, 1.0)


# ---- the total -------------------------------------------------------------------------------------

def _step(cfg: RewardConfig, outcome: str) -> RewardTerms:
    return step_reward(cfg, outcome, d_obs_m=1.05, to_target_m=[8.0, 0.0], velocity_mps=[0.0, 2.0],
                       p_prev=[0.0, 0.0], p_now=[1.0, 0.0], p_next=[1.0, 1.0], route_start=[0.0, 0.0],
                       route_end=[10.0, 0.0])


def test_step_reward_combines_the_terms_by_outcome() -> None:
    cfg = RewardConfig()
    flying = _step(cfg, "flying")
    assert flying.margin == pytest.approx(-0.5)
    assert flying.towards == pytest.approx(0.0, abs=1e-12)
    expected_smooth = -cfg.c3_collinearity_per_m * (2 - math.sqrt(2)) - cfg.c4_second_order_per_m * math.sqrt(2)
    assert flying.smooth == pytest.approx(expected_smooth)
    assert flying.forward == pytest.approx(0.0 - cfg.deviation_per_m * 1.0)
    assert flying.goal == 0.0 and flying.collision == 0.0
    assert flying.total == pytest.approx(flying.margin + flying.towards + flying.smooth + flying.forward)

    arrived = _step(cfg, "arrived")
    assert arrived.goal == cfg.r_goal and arrived.forward == 0.0 and arrived.collision == 0.0
    collided = _step(cfg, "collided")
    assert collided.collision == cfg.r_collision and collided.forward == 0.0 and collided.goal == 0.0
    assert collided.total == pytest.approx(collided.margin + collided.towards + collided.smooth + cfg.r_collision)

    held = _step(cfg, "geofence_hold")
    assert held.geofence == cfg.r_geofence_hold < 0.0
    assert held.forward == 0.0 and held.goal == 0.0 and held.collision == 0.0
    assert flying.geofence == 0.0 and collided.geofence == 0.0

    info = flying.as_info()
    assert set(info) == {"reward_margin", "reward_towards", "reward_smooth", "reward_goal", "reward_collision",
                         "reward_geofence", "reward_stall", "reward_forward", "reward_total"}
    assert info["reward_total"] == pytest.approx(flying.total)
    with pytest.raises(ValueError, match="outcome"):
        _step(cfg, "crashed")


def test_a_stall_scores_its_penalty_instead_of_normal_flight() -> None:
    cfg = RewardConfig()
    stalled = _step(cfg, "stalled")
    flying = _step(cfg, "flying")
    assert stalled.stall == cfg.r_stall < 0.0
    assert stalled.forward == 0.0 and stalled.goal == 0.0 and stalled.collision == 0.0 and stalled.geofence == 0.0
    # The shaping terms still count, as for the other ends.
    assert (stalled.margin, stalled.towards, stalled.smooth) == (flying.margin, flying.towards, flying.smooth)
    assert stalled.total == pytest.approx(stalled.margin + stalled.towards + stalled.smooth + cfg.r_stall)
    assert stalled.as_info()["reward_stall"] == cfg.r_stall
    for outcome in ("flying", "arrived", "collided", "geofence_hold"):
        assert _step(cfg, outcome).stall == 0.0, outcome
    assert _step(RewardConfig(r_stall=-7.0), "stalled").stall == -7.0
    with pytest.raises(ValueError, match="r_stall"):
        RewardConfig(r_stall=1.0)


def test_ablation_switches() -> None:
    no_smooth = _step(PAPER_VARIANTS["wo_smooth"], "flying")
    assert no_smooth.smooth == 0.0
    dist = _step(PAPER_VARIANTS["deep_dist"], "flying")
    assert dist.towards == pytest.approx(-0.05 * 8.0)
    assert PAPER_VARIANTS["deep_dist"].target_dim == 1 and PAPER_VARIANTS["w_smooth"].target_dim == 2
    assert RewardConfig().depth_full_scale_m(20.0) == 5.0
    assert PAPER_VARIANTS["deep_vec"].depth_full_scale_m(20.0) == 20.0


def test_config_rejects_bad_values_by_name() -> None:
    with pytest.raises(ValueError, match="d_hard_m < d_soft_m"):
        RewardConfig(d_soft_m=0.5, d_hard_m=0.6)
    with pytest.raises(ValueError, match="depth_mode"):
        RewardConfig(depth_mode="medium")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="r_collision"):
        RewardConfig(r_collision=5.0)
    with pytest.raises(ValueError, match="c3_collinearity_per_m"):
        RewardConfig(c3_collinearity_per_m=-1.0)


def test_every_config_field_has_a_doc() -> None:
    from dataclasses import fields

    from policy.ddpg import DDPGConfig

    for cls in (RewardConfig, DDPGConfig):
        docs = field_docs(cls)
        assert [f.name for f in fields(cls)] == list(docs), cls.__name__
        assert all(docs.values())


def test_vectors_are_checked() -> None:
    with pytest.raises(ValueError, match="finite"):
        towards_reward([np.nan, 0.0], [1.0, 0.0])
    with pytest.raises(ValueError, match="same length"):
        towards_reward([1.0, 0.0, 0.0], [1.0, 0.0])
