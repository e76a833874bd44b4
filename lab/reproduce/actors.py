"""Where each model's actor comes from: a shipped bundle checked against its model, or a training run.

A shipped actor is `actors_dir/NAME.snakefly`; its manifest must match the model (depth mode, target
encoding, training variant). A trained actor is the `snakefly train` run in `OUT/runs/<model>/`: a
finished run with the same settings is reused, an interrupted one resumes from its checkpoint, and every
run's config is built and checked before the first training starts. The runs train in parallel on
`lab.cluster`'s executor (worker processes here, or Ray tasks with --cluster), through the machinery of
`snakefly sweep` (`lab.sweep.run_trainings`).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from lab.reproduce.plan import TRAIN_MARKER, ModelEntry, ReproduceConfig, display_path, shipped_path
from sim.errors import UserInputError


def file_sha256(path: Path) -> str:
    """The sha256 of a file's bytes, in hex."""
    return hashlib.sha256(path.read_bytes()).hexdigest()


def bundle_facts(path: Path, name: str) -> dict[str, Any]:
    """A bundle's facts for the tables (file, sha256, its training); UserInputError if it is not model `name`."""
    from policy.bundle import ActorBundle
    from policy.config import PAPER_VARIANTS

    bundle = ActorBundle.load(path)
    want = PAPER_VARIANTS[name]
    training = bundle.manifest.get("training", {}) or {}
    variant = training.get("variant")
    problems = []
    if bundle.depth_mode != want.depth_mode:
        problems.append(f"depth mode {bundle.depth_mode!r} (model {name} uses {want.depth_mode!r})")
    if bundle.target_encoding != want.target_encoding:
        problems.append(f"target encoding {bundle.target_encoding!r} (model {name} uses {want.target_encoding!r})")
    if variant is not None and PAPER_VARIANTS.get(variant) != want:
        problems.append(f"training variant {variant!r} (not {name}'s reward config)")
    if problems:
        raise UserInputError(f"actor {path}: not a {name} model: {'; '.join(problems)}; put the {name} actor there "
                             f"(`snakefly train --variant {name} ...`)")
    reports = (training.get("evaluation") or {}).get("reports") or {}
    return {"bundle": str(path), "sha256": file_sha256(path), "untrained": bool(training.get("untrained", False)),
            "variant": variant, "mission": training.get("mission"), "checkpoint": training.get("checkpoint"),
            "env_steps": training.get("env_steps"), "seed": training.get("seed"),
            # Older bundles lack selected_on: they were chosen on every mission they evaluated.
            "selected_on": (list(training.get("selected_on") or sorted(reports))
                            if training.get("checkpoint") == "best" else []),
            "command": training.get("command")}


def resolve_shipped(config: ReproduceConfig, entries: Sequence[ModelEntry]) -> None:
    """Fill each entry's bundle from the shipped actors; missing ones: an error, or 'missing' rows."""
    missing = [e for e in entries if not shipped_path(config, e.name).is_file()]
    if missing and not config.allow_missing:
        how = "; ".join(f"{e.name}: `snakefly train --variant {e.name} --mission train --out runs/{e.name}` then "
                        f"copy runs/{e.name}/actor.snakefly to {shipped_path(config, e.name)}" for e in missing)
        names = ", ".join(e.name + (f" (standing for {', '.join(f for f in e.fills if f != e.name)})"
                                    if e.fills != [e.name] else "") for e in missing)
        raise UserInputError(f"--use-shipped: no shipped actor {names} in "
                             f"{config.actors}. Train it ({how}), or run without --use-shipped to train every model "
                             f"here, or add --allow-missing to report it as a missing row")
    for e in entries:
        path = shipped_path(config, e.name)
        if path.is_file():
            e.bundle = path
            e.facts = {"source": "shipped", **bundle_facts(path, e.name)}
        else:
            e.status, e.note = "missing", f"no shipped actor {display_path(str(path))}"
            e.facts = {"source": "shipped", "bundle": str(path)}


