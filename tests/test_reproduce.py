"""`snakefly reproduce`: the paper's tables from shipped or trained actors, checked against their per-trial CSVs.

The actors, in a temporary actors directory: random-weights bundles (`policy.export.make_untrained_bundle`,
one per paper variant, so each has its model's depth mode and target encoding; they hover to the time
limit), the "fly forward" actor of tests/bundles.py as wo_smooth (it collides at varying progress, so CAC
varies), and the repository's shipped, trained `w_smooth` actor, which reaches the goal in some trials of
every test scene, so the tables have means with intervals to check. Every number of results.md and
results.json is recomputed here from the CSVs with the formulas written out (Wilson score interval,
Student t), not with sim.world.metrics.
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
import shutil
import signal
from pathlib import Path
from typing import Any

import pytest
from bundles import write_constant_bundle
from scipy.stats import t as student_t

from lab.reproduce.plan import ReproduceConfig, plan_models
from lab.reproduce.run import reproduce
from lab.reproduce.stats import cell_stats
from lab.reproduce.tables import PLACEHOLDER
from lab.reproduce.trials import EnvTrialRunner, EnvTrialSpec
from policy.config import PAPER_VARIANTS
from policy.shipped import ACTORS_DIR
from sim.errors import UserInputError
from sim.world.setpoint_metrics import SETPOINT_METRICS
from snakefly.cli import main

SHIPPED_W_SMOOTH = ACTORS_DIR / "w_smooth.snakefly"
UNTRAINED = ("deep_dist", "shallow_dist", "deep_vec")


@pytest.fixture(scope="module")
def actors(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A shipped-actors directory: untrained bundles for four models and the trained shipped w_smooth."""
    from policy.export import make_untrained_bundle

    directory = tmp_path_factory.mktemp("actors")
    for i, name in enumerate(UNTRAINED):
        make_untrained_bundle(directory / f"{name}.snakefly", seed=i, rewards=PAPER_VARIANTS[name])
    write_constant_bundle(directory / "wo_smooth.snakefly", (0.75, 0.0))  # shallow depth, unit vector: wo_smooth's
    shutil.copy(SHIPPED_W_SMOOTH, directory / "w_smooth.snakefly")
    return directory


# ---- recomputation from the CSVs ----------------------------------------------------------------


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def t_mean(values: list[float]) -> tuple[float | None, float | None, float | None]:
    if not values:
        return None, None, None
    mean = sum(values) / len(values)
    if len(values) == 1:
        return mean, None, None
    sd = math.sqrt(sum((v - mean) ** 2 for v in values) / (len(values) - 1))
    half = float(student_t.ppf(0.975, len(values) - 1)) * sd / math.sqrt(len(values))
    return mean, mean - half, mean + half


def csv_rows(out: Path, model: str) -> list[dict[str, str]]:
    with (out / "eval" / model / "trials.csv").open(newline="") as f:
        return list(csv.DictReader(f))


def recompute(rows: list[dict[str, str]]) -> dict[str, Any]:
    """What a table cell must say about these trial rows."""
    ok = [r for r in rows if r["success"] == "True"]
    k, n = len(ok), len(rows)

    def values(name: str, chosen: list[dict[str, str]]) -> list[float]:
        return [float(r[name]) for r in chosen if r[name] != ""]

    return {"success": (k / n, *wilson(k, n)), "n": n, "k": k,
            "avg_acceleration_mps2": t_mean(values("avg_acceleration_mps2", ok)),
            "avg_curvature_per_m": t_mean(values("avg_curvature_per_m", ok)),
            "cac_percent": t_mean(values("cac_percent", rows)),
            # snakefly's setpoint metrics: means over all trials
            **{name: t_mean(values(name, rows)) for name in SETPOINT_METRICS}}


def assert_json_stat(stat: dict[str, Any], want: tuple[float | None, ...]) -> None:
    got = (stat["value"], stat["ci95_low"], stat["ci95_high"])
    for g, w in zip(got, want, strict=True):
        assert (g is None) == (w is None), (got, want)
        if w is not None:
            assert g == pytest.approx(w, rel=1e-9, abs=1e-12)


NUMBER = r"-?\d+\.\d+"


