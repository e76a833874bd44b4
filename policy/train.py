"""`snakefly train`: the LSTM-DDPG training loop, CleanRL style, readable top to bottom.

    run = RunConfig.build({"train.variant": "w_smooth", "train.steps": 300_000})
    train(Path("runs/w_smooth"), run)                  # continue it later:
    train(Path("runs/w_smooth"), resume_config(Path("runs/w_smooth"), {"train.steps": 400_000}), resume=True)

The settings are `policy.run_config.RunConfig`: one section per concern, each the frozen dataclass that
owns it (train: the run; env, camera, action, rewards: the env; scenes: the generated training scenes;
ddpg: the agent). A config file and the command line override fields by "section.field" key;
`RunConfig.build` checks every key and value.

The run directory:

    config.json            everything the run used (sections, env config, command, versions, machine)
    progress.csv           one row per log interval: training stats, losses, timings, eval metrics
    tb/                    the same scalars as TensorBoard events (when the tensorboard package is there)
    checkpoints/latest.pt  agent checkpoint (networks, optimizers, counters, noise) + latest.json (run state)
    checkpoints/best.pt    the agent at the best evaluation + best.json (its evaluation)
    actor.snakefly         the best (else latest) actor exported as a bundle at the end
    curve.png              episode return and evaluation success against env steps

Best = the highest mean evaluation success over `select_missions` (if empty, every evaluated mission:
the training mission plus `eval_missions`), ties broken by mean CAC. Evaluation episodes that stall
(`eval_stall_s`) end early as failures. Training episodes end on a stall only with the experimental
`env.stall_window_s` (off by default): terminated with R_stall, and not a success in `success_recent`;
the evaluation envs never use it.

Resume: networks, optimizers, counters, noise state, episode statistics and logs continue from
checkpoints/latest.*; rows and TensorBoard events after that step are dropped. The replay buffer is
not checkpointed (it reaches 0.6 GB); after a resume it is refilled by the restored policy (with its
exploration noise) for max(learning_starts, batch_size) env steps without updates, and the updates those
steps would have had are skipped (logged as `updates_skipped`), so the update-to-data ratio holds after.

SIGINT and SIGTERM stop the loop cleanly at the next env step: latest checkpoint, export and curve are
still written, so stopping loses nothing but the episode in flight.
"""

from __future__ import annotations

import csv
import json
import math
import os
import platform
import signal
import threading
import time
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from policy.ddpg import DDPGAgent
from policy.env import NavEnv, env_deployment
from policy.evaluate import evaluate, summarize_trials
from policy.export import export_actor
from policy.replay import ReplayBuffer
from policy.run_config import (
    GENERATED_MISSION,
    RUN_CONFIG_FILE,
    RUN_FORMAT,
    RUN_FORMAT_VERSION,
    RunConfig,
    TrainConfig,
    load_run_config,
)
from sim.errors import UserInputError
from sim.machine import describe_machine
from sim.version import snakefly_version
from sim.world.mission import load_mission

# ---- the run directory ------------------------------------------------------------------------------


@dataclass(frozen=True)
class RunPaths:
    """Where a run keeps its files."""

    root: Path

    @property
    def config(self) -> Path:
        return self.root / RUN_CONFIG_FILE

    @property
    def progress(self) -> Path:
        return self.root / "progress.csv"

    @property
    def tensorboard(self) -> Path:
        return self.root / "tb"

    @property
    def checkpoints(self) -> Path:
        return self.root / "checkpoints"

    def checkpoint(self, which: str) -> Path:
        """checkpoints/latest.pt or checkpoints/best.pt."""
        return self.checkpoints / f"{which}.pt"

    def state(self, which: str) -> Path:
        """The run state (latest) or evaluation (best) beside a checkpoint."""
        return self.checkpoints / f"{which}.json"

    @property
    def bundle(self) -> Path:
        return self.root / "actor.snakefly"

    @property
    def curve(self) -> Path:
        return self.root / "curve.png"


def _write_json(path: Path, data: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True, default=_json_default) + "\n", encoding="utf-8")
    os.replace(tmp, path)  # a crash mid-write keeps the previous file


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, tuple):
        return list(value)
    raise TypeError(f"not JSON-serialisable: {type(value).__name__}")


