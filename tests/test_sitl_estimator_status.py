"""ESTIMATOR_STATUS and SYS_STATUS's GPS health bit over a GPS loss, as a pymavlink client sees them.

A lockstep SITL (real JSBSim, sensors, estimator, UDP on 127.0.0.1) with an injected `gps_loss` fault
(sim/vehicle/faults.py), the vehicle standing on the ground, and pymavlink's mavutil as the offboard-link
client. Before the loss the estimator fuses GNSS: SYS_STATUS says GPS healthy and ESTIMATOR_STATUS
(message 230, PX4's onboard rate 1 Hz) carries EKF2's GNSS-aided flags, finite test ratios below 1 and
the steady position accuracy. During the loss the receiver reports no fix: the GPS health bit clears
(PX4 counts the GPS healthy only while EKF2 fuses it), the flags drop to constant-position mode, the
ratios are NaN (nothing fused), and pos_horiz_accuracy grows as the estimator's dead-reckoning model
says. When the fix is back, all of it returns. A `gps_jump` glitch, by contrast, leaves GNSS fused (EKF2
rejects the positions but keeps the fusion on): GPS stays healthy and ESTIMATOR_STATUS sets GPS_GLITCH,
with the horizontal position ratio above 1.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest
from sitl_fixtures import WireClient, free_udp_port, mavlink2, write_empty_mission

from sim.autopilot.estimator import EstimatorConfig
from sim.sitl.runner import LockstepConfig, SitlConfig, SitlServer
from sim.vehicle.faults import parse_fault

M = mavlink2
LOSS_START_S = 4.0
LOSS_S = 3.0
LOSS_END_S = LOSS_START_S + LOSS_S
RUN_S = 10.0
SETTLE_S = 0.3
"""Margin around the loss's edges: the next GPS report (10 Hz) and the next SYS_STATUS (5 Hz) come within it."""
GNSS_AIDED = (M.ESTIMATOR_VELOCITY_HORIZ | M.ESTIMATOR_VELOCITY_VERT | M.ESTIMATOR_POS_HORIZ_REL
              | M.ESTIMATOR_POS_HORIZ_ABS | M.ESTIMATOR_POS_VERT_ABS | M.ESTIMATOR_PRED_POS_HORIZ_REL
              | M.ESTIMATOR_PRED_POS_HORIZ_ABS)


class RecordingClient(WireClient):
    """A WireClient that keeps every ESTIMATOR_STATUS, SYS_STATUS and GPS_RAW_INT with the simulated time."""

    KINDS = ("ESTIMATOR_STATUS", "SYS_STATUS", "GPS_RAW_INT")

    def __init__(self, listen_port: int) -> None:
        super().__init__(listen_port)
        self.record: list[tuple[str, float, Any]] = []

    def poll(self, timeout_s: float = 0.05) -> Any | None:
        msg = super().poll(timeout_s)
        if msg is not None and msg.get_type() in self.KINDS and msg.get_srcSystem() == 1:
            stamp = getattr(msg, "time_usec", None)
            # SYS_STATUS has no time stamp: the newest time_boot_ms before it (it is sent in that step).
            t_s = stamp / 1e6 if stamp is not None else self.sim_time_s
            self.record.append((msg.get_type(), t_s, msg))
        return msg

    def of(self, kind: str, start_s: float, end_s: float) -> list[tuple[float, Any]]:
        """The recorded messages of one kind with start_s <= t < end_s."""
        return [(t, m) for k, t, m in self.record if k == kind and start_s <= t < end_s]


