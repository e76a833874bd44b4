"""A stop ends on the ground: each reason the bridge stops a flight, forced against the real SITL.

Nothing is mocked: the SITL is `python -m sim.sitl` (JSBSim, the PX4-like autopilot, UDP on 127.0.0.1),
the bridge is `MissionFlight` in a thread of the test (tests/fault_flights.py), the actor a real ONNX model.
The faults are real too: the SITL process is frozen with SIGSTOP (what a cold numba cache did to it after
arming), the limit on inference time is set below any inference, the link is cut by the project's UDP
fault proxy, and a depth frame is delayed in the bridge's own loop. After every stop the vehicle must end
landed and disarmed, by the bridge's result and by the SITL's ground truth, or, where the link is gone for
good, in the vehicle's own offboard-loss failsafe, which the result states. Ctrl-C is covered by
tests/test_bridge_flight.py::test_ctrl_c_holds_then_lands.
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from bundles import write_constant_bundle, write_open_mission
from fault_flights import (
    NAV_OFFBOARD,
    NAV_POSCTL,
    InProcessBridge,
    events,
    free_udp_port,
    nav_changes,
    reached_goal,
    start_sitl,
    truth_log_of,
    wait_for_actor_steps,
)

from bridge.config import SafetyConfig
from bridge.flight_result import FINAL_DISARMED, FINAL_FAILSAFE_PREFIX
from harness.faultproxy import FaultProxy, FaultProxyConfig
from sim.world.truth_log import TruthLog

SITL_FREEZE_S = 0.8
"""How long the SITL process stands still after arming: above the bridge's 0.35 s stale-state limit."""


