"""Where each model's actor comes from: a shipped bundle checked against its model, or a training run.

A shipped actor is `actors_dir/NAME.snakefly`; its manifest must match the model (depth mode, target
encoding, training variant). A trained actor is the `snakefly train` run in `OUT/runs/<model>/`: a
finished run with the same settings is reused, an interrupted one resumes from its checkpoint, and every
run's config is built and checked before the first training starts.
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
        out[e.name] = (rc.RunConfig.build(overrides, source=f"reproduce: the settings of {e.name}"), overrides)
    return out


def train_model(entry: ModelEntry, run: Any, overrides: Mapping[str, Any], out_dir: Path, command: Sequence[str],
                console: Any) -> bool:
    """Train (or reuse, or resume) the model's run in runs/<name>; False if the training was stopped."""
    from policy import run_config as rc
    from policy import train as tr

    run_dir = entry.run_dir(out_dir)
    paths = tr.RunPaths(run_dir)
    marker = run_dir / TRAIN_MARKER
    settings = json.loads(json.dumps(run.as_dict(), default=list))
    if marker.is_file() and json.loads(marker.read_text(encoding="utf-8")).get("sections") == settings \
            and paths.bundle.is_file():
        console.print(f"  {entry.name}: training finished before ({run_dir}), reusing {paths.bundle}")
    else:
        resume = paths.config.is_file()
        if resume:
            if not paths.checkpoint("latest").is_file():
                raise UserInputError(f"{run_dir}: a training run that stopped before its first checkpoint; delete "
                                     f"that directory to start {entry.name}'s training again")
            try:
                run = rc.resume_config(run_dir, overrides)
            except UserInputError as exc:
                raise UserInputError(f"{run_dir} holds {entry.name}'s training with other settings ({exc}); give "
                                     f"the settings it was started with (only --steps may grow), choose another "
                                     f"--out, or delete {run_dir} to train it again") from None
            console.print(f"  {entry.name}: resuming the training in {run_dir}")
        else:
            run_dir.parent.mkdir(parents=True, exist_ok=True)
            console.print(f"  {entry.name}: training {run.train.steps} env steps on {run.train.mission} in {run_dir}")
        result = tr.train(run_dir, run, resume=resume, command=list(command), console=console)
        if result.stopped_early:
            entry.status, entry.note = "interrupted", f"training stopped at step {result.steps}"
            return False
        marker.write_text(json.dumps({"sections": settings, "steps": result.steps, "bundle": str(result.bundle)},
                                     indent=2) + "\n", encoding="utf-8")
    entry.bundle = paths.bundle
    record = json.loads(paths.config.read_text(encoding="utf-8"))
    t = record["sections"]["train"]
    entry.facts = {"source": "trained", "run_dir": str(run_dir), **bundle_facts(paths.bundle, entry.name),
                   "train_mission": t["mission"], "train_steps": t["steps"], "train_seed": t["seed"],
                   "eval_missions": list(t.get("eval_missions", [])),
                   "select_missions": list(t.get("select_missions", []))}
    return True
