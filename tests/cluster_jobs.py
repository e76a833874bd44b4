"""Tiny `lab.cluster` jobs for the executor tests: a task that dies on its first try, one that always dies, one
that hangs. Their own module, so that a worker process imports only this to unpickle them."""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lab.cluster import Job


def _square(spec: tuple[str, int]) -> dict[str, Any]:
    """spec = (behaviour, n): "ok" -> n * n; "die_once:DIR" -> dies the first time (a marker file in DIR);
    "die" -> always dies; "hang" -> sleeps past its limit."""
    kind, n = spec
    if kind.startswith("die_once:"):
        marker = Path(kind.partition(":")[2]) / f"tried_{n}"
        if not marker.exists():
            marker.write_text(str(os.getpid()))
            os._exit(9)
    elif kind == "die":
        os._exit(9)
    elif kind == "hang":
        time.sleep(60.0)
    return {"n": n, "square": n * n, "outcome": "done", "pid": os.getpid()}


@dataclass(frozen=True)
class SquareJob(Job):
    """n -> n * n, with the behaviours above; a hard limit of 1 s per task."""

    def runner(self) -> Any:
        return _square

    def failed(self, spec: tuple[str, int], outcome: str, reason: str, wall_s: float) -> dict[str, Any]:
        return {"n": spec[1], "square": None, "outcome": outcome, "reason": reason}

    def timeout_s(self, spec: tuple[str, int]) -> float:
        return 1.0

    def label(self, spec: tuple[str, int]) -> str:
        return f"task {spec[1]}"
