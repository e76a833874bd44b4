"""`lab.cluster` jobs for the hung-limit tests: tasks that nap for a while (close to their limit, or far past
it), a job whose workers are slow to start, and a task that holds a Ray CPU. Their own module, so that a local
worker process imports only this to unpickle them (a Ray worker gets it by value: the test registers it)."""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lab.cluster import Job


def _nap(spec: tuple[float, int]) -> dict[str, Any]:
    """spec = (seconds, n): sleep that long, then the row."""
    seconds, n = spec
    time.sleep(seconds)
    return {"n": n, "outcome": "done", "pid": os.getpid()}


def _arrive(limit_s: float, start_delay_s: float) -> NapJob:
    """Unpickling a NapJob in a worker: `start_delay_s` first, as a worker's imports take on a loaded machine."""
    time.sleep(start_delay_s)
    return NapJob(limit_s, start_delay_s)


@dataclass(frozen=True)
class NapJob(Job):
    """Naps, with a hard limit of `limit_s` per task; its worker takes `start_delay_s` to start (to unpickle it)."""

    limit_s: float = 2.0
    start_delay_s: float = 0.0

    def __reduce__(self) -> tuple[Any, ...]:
        return _arrive, (self.limit_s, self.start_delay_s)

    def runner(self) -> Any:
        return _nap

    def failed(self, spec: tuple[float, int], outcome: str, reason: str, wall_s: float) -> dict[str, Any]:
        return {"n": spec[1], "outcome": outcome, "reason": reason, "wall_s": wall_s}

    def timeout_s(self, spec: tuple[float, int]) -> float:
        return self.limit_s

    def label(self, spec: tuple[float, int]) -> str:
        return f"nap {spec[1]}"


def hold_cpu(marker: str, seconds: float) -> None:
    """A Ray task that takes a CPU of the cluster: say so in the file `marker`, then hold it `seconds`."""
    Path(marker).write_text(str(os.getpid()), encoding="utf-8")
    time.sleep(seconds)
