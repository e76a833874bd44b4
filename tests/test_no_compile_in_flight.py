"""Nothing is compiled or loaded in flight: every numba kernel the SITL and the bridge run is ready first.

On a fresh installation numba compiles each kernel on its first call (seconds on 2 cores); a kernel first
called after arming stalled the lockstep SITL for 2.3 s, and the bridge stopped the flight for stale
state. Each probe flight runs in a fresh interpreter (tests/flight_kernel_probe.py: the real SITL in a
thread, the real bridge, UDP on 127.0.0.1), where no kernel is loaded yet; a kernel that gains an
overload during the flight was compiled or loaded from numba's cache in flight. The second test takes
the SITL's warm-up away and sees the probe catch it, so the first cannot pass by not looking.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from bundles import write_constant_bundle, write_open_mission

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def flight_files(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    work = tmp_path_factory.mktemp("probe")
    return write_open_mission(work), write_constant_bundle(work / "forward.snakefly", (0.75, 0.0))


def _probe(mission: Path, bundle: Path, log_dir: Path, *extra: str) -> dict:
    proc = subprocess.run([sys.executable, str(ROOT / "tests" / "flight_kernel_probe.py"), str(mission),
                           str(bundle), str(log_dir), *extra], capture_output=True, text=True, cwd=ROOT, timeout=180)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_a_flight_loads_no_kernel_after_construction(flight_files: tuple[Path, Path], tmp_path: Path) -> None:
    mission, bundle = flight_files
    report = _probe(mission, bundle, tmp_path)
    assert report["outcome"] == "arrived" and report["final_state"] == "landed and disarmed", report
    assert report["loaded_in_flight"] == [], report
    assert report["ready_before_flight"] >= 10, report  # the SITL's and the renderer's kernels


def test_the_probe_sees_kernels_loaded_in_flight_without_the_sitl_warm_up(flight_files: tuple[Path, Path],
                                                                           tmp_path: Path) -> None:
    mission, bundle = flight_files
    report = _probe(mission, bundle, tmp_path, "--skip-sitl-warm-up")
    # The controller's and the mixer's kernels run only once the vehicle is armed and flying.
    assert "sim._fcu_kernels.attitude_rate_mix" in report["loaded_in_flight"], report
