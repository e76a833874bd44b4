"""Where a mission leaves room to fly: for each y across a stretch of the route, the x spans at route
altitude whose exact distance to every surface exceeds a clearance.

    python benchmarks/free_lanes.py --mission ts3 --x 9.0 11.6 --y -2.5 1.5 --clearance 0.942 0.342

Clearances worth asking for: the vehicle's collision radius plus the hard margin d_hard (0.342 + 0.6 =
0.942 m, what the scene generator's flyability check demands) and the collision radius alone (0.342 m: any
less is a collision). On ts3 it shows why a trial that passed the cube and the cylinder on -y rarely
arrives: between the cylinder and the door the lane that keeps the hard margin is about 0.2 m wide in x
for y in [-1, 0] (docs/training.md, "Why ts3 is the hard scene"). A diagnostic, not a benchmark: it prints no timing.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from sim.world.geometry import Scene
from sim.world.mission import load_mission


def free_spans(scene: Scene, xs: np.ndarray, y_m: float, z_m: float, clearance_m: float) -> list[tuple[float, float]]:
    """The [x_start, x_end] runs of xs (metres, mission frame) at (y_m, z_m) farther than clearance_m from
    every surface."""
    free = scene.distances(np.column_stack([xs, np.full_like(xs, y_m), np.full_like(xs, z_m)])) > clearance_m
    # Rising and falling edges of the free mask, padded so that runs touching either end are closed.
    edges = np.flatnonzero(np.diff(np.concatenate(([0], free.astype(np.int8), [0]))))
    return [(float(xs[a]), float(xs[b - 1])) for a, b in zip(edges[::2], edges[1::2], strict=True)]

def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mission", default="ts3", help="bundled mission name or YAML path")
    parser.add_argument("--x", nargs=2, type=float, default=(9.0, 11.6), metavar=("FROM_M", "TO_M"),
                        help="stretch of the route (mission x, metres)")
    parser.add_argument("--y", nargs=2, type=float, default=(-2.5, 1.5), metavar=("FROM_M", "TO_M"),
                        help="rows across the route (mission y, metres), every --step-m")
    parser.add_argument("--clearance", nargs="+", type=float, default=(0.942, 0.342), metavar="M",
                        help="clearances to the nearest surface, metres")
    parser.add_argument("--step-m", type=float, default=0.5, help="spacing of the y rows, metres")
    args = parser.parse_args(argv)
    mission = load_mission(args.mission)
    scene = Scene.from_mission(mission)
    z_m = mission.route.start[2]
    xs = np.arange(args.x[0], args.x[1] + 1e-9, 0.01)
    print(f"{mission.name}: free x spans at z = {z_m:g} m, x {args.x[0]:g}-{args.x[1]:g} m (1 cm steps)")
    for clearance in args.clearance:
        print(f"clearance {clearance:g} m")
        for y in np.arange(args.y[0], args.y[1] + 1e-9, args.step_m):
            spans = free_spans(scene, xs, float(y), z_m, clearance)
            text = ", ".join(f"{a:.2f}-{b:.2f} ({b - a:.2f} wide)" for a, b in spans) or "none"
            print(f"  y {y:+5.2f}: {text}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
