"""Sensor faults injected into the SITL at scheduled simulated times: GPS jump, GPS loss, IMU bias step.

A fault is written as ``KIND@START[+DURATION]:MAGNITUDE[:AXIS]`` (seconds may carry an ``s``; magnitudes
their unit), the form `snakefly sitl --fault` takes (repeatable)::

    gps_jump@20s:50m          every GPS fix 50 m north of the truth from t = 20 s on
    gps_jump@20s+3s:50m:e     50 m east for 3 s, then back (a glitch)
    gps_loss@20s+5s           no GPS fix (fix_type NO_FIX, no position) from 20 s to 25 s
    imu_bias@20s:0.5mps2:x    the accelerometer's bias steps by +0.5 m/s^2 on body x at 20 s

Times are simulated seconds since the SITL booted (the clock of time_boot_ms), so a lockstep or
fast run puts the fault at the same point of the flight as a real-time one. Without ``+DURATION`` the
fault lasts until the end of the run. The faults act on the sensors only (`sim.vehicle.sensors.SensorSuite`):
what the autopilot's estimator, the MAVLink stream and the bridge make of them is theirs to show.

`FaultSchedule` is what the sensors ask, per fix or per step, cheaply: the sum of the active GPS
offsets, whether the GPS is lost, and the accelerometer bias steps to apply or remove now.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable
from dataclasses import dataclass
from enum import StrEnum

from sim.errors import UserInputError


class FaultKind(StrEnum):
    """The faults the SITL can inject."""

    GPS_JUMP = "gps_jump"
    GPS_LOSS = "gps_loss"
    IMU_BIAS = "imu_bias"


# Axis letters per kind: NED for the GPS position, body FRD for the accelerometer.
_AXES = {FaultKind.GPS_JUMP: "ned", FaultKind.IMU_BIAS: "xyz"}
_DEFAULT_AXIS = {FaultKind.GPS_JUMP: "n", FaultKind.IMU_BIAS: "x"}
_UNITS = {FaultKind.GPS_JUMP: ("m",), FaultKind.IMU_BIAS: ("mps2", "m/s2", "m/s^2")}
# A sanity bound, not physics: beyond these the "fault" is a typo (100 km, 100 g).
_MAX_MAGNITUDE = {FaultKind.GPS_JUMP: 1.0e5, FaultKind.IMU_BIAS: 981.0}
_SPEC = re.compile(r"^(?P<kind>[a-z_]+)@(?P<start>[^+:]+)(?:\+(?P<duration>[^:]+))?(?::(?P<rest>.*))?$")
EXAMPLES = "gps_jump@20s:50m, gps_jump@20s+3s:50m:e, gps_loss@20s+5s, imu_bias@20s:0.5mps2:x"


@dataclass(frozen=True)
class Fault:
    """One scheduled fault: kind, window in simulated seconds, magnitude (m or m/s^2) along one axis."""

    kind: FaultKind
    start_s: float
    duration_s: float = math.inf
    magnitude: float = 0.0
    axis: int = 0
    """0, 1, 2: north/east/down for a GPS jump, body x/y/z for an IMU bias step; unused for a GPS loss."""

    @property
    def end_s(self) -> float:
        """When the fault stops (inf: never)."""
        return self.start_s + self.duration_s

    def active(self, time_s: float) -> bool:
        """Whether the fault acts at simulated time `time_s`."""
        return self.start_s <= time_s < self.end_s

    def describe(self) -> str:
        """The fault in words, for the SITL's start-up line and logs."""
        until = "until the end" if math.isinf(self.duration_s) else f"for {self.duration_s:g} s"
        if self.kind is FaultKind.GPS_LOSS:
            return f"GPS lost at {self.start_s:g} s {until}"
        axis = _AXES[self.kind][self.axis]
        unit = "m" if self.kind is FaultKind.GPS_JUMP else "m/s^2"
        what = "GPS jump" if self.kind is FaultKind.GPS_JUMP else "accelerometer bias step"
        return f"{what} of {self.magnitude:g} {unit} along {axis} at {self.start_s:g} s {until}"


def _seconds(text: str, what: str, spec: str) -> float:
    value = text.strip()
    if value.endswith("s"):
        value = value[:-1]
    try:
        number = float(value)
    except ValueError:
        number = math.nan
    if not (math.isfinite(number) and number >= 0.0):
        raise UserInputError(f"--fault {spec!r}: {what} {text!r} is not a time; give seconds >= 0 such as 20s "
                             f"(examples: {EXAMPLES})")
    return number


