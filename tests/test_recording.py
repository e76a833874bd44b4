"""A real flight's logs as a Rerun recording, read back with Rerun's own reader; and `snakefly view`.

`snakefly fly --record` flies the constant forward actor (tests/bundles.py) down the open corridor and writes
the recording after the flight (lab/recording.py). The file is read back with `rerun.chunk.RrdReader` (the
Rerun 0.47 API for .rrd files): every entity family is there, the per-step entities have one row per logged
policy step, and the true positions are the truth log's rows in the mission frame.
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from bundles import write_constant_bundle, write_open_mission
from rerun.chunk import RrdReader
from test_bridge_flight import fly_json

from bridge.mission_log import read_policy_log
from lab import recording as rec
from sim.world.frames import ned_to_mission
from sim.world.truth_log import read_truth_log

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def recorded_flight(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, str]:
    """(log dir, .rrd, fly's stderr) of one `fly --json --record` of the forward actor."""
    work = tmp_path_factory.mktemp("recording")
    mission = write_open_mission(work)
    bundle = write_constant_bundle(work / "forward.snakefly", (0.75, 0.0))
    log_dir, rrd = work / "log", work / "flight.rrd"
    code, summary, err = fly_json("--mission", str(mission), "--policy", str(bundle), "--log-dir", str(log_dir),
                                  "--record", str(rrd))
    assert code == 0 and summary["success"], err[-3000:]
    return log_dir, rrd, err


def _columns(rrd: Path) -> dict[str, dict[str, list]]:
    """Per entity path: its component columns (by component name) and its vehicle_time column, row by row."""
    out: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    for chunk in RrdReader(rrd).stream().to_chunks():
        batch = chunk.to_record_batch()
        for field, column in zip(batch.schema, batch.columns, strict=True):
            kind = (field.metadata or {}).get(b"rerun:kind")
            if kind == b"data" or field.name == rec.TIMELINE:
                values = column.cast(pa.int64()) if pa.types.is_duration(column.type) else column
                out[chunk.entity_path][field.name].extend(values.to_pylist())
    return out


def test_every_entity_family_is_recorded(recorded_flight: tuple[Path, Path, str]) -> None:
    _, rrd, err = recorded_flight
    assert rrd.is_file() and rrd.stat().st_size > 0
    assert f"recording: {rrd}" in err  # --json keeps stdout to the summary line
    entities = set(_columns(rrd))
    families = ("CONTAINER", "ROUTE", "GOAL", "TRUTH_VEHICLE", "TRUTH_POSITION", "TRUTH_TRAIL", "TRUTH_SCALARS",
                "ESTIMATE_VEHICLE", "ESTIMATE_POSITION", "ESTIMATE_TRAIL", "CAMERA", "DEPTH", "SETPOINT_ARROW",
                "ACTION", "SETPOINT", "EKF_VELOCITY", "EVENTS")
    for path in (getattr(rec, f"ENTITY_{name}") for name in families):
        assert f"/{path}" in entities, (path, sorted(entities))


def test_per_step_entities_have_one_row_per_policy_step(recorded_flight: tuple[Path, Path, str]) -> None:
    log_dir, rrd, _ = recorded_flight
    plog = read_policy_log(log_dir)
    steps = len(plog.steps)
    assert steps > 20
    columns = _columns(rrd)
    for path in (rec.ENTITY_ACTION, rec.ENTITY_SETPOINT, rec.ENTITY_EKF_VELOCITY, rec.ENTITY_DEPTH):
        times_ns = columns[f"/{path}"][rec.TIMELINE]
        assert len(times_ns) == steps, path
        assert times_ns == [round(s["t_vehicle_s"] * 1e9) for s in plog.steps], path
    actions = np.array(columns[f"/{rec.ENTITY_ACTION}"]["Scalars:scalars"])
    assert actions.shape == (steps, 2) and np.allclose(actions, [0.75, 0.0])
    setpoints = np.array(columns[f"/{rec.ENTITY_SETPOINT}"]["Scalars:scalars"])
    logged = ned_to_mission([s["setpoint"]["velocity_ned_mps"] for s in plog.steps])
    assert np.array_equal(setpoints, logged)
    events = [text for (text,) in columns[f"/{rec.ENTITY_EVENTS}"]["TextLog:text"]]  # one text per row
    names = [e["event"] for e in plog.events]
    assert len(events) >= len(names) and [t.split(":")[0] for t in events[:len(names)]] == names


def test_true_positions_are_the_truth_log_rows(recorded_flight: tuple[Path, Path, str]) -> None:
    log_dir, rrd, _ = recorded_flight
    truth_path = rec.find_truth_log(log_dir)
    assert truth_path is not None
    truth = read_truth_log(truth_path)
    columns = _columns(rrd)[f"/{rec.ENTITY_TRUTH_SCALARS}"]
    recorded = np.array(columns["Scalars:scalars"])
    assert recorded.shape == (len(truth.t_s), 3)
    assert np.max(np.abs(recorded - ned_to_mission(truth.position_ned_m))) < 1e-6
    assert columns[rec.TIMELINE] == [round(t * 1e9) for t in truth.t_s]


def test_body_attitude_in_the_mission_frame() -> None:
    # Yawed 90 degrees clockwise in NED (nose East): in the mission frame (y = West) the nose points along -y.
    half = np.sqrt(0.5)
    xyzw = rec.body_quaternion_mission_xyzw([half, 0.0, 0.0, half])
    from scipy.spatial.transform import Rotation

    assert np.allclose(Rotation.from_quat(xyzw).apply([1.0, 0.0, 0.0]), [0.0, -1.0, 0.0])
    assert np.allclose(Rotation.from_quat(xyzw).apply([0.0, 0.0, 1.0]), [0.0, 0.0, 1.0])  # FLU z stays up


def _view(*argv: str, env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "snakefly", "view", *argv], capture_output=True, text=True,
                          cwd=ROOT, env=env, timeout=60)


def _no_display_env() -> dict[str, str]:
    return {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}


def test_view_of_a_missing_file_exits_2_with_one_line(tmp_path: Path) -> None:
    proc = _view(str(tmp_path / "none.rrd"), env=_no_display_env())
    assert proc.returncode == 2, proc
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "none.rrd" in lines[0] and "no such recording" in lines[0], proc.stderr


def test_view_without_a_display_prints_how_to_open_it(recorded_flight: tuple[Path, Path, str]) -> None:
    _, rrd, _ = recorded_flight
    proc = _view(str(rrd), env=_no_display_env())
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.strip().splitlines()
    assert len(lines) == 1 and f"rerun --web-viewer {rrd}" in lines[0] and f"`rerun {rrd}`" in lines[0], lines


def test_replay_records_the_same_flight(recorded_flight: tuple[Path, Path, str], tmp_path: Path) -> None:
    log_dir, rrd, _ = recorded_flight
    again = tmp_path / "replayed.rrd"
    proc = subprocess.run([sys.executable, "-m", "snakefly", "replay", str(log_dir), "-o", str(tmp_path / "report"),
                           "--record", str(again)], capture_output=True, text=True, cwd=ROOT, timeout=180)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert f"recording: {again}" in proc.stdout
    first, second = _columns(rrd), _columns(again)
    assert set(first) == set(second)
    for path in (rec.ENTITY_ACTION, rec.ENTITY_TRUTH_SCALARS):
        assert first[f"/{path}"]["Scalars:scalars"] == second[f"/{path}"]["Scalars:scalars"], path
