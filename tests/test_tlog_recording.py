"""A tlog alone as a Rerun recording (lab/tlog_recording.py), on a small tlog written here message by message.

The vehicle (1/1, PX4) sends HEARTBEATs that change mode and arm, ATTITUDE, LOCAL_POSITION_NED and a STATUSTEXT; a
ground station (255/190) sends a velocity setpoint, a position setpoint and a command, which the vehicle answers.
The recording is read back with `rerun.chunk.RrdReader`: each message is where the module docstring says, at the
vehicle's time. Then the same log cut short mid-record, and the vehicle's events alone (lab/vehicle_status.py).
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from pymavlink.dialects.v20 import common as mavlink2
from rerun.chunk import RrdReader

from bridge.mission_log import TlogWriter
from lab import recording as rec
from lab import tlog_recording as trec
from lab import vehicle_status
from sim.mavlink.px4 import Px4MainMode, px4_custom_mode
from sim.world.frames import ned_to_mission

M = mavlink2

OFFBOARD = px4_custom_mode(int(Px4MainMode.OFFBOARD))
POSCTL = px4_custom_mode(int(Px4MainMode.POSCTL))
ARMED = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_SAFETY_ARMED
VELOCITY_ONLY = 0b0000_1101_1100_0111  # position, acceleration and yaw rate ignored: vx, vy, vz and yaw used
POSITION_ONLY = 0b0000_1101_1111_1000


def _write_tlog(path: Path) -> dict[str, list]:
    vehicle, ground = M.MAVLink(None, 1, 1), M.MAVLink(None, 255, 190)
    sent: dict[str, list] = defaultdict(list)
    with_writer = TlogWriter(path)
    unix_us = 1_700_000_000_000_000

    def put(link: M.MAVLink, msg: M.MAVLink_message) -> None:
        nonlocal unix_us
        unix_us += 10_000
        with_writer.write(unix_us, msg.pack(link))
        sent[msg.get_type()].append(msg)

    put(vehicle, M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4,
                                             M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, POSCTL, M.MAV_STATE_STANDBY, 3))
    for k in range(20):
        t_ms = 1000 + 100 * k
        put(vehicle, M.MAVLink_attitude_message(t_ms, 0.01 * k, -0.02 * k, 0.1 * k, 0.0, 0.0, 0.0))
        put(vehicle, M.MAVLink_local_position_ned_message(t_ms, 0.5 * k, -0.1 * k, -3.0, 0.5, -0.1, 0.0))
        if k == 5:
            put(vehicle, M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, ARMED, OFFBOARD,
                                                     M.MAV_STATE_ACTIVE, 3))
            put(ground, M.MAVLink_command_long_message(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0))
            put(vehicle, M.MAVLink_command_ack_message(M.MAV_CMD_DO_SET_MODE, M.MAV_RESULT_ACCEPTED))
        if k in (6, 7):
            put(ground, M.MAVLink_set_position_target_local_ned_message(
                t_ms, 1, 1, M.MAV_FRAME_LOCAL_NED, VELOCITY_ONLY, 0, 0, 0, 1.0 + k, -0.5, 0.1, 0, 0, 0, 0.0, 0.0))
        if k == 8:
            put(ground, M.MAVLink_set_position_target_local_ned_message(
                t_ms, 1, 1, M.MAV_FRAME_LOCAL_NED, POSITION_ONLY, 4.0, 1.0, -3.0, 0, 0, 0, 0, 0, 0, 0.0, 0.0))
        if k == 12:
            put(vehicle, M.MAVLink_statustext_message(M.MAV_SEVERITY_WARNING, b"Failsafe: RC lost"))
    put(vehicle, M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4,
                                             M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, POSCTL, M.MAV_STATE_CRITICAL, 3))
    with_writer.close()
    return sent


def _columns(rrd: Path) -> dict[str, dict[str, list]]:
    out: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    for chunk in RrdReader(rrd).stream().to_chunks():
        batch = chunk.to_record_batch()
        for field, column in zip(batch.schema, batch.columns, strict=True):
            if (field.metadata or {}).get(b"rerun:kind") == b"data" or field.name == rec.TIMELINE:
                values = column.cast(pa.int64()) if pa.types.is_duration(column.type) else column
                out[chunk.entity_path][field.name].extend(values.to_pylist())
    return out


@pytest.fixture(scope="module")
def tlog(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, list]]:
    path = tmp_path_factory.mktemp("tlog") / "small.tlog"
    return path, _write_tlog(path)


def test_a_tlog_alone_is_recorded_on_the_vehicles_clock(tlog: tuple[Path, dict[str, list]], tmp_path: Path) -> None:
    path, sent = tlog
    done = trec.record_tlog(path, tmp_path / "small.rrd")  # no mission: the vehicle and its log only
    assert (done.positions, done.position_source, done.setpoints) == (20, "LOCAL_POSITION_NED", 3)
    columns = _columns(tmp_path / "small.rrd")
    local = sent["LOCAL_POSITION_NED"]
    position = columns[f"/{trec.ENTITY_TLOG_POSITION_SCALARS}"]
    assert position[rec.TIMELINE] == [m.time_boot_ms * 1_000_000 for m in local]
    assert np.allclose(position["Scalars:scalars"], ned_to_mission([(m.x, m.y, m.z) for m in local]))
    assert np.allclose(columns[f"/{trec.ENTITY_TLOG_VELOCITY}"]["Scalars:scalars"],
                       ned_to_mission([(m.vx, m.vy, m.vz) for m in local]), atol=1e-6)
    attitude = sent["ATTITUDE"]
    assert np.allclose(columns[f"/{trec.ENTITY_TLOG_ATTITUDE}"]["Scalars:scalars"],
                       np.degrees([(m.roll, m.pitch, m.yaw) for m in attitude]), atol=1e-4)
    (velocity_a, velocity_b, _position) = sent["SET_POSITION_TARGET_LOCAL_NED"]
    setpoint = columns[f"/{rec.ENTITY_SETPOINT}"]
    assert np.allclose(setpoint["Scalars:scalars"],
                       ned_to_mission([(m.vx, m.vy, m.vz) for m in (velocity_a, velocity_b)]), atol=1e-6)
    assert setpoint[rec.TIMELINE] == [1_600_000_000, 1_700_000_000]  # at the vehicle's latest stamp before each
    assert np.allclose(columns[f"/{trec.ENTITY_SETPOINT_POSITION}"]["Scalars:scalars"],
                       [ned_to_mission([4.0, 1.0, -3.0])], atol=1e-6)
    assert len(columns[f"/{rec.ENTITY_SETPOINT_ARROW}"][rec.TIMELINE]) == 2
    events = columns[f"/{rec.ENTITY_EVENTS}"]
    logged = list(zip(events[rec.TIMELINE], [t for (t,) in events["TextLog:text"]],
                      [lv for (lv,) in events["TextLog:level"]], strict=True))
    assert (0, "mode: POSCTL", "INFO") in logged
    assert (1_500_000_000, "mode: OFFBOARD", "INFO") in logged
    assert (1_500_000_000, "vehicle armed", "INFO") in logged
    assert (1_500_000_000, "command sent: MAV_CMD_DO_SET_MODE (1, 6, 0, 0, 0, 0, 0)", "INFO") in logged
    assert (1_500_000_000, "command answered: MAV_CMD_DO_SET_MODE MAV_RESULT_ACCEPTED", "INFO") in logged
    assert (2_200_000_000, "vehicle: Failsafe: RC lost", "WARN") in logged
    assert (2_900_000_000, "mode: POSCTL", "INFO") in logged
    assert (2_900_000_000, "vehicle disarmed", "INFO") in logged
    assert (2_900_000_000, "vehicle state: MAV_STATE_CRITICAL", "ERROR") in logged
    strips = columns[f"/{trec.ENTITY_TLOG_PATH}"]["LineStrips3D:strips"]
    assert len(strips[-1][0]) == 20 and f"/{trec.ENTITY_TLOG_TRAIL}" in columns
    assert f"/{rec.ENTITY_CONTAINER}" not in columns  # no mission given, no scene
    assert len(RrdReader(tmp_path / "small.rrd").blueprints()) == 1


def test_a_tlog_cut_short_is_recorded_up_to_its_last_record(tlog: tuple[Path, dict[str, list]],
                                                           tmp_path: Path) -> None:
    path, _ = tlog
    cut = tmp_path / "cut.tlog"
    cut.write_bytes(path.read_bytes()[:-7])  # the last HEARTBEAT cut in the middle
    done = trec.record_tlog(cut, tmp_path / "cut.rrd")
    assert done.positions == 20
    texts = [t for (t,) in _columns(tmp_path / "cut.rrd")[f"/{rec.ENTITY_EVENTS}"]["TextLog:text"]]
    assert "vehicle: Failsafe: RC lost" in texts and "vehicle disarmed" not in texts


def test_the_vehicles_events_alone(tlog: tuple[Path, dict[str, list]]) -> None:
    path, _ = tlog
    events = [(round(t, 3), text) for t, text, _ in vehicle_status.read_vehicle_status(path)]
    assert events == [(0.0, "mode: POSCTL"), (1.5, "mode: OFFBOARD"), (1.5, "vehicle armed"),
                      (2.2, "vehicle: Failsafe: RC lost"), (2.9, "mode: POSCTL"), (2.9, "vehicle disarmed"),
                      (2.9, "vehicle state: MAV_STATE_CRITICAL")]
    reader = vehicle_status.VehicleStatusReader()
    data = path.read_bytes()
    fed = [e for k in range(0, len(data), 37) for e in reader.feed(data[k:k + 37])]  # as a flight appends
    assert [(round(t, 3), text) for t, text, _ in fed] == events
