"""The run of `snakefly reproduce`: obtain every model's actor, evaluate it, write results.json and results.md.

Every setting is checked, every shipped actor resolved, every training config built and every run folder
checked before the first trial or training step. The models' trainings (without --use-shipped) then run in
parallel on the executor, as `snakefly sweep` runs its seeds (worker processes here, or Ray tasks with
--cluster); then the models are evaluated one by one (or reused), and the results are rewritten after each, so
Ctrl-C keeps what is finished: every running training stops cleanly (its checkpoint is kept), an evaluation in
flight is dropped, and the tables hold the finished models. Running the same command again resumes.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import platform
import subprocess
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lab.cluster import Executor, RayExecutor, cluster_address, executor_for
from lab.reproduce.actors import resolve_shipped, run_configs, train_models
from lab.reproduce.paper import MODEL_TITLES, SCENES
from lab.reproduce.plan import (
    EVAL_DIR,
    RESULTS_JSON,
    RESULTS_MD,
    TRIALS_CSV,
    ModelEntry,
    ReproduceConfig,
    canonical_command,
    plan_models,
)
from lab.reproduce.tables import build_tables, results_markdown
from lab.reproduce.trials import EnvTrialRunner, evaluate_model
from sim.machine import describe_machine
from sim.version import snakefly_version

RESULTS_FORMAT = "snakefly-reproduce"
"""results.json's `format`."""
RESULTS_FORMAT_VERSION = 1
"""results.json's `version`: raised when its layout changes."""
VERSIONED_PACKAGES = ("numpy", "scipy", "numba", "jsbsim", "pymavlink", "onnxruntime", "gymnasium", "torch")
"""The installed packages whose versions results.json records: the ones the numbers depend on."""


def versions() -> dict[str, str]:
    """Versions of snakefly, Python and the packages the numbers depend on (installed ones; nothing imported)."""
    from importlib import metadata

    out = {"snakefly": snakefly_version(), "python": platform.python_version()}
    for package in VERSIONED_PACKAGES:
        try:
            out[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            continue
    commit = git_commit()
    if commit:
        out["git"] = commit
    return out


def git_commit() -> str | None:
    """The checkout's commit (12 digits, '(modified)' when tracked files changed), or None outside a checkout."""
    root = Path(__file__).resolve().parents[2]
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "--short=12", "HEAD"], capture_output=True,
                              text=True, timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None  # not a git checkout (an installed package): the snakefly version says it
    return head + (" (modified)" if dirty else "") if head else None

@dataclass
class ReproduceResult:
    """What `reproduce` did: the results' files, each model's state, and whether it ran to the end."""

    out_dir: Path
    """The output directory (--out)."""
    results: dict[str, Any]
    """results.json's object, as written."""
    entries: list[ModelEntry]
    """Every evaluated model, with its final status."""
    interrupted: bool
    """Ctrl-C (or a stopped training) ended the run before every model was done."""

    @property
    def markdown_path(self) -> Path:
        """results.md."""
        return self.out_dir / RESULTS_MD

    @property
    def json_path(self) -> Path:
        """results.json."""
        return self.out_dir / RESULTS_JSON


def collect_results(config: ReproduceConfig, entries: Sequence[ModelEntry], command: Sequence[str],
                    raw_argv: Sequence[str], started: float, date: str, machine: str,
                    cluster: str | None = None) -> dict[str, Any]:
    """results.json's object."""
    statuses = {e.status for e in entries}
    status = "complete" if statuses <= {"evaluated"} else \
        "interrupted" if statuses & {"interrupted", "not_run", "pending"} else \
        "failed" if "failed" in statuses else "missing actors"
    return {
        "format": RESULTS_FORMAT, "version": RESULTS_FORMAT_VERSION, "status": status, "date": date,
        "command": list(command), "argv": list(raw_argv), "machine": machine, "versions": versions(),
        "wall_s": time.monotonic() - started,
        "settings": {"table": config.table, "pipeline": config.pipeline, "trials_per_scene": config.trials,
                     "seed": config.seed, "trial_seeds": "seed + i for trial i of each scene",
                     "scenes": list(SCENES), "time_limit_s": config.time_limit_s,
                     "trial_timeout_s": config.trial_timeout_s if config.pipeline == "full" else None,
                     "jobs": config.workers, "cluster": cluster, "use_shipped": config.use_shipped,
                     "actors_dir": str(config.actors) if config.use_shipped else None,
                     "steps": config.steps, "train_seed": config.train_seed,
                     "config_all": str(config.config_all) if config.config_all else None,
                     "config_per_model": {n: str(p) for n, p in config.config_per_model}},
        "models": {e.name: {"fills": list(e.fills), "status": e.status, "note": e.note, "facts": e.facts,
                            "trials_csv": (str(Path(EVAL_DIR) / e.name / TRIALS_CSV) if e.rows is not None else None)}
                   for e in entries},
        "tables": build_tables(config, entries),
    }


