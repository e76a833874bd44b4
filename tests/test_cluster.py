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
import io
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml
from bundles import write_constant_bundle, write_open_mission
from ray_cluster import LocalRayCluster, local_ray_cluster
from test_train_cli import SMOKE_OPTIONS

from lab.cluster import EXTRA_HINT, Interrupted, LocalExecutor, RayExecutor, executor_for, import_ray
from lab.evaluate_full import CSV_NAME, evaluate_full
from lab.reproduce.plan import TRAIN_MARKER, ReproduceConfig
from lab.reproduce.run import reproduce
from lab.reproduce.trials import EnvTrialSpec, run_env_trials
from lab.sweep import CHOICE_RULE, SWEEP_JSON, TrainRunJob, choose, parse_seeds, sweep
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


def _smoke_overrides() -> dict[str, object]:
    """The CI smoke run's training settings, parsed as `snakefly train` parses them."""
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    return run_overrides(parser.parse_args(["train", "--out", "unused", "--mission", "train", *SMOKE_OPTIONS]))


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
    overrides = _smoke_overrides()
    del overrides["train.seed"]  # the sweep sets each run's seed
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


def test_a_node_copy_is_known_by_its_content(tmp_path: Path) -> None:
    import hashlib

    from lab.cluster import NODE_CACHE_DIR, is_node_copy

    mission = tmp_path / "mission.yaml"
    mission.write_text("name: m\n", encoding="utf-8")
    sha = hashlib.sha256(mission.read_bytes()).hexdigest()
    assert is_node_copy(f"/tmp/{NODE_CACHE_DIR}/{sha}/mission.yaml", str(mission))
    assert not is_node_copy(f"/tmp/{NODE_CACHE_DIR}/{'0' * 64}/mission.yaml", str(mission))  # other bytes
    assert not is_node_copy(f"/tmp/elsewhere/{sha}/mission.yaml", str(mission))
    assert not is_node_copy("train", "train")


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


def _smoke_reproduce(tmp_path: Path, **settings: object) -> ReproduceConfig:
    """Table I's two models trained at the CI smoke size (a --config file with its settings), one env trial each."""
    sections: dict[str, dict[str, object]] = {}
    for key, value in _smoke_overrides().items():
        section, _, name = key.partition(".")
        if key not in ("train.seed", "train.steps", "train.mission"):
            sections.setdefault(section, {})[name] = value
    smoke = tmp_path / "smoke.yaml"
    smoke.write_text(yaml.safe_dump(sections), encoding="utf-8")
    return ReproduceConfig("table1", tmp_path / "t1", steps=300, train_seed=3, config_all=smoke, pipeline="env",
                           trials=1, time_limit_s=3.0, **settings)  # type: ignore[arg-type]


def _trained_here(*args: object, **kwargs: object) -> None:
    raise AssertionError("a model was trained in the driver process, not as a task of the executor")