def _versions() -> dict[str, str]:
    import torch

    return {"snakefly": snakefly_version(), "python": platform.python_version(), "torch": torch.__version__,
            "numpy": np.__version__}


# ---- logging ----------------------------------------------------------------------------------------

TRAIN_COLUMNS: tuple[str, ...] = (
    "step", "episodes", "updates", "updates_skipped", "wall_time_s", "steps_per_s", "eval_s", "env_ms_per_step",
    "act_ms_per_step", "update_ms", "return_recent", "success_recent", "collision_recent", "episode_steps_recent",
    "critic_loss", "actor_loss", "q_mean", "noise_sigma", "eval_score",
)
EVAL_FIELDS: tuple[str, ...] = ("success_rate", "cac_percent", "mean_return", "avg_acceleration_mps2",
                                "avg_curvature_per_m", "mean_setpoint_change_mps", "p95_setpoint_change_mps")


def progress_columns(eval_labels: Sequence[str]) -> list[str]:
    """progress.csv's header: the training columns, then eval_<mission>_<metric> for each evaluated mission."""
    return [*TRAIN_COLUMNS, *(f"eval_{m}_{k}" for m in eval_labels for k in EVAL_FIELDS)]


class ProgressLog:
    """progress.csv and TensorBoard scalars of one run (TensorBoard only if its package is installed)."""

    def __init__(self, paths: RunPaths, columns: list[str], resume_step: int | None) -> None:
        self.paths = paths
        self.columns = columns
        self.rows: list[dict[str, Any]] = []
        if resume_step is not None and paths.progress.is_file():
            with paths.progress.open(newline="", encoding="utf-8") as f:
                self.rows = [row for row in csv.DictReader(f) if int(row["step"]) <= resume_step]
        with paths.progress.open("w", newline="", encoding="utf-8") as f:
            writer = csv.DictWriter(f, fieldnames=columns)
            writer.writeheader()
            writer.writerows(self.rows)
        self.tensorboard_note = ""
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            self.writer = None
            self.tensorboard_note = "TensorBoard scalars off: the tensorboard package is not installed"
        else:
            purge = None if resume_step is None else resume_step + 1
            self.writer = SummaryWriter(str(paths.tensorboard), purge_step=purge)

    def append(self, row: Mapping[str, Any]) -> None:
        """Write one row (missing columns blank) and its numbers as TensorBoard scalars."""
        clean = {k: ("" if v is None or (isinstance(v, float) and math.isnan(v)) else v) for k, v in row.items()}
        self.rows.append(clean)
        with self.paths.progress.open("a", newline="", encoding="utf-8") as f:
            csv.DictWriter(f, fieldnames=self.columns).writerow(clean)
        if self.writer is not None:
            step = int(row["step"])
            for key, value in row.items():
                if key != "step" and isinstance(value, int | float) and not isinstance(value, bool) \
                        and math.isfinite(value):
                    self.writer.add_scalar(key.replace("eval_", "eval/", 1) if key.startswith("eval_") else
                                           f"train/{key}", value, step)
            self.writer.flush()

    def close(self) -> None:
        """Flush and close the TensorBoard writer."""
        if self.writer is not None:
            self.writer.close()


