"""What a flight tells its user: progress lines as the checklist goes, and the result at the end."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Protocol


class Reporter(Protocol):
    """Where the checklist's progress goes (the terminal, or nowhere with --json)."""

    def step(self, text: str) -> None:
        """A checklist item done."""
        ...

    def info(self, text: str) -> None:
        """A progress line."""
        ...

    def warn(self, text: str) -> None:
        """Something went wrong (a guard, a failsafe)."""
        ...


class QuietReporter:
    """Says nothing (`--json`)."""

    def step(self, text: str) -> None:
        """Nothing."""

    def info(self, text: str) -> None:
        """Nothing."""

    def warn(self, text: str) -> None:
        """Nothing."""


FINAL_DISARMED = "landed and disarmed"
FINAL_CRASHED = "crashed (the vehicle disarmed itself)"
FINAL_HOLDING = "holding in the air (land_after_abort is off)"
FINAL_FAILSAFE_PREFIX = "link lost: in the vehicle's own offboard-loss failsafe"
FINAL_STILL_ARMED = "STILL ARMED: did not land and disarm in time"
FINAL_NO_LINK = "never connected"


@dataclass
class FlightResult:
    """How the flight went, in the bridge's view (the truth log has the vehicle's)."""

    outcome: str = "not started"
    """'arrived', 'collision', 'failsafe', 'stopped' (a guard), 'timeout', 'interrupted', 'link lost'."""
    reason: str = ""
    arrived: bool = False
    collided: bool = False
    steps: int = 0
    rejected_actions: int = 0
    route_start_vehicle_s: float | None = None
    """Vehicle time of the actor's first step: the start of the route-following segment."""
    route_end_vehicle_s: float | None = None
    """Vehicle time the segment ended (arrival, collision, stop)."""
    hold_commanded_unix_us: int | None = None
    landed: bool = False
    disarmed: bool = False
    final_state: str = ""
    """How the bridge left the vehicle: FINAL_DISARMED (on the ground), FINAL_CRASHED, FINAL_HOLDING (told to
    hold, land_after_abort off), FINAL_FAILSAFE_PREFIX... (link lost for good), FINAL_STILL_ARMED (a failure)."""
    mode_changes: list[tuple[float | None, str]] = field(default_factory=list)
    resumes: int = 0
    """Times the route was resumed after a link loss (SafetyConfig.after_link_loss = "resume")."""
    latencies_us: list[int] = field(default_factory=list)
    """Per actor step: from reading the telemetry message that triggered it to sending its setpoint."""
    step_cpu_us: list[int] = field(default_factory=list)
    """Per actor step: this thread's CPU time from handling the triggering message to sending the setpoint
    (the load-independent part of the latency)."""
    inference_s: list[float] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready summary (without the per-step lists)."""
        out = asdict(self)
        out.pop("latencies_us")
        out.pop("step_cpu_us")
        out.pop("inference_s")
        return out