def assert_md_mean(cell: str, want: tuple[float | None, ...], digits: int, unit: str = "") -> int:
    """The cell shows the mean and its interval at `digits` decimals; returns 1 if it had an interval."""
    mean, low, _ = want
    if mean is None:
        assert cell == "NA"
        return 0
    if low is None:
        m = re.fullmatch(rf"({NUMBER}){re.escape(unit)} \[n = 1\]", cell)
        assert m, cell
        assert float(m.group(1)) == pytest.approx(mean, abs=0.51 * 10 ** -digits)
        return 0
    m = re.fullmatch(rf"({NUMBER}){re.escape(unit)} \[({NUMBER}), ({NUMBER})\]", cell)
    assert m, cell
    for text, value in zip(m.groups(), want, strict=True):
        assert float(text) == pytest.approx(value, abs=0.51 * 10 ** -digits), (cell, want)
    return 1


def assert_md_rate(cell: str, want: tuple[float, float, float]) -> None:
    m = re.fullmatch(rf"({NUMBER}) % \[({NUMBER}), ({NUMBER})\]", cell)
    assert m, cell
    for text, value in zip(m.groups(), want, strict=True):
        assert float(text) == pytest.approx(100 * value, abs=0.051), (cell, want)


def md_table(text: str, header_start: str) -> list[list[str]]:
    """The body rows of the Markdown table whose header line starts with `header_start`, as cells."""
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(header_start))
    body = []
    for line in lines[start + 2:]:
        if not line.startswith("|"):
            break
        body.append([c.strip() for c in line.strip("|").split("|")])
    return body


def check_tables_against_csvs(out: Path, tables: tuple[str, ...]) -> int:
    """Every Table I / II number of results.json and results.md equals its recomputation from the CSVs.

    Returns how many mean cells with an interval were checked (so a test can insist there were some)."""
    results = json.loads((out / "results.json").read_text())
    text = (out / "results.md").read_text()
    with_interval = 0
    if "table1" in tables:
        md_rows = md_table(text, "| scene | model |")
        rows = results["tables"]["table1"]["rows"]
        assert [(r["scene"], r["model"]) for r in rows] == [(s, m) for s in ("ts1", "ts2", "ts3")
                                                             for m in ("wo_smooth", "w_smooth")]
        assert len(md_rows) == len(rows)
        for row, cells in zip(rows, md_rows, strict=True):
            assert cells[:2] == [row["scene"].upper(), {"wo_smooth": "WO_smooth", "w_smooth": "W_smooth"}[row["model"]]]
            want = recompute([r for r in csv_rows(out, row["evaluated_as"]) if r["mission"] == row["scene"]])
            ours = row["ours"]
            assert ours["trials"] == want["n"] and ours["success_rate"]["count"] == want["k"]
            assert_json_stat(ours["success_rate"], want["success"])
            assert_json_stat(ours["avg_acceleration_mps2"], want["avg_acceleration_mps2"])
            assert_json_stat(ours["avg_curvature_per_m"], want["avg_curvature_per_m"])
            with_interval += assert_md_mean(cells[2], want["avg_acceleration_mps2"], 3)
            with_interval += assert_md_mean(cells[4], want["avg_curvature_per_m"], 3)
            assert_md_rate(cells[6], want["success"])
            paper = row["paper"]
            acc = paper["avg_acceleration_mps2"]
            assert cells[3] == ("NA" if acc is None else f"{acc:g}")
            assert cells[7] == f"{paper['success_percent']:g} %"
            assert cells[8] == f"{want['n']} ({paper['trials']})"
            for i, name in enumerate(SETPOINT_METRICS):  # snakefly's columns, after the paper's
                assert_json_stat(ours[name], want[name])
                with_interval += assert_md_mean(cells[9 + i], want[name], 3)
    if "table2" in tables:
        md_rows = md_table(text, "| model | success rate |")
        per_scene_md = md_table(text, "| model | TS1 success |")
        rows = results["tables"]["table2"]["rows"]
        assert [r["model"] for r in rows] == ["deep_dist", "shallow_dist", "deep_vec", "shallow_vec"]
        for row, cells, scene_cells in zip(rows, md_rows, per_scene_md, strict=True):
            trials = csv_rows(out, row["evaluated_as"])
            want = recompute(trials)  # pooled over the three scenes, as the paper pools them
            assert want["n"] == 3 * results["settings"]["trials_per_scene"]
            assert_json_stat(row["ours"]["success_rate"], want["success"])
            assert_json_stat(row["ours"]["cac_percent"], want["cac_percent"])
            assert_md_rate(cells[1], want["success"])
            assert_md_mean(cells[3], want["cac_percent"], 1, " %")
            assert cells[2] == f"{row['paper']['success_percent']:g} %"
            for i, scene in enumerate(("ts1", "ts2", "ts3")):
                per = recompute([r for r in trials if r["mission"] == scene])
                assert_json_stat(row["per_scene"][scene]["success_rate"], per["success"])
                assert_md_rate(scene_cells[1 + 2 * i], per["success"])
                assert_md_mean(scene_cells[2 + 2 * i], per["cac_percent"], 1, " %")
    return with_interval


