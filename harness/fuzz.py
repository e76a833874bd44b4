"""Fuzzing: a runner that classifies what a target does with each input, and where the inputs come from.

A *target* is any callable that takes one input as bytes. The runner `fuzz_target` calls it with each
input and sorts the outcome into ok, expected error (the exception types the target is allowed to raise
on bad input, e.g. `MissionError`), crash (any other exception) or hang (longer than `timeout_s`), and
saves the first few crashing and hanging inputs to a folder so they can be replayed.

The seeded generators (each takes a `numpy.random.Generator`, so a run is repeatable from its seed) are
`harness.fuzz_frames` (random bytes, valid and CRC-repaired mutated MAVLink frames) and
`harness.fuzz_documents` (mission YAML and policy bundles mutated with knowledge of their structure, and
byte-level file mutations); the targets are `harness.fuzz_targets` (the mission loader, pymavlink's
parser, a UDP endpoint answering PING, the real SITL) and `harness.bridge_target` (the bridge's link and
bundle loader). Run everything with `benchmarks/fuzz.py`.
"""

from __future__ import annotations

import math
import signal
import threading
import time
import traceback
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

Target = Callable[[bytes], object]


# ------------------------------------------------------------------------------------------ the runner


class Outcome(StrEnum):
    """How a target handled one input."""

    OK = "ok"
    EXPECTED = "expected_error"
    CRASH = "crash"
    HANG = "hang"


class _HangInterrupt(BaseException):
    """Raised into a target by the per-call timer; a BaseException so `except Exception` cannot swallow it."""


@dataclass(frozen=True)
class FuzzFinding:
    """One crashing or hanging input."""

    index: int
    outcome: Outcome
    error: str                 # exception type and message, or the time taken
    traceback: str
    data: bytes
    saved_to: Path | None


@dataclass
class FuzzReport:
    """Counts per outcome and the first findings of one run."""

    target: str
    counts: dict[Outcome, int] = field(default_factory=lambda: dict.fromkeys(Outcome, 0))
    findings: list[FuzzFinding] = field(default_factory=list)
    error_types: dict[str, int] = field(default_factory=dict)  # crash exception types -> count
    elapsed_s: float = 0.0
    slowest_s: float = 0.0

    @property
    def inputs(self) -> int:
        """Inputs run."""
        return sum(self.counts.values())

    @property
    def crashes(self) -> int:
        """Inputs that raised an unexpected exception."""
        return self.counts[Outcome.CRASH]

    @property
    def hangs(self) -> int:
        """Inputs that took longer than the time limit."""
        return self.counts[Outcome.HANG]

    @property
    def inputs_per_s(self) -> float:
        """Throughput of the run."""
        return self.inputs / self.elapsed_s if self.elapsed_s > 0 else math.nan

    def summary(self) -> str:
        """One line: target, inputs, outcome counts, throughput."""
        counts = ", ".join(f"{o.value} {n}" for o, n in self.counts.items())
        return (f"{self.target}: {self.inputs} inputs, {counts}; {self.inputs_per_s:.0f} inputs/s, "
                f"slowest {self.slowest_s * 1000:.1f} ms")


def fuzz_target(fn: Target, inputs: Iterable[bytes], timeout_s: float = 1.0,
                expected: tuple[type[BaseException], ...] = (), name: str = "target",
                save_dir: str | Path | None = None, max_saved: int = 5) -> FuzzReport:
    """Call `fn` with every input and classify each outcome; save the first `max_saved` findings per kind.

    Hang detection: every call is timed, and one that takes longer than `timeout_s` is a hang. In the
    main thread a real-time interval timer (`signal.setitimer`, two system calls per input) also
    interrupts a call that runs past the limit, so an endless loop in pure Python cannot stall the run;
    elsewhere (or in C code that never returns to the interpreter) the call is only timed.
    """
    if not (math.isfinite(timeout_s) and timeout_s > 0):
        raise ValueError(f"timeout_s = {timeout_s!r}: give a positive number of seconds")
    out_dir = Path(save_dir) if save_dir is not None else None
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
    report = FuzzReport(target=name)
    saved = dict.fromkeys((Outcome.CRASH, Outcome.HANG), 0)
    use_timer = threading.current_thread() is threading.main_thread() and hasattr(signal, "setitimer")
    previous_handler = signal.signal(signal.SIGALRM, _raise_hang) if use_timer else None
    started = time.perf_counter()
    try:
        for index, data in enumerate(inputs):
            outcome, error, tb, took = _run_one(fn, data, timeout_s, expected, use_timer)
            report.counts[outcome] += 1
            report.slowest_s = max(report.slowest_s, took)
            if outcome is Outcome.CRASH:
                kind = error.split(":", 1)[0]
                report.error_types[kind] = report.error_types.get(kind, 0) + 1
            if outcome in saved and saved[outcome] < max_saved:
                saved[outcome] += 1
                path = None
                if out_dir is not None:
                    path = out_dir / f"{name}-{outcome.value}-{index:07d}.bin"
                    path.write_bytes(data)
                    path.with_suffix(".txt").write_text(f"{error}\n\n{tb}", encoding="utf-8")
                report.findings.append(FuzzFinding(index, outcome, error, tb, data, path))
    finally:
        report.elapsed_s = time.perf_counter() - started
        if use_timer:
            signal.setitimer(signal.ITIMER_REAL, 0.0)
            signal.signal(signal.SIGALRM, previous_handler)
    return report


def _raise_hang(signum: int, frame: Any) -> None:
    raise _HangInterrupt


def _run_one(fn: Target, data: bytes, timeout_s: float, expected: tuple[type[BaseException], ...],
             use_timer: bool) -> tuple[Outcome, str, str, float]:
    t0 = time.perf_counter()
    try:
        if use_timer:
            signal.setitimer(signal.ITIMER_REAL, timeout_s)
        try:
            fn(data)
        finally:
            if use_timer:
                signal.setitimer(signal.ITIMER_REAL, 0.0)
    except _HangInterrupt:
        took = time.perf_counter() - t0
        return Outcome.HANG, f"interrupted after {took:.3f} s (limit {timeout_s} s)", traceback.format_exc(), took
    except expected:
        outcome, error, tb = Outcome.EXPECTED, "", ""
    except Exception as exc:  # the point of fuzzing: any unexpected exception is a finding, not a failure here
        outcome, error, tb = Outcome.CRASH, f"{type(exc).__name__}: {exc}", traceback.format_exc()
    else:
        outcome, error, tb = Outcome.OK, "", ""
    took = time.perf_counter() - t0
    if took > timeout_s:
        return Outcome.HANG, f"took {took:.3f} s (limit {timeout_s} s)", tb, took
    return outcome, error, tb, took
