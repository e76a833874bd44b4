"""Where a PX4 SITL build is: `--px4 DIR` or the environment variable SNAKEFLY_PX4_DIR.

A build is a folder holding `bin/px4` (the posix SITL binary, with its `bin/px4-*` links and
`bin/px4-alias.sh` beside it) and `etc/` (PX4's ROMFS: `etc/init.d-posix/rcS`, the airframes). PX4-Autopilot's
`make px4_sitl_default` leaves one in `build/px4_sitl_default`; the archive that the tests use unpacks into one.
"""

from __future__ import annotations

import os
import tarfile
from dataclasses import dataclass
from pathlib import Path

from sim.errors import UserInputError

PX4_DIR_ENV = "SNAKEFLY_PX4_DIR"
"""The environment variable naming the PX4 build when `--px4` is not given."""

_HOW_TO_GET_ONE = ("give --px4 DIR or set SNAKEFLY_PX4_DIR to a PX4 SITL build: the folder holding bin/px4 and "
                   "etc/ (in PX4-Autopilot, `make px4_sitl_default` makes build/px4_sitl_default)")


@dataclass(frozen=True)
class Px4Build:
    """A PX4 SITL build: its root folder, the binary and the ROMFS."""

    root: Path

    @property
    def binary(self) -> Path:
        """`bin/px4`."""
        return self.root / "bin" / "px4"

    @property
    def etc(self) -> Path:
        """`etc/`, PX4's ROMFS (passed to the binary; rcS is in etc/init.d-posix)."""
        return self.root / "etc"

    def problem(self) -> str | None:
        """What is missing in this folder for it to be a PX4 SITL build, or None."""
        if not self.root.is_dir():
            return f"{self.root} is not a folder"
        if not self.binary.is_file():
            return f"{self.binary} is missing"
        if not os.access(self.binary, os.X_OK):
            return f"{self.binary} is not executable"
        rcs = self.etc / "init.d-posix" / "rcS"
        if not rcs.is_file():
            return f"{rcs} is missing"
        if not (self.root / "bin" / "px4-alias.sh").is_file():
            return f"{self.root / 'bin' / 'px4-alias.sh'} is missing (keep bin/px4-* next to bin/px4)"
        return None


def find_px4_build(path: str | Path | None = None) -> Px4Build:
    """The PX4 build at `path`, else at $SNAKEFLY_PX4_DIR; UserInputError saying what is missing and how to
    get one. A folder holding one build folder (an unpacked archive's top level) is accepted too."""
    source = "--px4"
    if path is None or str(path) == "":
        env = os.environ.get(PX4_DIR_ENV, "")
        if not env:
            raise UserInputError(f"real PX4 needs a PX4 SITL build: {_HOW_TO_GET_ONE}")
        path, source = env, PX4_DIR_ENV
    root = Path(path).expanduser().resolve()
    build = Px4Build(root)
    problem = build.problem()
    if problem is not None and root.is_dir():
        inner = [Px4Build(p) for p in sorted(root.iterdir()) if p.is_dir()]
        usable = [b for b in inner if b.problem() is None]
        if len(usable) == 1:
            return usable[0]
    if problem is not None:
        raise UserInputError(f"{source} {path}: not a PX4 SITL build ({problem}); {_HOW_TO_GET_ONE}")
    return build


def unpack_px4_archive(archive: str | Path, destination: str | Path) -> Px4Build:
    """Unpack a PX4 SITL archive (a .tar.gz of one build folder, links kept) into `destination`; its build."""
    destination = Path(destination)
    destination.mkdir(parents=True, exist_ok=True)
    with tarfile.open(archive) as tar:
        tar.extractall(destination, filter="tar")
    return find_px4_build(destination)
