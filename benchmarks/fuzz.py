"""Fuzz a target with seeded inputs and report crashes, hangs and throughput.

    python benchmarks/fuzz.py --target mission --count 100000 [--seed 1] [--timeout-s 1] [--out runs/fuzz]

Targets: `mission` (sim.world.mission.parse_mission: only MissionError is allowed), `mavlink-parser`
(pymavlink's robust common-dialect parser as the endpoints use it: nothing may be raised),
`sitl-endpoint` (a real SITL on free ports; each input goes to its offboard port, then a PING that must be
answered: `harness.fuzz_targets.SitlEndpointTarget`; afterwards the vehicle must not have moved more than 0.1 m nor be
armed) and `bridge-link` (a real `bridge.link.MavlinkLink` on a free UDP port; each input, half of them
re-addressed as the autopilot's, then a sentinel that `poll()` must hand back: `harness.bridge_target`) and
`bundle` (policy bundles mutated from the shipped actors: `ActorBundle.load` may raise only BundleError).
The first crashing and hanging inputs are saved under --out (one .bin with the input, one .txt with
the traceback); replay one with
`python -c "from harness.fuzz_targets import mission_target; mission_target(open(P,'rb').read())"`.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import platform
import sys
import warnings
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from harness.bridge_target import BridgeLinkTarget, BundleLoaderTarget, bridge_link_inputs, bundle_inputs
from harness.fuzz import Target, fuzz_target
from harness.fuzz_documents import mission_texts
from harness.fuzz_targets import SitlEndpointTarget, frame_inputs, mavlink_parser_target, mission_target
from policy.bundle import BundleError
from sim.world.mission import MissionError


@dataclass(frozen=True)
class FuzzTargetSpec:
    """How to open a target, its input generator and the exceptions it may raise on bad input.

    `open_target` returns a context manager that yields the target (started SITL, bound link) and tears it
    down; a target with an `after_run_problems()` method is asked after the run what it found wrong.
    """

    open_target: Callable[[], AbstractContextManager[Target]]
    inputs: Callable[[np.random.Generator, int], Iterator[bytes]]
    expected: tuple[type[BaseException], ...]


TARGETS = {
    "mission": FuzzTargetSpec(lambda: contextlib.nullcontext(mission_target), mission_texts, (MissionError,)),
    "mavlink-parser": FuzzTargetSpec(lambda: contextlib.nullcontext(mavlink_parser_target), frame_inputs, ()),
    "sitl-endpoint": FuzzTargetSpec(SitlEndpointTarget, frame_inputs, ()),
    "bridge-link": FuzzTargetSpec(BridgeLinkTarget, bridge_link_inputs, ()),
    "bundle": FuzzTargetSpec(BundleLoaderTarget, bundle_inputs, (BundleError,)),
}


def machine() -> str:
    cpu = "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return (f"{cpu}; {os.cpu_count()} logical cores ({usable} usable); {platform.system()} {platform.machine()}; "
            f"Python {platform.python_version()}, numpy {np.__version__}")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--target", choices=sorted(TARGETS), action="append",
                   help="target to fuzz (repeatable; default: all)")
    p.add_argument("--count", type=int, default=10_000, help="inputs per target (default 10000)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--timeout-s", type=float, default=1.0, help="time limit per input (default 1 s)")
    p.add_argument("--out", type=Path, default=Path("runs/fuzz"), help="folder for crashing inputs")
    p.add_argument("--keep", type=int, default=5, help="findings saved per kind (default 5)")
    args = p.parse_args()
    # The bridge-link target plays an autopilot that never acknowledges the link's commands: their
    # time-out warnings are expected there and would bury the report.
    logging.getLogger("bridge.link").setLevel(logging.ERROR)
    print(f"machine: {machine()}")
    print(f"seed {args.seed}, {args.count} inputs per target, limit {args.timeout_s} s per input")
    failed = False
    for name in args.target or sorted(TARGETS):
        spec = TARGETS[name]
        with warnings.catch_warnings(), spec.open_target() as target:
            warnings.simplefilter("ignore", RuntimeWarning)  # numpy overflow warnings from extreme values
            report = fuzz_target(target, spec.inputs(np.random.default_rng(args.seed), args.count),
                                 timeout_s=args.timeout_s, expected=spec.expected, name=name,
                                 save_dir=args.out / name, max_saved=args.keep)
            check = getattr(target, "after_run_problems", None)
            problems = check() if check is not None else []
            state = getattr(target, "vehicle_state", None)
            vehicle = state() if state is not None else None
        print(report.summary())
        if vehicle is not None:
            print(f"  vehicle after the run: moved {vehicle[0]:.4f} m (ground truth), armed {vehicle[1]}")
        if problems:
            print(f"  after the run: {'; '.join(problems)}")
            failed = True
        print(f"  crashes {report.crashes} {report.error_types or ''}, hangs {report.hangs}, "
              f"{report.inputs_per_s:.0f} inputs/s over {report.elapsed_s:.1f} s")
        for f in report.findings:
            print(f"  #{f.index} {f.outcome.value}: {f.error[:140]} -> {f.saved_to}")
        failed |= report.crashes > 0 or report.hangs > 0
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
