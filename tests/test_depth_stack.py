"""The depth stack: k frames `stack_stride` policy steps apart, oldest first, as env and bridge both keep it."""

from __future__ import annotations

import numpy as np
import pytest

from policy.observation import DepthStack, ObservationSpec


def _spec(k: int, stride: int) -> ObservationSpec:
    return ObservationSpec(stack_size=k, height_px=2, width_px=3, depth_mode="shallow", depth_full_scale_m=5.0,
                           target_encoding="unit_vector", velocity_bound_mps=6.0, distance_bound_m=30.0,
                           stack_stride=stride)


def _frame(value: int) -> np.ndarray:
    return np.full((2, 3), value, dtype=np.uint8)


@pytest.mark.parametrize("stride", [1, 2, 3])
def test_stack_holds_every_stride_th_frame_newest_last(stride: int) -> None:
    stack = DepthStack(_spec(4, stride))
    stack.reset(_frame(0))
    assert np.array_equal(stack.array(), np.zeros((4, 2, 3), dtype=np.uint8))  # no history: the first frame k times
    for step in range(1, 20):
        stack.push(_frame(step))
        newest = step
        expected = [max(newest - stride * (3 - i), 0) for i in range(4)]  # before the start: the reset frame
        assert [int(f[0, 0]) for f in stack.array()] == expected, (stride, step)


def test_array_is_a_copy_and_the_stride_is_validated() -> None:
    stack = DepthStack(_spec(2, 2))
    stack.reset(_frame(7))
    kept = stack.array()
    stack.push(_frame(8))
    assert int(kept[-1, 0, 0]) == 7
    with pytest.raises(ValueError, match="stack_stride"):
        _spec(4, 0)
