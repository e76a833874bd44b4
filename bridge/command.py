"""Commands to the vehicle: a COMMAND_LONG in flight with its acknowledgement and retries, as MAVSDK tracks it."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

M = mavlink2


@dataclass
class PendingCommand:
    """A COMMAND_LONG in flight or finished; `done` once acknowledged or out of retries.

    result: the MAV_RESULT of the final COMMAND_ACK, None if none came (`timed_out`).
    """

    command: int
    params: tuple[float, float, float, float, float, float, float]
    target_system: int
    target_component: int
    attempts: int = 0
    sent_local_s: float = -math.inf
    deadline_local_s: float = math.inf
    result: int | None = None
    progress: int | None = None
    done: bool = False
    timed_out: bool = False
    on_done: Callable[[PendingCommand], None] | None = None

    @property
    def accepted(self) -> bool:
        """Whether the vehicle answered MAV_RESULT_ACCEPTED."""
        return self.result == M.MAV_RESULT_ACCEPTED

    @property
    def result_name(self) -> str:
        """MAV_RESULT's name, or "TIMEOUT" / "PENDING"."""
        if self.result is not None:
            entry = M.enums["MAV_RESULT"].get(self.result)
            return entry.name if entry is not None else str(self.result)
        return "TIMEOUT" if self.timed_out else "PENDING"

    def __str__(self) -> str:
        entry = M.enums["MAV_CMD"].get(self.command)
        name = entry.name if entry is not None else str(self.command)
        return f"{name}: {self.result_name} after {self.attempts} attempt(s)"


class CommandError(RuntimeError):
    """A command that cannot be sent (no autopilot yet) or invalid arguments for a setpoint."""

