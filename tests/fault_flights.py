"""Helpers for the fault flights: a real SITL process, the project's fault proxy, the bridge, their logs.

Nothing is mocked: the SITL is `python -m sim.sitl` (JSBSim, the PX4-like autopilot, UDP on 127.0.0.1),
the proxy is `harness.faultproxy.FaultProxy` (real sockets, its own thread), the bridge is `bridge.cli bridge`
as its own process, or `bridge.sequence.MissionFlight` in a thread of the test when a test needs a
`SafetyConfig` the command line does not offer.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bridge.config import SafetyConfig
from bridge.mission_log import read_policy_log
from sim.world.frames import ned_to_mission
from sim.world.mission import load_mission
from sim.world.truth_log import TruthLog, read_truth_log

ROOT = Path(__file__).resolve().parent.parent
NAV_OFFBOARD = 14     # PX4 nav states, as sim.autopilot.stack.NavState numbers them
NAV_POSCTL = 2
NAV_AUTO_LOITER = 4
NAV_AUTO_LAND = 18


def free_udp_port() -> int:
    """A UDP port that was free a moment ago on 127.0.0.1."""
    from sitl_fixtures import free_udp_port as _free

    return _free()


def start_sitl(mission: str | Path, log_dir: Path, *, offboard_port: int = 0, remote_port: int | None = None,
               speed: str = "1", lockstep: bool = False, faults: tuple[str, ...] = (), seed: int | None = None) -> Any:
    """`python -m sim.sitl` with a truth log in `log_dir`, the offboard link only, faults injected; started."""
    from sim.sitl.runner import SitlProcess

    args = ["--mission", str(mission), "--speed", speed, "--offboard-port", str(offboard_port),
            "--offboard-remote-port", str(remote_port if remote_port is not None else free_udp_port()),
            "--no-gcs", "--log", str(log_dir)]
    if lockstep:
        args.append("--lockstep")
    if seed is not None:
        args += ["--seed", str(seed)]
    for spec in faults:
        args += ["--fault", spec]
    return SitlProcess(args).start()


def bridge_process(connect: str, mission: str | Path, policy: str | Path, log_dir: Path) -> subprocess.Popen:
    """`python -m bridge.cli bridge --json` as a user starts it (stdout: the JSON summary)."""
    return subprocess.Popen([sys.executable, "-m", "bridge.cli", "bridge", "--json", "--connect", connect,
                             "--mission", str(mission), "--policy", str(policy), "--log-dir", str(log_dir)],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def wait_for_actor_steps(log_dir: Path, steps: int, proc: subprocess.Popen | None = None,
                         thread: threading.Thread | None = None, timeout_s: float = 60.0) -> None:
    """Until the policy log in `log_dir` has `steps` actor steps (AssertionError if the bridge ends first)."""
    deadline = time.monotonic() + timeout_s
    log_file = log_dir / "policy.jsonl"
    while not (log_file.exists() and log_file.read_text().count('"kind":"step"') >= steps):
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"the bridge ended (exit {proc.returncode}) before {steps} actor steps; stderr: "
                                 f"{proc.stderr.read()[-3000:] if proc.stderr else ''}")
        if thread is not None and not thread.is_alive():
            raise AssertionError(f"the bridge ended before {steps} actor steps")
        assert time.monotonic() < deadline, f"no {steps} actor steps within {timeout_s} s"
        time.sleep(0.01)


def finish_bridge(proc: subprocess.Popen, timeout_s: float = 120.0) -> dict[str, Any]:
    """Wait for the bridge process; its JSON summary."""
    try:
        out, err = proc.communicate(timeout=timeout_s)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    lines = [ln for ln in out.splitlines() if ln.strip()]
    assert lines, f"the bridge printed no summary (exit {proc.returncode}); stderr: {err[-3000:]}"
    return json.loads(lines[-1])


def truth_log_of(log_dir: Path) -> TruthLog:
    """The one truth log the SITL wrote into `log_dir`."""
    found = sorted(log_dir.glob("*.csv"))
    assert len(found) == 1, f"expected one truth log in {log_dir}, found {found}"
    return read_truth_log(found[0])


def nav_changes(truth: TruthLog) -> list[tuple[float, int]]:
    """(time, nav state) at every change of the vehicle's nav state in the truth log."""
    states = truth.nav_state
    idx = [0, *np.flatnonzero(np.diff(states) != 0) + 1]
    return [(float(truth.t_s[i]), int(states[i])) for i in idx]


def reached_goal(truth: TruthLog, mission: str | Path) -> bool:
    """Whether the true position came within the mission's goal radius at some time."""
    m = load_mission(mission)
    goal = np.asarray(m.route.goal, dtype=np.float64)
    distance = np.linalg.norm(ned_to_mission(truth.position_ned_m) - goal, axis=1)
    return bool(np.min(distance) <= m.route.goal_radius_m)


def events(log_dir: Path) -> list[dict[str, Any]]:
    """The policy log's event records, in order."""
    return list(read_policy_log(log_dir).events)


@dataclass
class InProcessBridge:
    """A `MissionFlight` run in a thread of the test (for a `SafetyConfig` the command line does not offer)."""

    flight: Any
    log: Any
    thread: threading.Thread | None = None
    result: Any = None
    error: BaseException | None = None
    _done: threading.Event = field(default_factory=threading.Event)

    @classmethod
    def build(cls, connect: str, mission: str | Path, policy: str | Path, log_dir: Path,
              safety: SafetyConfig) -> InProcessBridge:
        """The flight `snakefly bridge` builds, with `safety` instead of the default."""
        from dataclasses import asdict

        from bridge.depth_source import RenderedDepthSource
        from bridge.mission_log import MissionLog
        from bridge.runtime import PolicyRuntime, bundle_camera, load_policy
        from bridge.sequence import BRIDGE_LINK_CONFIG, MissionFlight

        m = load_mission(mission)
        bundle = load_policy(str(policy))
        runtime = PolicyRuntime(bundle, m, bundle_camera(bundle))
        depth = RenderedDepthSource(m, runtime.camera)
        mission_log = MissionLog(log_dir)
        flight = MissionFlight(connect, m, runtime, depth, mission_log, link_config=BRIDGE_LINK_CONFIG,
                               safety=safety)
        mission_log.start_policy_log({"mission": m.model_dump(mode="json"), "bundle": str(policy),
                                      "safety_config": asdict(safety), "policy_rate_hz": flight.policy_rate_hz},
                                     runtime.spec.depth_shape)
        return cls(flight, mission_log)

    def start(self) -> InProcessBridge:
        """Fly in a daemon thread."""
        def run() -> None:
            try:
                self.result = self.flight.run()
            except BaseException as exc:  # reported by join()
                self.error = exc
            finally:
                self.log.close()
                self._done.set()

        self.thread = threading.Thread(target=run, name="bridge", daemon=True)
        self.thread.start()
        return self

    def join(self, timeout_s: float = 120.0) -> Any:
        """The FlightResult; re-raises what the flight raised."""
        assert self._done.wait(timeout_s), f"the bridge did not finish within {timeout_s} s"
        if self.error is not None:
            raise self.error
        return self.result
