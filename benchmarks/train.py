"""Training-speed figures: DDPG update cost per network candidate, acting cost, peak memory.

    python benchmarks/train.py                 # every candidate, each in a fresh process
    python benchmarks/train.py --candidates base_32x24,flat_64x48 --updates 20

Each candidate runs in its own process, so its peak memory (ru_maxrss) is its own. Update time is the
minimum over rounds of the mean of a round (the machine's two cores are shared: the minimum is the
figure least disturbed by other work) and the median round for comparison. The env-step figure
(rendering + JSBSim) joins when `policy/env.py` exists: see `env_step_ms`.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.machine import describe_machine

TRAINING_BUDGET_S = 2 * 3600.0
ENV_STEP_MS_ESTIMATE = 2.0  # rendering + ~25 JSBSim steps per 10 Hz policy step: the upper end of 1-2 ms

# name -> DDPGConfig overrides (the rest at the defaults).
CANDIDATES: dict[str, dict[str, object]] = {
    "flat_64x48": dict(depth_width_px=64, depth_height_px=48),
    "conv_64x48": dict(depth_width_px=64, depth_height_px=48, encoder="conv"),
    "base_32x24": {},
    "separate_32x24": dict(shared_encoder=False),
    "conv_32x24": dict(encoder="conv"),
    "k3_32x24": dict(stack_k=3),
    "h64_32x24": dict(lstm_hidden=64),
    "b64_32x24": dict(batch_size=64),
    "flat_16x12": dict(depth_width_px=16, depth_height_px=12),
    "1thread_32x24": dict(update_threads=1),
    "1thread_k6_32x12": dict(update_threads=1, stack_k=6, depth_height_px=12),
    "1thread_k4_32x12": dict(update_threads=1, depth_height_px=12),
    "1thread_k6_32x12_b64": dict(update_threads=1, stack_k=6, depth_height_px=12, batch_size=64),
}


def machine_description() -> str:
    """The shared machine line plus the torch version."""
    import torch

    return f"{describe_machine()}; torch {torch.__version__}"


def peak_rss_mb() -> float:
    """This process's peak resident memory, MiB (Linux reports ru_maxrss in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def filled_buffer(cfg, transitions: int, seed: int):
    """A replay buffer holding random transitions of the config's shapes, episodes of 100 steps."""
    from policy.export import random_observation
    from policy.replay import ReplayBuffer

    rng = np.random.default_rng(seed)
    buffer = ReplayBuffer(transitions + transitions // 50 + 2, cfg.depth_shape, cfg.velocity_dim, cfg.target_dim,
                          seed=seed)
    obs = random_observation(cfg, rng)
    for i in range(transitions):
        next_obs = random_observation(cfg, rng)
        end = i % 100 == 99
        buffer.add(obs, rng.uniform(-1, 1, 2), float(rng.standard_normal()), next_obs, end, False)
        obs = random_observation(cfg, rng) if end else next_obs
    return buffer


def sample_ms(buffer, batch_size: int, samples: int = 50) -> float:
    """Mean wall time of drawing one batch from the replay buffer, ms."""
    t0 = time.perf_counter()
    for _ in range(samples):
        buffer.sample(batch_size)
    return (time.perf_counter() - t0) / samples * 1e3


def update_ms(cfg, buffer, updates: int, rounds: int) -> tuple[float, float]:
    """(min, median) over rounds of the mean wall time of one DDPG update (batches drawn beforehand), ms."""
    from policy.ddpg import DDPGAgent

    agent = DDPGAgent(cfg)
    batches = [buffer.sample(cfg.batch_size) for _ in range(updates)]
    for batch in batches[:3]:  # warm-up: allocator, thread pool
        agent.update(batch)
    times = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        for batch in batches:
            agent.update(batch)
        times.append((time.perf_counter() - t0) / updates * 1e3)
    return min(times), statistics.median(times)


def act_ms(cfg, steps: int = 200) -> float:
    """Mean wall time of one batch-1 eager torch action (the training loop's acting), ms."""
    from policy.ddpg import DDPGAgent
    from policy.export import random_observation

    agent = DDPGAgent(cfg)
    obs = random_observation(cfg, np.random.default_rng(0))
    for _ in range(10):
        agent.act(obs)
    t0 = time.perf_counter()
    for _ in range(steps):
        agent.act(obs)
    return (time.perf_counter() - t0) / steps * 1e3


def bundle_act_ms(steps: int = 500) -> float:
    """Mean wall time of one onnxruntime action from an exported bundle of the default config, ms."""
    import tempfile

    from policy.bundle import ActorBundle
    from policy.ddpg import DDPGConfig
    from policy.export import make_untrained_bundle, random_observation

    with tempfile.TemporaryDirectory() as tmp:
        bundle = ActorBundle.load(make_untrained_bundle(Path(tmp) / "actor.snakefly"))
    obs = random_observation(DDPGConfig(), np.random.default_rng(0))
    for _ in range(20):
        bundle.act(obs)
    t0 = time.perf_counter()
    for _ in range(steps):
        bundle.act(obs)
    return (time.perf_counter() - t0) / steps * 1e3