def plot_curve(rows: Sequence[Mapping[str, Any]], eval_labels: Sequence[str], path: Path, title: str) -> None:
    """curve.png: recent episode return (top) and evaluation success per mission (bottom) against env steps."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    def series(key: str) -> tuple[list[float], list[float]]:
        xs, ys = [], []
        for row in rows:
            value = row.get(key, "")
            if value not in ("", None):
                xs.append(float(row["step"]))
                ys.append(float(value))
        return xs, ys

    fig = Figure(figsize=(8, 6), dpi=100)
    FigureCanvasAgg(fig)
    top, bottom = fig.subplots(2, 1, sharex=True)
    top.plot(*series("return_recent"), color="tab:blue")
    top.set_ylabel("episode return\n(recent training episodes)")
    top.grid(alpha=0.3)
    top.set_title(title)
    for label in eval_labels:
        xs, ys = series(f"eval_{label}_success_rate")
        bottom.plot(xs, [100.0 * y for y in ys], marker="o", label=label)
    bottom.set_ylabel("evaluation success, %")
    bottom.set_xlabel("env steps")
    bottom.set_ylim(-5, 105)
    bottom.grid(alpha=0.3)
    if eval_labels:
        bottom.legend(loc="upper left")
    fig.tight_layout()
    fig.savefig(path)


# ---- the loop ---------------------------------------------------------------------------------------


@dataclass
class RunState:
    """What the loop carries besides the agent: saved beside each latest checkpoint as latest.json."""

    episodes: int = 0
    wall_time_s: float = 0.0
    best_score: list[float] | None = None
    """(mean success, mean CAC) of the best evaluation so far, None before the first."""
    best_step: int | None = None
    recent: list[list[float]] = field(default_factory=list)
    """Recent training episodes as [return, success, collided, steps]."""


@dataclass(frozen=True)
class TrainResult:
    """What `train` reports at the end."""

    run_dir: Path
    steps: int
    episodes: int
    wall_time_s: float
    best_step: int | None
    best_score: list[float] | None
    bundle: Path
    stopped_early: bool


class _StopFlag:
    """Set by SIGINT / SIGTERM; the loop stops at the next env step and saves everything."""

    def __init__(self) -> None:
        self.requested = False
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> _StopFlag:
        if threading.current_thread() is threading.main_thread():  # signal handlers live in the main thread
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._on_signal)
        return self

    def _on_signal(self, signum: int, frame: object) -> None:
        self.requested = True

    def __exit__(self, *exc: object) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


def _mean(values: Sequence[float]) -> float:
    return float(np.mean(values)) if len(values) else math.nan


def run_evaluation(agent: DDPGAgent, envs: Mapping[str, NavEnv], cfg: TrainConfig) -> dict[str, dict[str, Any]]:
    """Seeded noise-free episodes of the agent's actor on every evaluation mission, summarised per mission."""
    stall_window_s = cfg.eval_stall_s if cfg.eval_stall_s > 0 else None
    return {label: summarize_trials(evaluate(agent, env.mission, cfg.eval_episodes, cfg.eval_seed, env=env,
                                             stall_window_s=stall_window_s))
            for label, env in envs.items()}


def eval_score(reports: Mapping[str, Mapping[str, Any]]) -> list[float]:
    """(mean success rate, mean CAC %) over the evaluated missions: what `best` maximises, in this order."""
    return [_mean([r["success_rate"] for r in reports.values()]), _mean([r["cac_percent"] for r in reports.values()])]


