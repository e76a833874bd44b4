"""Depth-renderer throughput: Mrays/s of a 64x48 camera in every bundled scene, on one thread.

    python benchmarks/render.py [--poses 200] [--repeats 5]

For each scene it renders from poses spread along the route (start to goal, with seeded jitter of the
position, the heading and the attitude, skipping poses within 0.3 m of an obstacle) through the public
`DepthRenderer.render` call (NED position and quaternion, so the Python overhead is included), and
reports the best of several sweeps. For comparison it also times the scalar per-ray kernel behind
`Scene.raycast` (no culling, the "naive numba loop") on the same rays. Target: at least
30 Mrays/s in ts1, i.e. one frame in about 0.1 ms.
"""

from __future__ import annotations

import os

# One thread, set before numba is imported (the kernels do not use parallel=True anyway).
os.environ["NUMBA_NUM_THREADS"] = "1"

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.machine import describe_machine
from sim.world import _raycast as rk
from sim.world.frames import mission_to_ned
from sim.world.geometry import Scene
from sim.world.mission import bundled_names, load_mission
from sim.world.render import CameraConfig, DepthRenderer

TARGET_SCENE = "ts1"
TARGET_MRAYS_PER_S = 30.0
CLEARANCE_M = 0.3
POSITION_JITTER_M = (0.0, 1.0, 0.3)
HEADING_JITTER_DEG = 30.0
TILT_JITTER_DEG = 10.0


def poses(scene: Scene, count: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """(position NED, quaternion wxyz) along the route, jittered, clear of obstacles."""
    mission = scene.mission
    rng = np.random.default_rng(seed)
    start = np.array(mission.route.start)
    goal = np.array(mission.route.goal)
    heading = math.degrees(math.atan2(goal[1] - start[1], goal[0] - start[0]))
    out = []
    for f in np.linspace(0.0, 1.0, count):
        for _ in range(50):
            p = start + f * (goal - start) + rng.uniform(-1, 1, 3) * POSITION_JITTER_M
            if scene.distance(p) > CLEARANCE_M:
                break
        else:
            continue
        yaw_mission = heading + rng.uniform(-HEADING_JITTER_DEG, HEADING_JITTER_DEG)
        roll, pitch = rng.uniform(-TILT_JITTER_DEG, TILT_JITTER_DEG, 2)
        # NED yaw is minus mission yaw (sim.world.frames); scipy gives x, y, z, w.
        x, y, z, w = Rotation.from_euler("ZYX", [-yaw_mission, pitch, roll], degrees=True).as_quat()
        out.append((mission_to_ned(p), np.array([w, x, y, z])))
    return out


def best_sweep_s(fn, items, repeats: int) -> float:
    """Best over `repeats` sweeps of the mean time per item."""
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        for item in items:
            fn(item)
        best = min(best, (time.perf_counter() - t0) / len(items))
    return best


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--poses", type=int, default=200, help="poses along each route (default 200)")
    parser.add_argument("--repeats", type=int, default=5, help="sweeps over the poses; the best counts")
    args = parser.parse_args()

    camera = CameraConfig()
    rays = camera.width_px * camera.height_px
    print(f"machine: {describe_machine()}")
    print(f"camera: {camera.width_px}x{camera.height_px}, hfov {camera.hfov_deg:g} deg, {camera.depth_kind} "
          f"depth, max range {camera.max_range_m:g} m; poses along the route with jitter "
          f"{POSITION_JITTER_M} m, heading +-{HEADING_JITTER_DEG:g} deg, roll/pitch +-{TILT_JITTER_DEG:g} deg")

    t0 = time.perf_counter()
    warm = DepthRenderer(Scene.from_mission(load_mission(bundled_names()[0])), camera)
    warm.render(np.array([1.0, 0.0, -1.0]), np.array([1.0, 0.0, 0.0, 0.0]))
    print(f"first render (JIT compile, or load from numba's cache): {time.perf_counter() - t0:.2f} s")

    print(f"{'scene':6} {'obstacles':>9} {'poses':>5} {'us/frame':>9} {'Mrays/s':>8}   "
          f"{'naive per-ray kernel: us/frame':>31} {'Mrays/s':>8}")
    result = {}
    for name in bundled_names():
        mission = load_mission(name)
        scene = Scene.from_mission(mission)
        renderer = DepthRenderer(scene, camera)
        pose_list = poses(scene, args.poses, seed=1)
        out = np.empty(renderer.shape, dtype=np.float32)
        frame_s = best_sweep_s(lambda pq, r=renderer, o=out: r.render(pq[0], pq[1], o), pose_list, args.repeats)

        # The scalar reference: every pixel's unit ray against every primitive, no culling.
        batches = []
        for p, q in pose_list:
            origin, rot = renderer.camera_pose_mission(p, q)
            a = (np.arange(camera.width_px) + 0.5 - camera.width_px / 2) / camera.focal_px
            b = (np.arange(camera.height_px) + 0.5 - camera.height_px / 2) / camera.focal_px
            d = rot[:, 0] + a[None, :, None] * rot[:, 1] + b[:, None, None] * rot[:, 2]
            d = (d / np.linalg.norm(d, axis=2, keepdims=True)).reshape(-1, 3)
            batches.append((np.repeat(origin[None], len(d), axis=0), np.ascontiguousarray(d), np.empty(len(d))))

        def naive(batch, s=scene):
            rk.batch_raycast(batch[0], batch[1], camera.max_range_m, s.container_box, s.prisms, s.cylinders,
                             s.spheres, batch[2])

        naive(batches[0])
        naive_s = best_sweep_s(naive, batches, args.repeats)
        result[name] = rays / frame_s / 1e6
        print(f"{name:6} {len(mission.obstacles):9d} {len(pose_list):5d} {frame_s * 1e6:9.1f} {result[name]:8.1f}   "
              f"{naive_s * 1e6:31.1f} {rays / naive_s / 1e6:8.1f}")

    if TARGET_SCENE in result:
        verdict = "met" if result[TARGET_SCENE] >= TARGET_MRAYS_PER_S else "NOT met"
        print(f"target {TARGET_MRAYS_PER_S:g} Mrays/s in {TARGET_SCENE}: {verdict} ({result[TARGET_SCENE]:.1f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
