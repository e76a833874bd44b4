"""The autopilot's status texts, as PX4's mavlink_log (systemlib/mavlink_log.h) queues them for STATUSTEXT.

Every part of the simulated PX4 (commander, navigator, land detector, offboard intake) says what it does
through one `StatusLog`, in PX4's wording ("Armed by external command", "Failsafe activated: no offboard
signal"). The MAVLink endpoint drains the queue into STATUSTEXTs (`pop`); a listener, when set, hears
each text as it is said, with the detail that the short STATUSTEXT leaves out (`snakefly sitl` prints them
on its console).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from enum import IntEnum

STATUS_QUEUE_LENGTH = 256
"""Texts kept for `pop`; older ones are dropped (PX4's mavlink_log queue is bounded too)."""


class Severity(IntEnum):
    """MAVLink MAV_SEVERITY."""

    EMERGENCY = 0
    ALERT = 1
    CRITICAL = 2
    ERROR = 3
    WARNING = 4
    NOTICE = 5
    INFO = 6
    DEBUG = 7


StatusListener = Callable[[float, int, str], None]
"""(simulated time s, MAV_SEVERITY, text with its detail)."""


class StatusLog:
    """The queue of (MAV_SEVERITY, text) said since the last `pop`, and the optional listener."""

    def __init__(self, clock: Callable[[], float]) -> None:
        """`clock` gives the simulated time the listener is told."""
        self._clock = clock
        self._queue: deque[tuple[int, str]] = deque(maxlen=STATUS_QUEUE_LENGTH)
        self.listener: StatusListener | None = None
        """Told every text as it is said; None: the texts are only queued."""

    def say(self, severity: Severity, text: str, detail: str = "") -> None:
        """Queue a status text; the listener also gets `detail` after it (what the short STATUSTEXT leaves out)."""
        self._queue.append((int(severity), text))
        if self.listener is not None:
            self.listener(self._clock(), int(severity), f"{text}: {detail}" if detail else text)

    def pop(self) -> list[tuple[int, str]]:
        """(MAV_SEVERITY, text) queued since the last call, oldest first."""
        if not self._queue:
            return []
        out = list(self._queue)
        self._queue.clear()
        return out

    def clear(self) -> None:
        """Forget the queued texts (a new flight starts)."""
        self._queue.clear()