def test_reproduce_trains_its_models_in_parallel_worker_processes_here(tmp_path: Path,
                                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    from rich.console import Console

    from lab.reproduce.actors import run_configs, train_models
    from lab.reproduce.plan import canonical_command, plan_models
    from policy import train as tr

    monkeypatch.setattr(tr, "train", _trained_here)  # the worker processes import their own policy.train
    config = _smoke_reproduce(tmp_path, jobs=2)
    entries = plan_models(config)
    text = io.StringIO()
    interrupted = train_models(entries, run_configs(config, entries), config, canonical_command(config),
                               Console(file=text, width=200), progress=False)
    assert not interrupted
    assert "training 2 models on 2 worker processes on this machine" in text.getvalue(), text.getvalue()
    for e in entries:
        run = tmp_path / "t1" / "runs" / e.name
        assert e.status == "pending" and e.bundle == run / "actor.snakefly" and e.facts["source"] == "trained"
        assert (run / TRAIN_MARKER).is_file() and (run / "train.log").stat().st_size > 0
        assert int(_csv(run / "progress.csv")[-1]["step"]) == 300
    # Again: both runs are reused, nothing is trained.
    again = plan_models(config)
    assert not train_models(again, run_configs(config, again), config, canonical_command(config),
                            Console(file=io.StringIO()), progress=False)
    assert all(e.bundle is not None for e in again)


class _RecordingRayExecutor(RayExecutor):
    """A RayExecutor that notes every job it runs and the tasks' labels."""

    def __init__(self, address: str) -> None:
        super().__init__(address)
        self.calls: list[tuple[str, list[str]]] = []

    def map(self, job, specs, on_result=None):  # type: ignore[no-untyped-def]
        self.calls.append((type(job).__name__, [job.label(spec) for spec in specs]))
        return super().map(job, specs, on_result)


def test_reproduce_trains_its_models_as_tasks_on_the_cluster(cluster: LocalRayCluster, tmp_path: Path,
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    from policy import train as tr

    monkeypatch.setattr(tr, "train", _trained_here)  # the workers import their own policy.train
    config = _smoke_reproduce(tmp_path, cluster=cluster.address)
    executor = _RecordingRayExecutor(cluster.address)
    result = reproduce(config, progress=False, executor=executor)
    assert not result.interrupted and result.results["status"] == "complete", result.results["models"]
    # Both models' trainings went to the cluster as one batch of tasks (in parallel, a CPU each), before the trials.
    assert executor.calls[0][0] == TrainRunJob.__name__ and sorted(executor.calls[0][1]) == ["w_smooth", "wo_smooth"]
    assert all(name != TrainRunJob.__name__ for name, _labels in executor.calls[1:])
    for model in ("w_smooth", "wo_smooth"):
        run = tmp_path / "t1" / "runs" / model  # came back from the worker to where a local run writes it
        for name in ("config.json", "progress.csv", "checkpoints/latest.pt", "actor.snakefly", "train.log",
                     TRAIN_MARKER):
            assert (run / name).is_file(), (run, name)
        train = json.loads((run / "config.json").read_text())["sections"]["train"]
        assert train["variant"] == model and train["seed"] == 3 and train["steps"] == 300
        assert int(_csv(run / "progress.csv")[-1]["step"]) == 300
        facts = result.results["models"][model]["facts"]
        assert facts["source"] == "trained" and facts["train_steps"] == 300
    assert f"trainings and trials on the Ray cluster {cluster.address}" in result.markdown_path.read_text()
    # The same command again reuses both trainings (and evaluations): no training task.
    executor.calls.clear()
    again = reproduce(config, progress=False, executor=executor)
    assert again.results["status"] == "complete"
    assert all(name != TrainRunJob.__name__ for name, _labels in executor.calls)


def test_ray_tasks_queued_on_a_busy_cluster_are_not_hung(cluster: LocalRayCluster, tmp_path: Path) -> None:
    import cluster_naps
    from cluster_naps import NapJob, hold_cpu

    ray = import_ray()
    executor = RayExecutor(cluster.address, kill_grace_s=2.0)
    ray.cloudpickle.register_pickle_by_value(cluster_naps)  # the workers cannot import the tests' modules
    try:
        # Another user's work takes both CPUs for 8 s: the first tasks wait that long before they start.
        hold = ray.remote(num_cpus=1, max_retries=0)(hold_cpu)
        held = [hold.remote(str(tmp_path / f"held_{k}"), 8.0) for k in range(2)]
        deadline = time.monotonic() + 120.0
        while not all((tmp_path / f"held_{k}").is_file() for k in range(2)):
            assert time.monotonic() < deadline, "the cluster's CPUs were not taken"
            time.sleep(0.1)
        # Each task runs as long as its own limit (2 s, then 2 s of grace), the first one far past it.
        specs = [(60.0, 0)] + [(2.0, n) for n in range(1, 5)]
        rows = executor.map(NapJob(limit_s=2.0), specs)
        ray.get(held)
    finally:
        ray.cloudpickle.unregister_pickle_by_value(cluster_naps)
    assert [r["outcome"] for r in rows] == ["hung"] + ["done"] * 4, rows
    # The hung one was stopped 2 s + 2 s after it started, not after it was submitted (8 s earlier).
    assert 4.0 <= rows[0]["wall_s"] < 7.5, rows[0]
    assert "2 s + 2 s" in rows[0]["reason"]


def test_local_workers_slow_to_start_do_not_make_tasks_hung() -> None:
    from cluster_naps import NapJob

    # Every worker takes 3 s to start (to unpickle its job); each task runs as long as its limit (1.5 s).
    executor = LocalExecutor(2, kill_grace_s=1.0)
    rows = executor.map(NapJob(limit_s=1.5, start_delay_s=3.0), [(1.5, n) for n in range(4)] + [(60.0, 4)])
    assert [r["outcome"] for r in rows] == ["done"] * 4 + ["hung"], rows
    # The real hang is still found, 1.5 s + 1 s after the task started (its worker's start-up not counted).
    assert 2.5 <= rows[4]["wall_s"] < 4.0 and "1.5 s + 1 s" in rows[4]["reason"], rows[4]