def write_results(out_dir: Path, results: Mapping[str, Any]) -> None:
    """results.json and results.md, each replaced whole (a crash mid-write keeps the previous one)."""
    for name, text in ((RESULTS_JSON, json.dumps(results, indent=2) + "\n"), (RESULTS_MD, results_markdown(results))):
        tmp = out_dir / f"{name}.tmp"
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, out_dir / name)


def reproduce(config: ReproduceConfig, raw_argv: Sequence[str] = (), console: Any = None, progress: bool = True,
              runner: EnvTrialRunner | None = None, executor: Executor | None = None) -> ReproduceResult:
    """Obtain (train or take shipped) and evaluate every model of the chosen tables; write the results.

    Every setting is checked, every shipped actor resolved and every training config built before the
    first trial or training step. A KeyboardInterrupt (Ctrl-C) ends the run with what is finished.
    executor: where the trainings and the trials run (default: `config.cluster`'s Ray cluster, else worker
    processes here).
    """
    from rich.console import Console

    console = console if console is not None else Console(stderr=True)
    config.check()
    entries = plan_models(config)
    if config.use_shipped:
        resolve_shipped(config, entries)
        runs: dict[str, tuple[Any, dict[str, Any]]] = {}
    else:
        runs = run_configs(config, entries)
    # A cluster is connected to once, before anything runs (a wrong address is found first).
    if executor is None and cluster_address(config.cluster) is not None:
        executor = executor_for(config.cluster, config.jobs)
    config.out_dir.mkdir(parents=True, exist_ok=True)
    command = canonical_command(config)
    started, date, machine = time.monotonic(), dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC"), \
        describe_machine()

    def save() -> dict[str, Any]:
        results = collect_results(config, entries, command, raw_argv, started, date, machine,
                                  executor.description if isinstance(executor, RayExecutor) else None)
        write_results(config.out_dir, results)
        return results

    interrupted = False
    todo = [e for e in entries if e.status == "pending"]
    if not config.use_shipped and todo:
        console.print(f"[bold]training[/bold] {', '.join(e.name for e in todo)}")
        try:
            interrupted = train_models(todo, runs, config, command, console, progress, executor)
        except KeyboardInterrupt:  # outside the trainings themselves (they stop cleanly and return)
            interrupted = True
        save()
    todo = [e for e in todo if e.status == "pending"]  # not a failed training
    for i, e in enumerate(todo, 1):
        if interrupted:
            break
        console.print(f"[bold][{i}/{len(todo)}] {e.name}[/bold] ({', '.join(MODEL_TITLES[f] for f in e.fills)})")
        try:
            evaluate_model(e, config, console, progress, runner, executor)
        except KeyboardInterrupt:
            e.status, e.note = "interrupted", e.note or "stopped by Ctrl-C"
            interrupted = True
            break
        save()
    for e in entries:
        if e.status == "pending":
            e.status = "not_run"
    results = save()
    if interrupted:
        console.print(f"[yellow]interrupted[/yellow]: the tables in {config.out_dir / RESULTS_MD} hold the models "
                      f"finished so far; run the same command again to continue")
    return ReproduceResult(config.out_dir, results, entries, interrupted)
