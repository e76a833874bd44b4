"""Every benchmark of the project, one after the other, with a summary of the headline figures.

    python -m benchmarks                  # all, modest sizes (about 5-6 minutes on a 2-core machine)
    python -m benchmarks --only render --only bridge
    python -m benchmarks --list

Each benchmark runs as its own process (`python -m benchmarks.NAME ARGS`: a clean interpreter, its own
argv, and one benchmark's threads or caches cannot disturb the next); its output is shown as it comes.
At the end a table gives the headline figure of each, read from its output, with its target. A
benchmark whose output no longer has the expected line shows "not found" instead of a figure: update
its `Headline` pattern here when a benchmark's wording changes.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks.machine import describe_machine  # noqa: E402 -- after the path, as in every benchmark

BENCHMARK_TIMEOUT_S = 1200.0
"""Wall seconds one benchmark may run before it is stopped and reported as such."""


@dataclass(frozen=True)
class Headline:
    """How to find a benchmark's headline figure in its output, and what it is held against."""

    label: str
    pattern: str
    """A regular expression whose first group is the figure."""
    unit: str
    target: str
    meets: str | None = None
    """'ge:X' or 'le:X': the figure meets the target when >= / <= X; None: no pass/fail (information)."""
    sum_all: bool = False
    """Sum every group of every match (e.g. crashes and hangs of every fuzz target) instead of the first group."""

    def find(self, output: str) -> float | None:
        """The figure, or None when the pattern is not in the output."""
        if self.sum_all:
            matches = re.findall(self.pattern, output)
            if not matches:
                return None
            return float(sum(float(g) for m in matches for g in (m if isinstance(m, tuple) else (m,))))
        match = re.search(self.pattern, output)
        return float(match.group(1)) if match else None

    def verdict(self, value: float | None) -> str:
        """'met', 'NOT met', '-' (no target to hold against) or 'not found'."""
        if value is None:
            return "not found"
        if self.meets is None:
            return "-"
        kind, _, bound = self.meets.partition(":")
        ok = value >= float(bound) if kind == "ge" else value <= float(bound)
        return "met" if ok else "NOT met"


@dataclass(frozen=True)
class Benchmark:
    """One benchmark module, the modest arguments it runs with here, and its headline."""

    name: str
    args: tuple[str, ...]
    headline: Headline
    what: str


BENCHMARKS: tuple[Benchmark, ...] = (
    Benchmark("render", ("--poses", "50", "--repeats", "3"),
              Headline("depth render, ts1", r"target [\d.]+ Mrays/s in ts1: (?:met|NOT met) \(([\d.]+)\)", "Mrays/s",
                       ">= 30 Mrays/s", "ge:30"),
              "depth-renderer throughput per scene"),
    Benchmark("sitl", (),
              Headline("SITL real-time factor over MAVLink", r"real-time factor ([\d.]+)x\s+\[target: >= 50x\]", "x",
                       ">= 50x", "ge:50"),
              "velocity step, hover hold, Autopilot and SITL speed"),
    Benchmark("sitl_link", ("--seconds", "10"),
              Headline("SITL --speed max, both links", r"real-time factor\s+([\d.]+)x", "x", ">= 50x",
                       "ge:50"),
              "SITL real-time factor with PX4's default stream rates"),
    Benchmark("env", ("--steps", "500", "--resets", "100"),
              Headline("env step with rendering, 32x24", r"env step with rendering: ([\d.]+) ms", "ms",
                       "about 1-2 ms", "le:2"),
              "env reset and step times"),
    Benchmark("train", ("--candidates", "base_32x24", "--updates", "5", "--rounds", "2"),
              Headline("DDPG update, base_32x24, batch 128", r"\nbase_32x24\s+([\d.]+)", "ms",
                       "sets the training budget"),
              "DDPG update cost of the default network"),
    # --realtime 10: the bridge under SCHED_FIFO, as a companion computer runs it; without the privilege it
    # says so ("bridge scheduler: normal scheduler: ...") and measures under the normal scheduler.
    Benchmark("bridge", ("--speed", "max", "--route-s", "10", "--realtime", "10"),
              Headline("telemetry -> setpoint latency p99", r"latency: p50 [\d.]+ ms, p99 ([\d.]+) ms", "ms",
                       "<= 5 ms at 20 Hz", "le:5"),
              "bridge latency, inference, EKF, CPU over a SITL flight"),
    Benchmark("fuzz", ("--count", "500", "--out", str(Path("runs") / "fuzz")),
              Headline("fuzz crashes + hangs, all targets", r"crashes (\d+) .*?, hangs (\d+)", "", "0",
                       "le:0", sum_all=True),
              "fuzzing of every target: mission files, pymavlink's parser, the SITL endpoint, the bridge's link, "
              "actor bundles"),
)
BY_NAME = {b.name: b for b in BENCHMARKS}


