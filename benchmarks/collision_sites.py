"""Where an actor collides: for each collided env trial, the collision point and the obstacle it touched;
and, for every trial, which way it went around the obstacles, with the outcomes of each way.

    python benchmarks/collision_sites.py --policy w_smooth --mission ts3 --trials 30
    python benchmarks/collision_sites.py --policy runs/NAME/actor.snakefly --mission ts1 --trials 100 --json

A trial's collision point is the last true position of its trajectory (the env ends an episode at the
first contact); the obstacle touched is the one nearest that point (`Scene.distance_and_obstacle`, exact),
with the side it was passed on (y of the point against y of the obstacle's centre, mission frame). Seeds
are the `snakefly evaluate` seeds (trial i: seed S + i), so a site found here is the one behind that
command's `collided` count. The way around is the side of each obstacle's centre (y, mission frame)
at the moment the vehicle reached the centre's x: on ts3, w_smooth_s4 arrived
in every trial that passed the cylinder on +y and in none that passed it on -y. A diagnostic, not a
benchmark: it prints no timing.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from policy.bundle import ActorBundle
from policy.evaluate import evaluation_env, run_trial
from policy.shipped import resolve_actor
from sim.world.mission import Obstacle


@dataclass(frozen=True)
class CollisionSite:
    """One collided trial: where (mission frame, metres) and against which obstacle (index in the file)."""

    seed: int
    point_m: tuple[float, float, float]
    obstacle_index: int
    """-1: the container's wall."""
    obstacle_shape: str
    distance_m: float
    """The point's distance to that obstacle's surface: about the vehicle's collision radius."""
    side: str
    """"+y" or "-y": the side of the obstacle's centre the vehicle was on ("" for a wall)."""


def _rounded(point: np.ndarray) -> tuple[float, float, float]:
    x, y, z = (round(float(v), 3) for v in point)
    return x, y, z


def passing_sides(position_m: np.ndarray, obstacles: Sequence[Obstacle]) -> str:
    """The side ("+y" / "-y") of each non-door obstacle's centre the trajectory was on when it reached the
    centre's x, in file order, e.g. "-y -y"; "." for an obstacle it never reached (it ended before)."""
    sides = []
    for obstacle in obstacles:
        if obstacle.shape == "door":  # spans the container: passed through its opening, not beside it
            continue
        cx, cy = float(obstacle.center[0]), float(obstacle.center[1])
        reached = np.flatnonzero(position_m[:, 0] >= cx)
        sides.append("." if len(reached) == 0 else "+y" if position_m[reached[0], 1] >= cy else "-y")
    return " ".join(sides)


@dataclass
class Diagnosis:
    """What `diagnose` found over some trials."""

    sites: list[CollisionSite]
    """One per collided trial."""
    outcomes: Counter
    """Trials per outcome."""
    branches: dict[str, Counter]
    """Per `passing_sides` string (the way taken around the obstacles): trials per outcome."""


def diagnose(policy: str, mission: str, trials: int, seed: int = 0) -> Diagnosis:
    """Fly `trials` seeded env trials: collision sites, outcomes, and outcomes per way around the obstacles."""
    bundle = ActorBundle.load(resolve_actor(policy))
    env = evaluation_env(bundle, mission)
    obstacles = env.mission.obstacles
    found = Diagnosis([], Counter(), {})
    sites = found.sites
    for i in range(trials):
        result = run_trial(bundle, env, seed + i, mission)
        found.outcomes[result.outcome] += 1
        way = passing_sides(result.trajectory.position_m, obstacles)
        found.branches.setdefault(way, Counter())[result.outcome] += 1
        if result.outcome != "collided":
            continue
        point = result.trajectory.position_m[-1]
        distance_m, k = env.scene.distance_and_obstacle(point)
        if k < 0:
            site = CollisionSite(seed + i, _rounded(point), -1, "container wall", round(distance_m, 3), "")
        else:
            side = "+y" if point[1] >= float(obstacles[k].center[1]) else "-y"
            site = CollisionSite(seed + i, _rounded(point), k, obstacles[k].shape, round(distance_m, 3), side)
        sites.append(site)
    return found


def collision_sites(policy: str, mission: str, trials: int, seed: int = 0) -> tuple[list[CollisionSite], Counter]:
    """Fly `trials` seeded env trials; the sites of the collided ones and the count of every outcome."""
    found = diagnose(policy, mission, trials, seed)
    return found.sites, found.outcomes


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--policy", default="w_smooth", help="a shipped actor's name or a bundle file")
    parser.add_argument("--mission", default="ts3", help="a bundled mission name or a mission YAML path")
    parser.add_argument("--trials", type=int, default=30, help="seeded trials (seeds S, S + 1, ...)")
    parser.add_argument("--seed", type=int, default=0, help="seed S of the first trial")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of lines")
    args = parser.parse_args(argv)
    found = diagnose(args.policy, args.mission, args.trials, args.seed)
    sites, outcomes = found.sites, found.outcomes
    by_obstacle = Counter(f"{s.obstacle_index} {s.obstacle_shape} {s.side}" for s in sites)
    if args.json:
        print(json.dumps({"policy": args.policy, "mission": args.mission, "trials": args.trials,
                          "outcomes": dict(outcomes), "by_obstacle": dict(by_obstacle),
                          "branches": {k: dict(v) for k, v in found.branches.items()},
                          "sites": [asdict(s) for s in sites]}, indent=2))
        return 0
    print(f"{args.policy} on {args.mission}, {args.trials} trials from seed {args.seed}: {dict(outcomes)}")
    for s in sites:
        x, y, z = s.point_m
        print(f"  seed {s.seed}: ({x:.2f}, {y:.2f}, {z:.2f}) m, obstacle {s.obstacle_index} ({s.obstacle_shape}), "
              f"{s.side or 'no'} side, {s.distance_m:.2f} m from its surface")
    for key, n in by_obstacle.most_common():
        print(f"obstacle {key} side: {n} collision(s)")
    print("way around the obstacles (side of each non-door obstacle's centre, in file order; '.': not reached):")
    for way, counts in sorted(found.branches.items(), key=lambda kv: -sum(kv[1].values())):
        print(f"  {way or '(no obstacles)'}: {sum(counts.values())} trial(s), {dict(counts)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