# ---- tests --------------------------------------------------------------------------------------


@pytest.mark.parametrize(("k", "n", "low", "high"), [
    # Newcombe (1998), "Two-sided confidence intervals for the single proportion", method 3 (Wilson score).
    (81, 263, 0.2553, 0.3662), (15, 148, 0.0624, 0.1605), (0, 20, 0.0, 0.1611), (1, 29, 0.0061, 0.1718)])
def test_success_interval_is_wilson_against_published_values(k: int, n: int, low: float, high: float) -> None:
    rows = [{"mission": "ts1", "outcome": "x", "success": i < k, "collided": False} for i in range(n)]
    stat = cell_stats(rows)["success_rate"]
    assert stat["value"] == k / n and stat["count"] == k and stat["interval"] == "Wilson"
    assert (round(stat["ci95_low"], 4), round(stat["ci95_high"], 4)) == (low, high)


def test_plan_shallow_vec_is_trained_as_wo_smooth(actors: Path, tmp_path: Path) -> None:
    trained = plan_models(ReproduceConfig("paper", tmp_path))
    assert [(e.name, e.fills) for e in trained] == [
        ("wo_smooth", ["wo_smooth", "shallow_vec"]), ("w_smooth", ["w_smooth"]), ("deep_dist", ["deep_dist"]),
        ("shallow_dist", ["shallow_dist"]), ("deep_vec", ["deep_vec"])]
    assert [e.name for e in plan_models(ReproduceConfig("table2", tmp_path))] == \
        ["deep_dist", "shallow_dist", "deep_vec", "wo_smooth"]
    # A shipped shallow_vec actor of its own is evaluated on its own.
    own = tmp_path / "own"
    shutil.copytree(actors, own)
    shutil.copy(own / "wo_smooth.snakefly", own / "shallow_vec.snakefly")
    shipped = plan_models(ReproduceConfig("paper", tmp_path, use_shipped=True, actors_dir=own))
    assert ("shallow_vec", ["shallow_vec"]) in [(e.name, e.fills) for e in shipped]