def _lockstep_run(directory: Path, faults: tuple[str, ...], until_s: float,
                  estimator_status_interval_us: int | None = None) -> RecordingClient:
    """A lockstep SITL with these `--fault`s, the vehicle on the ground, recorded up to `until_s` (simulated)."""
    remote = free_udp_port()
    mission = write_empty_mission(directory)
    cfg = SitlConfig(mission=str(mission), speed=math.inf, seed=5, offboard_local_port=0, offboard_remote_port=remote,
                     gcs_local_port=None, lockstep=LockstepConfig(timeout_s=5.0),
                     faults=tuple(parse_fault(f) for f in faults))
    with SitlServer(cfg):
        client = RecordingClient(remote)
        try:
            client.lockstep_advance(0.0)
            if estimator_status_interval_us is not None:
                assert client.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ESTIMATOR_STATUS,
                                      estimator_status_interval_us) == M.MAV_RESULT_ACCEPTED
            client.lockstep_advance(until_s)
            # While the SITL holds: ESTIMATOR_STATUS on request too (REQUEST_MESSAGE), as PX4 answers it.
            assert client.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_ESTIMATOR_STATUS) == M.MAV_RESULT_ACCEPTED
            client.wait_for(lambda m: m.get_type() == "ESTIMATOR_STATUS", 5.0, "requested ESTIMATOR_STATUS")
        finally:
            client.close()
    return client


@pytest.fixture(scope="module")
def gps_loss_run(tmp_path_factory: pytest.TempPathFactory) -> RecordingClient:
    return _lockstep_run(tmp_path_factory.mktemp("estimator_status_loss"),
                         (f"gps_loss@{LOSS_START_S:g}s+{LOSS_S:g}s",), RUN_S)


def test_the_fault_is_on_the_wire(gps_loss_run: RecordingClient) -> None:
    fixes = gps_loss_run.of("GPS_RAW_INT", 1.0, RUN_S)
    lost = [t for t, m in fixes if m.fix_type < M.GPS_FIX_TYPE_3D_FIX]
    assert lost, "no GPS report without a fix: the fault was not injected"
    # (The simulated clock is a sum of 4 ms steps: a report at "7.0 s" may fall a hair inside the window.)
    assert LOSS_START_S - 1e-3 <= min(lost) < LOSS_START_S + 0.11
    assert LOSS_END_S - 0.11 <= max(lost) < LOSS_END_S + 1e-3


def test_estimator_status_at_px4s_onboard_rate(gps_loss_run: RecordingClient) -> None:
    streamed = gps_loss_run.of("ESTIMATOR_STATUS", 0.0, RUN_S)
    assert len(streamed) == pytest.approx(RUN_S * 1.0, abs=1)  # PX4's onboard mode: 1 Hz


def test_sys_status_gps_health_clears_during_the_loss(gps_loss_run: RecordingClient) -> None:
    def gps_healthy(m: Any) -> bool:
        return bool(m.onboard_control_sensors_health & M.MAV_SYS_STATUS_SENSOR_GPS)

    before = gps_loss_run.of("SYS_STATUS", 1.5, LOSS_START_S)
    during = gps_loss_run.of("SYS_STATUS", LOSS_START_S + SETTLE_S, LOSS_END_S)
    after = gps_loss_run.of("SYS_STATUS", LOSS_END_S + SETTLE_S, RUN_S)
    assert len(before) >= 5 and len(during) >= 10 and len(after) >= 5
    assert all(gps_healthy(m) for _, m in before)
    assert not any(gps_healthy(m) for _, m in during)
    assert all(gps_healthy(m) for _, m in after)
    # The GPS is still there (present, enabled): only its health goes, as PX4 reports a lost fix.
    assert all(m.onboard_control_sensors_present & M.MAV_SYS_STATUS_SENSOR_GPS for _, m in during)