def env_step_ms(steps: int = 500) -> float | None:
    """Mean wall time of one env step (JSBSim autopilot, depth rendering, reward) on `train`, ms.

    Uniform random actions from a seeded generator, resets (timed too) wherever episodes end, after 20
    warm-up steps (numba compilation, caches). None if the env cannot be built here (no jsbsim).
    """
    try:
        from policy.env import NavEnv
    except ImportError:
        return None
    env = NavEnv(mission="train")
    rng = np.random.default_rng(0)
    env.reset(seed=0)

    def run(n: int) -> None:
        for _ in range(n):
            _, _, terminated, truncated, _ = env.step(rng.uniform(-1.0, 1.0, 2).astype(np.float32))
            if terminated or truncated:
                env.reset()

    run(20)
    t0 = time.perf_counter()
    run(steps)
    return (time.perf_counter() - t0) / steps * 1e3


def run_candidate(name: str, updates: int, rounds: int) -> dict[str, object]:
    """Measure one candidate in this process; returns its figures."""
    from policy.ddpg import DDPGConfig

    cfg = replace(DDPGConfig(), **CANDIDATES[name])
    buffer = filled_buffer(cfg, 2_000, cfg.seed)
    best, median = update_ms(cfg, buffer, updates, rounds)
    sampling = sample_ms(buffer, cfg.batch_size)
    acting = act_ms(cfg)
    buffer_mb = cfg.buffer_size * (np.prod(cfg.depth_shape) + 4 * (cfg.velocity_dim + cfg.target_dim + 4)) / 2**20
    return {"name": name, "update_ms_min": best, "update_ms_median": median, "updates_per_s": 1e3 / best,
            "act_ms": acting, "sample_ms": sampling, "peak_rss_mb": peak_rss_mb(),
            "replay_at_capacity_mb": float(buffer_mb),
            "batch_size": cfg.batch_size, "buffer_size": cfg.buffer_size}


def main(argv: list[str] | None = None) -> int:
    """Print the figures of every (or the named) candidate and the training budget they imply."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--candidates", default=",".join(CANDIDATES), help="comma-separated names")
    parser.add_argument("--updates", type=int, default=15, help="updates per round")
    parser.add_argument("--rounds", type=int, default=3, help="rounds per candidate")
    parser.add_argument("--bundle", action="store_true", help="also time the exported default actor (onnxruntime)")
    parser.add_argument("--one", help=argparse.SUPPRESS)  # internal: measure one candidate, print JSON
    args = parser.parse_args(argv)
    if args.one:
        print(json.dumps(run_candidate(args.one, args.updates, args.rounds)))
        return 0
    names = [n for n in args.candidates.split(",") if n]
    unknown = [n for n in names if n not in CANDIDATES]
    if unknown:
        parser.error(f"unknown candidate(s) {', '.join(unknown)}; choose from {', '.join(CANDIDATES)}")

    print(f"machine: {machine_description()}")
    print(f"load average at start: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    env_ms = env_step_ms()
    print("env steps/s with rendering: " + (f"{1e3 / env_ms:.0f} ({env_ms:.2f} ms)" if env_ms else
                                              f"not measured yet (policy/env.py pending); budget below assumes "
                                              f"{ENV_STEP_MS_ESTIMATE} ms per env step"))
    step_ms = env_ms if env_ms else ENV_STEP_MS_ESTIMATE
    header = (f"{'candidate':16} {'ms/update':>9} {'(median)':>9} {'updates/s':>9} {'act ms':>7} {'sample ms':>9} "
              f"{'peak MiB':>8} {'replay MiB':>10} {'steps in 2 h @UTD1':>18} {'@UTD0.5':>8}")
    print(header)
    for name in names:
        out = subprocess.run([sys.executable, __file__, "--one", name, "--updates", str(args.updates),
                              "--rounds", str(args.rounds)], capture_output=True, text=True, check=False)
        if out.returncode != 0:
            print(f"{name:16} FAILED: {out.stderr.strip().splitlines()[-1] if out.stderr.strip() else out.returncode}")
            continue
        r = json.loads(out.stdout.strip().splitlines()[-1])
        update_cost = r["update_ms_min"] + r["sample_ms"]
        per_step_1 = step_ms + r["act_ms"] + update_cost
        per_step_05 = step_ms + r["act_ms"] + 0.5 * update_cost
        print(f"{name:16} {r['update_ms_min']:9.1f} {r['update_ms_median']:9.1f} {r['updates_per_s']:9.1f} "
              f"{r['act_ms']:7.2f} {r['sample_ms']:9.2f} {r['peak_rss_mb']:8.0f} {r['replay_at_capacity_mb']:10.0f} "
              f"{TRAINING_BUDGET_S / per_step_1 * 1e3:18,.0f} {TRAINING_BUDGET_S / per_step_05 * 1e3:8,.0f}")
    if args.bundle:
        print(f"bundle act (onnxruntime, 1 thread, default config): {bundle_act_ms():.3f} ms")
    print(f"load average at end: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