def train(run_dir: Path, run: RunConfig, resume: bool = False, command: Sequence[str] = (),
          console: Any = None) -> TrainResult:
    """Train (or resume) the run in `run_dir`; see the module docstring for what it writes."""
    from rich.console import Console

    console = console if console is not None else Console()
    paths = RunPaths(run_dir)
    cfg, ddpg = run.train, run.ddpg

    # -- the run directory and its config ---------------------------------------------------------
    eval_missions = _eval_missions(cfg)  # before anything is written: a bad name leaves no directory
    select_labels = _select_labels(cfg, eval_missions)
    fine_tuned: DDPGAgent | None = None
    if cfg.init_from and not resume:  # before anything is written: a checkpoint that does not fit leaves no directory
        if not Path(cfg.init_from).is_file():
            raise UserInputError(f"train.init_from = {cfg.init_from!r}: no such checkpoint file; give a run's "
                                 f"checkpoints/best.pt or latest.pt")
        fine_tuned = DDPGAgent(ddpg)
        try:
            fine_tuned.load_weights(cfg.init_from)
        except ValueError as exc:
            raise UserInputError(f"train.init_from: {exc}") from None
    if resume:
        if not paths.checkpoint("latest").is_file() or not paths.state("latest").is_file():
            raise UserInputError(f"run directory {run_dir}: no checkpoints/latest.pt and latest.json to resume from; "
                                 f"start the run without --resume")
    else:
        if paths.checkpoint("latest").exists() or paths.config.exists():
            raise UserInputError(f"run directory {run_dir} already holds a run; continue it with --resume, or "
                                 f"choose another --out")
        paths.checkpoints.mkdir(parents=True, exist_ok=True)
    config_record = {
        "format": RUN_FORMAT, "version": RUN_FORMAT_VERSION, "sections": run.as_dict(),
        "env": asdict(run.env_config()), "eval_missions": eval_missions, "command": list(command),
        "resumes": [], "versions": _versions(), "machine": describe_machine()}
    if resume:  # keep the command that started the run; record each resume (and a raised --steps) after it
        previous = json.loads(paths.config.read_text(encoding="utf-8"))
        config_record["command"] = previous.get("command", [])
        config_record["resumes"] = [*previous.get("resumes", []), {"command": list(command), "steps": cfg.steps}]
    _write_json(paths.config, config_record)

    # -- env, agent, replay buffer -----------------------------------------------------------------
    env = NavEnv(run.env_config())
    eval_envs = {label: NavEnv(run.env_config(mission)) for label, mission in eval_missions.items()}
    if resume:
        agent = DDPGAgent.load(paths.checkpoint("latest"))
        if agent.cfg != ddpg:
            raise UserInputError(f"{paths.checkpoint('latest')}: its agent config differs from {paths.config}; "
                                 f"the run directory was edited")
        state = RunState(**json.loads(paths.state("latest").read_text(encoding="utf-8")))
    else:
        agent = fine_tuned if fine_tuned is not None else DDPGAgent(ddpg)
        state = RunState()
    start_step = agent.env_steps
    buffer = ReplayBuffer(ddpg.buffer_size, ddpg.depth_shape, ddpg.velocity_dim, ddpg.target_dim,
                          seed=cfg.seed + start_step)
    refill_until = start_step + max(ddpg.learning_starts, ddpg.batch_size) if resume else 0
    updates_skipped = 0
    log = ProgressLog(paths, progress_columns(list(eval_envs)), start_step if resume else None)
    if log.tensorboard_note:
        console.print(f"[yellow]{log.tensorboard_note}[/yellow] (progress.csv has the same figures)")
    recent: deque[list[float]] = deque(state.recent, maxlen=cfg.recent_episodes)

    def save_latest() -> None:
        agent.save(paths.checkpoint("latest"))
        state.recent = list(recent)
        _write_json(paths.state("latest"), asdict(state))

    # -- the loop ------------------------------------------------------------------------------------
    obs, _ = env.reset(seed=cfg.seed + start_step)  # a resumed run does not replay the first episodes
    agent.reset_noise()
    episode_return, episode_steps = 0.0, 0
    losses: dict[str, list[float]] = {}
    timers = {"env": 0.0, "act": 0.0, "update": 0.0}
    interval_updates = 0
    interval_start_wall = time.perf_counter()
    interval_start_step = start_step
    session_start_wall = time.perf_counter()
    wall_at_start = state.wall_time_s

    def run_wall_time_s() -> float:
        """The run's wall clock so far, across resumes."""
        return wall_at_start + (time.perf_counter() - session_start_wall)
    stopped_early = False
    budget_spent = False

    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    progress = Progress(TextColumn("[bold]train[/bold]"), BarColumn(), MofNCompleteColumn(),
                        TextColumn("{task.fields[stats]}"), TimeElapsedColumn(), console=console, transient=False)
    with _StopFlag() as stop, progress:
        task = progress.add_task("train", total=cfg.steps, completed=start_step, stats="")
        while agent.env_steps < cfg.steps:
            if stop.requested:
                stopped_early = True
                break
            if (cfg.wall_time_budget_s and agent.env_steps % 20 == 0
                    and run_wall_time_s() >= cfg.wall_time_budget_s):
                budget_spent = True
                break
            t0 = time.perf_counter()
            action = agent.explore(obs)
            t1 = time.perf_counter()
            next_obs, reward, terminated, truncated, info = env.step(action)
            t2 = time.perf_counter()
            timers["act"] += t1 - t0
            timers["env"] += t2 - t1
            buffer.add(obs, action, reward, next_obs, terminated, truncated)
            episode_return += reward
            episode_steps += 1
            if terminated or truncated:
                recent.append([episode_return, float(info["success"]), float(info["collided"]), episode_steps])
                state.episodes += 1
                episode_return, episode_steps = 0.0, 0
                obs, _ = env.reset()
                agent.reset_noise()
            else:
                obs = next_obs

            # Updates keep pace with the env steps (update_to_data); none while a resume refills the buffer.
            if agent.env_steps <= refill_until:
                updates_skipped = agent.updates_due()
            else:
                t3 = time.perf_counter()
                for _ in range(agent.updates_due() - updates_skipped):
                    for key, value in agent.update(buffer.sample(ddpg.batch_size)).items():
                        losses.setdefault(key, []).append(value)
                    interval_updates += 1
                timers["update"] += time.perf_counter() - t3

            step = agent.env_steps
            if step % 20 == 0 or step == cfg.steps:
                rec = list(recent)
                stats = (f"{(step - interval_start_step) / max(time.perf_counter() - interval_start_wall, 1e-9):5.1f} "
                         f"steps/s  return {_mean([r[0] for r in rec]):7.1f}  "
                         f"success {100 * _mean([r[1] for r in rec]):3.0f} %  ep {state.episodes}")
                progress.update(task, completed=step, stats=stats)

            if step % cfg.log_every_steps == 0:
                row: dict[str, Any] = {}
                eval_s = 0.0
                if step % cfg.eval_every_steps == 0:
                    eval_start = time.perf_counter()
                    reports = run_evaluation(agent, eval_envs, cfg)
                    eval_s = time.perf_counter() - eval_start
                    score = eval_score({m: reports[m] for m in select_labels} if select_labels else reports)
                    row["eval_score"] = score[0]
                    for label, report in reports.items():
                        for key in EVAL_FIELDS:
                            row[f"eval_{label}_{key}"] = report.get(key)
                    improved = state.best_score is None or score > state.best_score
                    if improved:
                        state.best_score, state.best_step = score, step
                        agent.save(paths.checkpoint("best"))
                        # The checkpoint's own episode count and wall clock, for its bundle's manifest.
                        _write_json(paths.state("best"), {"step": step, "score": score, "reports": reports,
                                                          "episodes": state.episodes,
                                                          "wall_time_s": round(run_wall_time_s(), 1)})
                    summary = ", ".join(f"{m} {100 * r['success_rate']:.0f} % (CAC {r['cac_percent']:.0f})"
                                        for m, r in reports.items())
                    progress.console.print(f"eval @ {step}: {summary}" + ("  [green]best[/green]" if improved else ""))
                now = time.perf_counter()
                interval_steps = step - interval_start_step
                rec = list(recent)
                state.wall_time_s = wall_at_start + (now - session_start_wall)
                row.update({
                    "step": step, "episodes": state.episodes, "updates": agent.update_steps,
                    "updates_skipped": updates_skipped, "wall_time_s": round(state.wall_time_s, 2),
                    "steps_per_s": interval_steps / max(now - interval_start_wall - eval_s, 1e-9), "eval_s": eval_s,
                    "env_ms_per_step": 1e3 * timers["env"] / max(interval_steps, 1),
                    "act_ms_per_step": 1e3 * timers["act"] / max(interval_steps, 1),
                    "update_ms": 1e3 * timers["update"] / interval_updates if interval_updates else math.nan,
                    "return_recent": _mean([r[0] for r in rec]), "success_recent": _mean([r[1] for r in rec]),
                    "collision_recent": _mean([r[2] for r in rec]), "episode_steps_recent": _mean([r[3] for r in rec]),
                    "critic_loss": _mean(losses.get("critic_loss", [])),
                    "actor_loss": _mean(losses.get("actor_loss", [])), "q_mean": _mean(losses.get("q_mean", [])),
                    "noise_sigma": agent.noise.sigma(step),
                })
                log.append(row)
                progress.console.print(
                    f"step {step}: {row['steps_per_s']:.1f} steps/s (env {row['env_ms_per_step']:.1f} ms, "
                    f"act {row['act_ms_per_step']:.1f} ms, update {row['update_ms']:.1f} ms), return "
                    f"{row['return_recent']:.1f}, success {100 * row['success_recent']:.0f} %, collision "
                    f"{100 * row['collision_recent']:.0f} %, critic {row['critic_loss']:.3g}, "
                    f"episodes {state.episodes}")
                losses.clear()
                timers = dict.fromkeys(timers, 0.0)
                interval_updates = 0
                interval_start_wall, interval_start_step = time.perf_counter(), step
                if step % cfg.checkpoint_every_steps == 0:
                    save_latest()
                if step % cfg.eval_every_steps == 0:
                    plot_curve(log.rows, list(eval_envs), paths.curve, f"{cfg.variant} on {cfg.mission}")

    # -- the end: checkpoint, export, curve ----------------------------------------------------------
    state.wall_time_s = run_wall_time_s()
    save_latest()
    log.close()
    plot_curve(log.rows, list(eval_envs), paths.curve, f"{cfg.variant} on {cfg.mission}")
    which = "best" if paths.checkpoint("best").is_file() else "latest"
    bundle = export_run(run_dir, paths.bundle, which, run=run, command=command, state=state)
    ending = "stopped early" if stopped_early else ("wall-time budget spent" if budget_spent else "done")
    console.print(f"{ending} at step {agent.env_steps} after "
                  f"{state.wall_time_s:.0f} s of training; exported the {which} actor"
                  f"{f' (step {state.best_step})' if which == 'best' else ''} to {bundle}")
    return TrainResult(run_dir=run_dir, steps=agent.env_steps, episodes=state.episodes, wall_time_s=state.wall_time_s,
                       best_step=state.best_step, best_score=state.best_score, bundle=bundle,
                       stopped_early=stopped_early)


