"""Whole flights through the project's fault proxy between the bridge and a real-time SITL.

bridge <-> harness.faultproxy.FaultProxy <-> python -m sim.sitl (JSBSim, PX4-like autopilot), all on real UDP
sockets on 127.0.0.1. The SITL runs in real time (speed 1, no lockstep), so the proxy's delays and
blackouts are the wall-clock faults a radio link would have; the vehicle's side is read from its truth
log (nav state, position), the bridge's from its policy log and summary.

* 10 % loss and 50 ms delay in both directions: the shipped actor still flies ts1 to the goal.
* A 3 s blackout in both directions during the actor phase: the bridge holds (zero velocity, HOLD) within
  half a second (that HOLD is lost in the blackout), the vehicle leaves OFFBOARD after COM_OF_LOSS_T (1 s)
  for Position mode (COM_OBL_RC_ACT 0, PX4's default) and holds where it is, and once the link is back the
  bridge asks for HOLD again and the flight lands (the default, `SafetyConfig.after_link_loss = "land"`) or
  flies on to the goal (`"resume"`).
"""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from bundles import write_constant_bundle
from fault_flights import (
    NAV_AUTO_LAND,
    NAV_AUTO_LOITER,
    NAV_OFFBOARD,
    NAV_POSCTL,
    ROOT,
    InProcessBridge,
    bridge_process,
    events,
    finish_bridge,
    free_udp_port,
    nav_changes,
    reached_goal,
    start_sitl,
    truth_log_of,
    wait_for_actor_steps,
)

from bridge.config import SafetyConfig
from bridge.mission_log import read_policy_log
from harness.faultproxy import FaultProxy, FaultProxyConfig, LinkFaults
from sim.world.truth_log import TruthLog

BLACKOUT_S = 3.0
COM_OF_LOSS_T_S = 1.0  # the SITL's default (sim/autopilot/params.py), as PX4's
LOSS_PCT = 10.0
DELAY_MS = 50.0
LOADED_MACHINE_INFERENCE_LIMIT_S = 0.5

OPEN_MISSION_YAML = """\
name: link_fault_open
description: Obstacle-free container for the link-fault flights.
container: {length_m: 30.0, width_m: 12.0, height_m: 10.0}
route: {start: [2.0, 0.0, 3.0], goal: [13.0, 0.0, 3.0], goal_radius_m: 1.0}
obstacles: []
trials: {count: 1, time_limit_s: 40.0}
"""


