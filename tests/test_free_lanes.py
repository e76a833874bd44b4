"""benchmarks/free_lanes.py: the free x spans a mission leaves at a clearance, from exact distances."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.free_lanes import free_spans, main
from sim.world.geometry import Scene
from sim.world.mission import load_mission


def test_ts3s_lane_behind_the_cylinder_is_narrow_at_the_hard_margin(capsys) -> None:
    # Exact distances: the cylinder (centre x 8.3 m, radius 1 m) and the door panel (faces at 11.35 and
    # 11.65 m) leave x in (9.3 + c, 11.35 - c) at y = -0.5, where the cylinder's back is nearest.
    scene = Scene.from_mission(load_mission("ts3"))
    xs = np.arange(9.0, 11.6, 0.01)
    for clearance in (0.942, 0.342):
        (lane,) = free_spans(scene, xs, -0.5, 5.0, clearance)
        assert lane[0] == pytest.approx(9.3 + clearance, abs=0.011)
        assert lane[1] == pytest.approx(11.35 - clearance, abs=0.011)
    assert free_spans(scene, xs, -0.5, 5.0, 1.1) == []  # wider than the gap: no lane at all
    assert main(["--mission", "ts3", "--clearance", "0.942"]) == 0
    assert "y -0.50" in capsys.readouterr().out