@pytest.fixture(scope="module")
def open_mission(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_open_mission(tmp_path_factory.mktemp("missions"))


@pytest.fixture(scope="module")
def forward_bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_constant_bundle(tmp_path_factory.mktemp("bundles") / "forward.snakefly", (0.75, 0.0))


def _wait_for_event(log_dir: Path, name: str, bridge: InProcessBridge, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    log_file = log_dir / "policy.jsonl"
    while not (log_file.exists() and f'"event":"{name}"' in log_file.read_text()):
        assert bridge.thread is not None and bridge.thread.is_alive(), f"the bridge ended before {name!r}"
        assert time.monotonic() < deadline, f"no {name!r} event within {timeout_s} s"
        time.sleep(0.005)


def _assert_on_the_ground_disarmed(result, truth: TruthLog) -> None:
    assert result.landed and result.disarmed and result.final_state == FINAL_DISARMED, result.as_dict()
    assert not bool(truth.armed[-1]) and truth.collision_time_s is None
    assert float(-truth.position_ned_m[-1, 2]) < 0.2  # resting on the floor (CG about 0.06 m above it)
    assert float(np.linalg.norm(truth.velocity_ned_mps[-1])) < 0.1


def test_sitl_frozen_after_arming_stops_then_lands_and_disarms(tmp_path: Path, open_mission: Path,
                                                               forward_bundle: Path) -> None:
    """The cold-cache failure on purpose: the vehicle's process stalls after arming; stale state -> HOLD -> land."""
    port = free_udp_port()
    sitl = start_sitl(open_mission, tmp_path / "sitl", remote_port=port, speed="1", lockstep=True)
    log_dir = tmp_path / "bridge"
    bridge = InProcessBridge.build(f"udpin:127.0.0.1:{port}", open_mission, forward_bundle, log_dir,
                                   SafetyConfig()).start()
    try:
        _wait_for_event(log_dir, "armed", bridge)
        os.kill(sitl.proc.pid, signal.SIGSTOP)
        time.sleep(SITL_FREEZE_S)
        os.kill(sitl.proc.pid, signal.SIGCONT)
        result = bridge.join(120.0)
    finally:
        os.kill(sitl.proc.pid, signal.SIGCONT)
        sitl.stop()
    assert result.outcome == "stopped" and "state stale" in result.reason, result.as_dict()
    assert result.steps == 0  # it stopped in the take-off, before the actor flew
    _assert_on_the_ground_disarmed(result, truth_log_of(tmp_path / "sitl"))


def test_stalled_inference_stops_then_lands_and_disarms(tmp_path: Path, open_mission: Path,
                                                        forward_bundle: Path) -> None:
    """An inference over `max_inference_s` (here any inference is): zero velocity, HOLD, land, disarm."""
    port = free_udp_port()
    sitl = start_sitl(open_mission, tmp_path / "sitl", remote_port=port, speed="max", lockstep=True)
    bridge = InProcessBridge.build(f"udpin:127.0.0.1:{port}", open_mission, forward_bundle, tmp_path / "bridge",
                                   SafetyConfig(max_inference_s=1e-9)).start()
    try:
        result = bridge.join(120.0)
    finally:
        sitl.stop()
    assert result.outcome == "stopped" and "actor inference took" in result.reason, result.as_dict()
    assert result.steps == 1
    _assert_on_the_ground_disarmed(result, truth_log_of(tmp_path / "sitl"))


def test_link_lost_for_good_leaves_the_vehicle_in_its_failsafe_and_says_so(tmp_path: Path, open_mission: Path,
                                                                           forward_bundle: Path) -> None:
    """No link back: the bridge cannot land the vehicle; it stops waiting and states the vehicle's own failsafe."""
    sitl_port = free_udp_port()
    sitl = start_sitl(open_mission, tmp_path / "sitl", offboard_port=sitl_port)
    proxy = FaultProxy(FaultProxyConfig(target=("127.0.0.1", sitl_port))).start()
    host, port = proxy.listen_address
    log_dir = tmp_path / "bridge"
    bridge = InProcessBridge.build(f"udpout:{host}:{port}", open_mission, forward_bundle, log_dir,
                                   SafetyConfig(link_return_timeout_s=2.0)).start()
    try:
        wait_for_actor_steps(log_dir, 10, thread=bridge.thread)
        cut = time.monotonic()
        proxy.blackout(600.0)
        result = bridge.join(60.0)
        waited_s = time.monotonic() - cut
        time.sleep(1.5)  # the vehicle's offboard-loss failsafe (COM_OF_LOSS_T 1 s) has acted by now
    finally:
        proxy.stop()
        sitl.stop()
    assert result.outcome == "stopped" and "state stale" in result.reason, result.as_dict()
    assert result.final_state.startswith(FINAL_FAILSAFE_PREFIX) and not result.disarmed, result.as_dict()
    assert "left_to_failsafe" in [e["event"] for e in events(log_dir)]
    # The link-loss timeout (3 s without HEARTBEAT) plus link_return_timeout_s, and not the 60 s land timeout.
    assert waited_s < 15.0, waited_s
    truth = truth_log_of(tmp_path / "sitl")
    states = [s for _, s in nav_changes(truth)]
    assert states[states.index(NAV_OFFBOARD) + 1] == NAV_POSCTL, states  # COM_OBL_RC_ACT 0 (PX4's): Position
    assert truth.collision_time_s is None


class _SlowFrameOnce:
    """A depth source whose frame at one step takes `delay_s` (a camera that hiccups once)."""

    def __init__(self, inner, at_call: int, delay_s: float) -> None:
        self.inner, self.at_call, self.delay_s, self.calls = inner, at_call, delay_s, 0

    @property
    def camera(self):
        return self.inner.camera

    def frame(self, t_s, position_ned_m, quaternion_wxyz):
        self.calls += 1
        if self.calls == self.at_call:
            time.sleep(self.delay_s)
        return self.inner.frame(t_s, position_ned_m, quaternion_wxyz)


def test_a_stall_of_the_bridge_itself_is_not_stale_vehicle_state(tmp_path: Path, open_mission: Path,
                                                                 forward_bundle: Path) -> None:
    """The bridge's loop stands still 0.6 s (a slow frame) while telemetry keeps arriving: it reads what waited
    and flies on; only a vehicle that stopped sending is stale."""
    sitl_port = free_udp_port()
    sitl = start_sitl(open_mission, tmp_path / "sitl", offboard_port=sitl_port)
    bridge = InProcessBridge.build(f"udpout:127.0.0.1:{sitl_port}", open_mission, forward_bundle, tmp_path / "bridge",
                                   SafetyConfig())
    step = bridge.flight.policy_step
    step.depth = _SlowFrameOnce(step.depth, at_call=10, delay_s=0.6)
    bridge.start()
    try:
        result = bridge.join(120.0)
    finally:
        sitl.stop()
    assert step.depth.calls > 10
    assert result.outcome == "arrived", result.as_dict()
    assert result.landed and result.disarmed
    assert reached_goal(truth_log_of(tmp_path / "sitl"), open_mission)