def test_bad_input_exits_2_with_a_clear_line(actors: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = str(tmp_path / "out")
    empty = tmp_path / "empty.yaml"
    empty.write_text("{}\n")
    cases = [
        (["reproduce", "table3", "--out", out], "table 'table3': unknown; use paper, table1, table2"),
        (["reproduce", "paper", "--out", out, "--trials", "0"], "--trials 0: give a whole number >= 1"),
        (["reproduce", "paper", "--out", out, "--pipeline", "fast"], "--pipeline 'fast': use full or env"),
        (["reproduce", "paper", "--out", out, "--use-shipped", "--steps", "10"], "--steps: training settings"),
        (["reproduce", "paper", "--out", out, "--actors-dir", str(actors)], "go with --use-shipped"),
        (["reproduce", "paper", "--out", out, "--config", f"shallow_vec={empty}"],
         "shallow_vec is trained as wo_smooth"),
    ]
    for argv, message in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.startswith("snakefly: error: ") and message in err, (argv, err)
        assert "Traceback" not in err
    # Missing shipped actors: each named, with how to train it; nothing is written.
    partial = tmp_path / "partial"
    partial.mkdir()
    shutil.copy(actors / "w_smooth.snakefly", partial / "w_smooth.snakefly")
    assert main(["reproduce", "paper", "--out", out, "--use-shipped", "--actors-dir", str(partial)]) == 2
    err = capsys.readouterr().err
    for name in (*UNTRAINED, "wo_smooth"):
        assert f"snakefly train --variant {name}" in err
    assert "wo_smooth (standing for shallow_vec)" in err and "--allow-missing" in err
    assert not Path(out).exists()
    # An actor of another model under a model's name is refused, naming the file and what differs.
    wrong = tmp_path / "wrong"
    shutil.copytree(actors, wrong)
    shutil.copy(wrong / "w_smooth.snakefly", wrong / "deep_dist.snakefly")
    assert main(["reproduce", "table2", "--out", out, "--use-shipped", "--actors-dir", str(wrong)]) == 2
    err = capsys.readouterr().err
    assert "deep_dist.snakefly: not a deep_dist model" in err and "depth mode 'shallow'" in err
    # A training config that names another variant.
    bad = tmp_path / "bad.yaml"
    bad.write_text("train: {variant: deep_dist}\n")
    assert main(["reproduce", "table1", "--out", out, "--config", str(bad)]) == 2
    assert "train.variant = 'deep_dist', but this run trains wo_smooth" in capsys.readouterr().err


def test_shipped_env_pipeline_tables_equal_their_csvs(actors: Path, tmp_path: Path) -> None:
    out = tmp_path / "paper"
    argv = ["reproduce", "paper", "--out", str(out), "--use-shipped", "--actors-dir", str(actors), "--pipeline", "env",
            "--trials", "3", "--seed", "3", "--jobs", "1", "--time-limit-s", "40"]
    assert main(argv) == 0
    results = json.loads((out / "results.json").read_text())
    assert results["status"] == "complete" and results["settings"]["pipeline"] == "env"
    assert set(results["models"]) == {"wo_smooth", "w_smooth", "deep_dist", "shallow_dist", "deep_vec"}
    assert results["models"]["wo_smooth"]["fills"] == ["wo_smooth", "shallow_vec"]
    shallow_vec = next(r for r in results["tables"]["table2"]["rows"] if r["model"] == "shallow_vec")
    assert shallow_vec["evaluated_as"] == "wo_smooth"
    for model in results["models"]:
        rows = csv_rows(out, model)
        assert [(r["mission"], int(r["seed"])) for r in rows] == [(s, 3 + i) for s in ("ts1", "ts2", "ts3")
                                                                  for i in range(3)]
        # The same seeds give the same starts for every model (the trials differ only by the actor).
        assert [r["start_y_m"] for r in rows] == [r["start_y_m"] for r in csv_rows(out, "w_smooth")]
    # The shipped w_smooth reaches the goal with seeds 4 and 5 in TS1 and 3 and 5 in TS3 (40 s limit): means of
    # two trials, with intervals. If a new shipped actor does not, pick seeds where it does.
    assert check_tables_against_csvs(out, ("table1", "table2")) >= 2, "no mean with an interval was checked"
    cac = [float(r["cac_percent"]) for r in csv_rows(out, "wo_smooth")]
    assert len(set(cac)) > 1 and max(cac) < 100.0  # the forward actor collides, at varying progress
    text = (out / "results.md").read_text()
    for needle in ("# snakefly against the paper's Tables I and II", "## Table I", "## Table II",
                   "## How snakefly differs from the paper", f"`snakefly reproduce paper --out {out} --pipeline env "
                   "--trials 3 --seed 3 --jobs 1 --time-limit-s 40 --use-shipped", "**Machine:**", "**Versions:**",
                   "seeds 3-5", "shallow + vec is evaluated as WO_smooth"):
        assert needle in text, needle
    assert text.count(PLACEHOLDER) == 4  # the prose the lead writes, and nothing invented in its place


def test_ctrl_c_keeps_finished_models_and_the_same_command_continues(actors: Path, tmp_path: Path) -> None:
    out = tmp_path / "t1"
    config = ReproduceConfig("table1", out, use_shipped=True, actors_dir=actors, pipeline="env", trials=2, jobs=1,
                             time_limit_s=5.0)

    class CtrlCOnSecondModel(EnvTrialRunner):
        def __call__(self, spec: EnvTrialSpec) -> dict[str, Any]:
            if spec.bundle_path.endswith("w_smooth.snakefly") and not spec.bundle_path.endswith("wo_smooth.snakefly"):
                os.kill(os.getpid(), signal.SIGINT)  # a real Ctrl-C: Python raises KeyboardInterrupt in this thread
            return super().__call__(spec)

    first = reproduce(config, progress=False, runner=CtrlCOnSecondModel())
    assert first.interrupted
    results = json.loads((out / "results.json").read_text())
    assert results["status"] == "interrupted"
    assert results["models"]["wo_smooth"]["status"] == "evaluated"
    assert results["models"]["w_smooth"]["status"] == "interrupted"
    assert not (out / "eval" / "w_smooth" / "reproduce.json").exists()
    text = (out / "results.md").read_text()
    assert "**Incomplete (interrupted):**" in text and "| TS1 | W_smooth | interrupted |" in text
    marker = out / "eval" / "wo_smooth" / "reproduce.json"
    finished_at = marker.stat().st_mtime_ns

    second = reproduce(config, progress=False)
    assert not second.interrupted and second.results["status"] == "complete"
    assert marker.stat().st_mtime_ns == finished_at  # the finished model was reused, not flown again
    check_tables_against_csvs(out, ("table1",))
    # The same --out with other trial settings is refused instead of mixing trials.
    with pytest.raises(UserInputError, match="trials_per_scene 2 -> 3"):
        reproduce(ReproduceConfig("table1", out, use_shipped=True, actors_dir=actors, pipeline="env", trials=3,
                                     jobs=1, time_limit_s=5.0), progress=False)


def test_training_path_trains_each_model_with_its_config(tmp_path: Path) -> None:
    shared = tmp_path / "small.yaml"
    shared.write_text("ddpg: {buffer_size: 500, learning_starts: 40, batch_size: 8}\n")
    own = tmp_path / "w_smooth.yaml"
    own.write_text("rewards: {r_goal: 80.0}\n")
    out = tmp_path / "trained"
    argv = ["reproduce", "table1", "--out", str(out), "--steps", "60", "--train-seed", "3", "--config", str(shared),
            "--config", f"w_smooth={own}", "--pipeline", "env", "--trials", "1", "--jobs", "1", "--time-limit-s", "3"]
    assert main(argv) == 0
    for model, r_goal in (("wo_smooth", 50.0), ("w_smooth", 80.0)):
        run = json.loads((out / "runs" / model / "config.json").read_text())["sections"]
        assert run["train"]["variant"] == model and run["train"]["steps"] == 60 and run["train"]["seed"] == 3
        assert run["ddpg"]["buffer_size"] == 500 and run["rewards"]["r_goal"] == r_goal
        assert (out / "runs" / model / "actor.snakefly").is_file()
    results = json.loads((out / "results.json").read_text())
    facts = results["models"]["w_smooth"]["facts"]
    assert facts["source"] == "trained" and facts["train_steps"] == 60 and facts["variant"] == "w_smooth"
    check_tables_against_csvs(out, ("table1",))
    assert f"--steps 60 --train-seed 3 --config {shared} --config w_smooth={own}" in (out / "results.md").read_text()


def test_full_pipeline_one_trial_per_scene(actors: Path, tmp_path: Path) -> None:
    out = tmp_path / "full"
    argv = ["reproduce", "table1", "--out", str(out), "--use-shipped", "--actors-dir", str(actors), "--trials", "1",
            "--jobs", "2", "--time-limit-s", "5"]
    assert main(argv) == 0
    results = json.loads((out / "results.json").read_text())
    assert results["settings"]["pipeline"] == "full" and results["status"] == "complete"
    for model in ("wo_smooth", "w_smooth"):
        rows = csv_rows(out, model)
        assert [r["mission"] for r in rows] == ["ts1", "ts2", "ts3"]
        assert all(r["log_dir"] and Path(r["log_dir"]).is_dir() for r in rows)  # real flights, with their logs
        assert all(r["outcome"] not in ("hung", "failed") for r in rows), [(r["outcome"], r["reason"]) for r in rows]
    check_tables_against_csvs(out, ("table1",))
    assert "SITL + MAVLink + bridge" in (out / "results.md").read_text()
