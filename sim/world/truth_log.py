"""Ground-truth flight log: a CSV file written as the flight goes, and its reader.

Format (one file per flight, UTF-8 text):

* Lines starting with `#` are comments: the first ones name the format version and the columns' units.
* One header line with the column names (below), then one row per sample at a fixed rate (50 Hz by
  default) of simulated time:

  `t_s, x_ned_m, y_ned_m, z_ned_m, vx_ned_mps, vy_ned_mps, vz_ned_mps, ax_ned_mps2, ay_ned_mps2,
  az_ned_mps2, qw, qx, qy, qz, rotor0, rotor1, rotor2, rotor3, nav_state, armed, crashed, event`

  Positions, velocities and accelerations are true values in PX4 local NED (home = mission origin);
  the quaternion rotates body FRD into NED; rotorN is the commanded thrust fraction 0..1; nav_state is
  PX4's vehicle_status nav_state number (`sim.autopilot.stack.NavState`); armed and crashed are 0/1; event is
  empty or a short text (e.g. `collision`, `crash_floor`), written in an extra row at the event's time.

Every row is flushed when written, so after a crash of the process the file is complete except for
the row being written. `read_truth_log()` ignores a last line that is cut short.
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from sim.validation import require_positive

FORMAT_VERSION = 1
COLUMNS = ("t_s", "x_ned_m", "y_ned_m", "z_ned_m", "vx_ned_mps", "vy_ned_mps", "vz_ned_mps",
           "ax_ned_mps2", "ay_ned_mps2", "az_ned_mps2", "qw", "qx", "qy", "qz",
           "rotor0", "rotor1", "rotor2", "rotor3", "nav_state", "armed", "crashed", "event")
_NUMERIC = len(COLUMNS) - 1


class TruthLogWriter:
    """Writes truth rows to `path` (created or truncated); use as a context manager or call `close()`."""

    def __init__(self, path: str | Path, rate_hz: float = 50.0) -> None:
        require_positive("TruthLogWriter", "rate_hz", rate_hz, unit="samples per second")
        self.path = Path(path)
        self.rate_hz = float(rate_hz)
        try:
            self._file = self.path.open("w", encoding="utf-8", newline="")
        except OSError as exc:
            raise OSError(f"cannot write the truth log {self.path}: {exc}; choose a writable path") from None
        self._file.write(f"# snakefly truth log, format {FORMAT_VERSION}; NED metres, m/s, m/s^2; "
                         f"quaternion body FRD -> NED; rotor thrust fractions; see sim/world/truth_log.py\n")
        self._file.write(",".join(COLUMNS) + "\n")
        self._file.flush()
        self.rows_written = 0

    def write(self, t_s: float, position_ned_m, velocity_ned_mps, acceleration_ned_mps2, quaternion_wxyz,
              rotor_commands, nav_state: int, armed: bool, crashed: bool, event: str = "") -> None:
        """Append one row and flush it."""
        if "," in event or "\n" in event:
            raise ValueError(f"truth log event {event!r} must not contain commas or newlines")
        values = [t_s, *position_ned_m, *velocity_ned_mps, *acceleration_ned_mps2, *quaternion_wxyz, *rotor_commands]
        text = ",".join(f"{float(v):.9g}" for v in values)
        self._file.write(f"{text},{int(nav_state)},{int(bool(armed))},{int(bool(crashed))},{event}\n")
        self._file.flush()
        self.rows_written += 1

    def close(self) -> None:
        """Close the file (further writes raise)."""
        if not self._file.closed:
            self._file.close()

    def __enter__(self) -> TruthLogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass(frozen=True)
class TruthLog:
    """A truth log read back: arrays of equal length N (rows in time order)."""

    t_s: NDArray[np.float64]
    position_ned_m: NDArray[np.float64]
    """(N, 3)."""
    velocity_ned_mps: NDArray[np.float64]
    acceleration_ned_mps2: NDArray[np.float64]
    quaternion_wxyz: NDArray[np.float64]
    rotor_commands: NDArray[np.float64]
    nav_state: NDArray[np.int64]
    armed: NDArray[np.bool_]
    crashed: NDArray[np.bool_]
    events: tuple[tuple[float, str], ...]
    """(time, text) of every row with an event."""

    @property
    def collision_time_s(self) -> float | None:
        """Time of the first collision / crash event, or None."""
        for t, text in self.events:
            if text.startswith(("collision", "crash")):
                return t
        return None

    def trajectory(self):
        """The flight as `sim.world.metrics.Trajectory` (mission frame), if that module is available."""
        from sim.world.metrics import Trajectory  # written by the metrics engineer; imported only when asked

        return Trajectory.from_ned(self.t_s, self.position_ned_m, self.collision_time_s)


def read_truth_log(path: str | Path) -> TruthLog:
    """Read a truth log written by `TruthLogWriter`; a last line cut short by a crash is ignored."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise OSError(f"cannot read the truth log {path}: {exc}") from None
    lines = [ln for ln in text.splitlines(keepends=True) if not ln.startswith("#")]
    if not lines or lines[0].strip().split(",") != list(COLUMNS):
        raise ValueError(f"{path}: not a snakefly truth log (missing header line {','.join(COLUMNS)})")
    rows = []
    for line in lines[1:]:
        if not line.endswith("\n"):
            break  # cut short by a crash of the writing process
        fields = next(csv.reader(io.StringIO(line)))
        if len(fields) != len(COLUMNS):
            raise ValueError(f"{path}: a row has {len(fields)} fields, expected {len(COLUMNS)}: {line!r}")
        rows.append(fields)
    num = np.array([[float(v) for v in r[:_NUMERIC]] for r in rows], dtype=np.float64).reshape(len(rows), _NUMERIC)
    events = tuple((float(r[0]), r[-1]) for r in rows if r[-1])
    return TruthLog(
        t_s=num[:, 0], position_ned_m=num[:, 1:4], velocity_ned_mps=num[:, 4:7],
        acceleration_ned_mps2=num[:, 7:10], quaternion_wxyz=num[:, 10:14], rotor_commands=num[:, 14:18],
        nav_state=num[:, 18].astype(np.int64), armed=num[:, 19] > 0.5, crashed=num[:, 20] > 0.5, events=events,
    )