def _eval_missions(cfg: TrainConfig) -> dict[str, str]:
    """The missions a run evaluates, {report label: mission as given}: the training mission, then eval_missions.

    Labels are the missions' own names; held-out generated scenes are labelled by that word. A run on
    generated scenes has nothing fixed to evaluate on but its named evaluation missions.
    """
    missions: dict[str, str] = {}
    if cfg.mission != GENERATED_MISSION:
        missions[load_mission(cfg.mission).name] = cfg.mission
    for name in cfg.eval_missions:
        missions.setdefault(name if name == GENERATED_MISSION else load_mission(name).name, name)
    return missions


def _select_labels(cfg: TrainConfig, eval_missions: Mapping[str, str]) -> list[str]:
    """The report labels of `select_missions` among the evaluated missions (empty: none are set)."""
    return [label for label, name in eval_missions.items() if name in cfg.select_missions]


def export_run(run_dir: Path, out: Path, which: str = "auto", run: RunConfig | None = None,
               command: Sequence[str] = (), state: RunState | None = None) -> Path:
    """Export a run's best (or latest) checkpoint to a bundle at `out`; which: best, latest or auto (best if any)."""
    paths = RunPaths(run_dir)
    run = run if run is not None else load_run_config(run_dir)
    if which == "auto":
        which = "best" if paths.checkpoint("best").is_file() else "latest"
    checkpoint = paths.checkpoint(which)
    if which not in ("best", "latest"):
        raise UserInputError(f"checkpoint {which!r}: use best, latest or auto")
    if not checkpoint.is_file():
        raise UserInputError(f"run directory {run_dir}: has no checkpoints/{which}.pt (the run has not "
                             f"{'evaluated' if which == 'best' else 'checkpointed'} yet)")
    t, env = run.train, run.env_config()
    spec = env_deployment(env)
    training: dict[str, Any] = {"run_dir": str(run_dir), "checkpoint": which, "mission": t.mission,
                                "variant": t.variant, "command": list(command) or None}
    if paths.state(which).is_file():
        info = json.loads(paths.state(which).read_text(encoding="utf-8"))
        training["evaluation" if which == "best" else "run_state"] = {
            k: v for k, v in info.items() if k in ("step", "score", "reports", "episodes", "wall_time_s")}
        if which == "best":
            # What picked this checkpoint: the select missions, or every evaluated one when none are set.
            reports = info.get("reports") or {}
            training["selected_on"] = _select_labels(t, _eval_missions(t)) or sorted(reports)
        # The checkpoint's own figures (best.json of older runs lacks them; latest.json always had them).
        for key in ("episodes", "wall_time_s"):
            if key in info:
                training[key] = info[key]
    if state is not None:  # the whole run's, which can be longer than the best checkpoint's
        training["run_wall_time_s"] = round(state.wall_time_s, 1)
        training["run_episodes"] = state.episodes
    out.parent.mkdir(parents=True, exist_ok=True)
    return export_actor(checkpoint, out, spec, training=json.loads(json.dumps(training, default=_json_default)))