@dataclass(frozen=True)
class Outcome:
    """What one benchmark run gave."""

    benchmark: Benchmark
    exit_code: int | None
    """None when it was stopped at BENCHMARK_TIMEOUT_S."""
    wall_s: float
    value: float | None

    @property
    def status(self) -> str:
        """The verdict, or why there is none."""
        if self.exit_code is None:
            return f"stopped after {BENCHMARK_TIMEOUT_S:g} s"
        verdict = self.benchmark.headline.verdict(self.value)
        return verdict if self.exit_code == 0 else f"{verdict} (exit code {self.exit_code})"


def run_one(benchmark: Benchmark) -> Outcome:
    """Run one benchmark module in its own process, echoing its output; its figure from that output."""
    command = [sys.executable, "-m", f"benchmarks.{benchmark.name}", *benchmark.args]
    print(f"\n=== {benchmark.name}: {benchmark.what}\n$ {' '.join(command[1:])}", flush=True)
    t0 = time.monotonic()
    lines: list[str] = []
    proc = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    assert proc.stdout is not None
    code: int | None
    try:
        for line in proc.stdout:
            print(line, end="", flush=True)
            lines.append(line)
            if time.monotonic() - t0 > BENCHMARK_TIMEOUT_S:
                raise subprocess.TimeoutExpired(command, BENCHMARK_TIMEOUT_S)
        code = proc.wait()
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        code = None
    output = "".join(lines)
    return Outcome(benchmark, code, time.monotonic() - t0, benchmark.headline.find("\n" + output))


def summary_table(outcomes: list[Outcome]) -> str:
    """The headline of each benchmark with its target, as a Markdown table."""
    rows = ["| benchmark | headline | figure | target | status | wall (s) |", "|---|---|---|---|---|---|"]
    for o in outcomes:
        h = o.benchmark.headline
        figure = "not found" if o.value is None else f"{o.value:g} {h.unit}".strip()
        rows.append(f"| {o.benchmark.name} | {h.label} | {figure} | {h.target} | {o.status} | {o.wall_s:.0f} |")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    """Run the chosen benchmarks; exit code 1 if one failed to run (a target not met is not a failure)."""
    parser = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__.split("\n\n")[0])
    parser.add_argument("--only", action="append", default=None, metavar="NAME",
                        help=f"run only this benchmark (repeatable, or comma-separated): {', '.join(BY_NAME)}")
    parser.add_argument("--list", action="store_true", help="list the benchmarks and their arguments, run nothing")
    args = parser.parse_args(argv)
    chosen = list(BENCHMARKS)
    if args.only:
        names = [n.strip() for item in args.only for n in item.split(",") if n.strip()]
        unknown = [n for n in names if n not in BY_NAME]
        if unknown:
            parser.error(f"--only {', '.join(unknown)}: no such benchmark; choose from {', '.join(BY_NAME)}")
        chosen = [BY_NAME[n] for n in names]
    if args.list:
        for b in chosen:
            print(f"{b.name:10} python -m benchmarks.{b.name} {' '.join(b.args)}   ({b.what}; headline: "
                  f"{b.headline.label}, target {b.headline.target})")
        return 0
    print(f"machine: {describe_machine()}")
    outcomes = [run_one(b) for b in chosen]
    print(f"\n=== summary (machine: {describe_machine()})\n")
    print(summary_table(outcomes))
    return 0 if all(o.exit_code == 0 for o in outcomes) else 1


if __name__ == "__main__":
    raise SystemExit(main())
