"""benchmarks/collision_sites.py: the collision point and the obstacle touched, on real env trials."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from benchmarks.collision_sites import collision_sites, main
from sim.vehicle.quadrotor import VehicleConfig
from tests.bundles import write_constant_bundle


def test_straight_flight_into_ts3_touches_its_first_obstacle(tmp_path: Path, capsys) -> None:
    # Full speed straight along the route: ts3's cube (obstacle 0, 2.2 m, centre y = 0.3) blocks every
    # start of the +-1 m jitter, so every trial ends there, at about the vehicle's radius from the surface.
    bundle = write_constant_bundle(tmp_path / "forward.snakefly", (1.0, 0.0))
    sites, outcomes = collision_sites(str(bundle), "ts3", trials=3, seed=0)
    assert outcomes == {"collided": 3}
    assert [s.seed for s in sites] == [0, 1, 2]
    radius_m = VehicleConfig().collision_radius_m
    for site in sites:
        assert (site.obstacle_index, site.obstacle_shape) == (0, "box")
        assert 0.0 < site.distance_m <= radius_m + 0.05
        assert site.point_m[0] < 5.0  # in front of the cube's centre (x = 5 m), not past it
    assert main(["--policy", str(bundle), "--mission", "ts3", "--trials", "1"]) == 0
    out = capsys.readouterr().out
    assert "obstacle 0 (box)" in out and "way around the obstacles" in out


def test_passing_sides_names_the_way_around_each_obstacle() -> None:
    from benchmarks.collision_sites import passing_sides
    from sim.world.mission import load_mission

    obstacles = load_mission("ts3").obstacles  # cube (5, 0.3), cylinder (8.3, -0.5), door (11.5), sphere (15, 1.2)
    x = np.linspace(2.0, 18.0, 161)
    left_then_right = np.stack([x, np.where(x < 7.0, 2.0, -3.0), np.full_like(x, 5.0)], axis=1)
    assert passing_sides(left_then_right, obstacles) == "+y -y -y"  # the door is not counted
    stopped = left_then_right[x < 9.0]
    assert passing_sides(stopped, obstacles) == "+y -y ."