def parse_fault(spec: str) -> Fault:
    """A `Fault` from ``KIND@START[+DURATION]:MAGNITUDE[:AXIS]``; UserInputError naming the part that is wrong."""
    match = _SPEC.match(spec.strip().lower())
    if match is None:
        raise UserInputError(f"--fault {spec!r}: write KIND@START[+DURATION][:MAGNITUDE[:AXIS]] (examples: {EXAMPLES})")
    try:
        kind = FaultKind(match["kind"])
    except ValueError:
        raise UserInputError(f"--fault {spec!r}: unknown fault {match['kind']!r}; use one of "
                             f"{', '.join(k.value for k in FaultKind)} (examples: {EXAMPLES})") from None
    start = _seconds(match["start"], "start", spec)
    duration = math.inf if match["duration"] is None else _seconds(match["duration"], "duration", spec)
    if duration == 0.0:
        raise UserInputError(f"--fault {spec!r}: duration 0 s does nothing; give a positive duration or none "
                             f"(until the end)")
    parts = [] if match["rest"] is None else match["rest"].split(":")
    if kind is FaultKind.GPS_LOSS:
        if parts:
            raise UserInputError(f"--fault {spec!r}: gps_loss takes no magnitude; write gps_loss@START[+DURATION]")
        return Fault(kind, start, duration)
    if not parts or len(parts) > 2:
        raise UserInputError(f"--fault {spec!r}: {kind.value} needs a magnitude and at most an axis, e.g. "
                             f"{'gps_jump@20s:50m:n' if kind is FaultKind.GPS_JUMP else 'imu_bias@20s:0.5mps2:x'}")
    text = parts[0].strip()
    unit = next((u for u in sorted(_UNITS[kind], key=len, reverse=True) if text.endswith(u)), None)
    number_text = text[: -len(unit)] if unit is not None else text
    try:
        magnitude = float(number_text)
    except ValueError:
        magnitude = math.nan
    if not (math.isfinite(magnitude) and abs(magnitude) <= _MAX_MAGNITUDE[kind]):
        raise UserInputError(f"--fault {spec!r}: magnitude {text!r} must be a finite number of "
                             f"{_UNITS[kind][0]} within +-{_MAX_MAGNITUDE[kind]:g}")
    axis_letter = parts[1].strip() if len(parts) == 2 else _DEFAULT_AXIS[kind]
    if len(axis_letter) != 1 or axis_letter not in _AXES[kind]:
        raise UserInputError(f"--fault {spec!r}: axis {axis_letter!r}; {kind.value} takes one of "
                             f"{', '.join(_AXES[kind])}")
    return Fault(kind, start, duration, magnitude, _AXES[kind].index(axis_letter))


class FaultSchedule:
    """The faults of one run, asked by the sensors. Cheap when empty or idle (one comparison per step)."""

    def __init__(self, faults: Iterable[Fault]) -> None:
        self.faults = tuple(sorted(faults, key=lambda f: f.start_s))
        self._bias = [f for f in self.faults if f.kind is FaultKind.IMU_BIAS]
        self._bias_applied = [False] * len(self._bias)
        self._bias_removed = [False] * len(self._bias)
        self._next_bias_event_s = self._next_bias_time(-math.inf)

    @classmethod
    def parse(cls, specs: Iterable[str]) -> FaultSchedule:
        """From `--fault` texts."""
        return cls(parse_fault(s) for s in specs)

    def __bool__(self) -> bool:
        return bool(self.faults)

    def gps_lost(self, time_s: float) -> bool:
        """Whether the receiver has no fix at `time_s`."""
        return any(f.kind is FaultKind.GPS_LOSS and f.active(time_s) for f in self.faults)

    def gps_offset_ned_m(self, time_s: float) -> tuple[float, float, float]:
        """The sum of the GPS jumps active at `time_s`, NED metres, added to every fix."""
        offset = [0.0, 0.0, 0.0]
        for f in self.faults:
            if f.kind is FaultKind.GPS_JUMP and f.active(time_s):
                offset[f.axis] += f.magnitude
        return offset[0], offset[1], offset[2]

    def _next_bias_time(self, after_s: float) -> float:
        times = [t for f in self._bias for t in (f.start_s, f.end_s) if t > after_s and math.isfinite(t)]
        return min(times, default=math.inf)

    def accel_bias_changes(self, time_s: float) -> list[tuple[int, float]]:
        """(body axis, change in m/s^2) to add to the accelerometer bias now: each step on at its start, off at its end.

        Each change is returned once; the caller adds it to the bias that otherwise keeps walking.
        """
        if time_s < self._next_bias_event_s:
            return []
        changes = []
        for i, f in enumerate(self._bias):
            if not self._bias_applied[i] and time_s >= f.start_s:
                self._bias_applied[i] = True
                changes.append((f.axis, f.magnitude))
            if self._bias_applied[i] and not self._bias_removed[i] and time_s >= f.end_s:
                self._bias_removed[i] = True
                changes.append((f.axis, -f.magnitude))
        self._next_bias_event_s = self._next_bias_time(time_s)
        return changes