def run_configs(config: ReproduceConfig, entries: Sequence[ModelEntry]) -> dict[str, tuple[Any, dict[str, Any]]]:
    """Each model's `policy.run_config.RunConfig` and its overrides, all checked before any training starts."""
    from lab.sweep import absolute_paths

    try:
        from policy import run_config as rc  # it holds DDPGConfig, beside torch
    except ImportError as exc:
        raise UserInputError(f"training needs the training extra ({exc}); install it with pip install "
                             f"'snakefly[train]', or evaluate the shipped actors with --use-shipped") from None
    shared = rc.read_config_file(config.config_all) if config.config_all is not None else {}
    per_model = {name: path for name, path in config.config_per_model}
    out: dict[str, tuple[Any, dict[str, Any]]] = {}
    for e in entries:
        overrides = dict(shared)
        files = [(config.config_all, shared)] if config.config_all is not None else []
        if e.name in per_model:
            own = rc.read_config_file(per_model[e.name])
            overrides.update(own)
            files.append((per_model[e.name], own))
        for path, values in files:
            if "train.variant" in values and values["train.variant"] != e.name:
                raise UserInputError(f"config file {path}: train.variant = {values['train.variant']!r}, but this run "
                                     f"trains {e.name}; drop train.variant (reproduce sets it for each model)")
        overrides["train.variant"] = e.name
        if config.steps is not None:
            overrides["train.steps"] = config.steps
        if config.train_seed is not None:
            overrides["train.seed"] = config.train_seed
        overrides = absolute_paths(overrides)  # the runs may train on a cluster's workers
        out[e.name] = (rc.RunConfig.build(overrides, source=f"reproduce: the settings of {e.name}"), overrides)
    return out


def _as_recorded(run_dir: Path, overrides: Mapping[str, Any]) -> dict[str, Any]:
    """The settings with each file path that the run's config.json holds as a cluster node's copy of the same file
    (the run trained there) replaced by that copy's path, so that resuming compares like with like."""
    from lab.cluster import is_node_copy
    from policy import run_config as rc

    recorded = rc.load_run_config(run_dir).as_dict()

    def same(value: Any, have: Any) -> Any:
        return have if isinstance(value, str) and isinstance(have, str) and is_node_copy(have, value) else value

    out: dict[str, Any] = {}
    for key, value in overrides.items():
        section, _, name = key.partition(".")
        have = recorded.get(section, {}).get(name)
        if isinstance(value, tuple) and isinstance(have, list | tuple) and len(have) == len(value):
            out[key] = tuple(same(v, h) for v, h in zip(value, have, strict=True))
        else:
            out[key] = same(value, have)
    return out


def plan_training(entry: ModelEntry, run: Any, overrides: Mapping[str, Any], out_dir: Path, command: Sequence[str],
                  console: Any) -> Any:
    """The model's training run in runs/<name> as a task (`lab.sweep.TrainRun`: new, or resumed from its
    checkpoint), or None when its training finished before with the same settings (then the entry has its actor).
    UserInputError, before anything trains, for a folder that cannot be resumed."""
    from lab.sweep import TrainRun, files_named
    from policy import run_config as rc
    from policy import train as tr

    run_dir = entry.run_dir(out_dir)
    paths = tr.RunPaths(run_dir)
    marker = run_dir / TRAIN_MARKER
    settings = json.loads(json.dumps(run.as_dict(), default=list))
    if marker.is_file() and json.loads(marker.read_text(encoding="utf-8")).get("sections") == settings \
            and paths.bundle.is_file():
        console.print(f"  {entry.name}: training finished before ({run_dir}), reusing {paths.bundle}")
        record_training(entry, out_dir)
        return None
    if paths.config.is_file():
        if not (paths.checkpoint("latest").is_file() and paths.state("latest").is_file()):
            raise UserInputError(f"{run_dir}: a training run that stopped before its first checkpoint; delete "
                                 f"that directory to start {entry.name}'s training again")
        try:
            rc.resume_config(run_dir, _as_recorded(run_dir, overrides))
        except UserInputError as exc:
            raise UserInputError(f"{run_dir} holds {entry.name}'s training with other settings ({exc}); give "
                                 f"the settings it was started with (only --steps may grow), choose another "
                                 f"--out, or delete {run_dir} to train it again") from None
        console.print(f"  {entry.name}: resuming the training in {run_dir}")
    else:
        console.print(f"  {entry.name}: training {run.train.steps} env steps on {run.train.mission} in {run_dir}")
    return TrainRun(entry.name, str(run_dir.resolve()), dict(overrides), tuple(command), files_named(overrides))


