"""The trial rules of sim.world.trials: one start draw and one arrival rule for the env and the full pipeline.

The start: deterministic under a seed, inside the mission's jitter box, one draw of three from the generator,
and the same point in `NavEnv.reset(seed=s)` and in the full pipeline's trial spec. The arrival rule on the
truth: exactly on the goal radius is arrived, a crash in the same step (or at the same instant) wins. The stall
rule: a window whose samples all lie within 0.5 m of the newest, the one rule of the env and the evaluation.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from lab.evaluate_full import FullEvalConfig, trial_specs
from policy.env import NavEnv
from sim.world.mission import load_mission
from sim.world.trials import (
    ARRIVED,
    COLLIDED,
    FLYING,
    STALL_DISTANCE_M,
    arrived_before_collision,
    draw_start,
    in_goal_ball,
    stalled,
    step_outcome,
    trial_seed,
    trial_start,
    within_radius,
)

GOAL = np.array([18.0, 0.0, 5.0])  # ts1's goal, radius 1 m


@pytest.fixture(scope="module")
def ts1_env() -> NavEnv:
    return NavEnv(mission="ts1")


# --- the start ---------------------------------------------------------------------------------------


def test_the_draw_is_deterministic_under_a_seed_and_differs_between_seeds() -> None:
    mission = load_mission("ts1")
    assert trial_start(mission, 7) == trial_start(mission, 7)
    starts = {trial_start(mission, s) for s in range(20)}
    assert len(starts) == 20
    rng_a, rng_b = np.random.default_rng(123), np.random.default_rng(123)
    assert np.array_equal(draw_start((1.0, 2.0, 3.0), (0.5, 0.5, 0.5), rng_a),
                          draw_start((1.0, 2.0, 3.0), (0.5, 0.5, 0.5), rng_b))


def test_the_draw_stays_inside_the_jitter_box() -> None:
    mission = load_mission("ts1")  # jitter (0, 1, 0.3): x is never jittered
    start = np.asarray(mission.route.start)
    jitter = np.asarray(mission.trials.start_jitter_m)
    starts = np.array([trial_start(mission, s) for s in range(300)])
    assert np.all(np.abs(starts - start) <= jitter)
    assert np.all(starts[:, 0] == start[0])
    assert np.ptp(starts[:, 1]) > 1.8 and np.ptp(starts[:, 2]) > 0.5  # the box is used, not a sliver of it


def test_the_draw_is_one_uniform_call_of_three_and_nothing_else() -> None:
    """Its order is part of the rule: what the env draws next (the sensor seed) comes right after it."""
    jitter = np.array([0.2, 1.0, 0.3])
    rng, reference = np.random.default_rng(5), np.random.default_rng(5)
    start = draw_start((2.0, 0.0, 5.0), jitter, rng)
    assert np.array_equal(start, np.array([2.0, 0.0, 5.0]) + reference.uniform(-jitter, jitter))
    assert rng.integers(0, 2**63 - 1) == reference.integers(0, 2**63 - 1)


def test_trial_seeds_are_the_evaluation_seed_plus_the_index() -> None:
    assert [trial_seed(10, i) for i in range(3)] == [10, 11, 12]


def test_the_env_and_the_full_pipeline_start_where_the_function_says(ts1_env: NavEnv, tmp_path: Path) -> None:
    mission = load_mission("ts1")
    specs = trial_specs({"ts1": "ts1"}, 6, 3, tmp_path / "actor.snakefly", tmp_path, FullEvalConfig())
    for i, spec in enumerate(specs):
        assert spec.seed == trial_seed(3, i)
        expected = trial_start(mission, spec.seed)
        assert spec.start_m == expected  # exactly: the same arithmetic on the same draw
        _, info = ts1_env.reset(seed=spec.seed)
        assert tuple(float(x) for x in info["start_m"]) == expected
        assert np.allclose(info["true_position_m"], expected, atol=1e-6)  # and the vehicle really is there


# --- arrival on the truth ---------------------------------------------------------------------------


def test_exactly_on_the_goal_radius_is_arrived() -> None:
    on = GOAL + np.array([1.0, 0.0, 0.0])
    assert in_goal_ball(on, GOAL, 1.0)
    assert in_goal_ball(GOAL + np.array([0.0, -1.0, 0.0]), GOAL, 1.0)
    assert in_goal_ball(GOAL + np.array([0.0, 0.0, 0.5]), GOAL, 0.5)  # the ball is 3-D
    beyond = GOAL + np.array([1.000001, 0.0, 0.0])
    assert not in_goal_ball(beyond, GOAL, 1.0)
    assert step_outcome(on, GOAL, 1.0, crashed=False) == ARRIVED
    assert step_outcome(beyond, GOAL, 1.0, crashed=False) == FLYING
    assert within_radius((0.6, 0.0, 0.8), 1.0) and not within_radius((0.6, 0.0, 0.81), 1.0)
    assert within_radius((1.0, 0.0, 0.0), 1.0) and not within_radius((np.nextafter(1.0, 2.0), 0.0, 0.0), 1.0)


def test_a_crash_in_the_same_step_wins() -> None:
    assert step_outcome(GOAL, GOAL, 1.0, crashed=True) == COLLIDED
    assert step_outcome(GOAL + np.array([5.0, 0.0, 0.0]), GOAL, 1.0, crashed=True) == COLLIDED


@pytest.mark.parametrize(("arrival_s", "collision_s", "counts"), [
    (5.0, None, True),
    (5.0, 6.0, True),  # a collision after arrival does not undo it
    (5.0, 5.0, False),  # at the very moment of arrival the crash wins
    (5.0, 4.0, False),
    (None, None, False),
    (None, 3.0, False),
    (0.0, math.inf, True),
])
def test_arrival_on_a_trajectory_counts_only_before_the_collision(arrival_s: float | None,
                                                                  collision_s: float | None, counts: bool) -> None:
    assert arrived_before_collision(arrival_s, collision_s) is counts


# --- the stall rule ----------------------------------------------------------------------------------


def test_a_stall_is_a_window_within_half_a_metre_of_its_newest_sample() -> None:
    assert STALL_DISTANCE_M == 0.5
    hover = [(5.0, 0.0, 5.0), (5.2, 0.1, 5.0), (4.9, -0.2, 5.1), (5.0, 0.0, 5.0)]
    assert stalled(hover)
    assert stalled(np.asarray(hover)[:, :2])  # route-plane positions too
    # Measured from the newest sample; exactly 0.5 m away is movement.
    assert not stalled([(4.5, 0.0, 5.0), (5.0, 0.0, 5.0)])
    assert stalled([(np.nextafter(4.5, 5.0), 0.0, 5.0), (5.0, 0.0, 5.0)])
    # Slow but steady flight over the window is no stall; neither is an empty window.
    assert not stalled([(x, 0.0, 5.0) for x in np.linspace(0.0, 0.6, 31)])
    assert not stalled(np.empty((0, 3)))
    assert stalled([(0.0, 0.0, 5.0), (0.7, 0.0, 5.0), (0.1, 0.0, 5.0)], distance_m=1.0)
    with pytest.raises(ValueError, match="shape"):
        stalled([1.0, 2.0, 3.0])


def test_the_env_and_the_evaluation_share_the_stall_rule() -> None:
    import policy.env
    import policy.evaluate

    assert policy.env.stalled is stalled and policy.evaluate.stalled is stalled
