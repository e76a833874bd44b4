"""Scale-out on Ray (lab/cluster.py): a real local Ray cluster, started and stopped by this module, runs the same
trials as the local worker processes and finds the same rows.

The cluster is one head on this machine with 2 CPUs (tests/ray_cluster.py), up for the whole module; the code
reaches its workers as the runtime environment's py_modules, the bundle and mission of each trial through the
object store, and the trials' log directories come back as archives, exactly as on a cluster of other machines.
The full pipeline is repeatable under lockstep (the SITL reads its client's messages at lockstep boundaries only,
the bridge holds its lockstep answer while a command awaits its ACK and sends OFFBOARD only after a newer vehicle
message), so its rows match too, every column but the wall time and the log directory.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from bundles import write_constant_bundle, write_open_mission
from ray_cluster import LocalRayCluster, local_ray_cluster
from test_train_cli import SMOKE_OPTIONS

from lab.cluster import EXTRA_HINT, Interrupted, LocalExecutor, RayExecutor, executor_for
from lab.evaluate_full import CSV_NAME, evaluate_full
from lab.reproduce.trials import EnvTrialSpec, run_env_trials
from lab.sweep import CHOICE_RULE, SWEEP_JSON, choose, parse_seeds, sweep
from policy.cli import register, run_overrides
from policy.shipped import resolve_actor
from sim.errors import UserInputError
from sim.world.trials import trial_seed

ROOT = Path(__file__).resolve().parent.parent
UNREPEATABLE = ("wall_s", "log_dir")
"""Columns that differ between any two runs: the wall clock, and where the logs went."""


@pytest.fixture(scope="module")
def cluster(tmp_path_factory: pytest.TempPathFactory) -> LocalRayCluster:
    pytest.importorskip("ray")  # the [cluster] extra ([test] brings it)
    with local_ray_cluster(tmp_path_factory.mktemp("ray"), cpus=2) as running:
        yield running
    assert not running.session_processes(), "a Ray process outlived the cluster"


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    work = tmp_path_factory.mktemp("cluster_flights")
    return work, write_open_mission(work), write_constant_bundle(work / "forward.snakefly", (0.75, 0.0))


def _repeatable(rows: list[dict[str, str]]) -> list[dict[str, str]]:
    return [{k: v for k, v in r.items() if k not in UNREPEATABLE} for r in rows]


def _csv(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def test_full_and_env_trials_on_the_cluster_equal_the_local_ones(cluster: LocalRayCluster,
                                                                 flight: tuple[Path, Path, Path]) -> None:
    work, mission, bundle = flight
    here = evaluate_full(bundle, [str(mission)], trials=4, seed=20, workers=2, out_dir=work / "local", progress=False)
    there = evaluate_full(bundle, [str(mission)], trials=4, seed=20, out_dir=work / "ray", progress=False,
                          cluster=cluster.address)
    assert there.where.startswith(f"Ray cluster {cluster.address}") and "2 CPUs" in there.where
    local_rows, ray_rows = _csv(work / "local" / CSV_NAME), _csv(work / "ray" / CSV_NAME)
    assert [r["outcome"] for r in ray_rows] == ["arrived"] * 4, [(r["outcome"], r["reason"]) for r in ray_rows]
    assert _repeatable(ray_rows) == _repeatable(local_rows)
    assert here.pooled == there.pooled
    # Each trial's logs came back from the worker to where a local run writes them.
    for row in ray_rows:
        log_dir = Path(row["log_dir"])
        assert log_dir.parent == work / "ray" / "trials" and (log_dir / "flight.tlog").stat().st_size > 0
        assert (log_dir / "summary.json").is_file() and list(log_dir.glob("*.csv"))

    actor = str(resolve_actor("w_smooth").resolve())
    specs = [EnvTrialSpec(scene, i, trial_seed(5, i), actor, 20.0) for scene in ("ts1", "ts2") for i in range(10)]
    env_local = run_env_trials(specs, 2, lambda row: None)
    env_ray = run_env_trials(specs, 2, lambda row: None, executor=executor_for(cluster.address))
    assert len(env_ray) == 20
    assert _repeatable(env_ray) == _repeatable(env_local)


def test_env_evaluate_command_on_the_cluster_prints_the_local_figures(cluster: LocalRayCluster,
                                                                      tmp_path: Path) -> None:
    command = [sys.executable, "-m", "snakefly", "evaluate", "--policy", "w_smooth", "--mission", "ts1", "ts2",
               "--trials", "3", "--seed", "4", "--json"]
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    here = subprocess.run(command, capture_output=True, text=True, cwd=ROOT, env=env, timeout=300)
    there = subprocess.run([*command, "--cluster", cluster.address], capture_output=True, text=True, cwd=ROOT,
                           env=env, timeout=300)
    assert here.returncode == 0 and there.returncode == 0, there.stderr[-2000:]
    assert json.loads(there.stdout) == json.loads(here.stdout)
    # RAY_ADDRESS alone sends the trials there as well.
    by_env = subprocess.run(command, capture_output=True, text=True, cwd=ROOT,
                            env={**env, "RAY_ADDRESS": cluster.address}, timeout=300)
    assert by_env.returncode == 0 and json.loads(by_env.stdout) == json.loads(here.stdout)


def test_a_worker_killed_mid_trial_costs_one_try(cluster: LocalRayCluster, flight: tuple[Path, Path, Path]) -> None:
    work, mission, bundle = flight
    executor = RayExecutor(cluster.address)
    killed: list[int] = []

    def kill_one_worker() -> None:  # the first Ray worker seen flying a trial, a few seconds into it
        deadline = time.monotonic() + 120.0
        while time.monotonic() < deadline and not killed:
            busy = cluster.worker_processes("_ray_task")
            if busy:
                time.sleep(2.0)
                if busy[0] in cluster.worker_processes("_ray_task"):
                    os.kill(busy[0], signal.SIGKILL)
                    killed.append(busy[0])
                    return
            time.sleep(0.1)

    killer = threading.Thread(target=kill_one_worker, daemon=True)
    killer.start()
    evaluation = evaluate_full(bundle, [str(mission)], trials=2, seed=20, out_dir=work / "killed", progress=False,
                               executor=executor)
    killer.join(5.0)
    assert killed, "no Ray worker was seen running a trial"
    assert len(executor.retried) == 1 and executor.retried[0].rpartition("(seed ")[2] in ("20)", "21)"), \
        executor.retried
    rows = _csv(work / "killed" / CSV_NAME)
    assert [r["outcome"] for r in rows] == ["arrived", "arrived"], [(r["outcome"], r["reason"]) for r in rows]
    # The retried trial flew from the start again: the same row as the local run's (first two trials, seed 20).
    assert _repeatable(rows) == _repeatable(_csv(work / "local" / CSV_NAME))[:2]
    assert evaluation.retried == tuple(executor.retried)
    assert "Run again after their worker died" in evaluation.markdown_path.read_text()


def test_four_seed_sweep_of_the_smoke_size_locally_and_on_the_cluster(cluster: LocalRayCluster,
                                                                      tmp_path: Path) -> None:
    parser = argparse.ArgumentParser()  # the smoke run's train options, parsed as `snakefly train` parses them
    register(parser.add_subparsers())
    options = list(SMOKE_OPTIONS)
    del options[options.index("--seed"):options.index("--seed") + 2]  # the sweep sets each run's seed
    overrides = run_overrides(parser.parse_args(["train", "--out", "unused", "--mission", "train", *options]))
    seeds = parse_seeds("0-3")
    here = sweep(seeds, tmp_path / "local", overrides, validation_trials=2, workers=2, progress=False)
    there = sweep(seeds, tmp_path / "ray", overrides, validation_trials=2, cluster=cluster.address, progress=False)
    for result in (here, there):
        assert [r["seed"] for r in result.rows] == seeds
        assert [r["status"] for r in result.rows] == ["validated"] * 4, result.rows
        assert result.chosen == choose(result.rows)
        text = result.markdown_path.read_text()
        assert CHOICE_RULE in text and f"Chosen: seed {result.chosen}" in text
        assert (result.out_dir / "actor.snakefly").is_file()
        for seed in seeds:
            run = result.out_dir / f"seed_{seed}"
            for name in ("config.json", "progress.csv", "checkpoints/latest.pt", "actor.snakefly", "validation.json"):
                assert (run / name).is_file(), (run, name)
            assert json.loads((run / "config.json").read_text())["sections"]["train"]["seed"] == seed
        assert json.loads((result.out_dir / SWEEP_JSON).read_text())["chosen"] == result.chosen
    assert isinstance(executor_for(None, 2), LocalExecutor)
    # Seeded training and seeded validation: the cluster's runs are the local runs.
    assert [r["validation"] for r in there.rows] == [r["validation"] for r in here.rows]
    assert [r["best_score"] for r in there.rows] == [r["best_score"] for r in here.rows]
    # The same command again reuses every validated seed.
    again = sweep(seeds, tmp_path / "ray", overrides, validation_trials=2, cluster=cluster.address, progress=False)
    assert all("reused" in r["note"] for r in again.rows) and again.chosen == there.chosen


def test_local_workers_retry_a_dead_worker_once_and_report_the_rest(tmp_path: Path) -> None:
    from cluster_jobs import SquareJob

    executor = LocalExecutor(2, kill_grace_s=1.0)
    specs = [("ok", 1), (f"die_once:{tmp_path}", 2), ("die", 3), ("hang", 4), ("ok", 5)]
    seen: list[int] = []
    rows = executor.map(SquareJob(), specs, lambda i, row: seen.append(i))
    assert [r["outcome"] for r in rows] == ["done", "done", "failed", "hung", "done"]
    assert [r["square"] for r in rows] == [1, 4, None, None, 25] and sorted(seen) == [0, 1, 2, 3, 4]
    assert "died on both tries" in rows[2]["reason"] and "1 s + 1 s" in rows[3]["reason"]
    assert sorted(executor.retried) == ["task 2", "task 3"]  # each dead worker's task ran once more; 3 died again

    def ctrl_c(i: int, row: dict[str, object]) -> None:  # Ctrl-C as the first result comes in
        raise KeyboardInterrupt

    with pytest.raises(Interrupted) as stop:
        executor.map(SquareJob(), [("ok", n) for n in range(6)], ctrl_c)
    assert stop.value.results and all(r["square"] == i * i for i, r in stop.value.results.items())


def test_seed_lists_and_bad_addresses() -> None:
    assert parse_seeds("0-3") == [0, 1, 2, 3] and parse_seeds("1-2,7,2") == [1, 2, 7]
    for bad in ("", "3-1", "a", "-2"):
        with pytest.raises(UserInputError, match="--seeds"):
            parse_seeds(bad)
    with pytest.raises(UserInputError, match="no Ray cluster answers"):
        executor_for("127.0.0.1:9")


_BLOCK_RAY = '''\
import sys


class _Blocker:
    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] == "ray":
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return None


sys.meta_path.insert(0, _Blocker())
'''


def test_without_the_cluster_extra_a_cluster_is_refused_in_one_line(tmp_path: Path,
                                                                     flight: tuple[Path, Path, Path]) -> None:
    (tmp_path / "sitecustomize.py").write_text(_BLOCK_RAY, encoding="utf-8")
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    env["PYTHONPATH"] = os.pathsep.join((str(tmp_path), str(ROOT)))
    _work, mission, bundle = flight
    for args in (["evaluate", "--policy", str(bundle), "--mission", str(mission), "--trials", "1", "--pipeline",
                  "full", "--cluster", "127.0.0.1:9"],
                 ["evaluate", "--policy", "w_smooth", "--mission", "ts1", "--trials", "1", "--cluster", "127.0.0.1:9"]):
        done = subprocess.run([sys.executable, "-m", "snakefly", *args], capture_output=True, text=True, cwd=tmp_path,
                              env=env, timeout=120)
        assert done.returncode == 2, done.stderr[-2000:]
        assert EXTRA_HINT in done.stderr and len(done.stderr.strip().splitlines()) == 1, done.stderr
    # Without a cluster the same install runs here, as before.
    done = subprocess.run([sys.executable, "-m", "snakefly", "evaluate", "--policy", "w_smooth", "--mission", "ts1",
                           "--trials", "1", "--json"], capture_output=True, text=True, cwd=tmp_path, env=env,
                          timeout=120)
    assert done.returncode == 0 and json.loads(done.stdout)["trials"] == 1