@pytest.fixture(scope="module")
def open_mission(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("missions") / "link_fault_open.yaml"
    path.write_text(OPEN_MISSION_YAML, encoding="utf-8")
    return path


@pytest.fixture(scope="module")
def forward_bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_constant_bundle(tmp_path_factory.mktemp("bundles") / "forward.snakefly", (0.75, 0.0))


NO_FAULTS = LinkFaults()


def _proxy(sitl_port: int, faults: LinkFaults = NO_FAULTS, seed: int = 7) -> FaultProxy:
    return FaultProxy(FaultProxyConfig(target=("127.0.0.1", sitl_port), to_target=faults, to_client=faults,
                                       seed=seed)).start()


def _proxy_process(listen_port: int, sitl_port: int) -> subprocess.Popen:
    """`python -m harness.faultproxy` with the loss and delay both ways, as a user runs it; ready when it says so."""
    proc = subprocess.Popen([sys.executable, "-m", "harness.faultproxy", "--listen", str(listen_port), "--target",
                             f"127.0.0.1:{sitl_port}", "--loss", str(LOSS_PCT), "--delay-ms", str(DELAY_MS),
                             "--seed", "7"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    first = proc.stdout.readline()
    assert first.startswith("faultproxy: listening"), first
    return proc


def _proxy_counters(proc: subprocess.Popen) -> dict[str, dict[str, int]]:
    """Stop the proxy process (Ctrl-C) and parse the counters it prints per direction."""
    proc.send_signal(signal.SIGINT)
    out, _ = proc.communicate(timeout=20)
    counters = {}
    for line in out.splitlines():
        name, sep, rest = line.strip().partition(": ")
        if sep and name in ("to_target", "to_client") and "=" in rest:
            counters[name] = {k: int(v) for k, v in (item.split("=") for item in rest.split(", "))}
    assert set(counters) == {"to_target", "to_client"}, out
    return counters


LOSSY_FLIGHT_SEEDS = (0, 1, 2)
"""SITL seeds (sensor noise) of the flights through the lossy, delayed link."""


def _fly_ts1_through_loss_and_delay(tmp_path: Path, seed: int) -> bool:
    """One ts1 flight of the shipped w_smooth through the lossy proxy; whether it arrived (asserts the rest)."""
    sitl_port, proxy_port = free_udp_port(), free_udp_port()
    sitl = start_sitl("ts1", tmp_path / "sitl", offboard_port=sitl_port, seed=seed)
    proxy = _proxy_process(proxy_port, sitl_port)
    try:
        bridge = InProcessBridge.build(f"udpout:127.0.0.1:{proxy_port}", "ts1", "w_smooth", tmp_path / "bridge",
                                       SafetyConfig(max_inference_s=LOADED_MACHINE_INFERENCE_LIMIT_S)).start()
        result = bridge.join()
    finally:
        counters = _proxy_counters(proxy) if proxy.poll() is None else {}
        sitl.stop()
    truth = truth_log_of(tmp_path / "sitl")
    arrived = result.outcome == "arrived"
    if arrived:
        assert truth.collision_time_s is None
        assert reached_goal(truth, "ts1")
    if not result.collided:  # a crash ends on the ground by itself; every other ending must have landed
        assert result.landed and result.disarmed, result.as_dict()
    # A flight can end before the actor's first step (then the route has no start time): say how it ended.
    route_s = ("no route flown" if result.route_start_vehicle_s is None or result.route_end_vehicle_s is None
               else f"{result.route_end_vehicle_s - result.route_start_vehicle_s:.1f} s")
    print(f"seed {seed}: ts1 through {LOSS_PCT:g} % loss + {DELAY_MS:g} ms: {result.outcome} ({result.reason}) "
          f"after {result.steps} steps, {route_s}; proxy {counters}")
    # The faults were really there: 10 % of each direction dropped (inside the binomial 5-sigma band),
    # everything else delayed.
    for direction, c in counters.items():
        assert c["received"] > 200, (direction, c)
        p = LOSS_PCT / 100.0
        band = 5.0 * (c["received"] * p * (1.0 - p)) ** 0.5
        assert abs(c["dropped_loss"] - p * c["received"]) <= band, (direction, c)
        # Stopped with the last datagrams still queued: delayed but not yet forwarded.
        assert 0 <= c["delayed"] - c["forwarded"] <= 50, (direction, c)
    return arrived


def test_ts1_flights_survive_10_percent_loss_and_50_ms_delay(tmp_path: Path) -> None:
    """The shipped w_smooth on ts1 through 10 % loss + 50 ms delay each way: at least 2 of 3 seeded flights arrive.

    Not all 3: the actor trained without link delay, and 50 ms each way puts a whole 10 Hz policy period
    between what the vehicle did and the setpoint that answers it; it arrived in most such flights seen,
    and collided in some (seed 0 once, seed 1 once; other runs of seed 0 arrived). Every flight that
    did not crash must end landed and disarmed. The proxy is `python -m harness.faultproxy` in its own
    process. The bridge runs in-process with the default safety limits except `max_inference_s`: on the
    shared 2-core test machine a load spike can stall one inference past 100 ms, which that guard (tested
    on its own in tests/test_bridge_safety.py) rightly stops; this test is about the link, not the CPU.
    """
    arrived = [_fly_ts1_through_loss_and_delay(tmp_path / f"seed{seed}", seed) for seed in LOSSY_FLIGHT_SEEDS]
    assert sum(arrived) >= 2, dict(zip(LOSSY_FLIGHT_SEEDS, arrived, strict=True))


POLICY_PERIOD_S = 0.1
"""The shipped actor's policy period (10 Hz): the spacing of the bridge's setpoints."""


def _blackout_during_actor_phase(proxy: FaultProxy, log_dir: Path, *, proc: subprocess.Popen | None = None,
                                 thread: threading.Thread | None = None) -> tuple[float, float]:
    """Black the link out both ways once the actor has flown a second; (monotonic start, end) of the window."""
    wait_for_actor_steps(log_dir, 10, proc=proc, thread=thread)
    start = time.monotonic()
    proxy.blackout(BLACKOUT_S)
    return start, start + BLACKOUT_S


def _check_vehicle_failsafe(truth: TruthLog, last_setpoint_vehicle_s: float, blackout_end_vehicle_s: float) -> float:
    """The vehicle left OFFBOARD for Position mode (its offboard-loss failsafe) COM_OF_LOSS_T after the last
    setpoint and held; returns the delay."""
    changes = nav_changes(truth)
    failsafe = next((t, s) for t, s in changes if t > last_setpoint_vehicle_s)
    assert failsafe[1] == NAV_POSCTL, changes
    delay_s = failsafe[0] - last_setpoint_vehicle_s
    # The commander runs at 50 Hz; the setpoint reached the SITL a few ms after the bridge read the telemetry.
    # The bridge's last setpoint may itself have been swallowed by the blackout's first instants (sent as the
    # window opened), so the vehicle's last one can be a policy period (0.1 s at 10 Hz) older: hence the
    # lower bound. Later than COM_OF_LOSS_T + 0.3 s would be a failsafe that waited too long.
    assert COM_OF_LOSS_T_S - 0.05 - POLICY_PERIOD_S <= delay_s <= COM_OF_LOSS_T_S + 0.3, (delay_s, changes)
    # Holding: braked within a second, then (nearly) still until the link came back.
    window = (truth.t_s >= failsafe[0] + 1.0) & (truth.t_s <= blackout_end_vehicle_s)
    assert np.count_nonzero(window) > 10
    speeds = np.linalg.norm(truth.velocity_ned_mps[window], axis=1)
    assert float(np.max(speeds)) < 0.3, float(np.max(speeds))
    return delay_s


def _last_actor_step_before(log_dir: Path, local_s: float) -> dict:
    steps = [s for s in read_policy_log(log_dir).steps if s["t_local_s"] < local_s]
    assert steps and steps[-1]["setpoint"]["kind"] == "actor", steps[-1:]
    return steps[-1]


def test_3s_blackout_holds_vehicle_fails_safe_then_lands(tmp_path: Path, open_mission: Path,
                                                          forward_bundle: Path) -> None:
    """Default `after_link_loss = "land"`: hold within 0.5 s, PX4-like offboard-loss failsafe, land after."""
    sitl_port = free_udp_port()
    sitl = start_sitl(open_mission, tmp_path / "sitl", offboard_port=sitl_port)
    proxy = _proxy(sitl_port)
    host, port = proxy.listen_address
    log_dir = tmp_path / "bridge"
    proc = bridge_process(f"udpout:{host}:{port}", open_mission, forward_bundle, log_dir)
    try:
        black_start, black_end = _blackout_during_actor_phase(proxy, log_dir, proc=proc)
        summary = finish_bridge(proc)
    finally:
        proxy.stop()
        sitl.stop()
    b = summary["bridge"]
    assert b["outcome"] == "stopped" and "state stale" in b["reason"], b
    hold = next(e for e in events(log_dir) if e["event"] == "hold_commanded")
    time_to_hold_s = hold["t_local_s"] - black_start  # both CLOCK_MONOTONIC: one clock for all processes
    assert 0.3 <= time_to_hold_s <= 0.6, time_to_hold_s
    last = _last_actor_step_before(log_dir, black_start)
    truth = truth_log_of(tmp_path / "sitl")
    # Vehicle time at the end of the blackout: the SITL runs in real time from the last step the bridge saw.
    end_vehicle_s = last["t_vehicle_s"] + (black_end - last["t_local_s"])
    failsafe_s = _check_vehicle_failsafe(truth, last["t_vehicle_s"], end_vehicle_s)
    print(f"3 s blackout (land): HOLD commanded {time_to_hold_s:.3f} s after it began; the vehicle left OFFBOARD "
          f"{failsafe_s:.3f} s after the last setpoint")
    states = [s for _, s in nav_changes(truth)]
    after = states[states.index(NAV_POSCTL, states.index(NAV_OFFBOARD)):]
    assert after[:2] == [NAV_POSCTL, NAV_AUTO_LOITER], states  # the HOLD asked again once the link was back
    assert NAV_OFFBOARD not in after, states  # the bridge never took the vehicle back
    assert NAV_AUTO_LAND in after, states
    assert b["landed"] and b["disarmed"] and b["resumes"] == 0
    assert truth.collision_time_s is None


def test_3s_blackout_then_resume_reaches_the_goal(tmp_path: Path, open_mission: Path, forward_bundle: Path) -> None:
    """`after_link_loss = "resume"`: hold, failsafe as above, then OFFBOARD again and on to the goal."""
    sitl_port = free_udp_port()
    sitl = start_sitl(open_mission, tmp_path / "sitl", offboard_port=sitl_port)
    proxy = _proxy(sitl_port)
    host, port = proxy.listen_address
    log_dir = tmp_path / "bridge"
    bridge = InProcessBridge.build(f"udpout:{host}:{port}", open_mission, forward_bundle, log_dir,
                                   SafetyConfig(after_link_loss="resume")).start()
    try:
        black_start, black_end = _blackout_during_actor_phase(proxy, log_dir, thread=bridge.thread)
        result = bridge.join()
    finally:
        proxy.stop()
        sitl.stop()
    assert result.outcome == "arrived" and result.resumes == 1, result.as_dict()
    names = [e["event"] for e in events(log_dir)]
    assert names.index("hold_commanded") < names.index("link_loss_hold") < names.index("resumed") \
        < names.index("route_end"), names
    hold = next(e for e in events(log_dir) if e["event"] == "hold_commanded")
    time_to_hold_s = hold["t_local_s"] - black_start
    assert 0.3 <= time_to_hold_s <= 0.6, time_to_hold_s
    resumed = next(e for e in events(log_dir) if e["event"] == "resumed")
    assert resumed["t_local_s"] > black_end  # not before the link was back
    last = _last_actor_step_before(log_dir, black_start)
    truth = truth_log_of(tmp_path / "sitl")
    failsafe_s = _check_vehicle_failsafe(truth, last["t_vehicle_s"],
                                         last["t_vehicle_s"] + (black_end - last["t_local_s"]))
    print(f"3 s blackout (resume): HOLD {time_to_hold_s:.3f} s after it began; vehicle left OFFBOARD "
          f"{failsafe_s:.3f} s after the last setpoint; OFFBOARD again {resumed['t_local_s'] - black_end:.2f} s "
          f"after the link came back")
    states = [s for _, s in nav_changes(truth)]
    first_offboard = states.index(NAV_OFFBOARD)
    assert states[first_offboard:first_offboard + 4] == [NAV_OFFBOARD, NAV_POSCTL, NAV_AUTO_LOITER, NAV_OFFBOARD], \
        states
    assert reached_goal(truth, open_mission) and truth.collision_time_s is None
    assert result.landed and result.disarmed
    # Steps after the resume are the actor's again.
    after = [s for s in read_policy_log(log_dir).steps if s["t_local_s"] > resumed["t_local_s"]]
    assert sum(s["setpoint"]["kind"] == "actor" for s in after) > 10