def record_training(entry: ModelEntry, out_dir: Path, settings: Mapping[str, Any] | None = None,
                    row: Mapping[str, Any] | None = None) -> None:
    """The entry's actor and facts from its finished run in runs/<name>; with `settings` (the run's sections) and
    the task's `row`, first the marker that says the training reached its steps."""
    from policy import train as tr

    run_dir = entry.run_dir(out_dir)
    paths = tr.RunPaths(run_dir)
    if settings is not None:
        (run_dir / TRAIN_MARKER).write_text(json.dumps({"sections": settings, "steps": (row or {}).get("steps"),
                                                        "bundle": str(paths.bundle)}, indent=2) + "\n",
                                            encoding="utf-8")
    entry.bundle = paths.bundle
    record = json.loads(paths.config.read_text(encoding="utf-8"))
    t = record["sections"]["train"]
    entry.facts = {"source": "trained", "run_dir": str(run_dir), **bundle_facts(paths.bundle, entry.name),
                   "train_mission": t["mission"], "train_steps": t["steps"], "train_seed": t["seed"],
                   "eval_missions": list(t.get("eval_missions", [])),
                   "select_missions": list(t.get("select_missions", []))}


def train_models(entries: Sequence[ModelEntry], runs: Mapping[str, tuple[Any, Mapping[str, Any]]],
                 config: ReproduceConfig, command: Sequence[str], console: Any, progress: bool = True,
                 executor: Any = None) -> bool:
    """Train (or reuse, or resume) every entry's model, the runs in parallel on `executor` (default: worker
    processes here, one per run up to `config.workers`), as `snakefly sweep` trains its seeds
    (`lab.sweep.run_trainings`): each run in its own folder runs/<name>, its console in runs/<name>/train.log.
    A finished run gets its marker and its entry its actor; a stopped one is "interrupted", one whose worker
    died twice "failed". True when Ctrl-C stopped the trainings."""
    from lab.cluster import LocalExecutor
    from lab.sweep import TrainRunJob, run_trainings

    planned = [(e, plan_training(e, runs[e.name][0], runs[e.name][1], config.out_dir, command, console))
               for e in entries]  # every folder checked before the first training starts
    todo = [(e, spec) for e, spec in planned if spec is not None]
    if not todo:
        return False
    if executor is None:
        executor = LocalExecutor(min(len(todo), config.workers))
    console.print(f"  training {len(todo)} model{'s' if len(todo) != 1 else ''} on {executor.description}")

    def finished(i: int, row: dict[str, Any]) -> None:
        entry = todo[i][0]
        if row["status"] == "trained":
            settings = json.loads(json.dumps(runs[entry.name][0].as_dict(), default=list))
            record_training(entry, config.out_dir, settings, row)
            console.print(f"  {entry.name}: trained, {row['steps']} env steps ({row['run_dir']})")
        elif row["status"] == "interrupted":
            entry.status, entry.note = "interrupted", f"training stopped at step {row['steps']}"
        else:
            entry.status, entry.note = "failed", f"training {row['status']}: {row['note']}"
            console.print(f"  [red]{entry.name}[/red]: training {row['status']}: {row['note']}")

    totals = [int(runs[e.name][0].train.steps) for e, _spec in todo]
    _done, interrupted = run_trainings(executor, TrainRunJob(), [spec for _e, spec in todo], totals, finished,
                                       progress)
    for e, _spec in todo:
        if interrupted and e.status == "pending" and e.bundle is None:
            e.status, e.note = "interrupted", "training stopped by Ctrl-C"
    return interrupted
