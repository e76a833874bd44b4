"""A real flight's logs as a Rerun recording, read back with Rerun's own reader; streaming it; and `snakefly view`.

`snakefly fly --record --view-url` flies the constant forward actor (tests/bundles.py) down the open corridor,
streams it live while it flies to a viewer stand-in (tests/viewer_servers.py: Rerun's own program, saving what it
receives) and writes the recording after the flight (lab/recording.py). Both are read back with
`rerun.chunk.RrdReader` (the Rerun 0.47 API for .rrd files): every entity family is there, the per-step entities
have one row per logged policy step, the true positions are the truth log's rows in the mission frame, the
paths grow, the metrics are the flight's summary's, the vehicle's modes are events, a default blueprint comes
with it, and the live stream holds what the file holds. Then the same flight's `.tlog` alone is recorded, and
`replay --view` without a display serves the web viewer's relay, which Rerun's program reads back.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
from collections import defaultdict
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from bundles import write_constant_bundle, write_open_mission
from rerun.chunk import RrdReader
from test_bridge_flight import fly_json, tlog_messages
from viewer_servers import SavingViewer, free_tcp_port, pull_from_relay

from bridge.mission_log import read_policy_log
from lab import recording as rec
from lab import tlog_recording as trec
from sim.world.frames import ned_to_mission
from sim.world.metrics import FlightMetrics
from sim.world.truth_log import read_truth_log

ROOT = Path(__file__).resolve().parent.parent


@dataclass(frozen=True)
class Flown:
    """One `fly --json --record FILE --view-url URL` of the forward actor."""

    work: Path
    mission: Path
    log_dir: Path
    rrd: Path
    """The recording written after the flight."""
    live: Path
    """What the viewer stand-in received while the flight flew."""
    summary: dict
    err: str


@pytest.fixture(scope="module")
def flown(tmp_path_factory: pytest.TempPathFactory) -> Flown:
    work = tmp_path_factory.mktemp("recording")
    mission = write_open_mission(work)
    bundle = write_constant_bundle(work / "forward.snakefly", (0.75, 0.0))
    log_dir, rrd = work / "log", work / "flight.rrd"
    viewer = SavingViewer(work / "live.rrd")
    try:
        code, summary, err = fly_json("--mission", str(mission), "--policy", str(bundle), "--log-dir", str(log_dir),
                                      "--record", str(rrd), "--view-url", viewer.url)
    finally:
        live = viewer.stop()
    assert code == 0 and summary["success"], err[-3000:]
    return Flown(work, mission, log_dir, rrd, live, summary, err)


@pytest.fixture(scope="module")
def recorded_flight(flown: Flown) -> tuple[Path, Path, str]:
    """(log dir, .rrd, fly's stderr) of the flight."""
    return flown.log_dir, flown.rrd, flown.err


def _columns(rrd: Path, store: object = None) -> dict[str, dict[str, list]]:
    """Per entity path: its component columns (by component name) and its vehicle_time column, row by row."""
    out: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    for chunk in RrdReader(rrd).stream(store=store).to_chunks():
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
    families = ("CONTAINER", "ROUTE", "GOAL", "TRUTH_VEHICLE", "TRUTH_POSITION", "TRUTH_PATH", "TRUTH_TRAIL",
                "TRUTH_SCALARS", "ESTIMATE_VEHICLE", "ESTIMATE_POSITION", "ESTIMATE_PATH", "ESTIMATE_TRAIL", "CAMERA",
                "DEPTH", "DEPTH_STACK",
                "SETPOINT_ARROW", "ACTION", "SETPOINT", "EKF_VELOCITY", "METRICS_SUMMARY", "EVENTS")
    for path in (getattr(rec, f"ENTITY_{name}") for name in families):
        assert f"/{path}" in entities, (path, sorted(entities))
    for name in (*rec.PATH_SERIES, *rec.SETPOINT_SERIES):
        assert f"/{rec.ENTITY_METRICS}/{name}" in entities, name


def test_per_step_entities_have_one_row_per_policy_step(recorded_flight: tuple[Path, Path, str]) -> None:
    log_dir, rrd, _ = recorded_flight
    plog = read_policy_log(log_dir)
    steps = len(plog.steps)
    assert steps > 20
    columns = _columns(rrd)
    for path in (rec.ENTITY_ACTION, rec.ENTITY_SETPOINT, rec.ENTITY_EKF_VELOCITY, rec.ENTITY_DEPTH,
                 rec.ENTITY_DEPTH_STACK):
        times_ns = columns[f"/{path}"][rec.TIMELINE]
        assert len(times_ns) == steps, path
        assert times_ns == [round(s["t_vehicle_s"] * 1e9) for s in plog.steps], path
    actions = np.array(columns[f"/{rec.ENTITY_ACTION}"]["Scalars:scalars"])
    assert actions.shape == (steps, 2) and np.allclose(actions, [0.75, 0.0])
    setpoints = np.array(columns[f"/{rec.ENTITY_SETPOINT}"]["Scalars:scalars"])
    logged = ned_to_mission([s["setpoint"]["velocity_ned_mps"] for s in plog.steps])
    assert np.array_equal(setpoints, logged)
    texts = [text for (text,) in columns[f"/{rec.ENTITY_EVENTS}"]["TextLog:text"]]  # one text per row
    times = columns[f"/{rec.ENTITY_EVENTS}"][rec.TIMELINE]
    logged = {(t, text.split(":")[0]) for t, text in zip(times, texts, strict=True)}
    for event in plog.events:  # every policy-log event, at its vehicle time (0 before the clock was known)
        t_ns = round((event["t_vehicle_s"] or 0.0) * 1e9)
        assert (t_ns, event["event"]) in logged, event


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


# ---------------------------------------------------------------------------------------------------
# Growing paths, metrics, the vehicle's modes, the blueprint
# ---------------------------------------------------------------------------------------------------


def test_the_paths_grow_with_the_flight(recorded_flight: tuple[Path, Path, str]) -> None:
    log_dir, rrd, _ = recorded_flight
    truth = read_truth_log(rec.find_truth_log(log_dir))
    positions = ned_to_mission(truth.position_ned_m)
    columns = _columns(rrd)
    path = columns[f"/{rec.ENTITY_TRUTH_PATH}"]
    strips, times = path["LineStrips3D:strips"], path[rec.TIMELINE]
    assert len(strips) >= 8 * (truth.t_s[-1] - truth.t_s[0])  # about ten a second (PATH_PERIOD_S)
    rows_ns = np.round(truth.t_s * 1e9)
    for (strip,), t_ns in zip(strips, times, strict=True):  # each is the true path up to a row of its time
        rows = np.flatnonzero(rows_ns == t_ns)
        assert rows.size and any(np.asarray(strip).shape == rec.thinned(positions[:r + 1]).shape
                                 and np.allclose(strip, rec.thinned(positions[:r + 1]), atol=1e-5) for r in rows), t_ns
    assert np.allclose(strips[-1][0], rec.thinned(positions), atol=1e-5)  # the last one: the whole flight
    estimate = columns[f"/{rec.ENTITY_ESTIMATE_PATH}"]["LineStrips3D:strips"]
    steps = read_policy_log(log_dir).steps
    assert len(estimate) == len(steps) - 1  # from the second step on: a strip needs two points
    last = np.array(estimate[-1][0])
    assert np.allclose(last, ned_to_mission([s["ekf"]["position_ned_m"] for s in steps]), atol=1e-5)


def test_the_metrics_are_the_flights_summary(flown: Flown) -> None:
    columns = _columns(flown.rrd)
    for field in fields(FlightMetrics):  # what `fly` printed, measured the same way from the logs
        entity, value = f"/{rec.ENTITY_METRICS_FLIGHT}/{field.name}", flown.summary[field.name]
        if value is None:
            assert entity not in columns, field.name
            continue
        (logged,) = columns[entity]["Scalars:scalars"]
        assert logged[0] == pytest.approx(float(value), rel=1e-9, abs=1e-12), field.name
    (summary_text,) = columns[f"/{rec.ENTITY_METRICS_SUMMARY}"]["TextDocument:text"]
    assert "path_length_m" in summary_text[0] and "SITL ground truth" in summary_text[0]
    deviation = columns[f"/{rec.ENTITY_METRICS}/route_deviation_m"]
    assert max(v for (v,) in deviation["Scalars:scalars"]) == pytest.approx(flown.summary["max_route_deviation_m"])


def test_the_vehicles_modes_and_arming_are_events(recorded_flight: tuple[Path, Path, str]) -> None:
    _, rrd, _ = recorded_flight
    texts = [text for (text,) in _columns(rrd)[f"/{rec.ENTITY_EVENTS}"]["TextLog:text"]]
    for expected in ("mode: AUTO.TAKEOFF", "mode: OFFBOARD", "mode: AUTO.LAND", "vehicle armed", "vehicle disarmed"):
        assert expected in texts, (expected, texts)
    assert any(t.startswith("route_end: outcome=arrived") for t in texts)
    assert any(t.startswith("metrics (SITL ground truth") for t in texts)


def test_a_default_blueprint_comes_with_the_recording(recorded_flight: tuple[Path, Path, str]) -> None:
    _, rrd, _ = recorded_flight
    reader = RrdReader(rrd)
    (blueprint,) = reader.blueprints()
    assert blueprint.application_id == rec.APPLICATION_ID
    entities = set(_columns(rrd, blueprint))
    assert "/viewport" in entities
    views = {e for e in entities if e.startswith("/view/") and e.count("/") == 2}
    assert len(views) >= 7  # 3D, depth, two plots, two metrics tabs, events, metrics summary


# ---------------------------------------------------------------------------------------------------
# Streaming to a viewer
# ---------------------------------------------------------------------------------------------------


def _rows(rrd: Path) -> dict[str, int]:
    rows: dict[str, int] = defaultdict(int)
    for chunk in RrdReader(rrd).stream().to_chunks():
        rows[chunk.entity_path] += chunk.to_record_batch().num_rows
    return dict(rows)


def test_fly_view_streams_what_the_recording_holds(flown: Flown) -> None:
    assert "viewer: streaming to rerun+http://127.0.0.1:" in flown.err  # --json: the notes go to stderr
    assert "viewer: streamed the flight live" in flown.err
    (live,), (recorded,) = RrdReader(flown.live).recordings(), RrdReader(flown.rrd).recordings()
    assert live.recording_id == recorded.recording_id == rec.flight_recording_id(flown.log_dir)
    assert _rows(flown.live) == _rows(flown.rrd)  # entity by entity, row by row
    live_columns, columns = _columns(flown.live), _columns(flown.rrd)
    for path in (rec.ENTITY_TRUTH_SCALARS, rec.ENTITY_ACTION, rec.ENTITY_SETPOINT):
        assert sorted(zip(live_columns[f"/{path}"][rec.TIMELINE], live_columns[f"/{path}"]["Scalars:scalars"],
                          strict=True)) == \
            sorted(zip(columns[f"/{path}"][rec.TIMELINE], columns[f"/{path}"]["Scalars:scalars"], strict=True)), path
    assert len(RrdReader(flown.live).blueprints()) == 1


def _read_lines(proc: subprocess.Popen, until: str, timeout_s: float) -> list[str]:
    """Lines of a child's stdout up to and including the first that contains `until`."""
    lines: list[str] = []
    done = threading.Event()

    def read() -> None:
        for line in proc.stdout:
            lines.append(line)
            if until in line:
                break
        done.set()

    threading.Thread(target=read, daemon=True).start()
    assert done.wait(timeout_s), lines
    return lines


def test_replay_view_without_a_display_serves_the_web_viewer(recorded_flight: tuple[Path, Path, str],
                                                            tmp_path: Path) -> None:
    log_dir, rrd, _ = recorded_flight
    proc = subprocess.Popen([sys.executable, "-m", "snakefly", "replay", str(log_dir), "-o", str(tmp_path / "report"),
                             "--view"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                            env={**_no_display_env(), "RERUN_ANALYTICS": "0"})
    try:
        lines = _read_lines(proc, "press Ctrl-C to stop", 180)
        text = "".join(lines)
        assert "no display here" in text and "open http://127.0.0.1:" in text and "/?url=rerun%2Bhttp" in text
        relay = next(ln.split("rerun --connect ")[1].strip() for ln in lines if "rerun --connect " in ln)
        expected = _rows(rrd)[f"/{rec.ENTITY_ACTION}"]
        for seconds in (4, 8, 16):  # what the relay holds, read by Rerun's own program
            got = pull_from_relay(relay, tmp_path / f"pulled_{seconds}.rrd", seconds)
            if got.is_file() and _rows(got).get(f"/{rec.ENTITY_ACTION}") == expected:
                break
        without_properties = {k: v for k, v in _rows(got).items() if k != "/__properties"}  # the relay's own too
        assert without_properties == {k: v for k, v in _rows(rrd).items() if k != "/__properties"}
    finally:
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err[-3000:]


def test_a_view_url_that_nothing_answers_is_refused_before_the_replay(recorded_flight: tuple[Path, Path, str],
                                                                     tmp_path: Path) -> None:
    log_dir, _, _ = recorded_flight
    port = free_tcp_port()
    proc = subprocess.run([sys.executable, "-m", "snakefly", "replay", str(log_dir), "-o", str(tmp_path / "report"),
                           "--view-url", str(port)], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert proc.returncode == 2, proc
    (line,) = proc.stderr.strip().splitlines()
    assert f"--view-url rerun+http://127.0.0.1:{port}/proxy: no viewer answers there" in line, line
    assert not (tmp_path / "report").exists()


def test_the_view_choice() -> None:
    from lab.viewer import MODE_CONNECT, MODE_SERVE, MODE_SPAWN, choose_view
    from sim.errors import UserInputError

    assert choose_view(None, {"DISPLAY": ":0"}, "linux").mode == MODE_SPAWN
    assert choose_view(None, {"WAYLAND_DISPLAY": "wayland-0"}, "linux").mode == MODE_SPAWN
    assert choose_view(None, {"DISPLAY": ""}, "linux").mode == MODE_SERVE
    assert choose_view(None, {}, "darwin").mode == MODE_SPAWN
    for given, url in (("9876", "rerun+http://127.0.0.1:9876/proxy"), ("host:1234", "rerun+http://host:1234/proxy"),
                       ("rerun+http://10.0.0.2:9876", "rerun+http://10.0.0.2:9876/proxy"),
                       ("rerun+http://10.0.0.2:9876/relay", "rerun+http://10.0.0.2:9876/relay")):
        choice = choose_view(given, {"DISPLAY": ":0"}, "linux")  # a URL wins over the display
        assert (choice.mode, choice.url) == (MODE_CONNECT, url), given
    for bad in ("http://host:9876", "host", "rerun+http://host"):
        with pytest.raises(UserInputError):
            choose_view(bad, {}, "linux")


def test_bridge_takes_record_and_view_from_the_lab() -> None:
    proc = subprocess.run([sys.executable, "-m", "snakefly", "bridge", "--help"], capture_output=True, text=True,
                          cwd=ROOT, timeout=60)
    assert proc.returncode == 0 and "--record" in proc.stdout and "--view-url" in proc.stdout
    proc = subprocess.run([sys.executable, "-m", "bridge.cli", "bridge", "--help"], capture_output=True, text=True,
                          cwd=ROOT, timeout=60)
    assert proc.returncode == 0 and "--view" not in proc.stdout  # the companion computer's own entry has none


# ---------------------------------------------------------------------------------------------------
# A tlog alone
# ---------------------------------------------------------------------------------------------------


def test_replay_of_a_tlog_alone_records_what_it_holds(flown: Flown, tmp_path: Path) -> None:
    tlog = tmp_path / "alone.tlog"
    tlog.write_bytes((flown.log_dir / "flight.tlog").read_bytes())
    out = tmp_path / "tlog.rrd"
    proc = subprocess.run([sys.executable, "-m", "snakefly", "replay", "--tlog", str(tlog), "--mission",
                           str(flown.mission), "-o", str(tmp_path / "report"), "--record", str(out)],
                          capture_output=True, text=True, cwd=ROOT, timeout=180)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert f"recording: {out}" in proc.stdout
    messages = tlog_messages(tlog)
    vehicle = [(s, m) for _, s, m in messages if s == (1, 1)]
    local = [m for _, m in vehicle if m.get_type() == "LOCAL_POSITION_NED"]
    attitude = [m for _, m in vehicle if m.get_type() == "ATTITUDE"]
    setpoints = [m for _, s, m in messages if s != (1, 1) and m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
                 and not m.type_mask & 0b111000]  # the velocity setpoints (vx, vy, vz not masked out)
    columns = _columns(out)
    position = columns[f"/{trec.ENTITY_TLOG_POSITION_SCALARS}"]
    assert np.allclose(position["Scalars:scalars"], ned_to_mission([(m.x, m.y, m.z) for m in local]), atol=1e-5)
    assert position[rec.TIMELINE] == [m.time_boot_ms * 1_000_000 for m in local]
    assert len(columns[f"/{trec.ENTITY_TLOG_VEHICLE}"][rec.TIMELINE]) == len(local)
    assert np.allclose(columns[f"/{trec.ENTITY_TLOG_ATTITUDE}"]["Scalars:scalars"],
                       np.degrees([(m.roll, m.pitch, m.yaw) for m in attitude]), atol=1e-4)
    assert np.allclose(columns[f"/{rec.ENTITY_SETPOINT}"]["Scalars:scalars"],
                       ned_to_mission([(m.vx, m.vy, m.vz) for m in setpoints]), atol=1e-6)
    texts = [text for (text,) in columns[f"/{rec.ENTITY_EVENTS}"]["TextLog:text"]]
    for expected in ("mode: OFFBOARD", "vehicle armed", "vehicle disarmed"):
        assert expected in texts, expected
    assert any(t.startswith("command sent: MAV_CMD_COMPONENT_ARM_DISARM") for t in texts)
    assert any(t.startswith("command answered: MAV_CMD_COMPONENT_ARM_DISARM MAV_RESULT_ACCEPTED") for t in texts)
    entities = set(columns)
    for path in (f"/{rec.ENTITY_CONTAINER}", f"/{trec.ENTITY_TLOG_PATH}", f"/{trec.ENTITY_TLOG_TRAIL}",
                 f"/{rec.ENTITY_SETPOINT_ARROW}"):
        assert path in entities, path
    assert len(RrdReader(out).blueprints()) == 1