def test_estimator_status_follows_the_loss(gps_loss_run: RecordingClient) -> None:
    before = gps_loss_run.of("ESTIMATOR_STATUS", 1.5, LOSS_START_S)
    during = gps_loss_run.of("ESTIMATOR_STATUS", LOSS_START_S + SETTLE_S, LOSS_END_S)
    after = gps_loss_run.of("ESTIMATOR_STATUS", LOSS_END_S + SETTLE_S, RUN_S)
    assert len(before) >= 2 and len(during) >= 2 and len(after) >= 2
    steady = EstimatorConfig().steady_position_sigma_m
    for _, m in before + after:
        assert m.flags & GNSS_AIDED == GNSS_AIDED and m.flags & M.ESTIMATOR_ATTITUDE
        assert not m.flags & (M.ESTIMATOR_CONST_POS_MODE | M.ESTIMATOR_GPS_GLITCH)
        for ratio in (m.vel_ratio, m.pos_horiz_ratio, m.pos_vert_ratio):
            assert 0.0 <= ratio < 1.0  # fused: below the 5-sigma gate
        assert steady <= m.pos_horiz_accuracy < steady + 0.05
        assert math.isnan(m.hagl_ratio)  # no range finder, as EKF2 reports it
    for _, m in during:
        assert m.flags & GNSS_AIDED == 0
        assert m.flags & M.ESTIMATOR_CONST_POS_MODE and m.flags & M.ESTIMATOR_ATTITUDE
        assert all(math.isnan(r) for r in (m.vel_ratio, m.pos_horiz_ratio, m.pos_vert_ratio))


def test_position_accuracy_grows_as_the_dead_reckoning_model(gps_loss_run: RecordingClient) -> None:
    cfg = EstimatorConfig()
    # Standing still, the last fix before the loss is fused (position, height and velocity at once).
    last_fix_s = max(t for t, m in gps_loss_run.of("GPS_RAW_INT", 0.0, LOSS_START_S) if m.fix_type >= 3)
    during = gps_loss_run.of("ESTIMATOR_STATUS", LOSS_START_S, LOSS_END_S)
    accuracies = [m.pos_horiz_accuracy for _, m in during]
    assert accuracies == sorted(accuracies) and accuracies[-1] > accuracies[0]
    for t, m in during:
        dt = t - last_fix_s
        drift = 0.5 * cfg.dead_reckoning_accel_error_mps2 * dt * dt
        expected = math.sqrt(cfg.steady_position_sigma_m ** 2 + (cfg.steady_velocity_sigma_mps * dt) ** 2 + drift ** 2)
        assert m.pos_horiz_accuracy == pytest.approx(expected, rel=1e-5)
        assert m.pos_vert_accuracy == pytest.approx(expected, rel=1e-5)


def test_gps_jump_is_a_glitch_while_gnss_stays_fused(tmp_path: Path) -> None:
    """A 2 s, 50 m jump: EKF2 keeps GNSS fusion on (rejecting), so GPS stays healthy and the glitch flag shows it."""
    jump_start_s, jump_s = 3.0, 2.0
    run = _lockstep_run(tmp_path, (f"gps_jump@{jump_start_s:g}s+{jump_s:g}s:50m",), 7.0,
                        estimator_status_interval_us=100_000)  # 10 Hz (SET_MESSAGE_INTERVAL), to see the window
    during = run.of("ESTIMATOR_STATUS", jump_start_s + SETTLE_S, jump_start_s + jump_s)
    outside = run.of("ESTIMATOR_STATUS", 1.5, jump_start_s) + run.of("ESTIMATOR_STATUS", jump_start_s + jump_s
                                                                      + SETTLE_S, 7.0)
    assert len(during) >= 12 and len(outside) >= 25
    for _, m in during:
        assert m.flags & M.ESTIMATOR_GPS_GLITCH and m.flags & GNSS_AIDED == GNSS_AIDED
        assert m.pos_horiz_ratio > 1.0 and m.vel_ratio < 1.0  # the position is rejected, the velocity fused
    for _, m in outside:
        assert not m.flags & M.ESTIMATOR_GPS_GLITCH and m.pos_horiz_ratio < 1.0
    assert all(m.onboard_control_sensors_health & M.MAV_SYS_STATUS_SENSOR_GPS
               for _, m in run.of("SYS_STATUS", 1.5, 7.0))
