"""benchmarks/collision_sites.py: the collision point and the obstacle touched, on real env trials."""

from __future__ import annotations

from pathlib import Path

from benchmarks.collision_sites import collision_sites, main
from sim.vehicle import VehicleConfig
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
    assert "obstacle 0 (box)" in capsys.readouterr().out
