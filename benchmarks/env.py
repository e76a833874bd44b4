"""Env figures: reset time, env steps/s with rendering, and where one env step's time goes.

Run: `python benchmarks/env.py` (about 20 s on a 2-core machine). Prints the machine, then for the default
camera (32x24) and 64x48: reset ms (median and max), env step ms and steps/s with rendering (random actions
in [-1, 1]^2 on `train`, episodes reset as they end), and the step's split between the autopilot (25
physics + controller steps at 10 Hz), the depth renderer and the rest (setpoint, observation, rewards,
info). Targets: reset well under 10 ms; an env step at the 10 Hz policy rate in about 1-2 ms.

`env_step_ms()` is importable (benchmarks/train.py reports it beside the update figures).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.machine import describe_machine
from policy.env import NavEnv
from sim.world.render import CameraConfig


def reset_ms(env: NavEnv, resets: int = 300) -> tuple[float, float]:
    """(median, max) wall time of `env.reset(seed=i)`, ms, after a warm-up."""
    for i in range(10):
        env.reset(seed=10_000 + i)
    times = []
    for i in range(resets):
        t0 = time.perf_counter()
        env.reset(seed=i)
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e3, max(times) * 1e3


class _Timed:
    """Wraps a bound method and sums its wall time (benchmark instrumentation only)."""

    def __init__(self, fn) -> None:
        self.fn = fn
        self.total_s = 0.0

    def __call__(self, *args, **kwargs):
        t0 = time.perf_counter()
        out = self.fn(*args, **kwargs)
        self.total_s += time.perf_counter() - t0
        return out


def step_figures(env: NavEnv, steps: int = 2_000, seed: int = 0) -> dict[str, float]:
    """Env step wall time with rendering (resets excluded), and its split, over `steps` random actions."""
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-1.0, 1.0, (steps, 2)).astype(np.float32)
    env.reset(seed=seed)
    for a in actions[:50]:  # warm-up (numba kernels are compiled or loaded from the cache by now)
        if any(env.step(a)[2:4]):
            env.reset()
    ap_step, render = _Timed(env.autopilot.step), _Timed(env.renderer.render)
    env.autopilot.step, env.renderer.render = ap_step, render
    try:
        stepping_s = 0.0
        episodes = 0
        env.reset(seed=seed + 1)
        for a in actions:
            t0 = time.perf_counter()
            _, _, terminated, truncated, _ = env.step(a)
            stepping_s += time.perf_counter() - t0
            if terminated or truncated:
                episodes += 1
                env.reset()
    finally:
        del env.autopilot.step, env.renderer.render
    step_ms = stepping_s / steps * 1e3
    autopilot_ms = ap_step.total_s / steps * 1e3
    render_ms = render.total_s / steps * 1e3
    return {"step_ms": step_ms, "steps_per_s": 1e3 / step_ms, "autopilot_ms": autopilot_ms,
            "render_ms": render_ms, "rest_ms": step_ms - autopilot_ms - render_ms, "episodes_ended": episodes}


def env_step_ms(camera: CameraConfig | None = None, steps: int = 500) -> float:
    """Wall time of one env step with rendering on `train`, ms (default camera unless given)."""
    env = NavEnv(mission="train") if camera is None else NavEnv(mission="train", camera=camera)
    return step_figures(env, steps)["step_ms"]


def main(argv: list[str] | None = None) -> int:
    """Print the machine and the env figures for the default and a 64x48 camera."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=2_000, help="env steps per camera")
    parser.add_argument("--resets", type=int, default=300, help="resets per camera")
    args = parser.parse_args(argv)
    print(f"machine: {describe_machine()}")
    for label, camera in (("32x24 (default)", None), ("64x48", CameraConfig(width_px=64, height_px=48))):
        env = NavEnv(mission="train") if camera is None else NavEnv(mission="train", camera=camera)
        substeps = env._substeps
        median_ms, max_ms = reset_ms(env, args.resets)
        f = step_figures(env, args.steps)
        print(f"camera {label}, k={env.config.stack_size}, {env.config.policy_rate_hz:g} Hz policy "
              f"({substeps} autopilot steps per env step):")
        print(f"  reset: median {median_ms:.3f} ms, max {max_ms:.3f} ms over {args.resets} seeded resets")
        print(f"  env step with rendering: {f['step_ms']:.3f} ms = {f['steps_per_s']:.0f} steps/s "
              f"({args.steps} random actions, {f['episodes_ended']} episodes ended)")
        print(f"    autopilot {f['autopilot_ms']:.3f} ms ({f['autopilot_ms'] / substeps * 1e3:.1f} us per physics "
              f"step), render {f['render_ms']:.3f} ms, rest (setpoint, observation, rewards, info) "
              f"{f['rest_ms']:.3f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
