"""Where a full-pipeline trial differs from the env the actor trained in: one line of figures per trial.

    python benchmarks/pipeline_gap.py runs/full_ts1                 # an `evaluate --pipeline full --out` folder
    python benchmarks/pipeline_gap.py runs/full_ts1/trials/ts1_000_seed0 --json
    python benchmarks/pipeline_gap.py runs/full_ts1 --env-json env_trials.json   # env outcome per seed beside it

For each trial log (policy.jsonl, policy_depth.u8, the SITL's truth CSV) it measures, at every actor step:

* state: the bridge EKF's horizontal position and velocity error against the truth;
* observation: the actor's logged velocity and target inputs against the same terms built from the truth
  (the env builds them from its autopilot's estimate, whose error is of the same kind), the newest depth
  frame against the frame the env would render at the TRUE pose and attitude, and the depth stack's
  order, stride and initial fill against the frames of the earlier steps; the actor re-run on the
  truth-built observation gives the action gap that the observation differences cause;
* the start: the true horizontal speed and the distance from the jittered start at the actor's first step
  (the env starts hovering, at rest, exactly there);
* timing: the step period (vehicle time) and the delay from the state the step used to the lockstep
  boundary at which the SITL applies its setpoint (the env applies it at that state's time, for exactly
  one policy period);
* limiting: the fraction of actor steps whose setpoint the bridge's `VelocityLimiter` changed, and by how
  much (the env sends `action_to_setpoint` unchanged).

Needs the renderer, onnxruntime and numpy; neither torch nor jsbsim.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bridge.mission_log import read_policy_log
from bridge.runtime import PolicyRuntime, bundle_camera
from policy.bundle import ActorBundle
from policy.observation import (
    DEPTH_KEY,
    TARGET_KEY,
    VELOCITY_KEY,
    DepthStack,
    encode_depth,
    target_observation,
    velocity_observation,
)
from sim.world.frames import mission_to_ned
from sim.world.geometry import Scene
from sim.world.mission import Mission
from sim.world.render import DepthRenderer
from sim.world.truth_log import TruthLog, read_truth_log

SITL_LOCKSTEP_PERIOD_S = 0.04
"""The SITL's default `--lockstep-period` (sim.sitl.runner.LockstepConfig; not imported: sim.sitl imports jsbsim)."""
DEPTH_TOLERANCE_M = 0.25
"""Depth difference (m) above which a pixel counts as different: well above the codes (5 m / 255 each) that
the few centimetres of position error shift every pixel by, below an obstacle edge's jump."""
LIMITER_TOLERANCE_MPS = 1e-6
"""Setpoint difference (m/s) above which the bridge's limiter counts as having changed a step's setpoint. A
stateful action pipeline is rebuilt here from the previous setpoint as the actor observed it, in float32, so
its recomputed setpoint carries rounding of about 1e-8 m/s."""


@dataclass(frozen=True)
class TrialGap:
    """The figures of one trial (module docstring); distances in metres, speeds in m/s, times in seconds."""

    log_dir: str
    seed: int | None
    steps: int
    step_period_mean_s: float
    step_period_max_s: float
    setpoint_delay_mean_s: float
    """Mean time from a step's state (vehicle time) to the lockstep boundary from which its setpoint acts."""
    ekf_position_error_mean_m: float
    ekf_position_error_max_m: float
    ekf_velocity_error_mean_mps: float
    start_speed_mps: float
    start_offset_m: float
    velocity_input_error_mean_mps: float
    """|logged velocity input - the truth's| (route frame, horizontal)."""
    target_input_error_mean_deg: float
    """Angle between the logged target unit vector and the truth's."""
    depth_replay_max_code: int
    """Largest |logged newest frame - frame re-rendered at the logged EKF pose|: 0 when the log is read right."""
    depth_vs_truth_mean_code: float
    """Mean |logged newest frame - frame rendered at the true pose| over all pixels and steps."""
    depth_vs_truth_pixels: float
    """Fraction of pixels differing from the true-pose frame by more than DEPTH_TOLERANCE_M."""
    stack_consistent: bool
    """Every logged stack equals the newest frames of steps i, i - s, i - 2s, ... (oldest first, step 0's
    frame filling the slots before the first step), s = the bundle's stride."""
    action_gap_mean: float
    """Mean |logged action - the actor's action on the truth-built observation| (action units, norm)."""
    clamped_fraction: float
    """Actor steps whose sent setpoint differs from `action_to_setpoint` (the bridge's limiter changed it)."""
    limiter_change_mean_mps: float
    """Mean |sent setpoint - action_to_setpoint| over actor steps."""


def _truth_csv(log_dir: Path) -> Path:
    found = sorted(p for p in log_dir.glob("*.csv") if p.read_text(encoding="utf-8", errors="replace")
                   .startswith("# snakefly truth log"))
    if not found:
        raise FileNotFoundError(f"{log_dir}: no SITL truth log (*.csv starting '# snakefly truth log'); "
                                f"diagnose a trial of `snakefly evaluate --pipeline full` or `snakefly fly`")
    return found[0]


def _truth_at(truth: TruthLog, t_s: NDArray[np.float64]) -> tuple[NDArray[np.float64], ...]:
    """Truth position, velocity (NED) and normalised attitude, linearly interpolated to the step times."""
    def interp(columns: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.stack([np.interp(t_s, truth.t_s, columns[:, i]) for i in range(columns.shape[1])], axis=1)

    q = interp(truth.quaternion_wxyz)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return interp(truth.position_ned_m), interp(truth.velocity_ned_mps), q


def _lockstep_period_s(meta: dict[str, Any]) -> float:
    args = list((meta.get("trial") or {}).get("sitl_args") or [])
    if "--lockstep-period" in args:
        return float(args[args.index("--lockstep-period") + 1])
    return SITL_LOCKSTEP_PERIOD_S


def _angle_deg(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    dot = np.clip(np.sum(a * b, axis=1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1)), -1.0, 1.0)
    return np.degrees(np.arccos(dot))


def trial_gap(log_dir: str | Path, bundle: ActorBundle | None = None) -> TrialGap:
    """Measure one trial's log folder (module docstring). bundle: the flown bundle (default: the log's)."""
    log_dir = Path(log_dir)
    log = read_policy_log(log_dir)
    meta = log.meta
    mission = Mission.model_validate(meta["mission"])
    bundle = bundle if bundle is not None else ActorBundle.load(meta["bundle"])
    runtime = PolicyRuntime(bundle, mission, bundle_camera(bundle))
    renderer = DepthRenderer(Scene.from_mission(mission), runtime.camera)
    actor_steps = [s for s in log.steps if s.get("actor") is not None and log.depth_of(s) is not None]
    if not actor_steps:
        raise ValueError(f"{log_dir}: no actor step with a depth stack in the policy log")
    truth = read_truth_log(_truth_csv(log_dir))
    # Up to the step at which the truth is in the goal ball, as the metrics and an env episode end there; the
    # bridge may fly on (hovering by the goal) until its estimate is inside too.
    goal_ned = mission_to_ned(runtime.route.goal_m)
    for i, s in enumerate(actor_steps):
        p_i = _truth_at(truth, np.array([s["t_vehicle_s"]]))[0][0]
        if float(np.linalg.norm(p_i - goal_ned)) <= mission.route.goal_radius_m:
            actor_steps = actor_steps[:i + 1]
            break

    t = np.array([s["t_vehicle_s"] for s in actor_steps])
    p_ekf = np.array([s["ekf"]["position_ned_m"] for s in actor_steps])
    v_ekf = np.array([s["ekf"]["velocity_ned_mps"] for s in actor_steps])
    p_true, v_true, q_true = _truth_at(truth, t)
    period = np.diff(t) if len(t) > 1 else np.array([math.nan])
    lockstep_s = _lockstep_period_s(meta)
    # The SITL holds at each boundary k * period; a setpoint stamped t acts from the first boundary >= t.
    delay = np.ceil(t / lockstep_s - 1e-9) * lockstep_s - t

    start = (meta.get("trial") or {}).get("start_m")
    start_ned = None if start is None else mission_to_ned(start)
    start_offset = math.nan if start_ned is None else float(np.linalg.norm(p_true[0] - start_ned))

    spec = runtime.spec
    truth_stack = DepthStack(spec)
    newest: list[NDArray[np.uint8]] = []
    replay_max = 0
    vs_truth_codes: list[float] = []
    vs_truth_pixels: list[float] = []
    action_gaps: list[float] = []
    vel_err: list[float] = []
    tgt_true: list[NDArray[np.float64]] = []
    tgt_logged: list[NDArray[np.float64]] = []
    consistent = True
    clamped: list[bool] = []
    change: list[float] = []
    for i, s in enumerate(actor_steps):
        stack = log.depth_of(s)
        assert stack is not None
        frame = stack[-1]
        newest.append(frame)
        ekf_frame = encode_depth(renderer.render(s["ekf"]["position_ned_m"], s["quaternion_wxyz"]), spec)
        replay_max = max(replay_max, int(np.max(np.abs(ekf_frame.astype(int) - frame.astype(int)))))
        true_frame = encode_depth(renderer.render(p_true[i], q_true[i]), spec)
        diff = np.abs(true_frame.astype(int) - frame.astype(int))
        vs_truth_codes.append(float(diff.mean()))
        vs_truth_pixels.append(float(np.mean(diff * spec.depth_full_scale_m / 255.0 > DEPTH_TOLERANCE_M)))
        expected = [newest[max(0, i - j * spec.stack_stride)] for j in range(spec.stack_size - 1, -1, -1)]
        consistent = consistent and bool(np.array_equal(np.stack(expected), stack))
        if i == 0:
            truth_stack.reset(true_frame)
        else:
            truth_stack.push(true_frame)
        logged_v = np.asarray(s["actor"]["velocity"], dtype=np.float64)
        previous = logged_v[2:] if spec.previous_setpoint else None  # the pipeline's state as the flight had it
        obs_true = {DEPTH_KEY: truth_stack.array(),
                    VELOCITY_KEY: velocity_observation(v_true[i], runtime.route, spec, previous),
                    TARGET_KEY: target_observation(p_true[i], runtime.route, spec)}
        vel_err.append(float(np.linalg.norm(logged_v - obs_true[VELOCITY_KEY])))
        tgt_true.append(np.asarray(obs_true[TARGET_KEY], dtype=np.float64))
        tgt_logged.append(np.asarray(s["actor"]["target"], dtype=np.float64))
        action = s["actor"].get("action")
        if action is not None:
            action_gaps.append(float(np.linalg.norm(np.asarray(action) - bundle.act(obs_true))))
        if s["setpoint"]["kind"] == "actor" and action is not None:
            if previous is not None:
                runtime.shaper.sent(previous)
            raw = runtime.setpoint(action, s["ekf"]["position_ned_m"]).velocity_ned_mps
            d = float(np.linalg.norm(np.asarray(s["setpoint"]["velocity_ned_mps"]) - raw))
            change.append(d)
            clamped.append(d > LIMITER_TOLERANCE_MPS)
    target_deg = _angle_deg(np.array(tgt_logged), np.array(tgt_true)) if spec.target_dim == 2 \
        else np.abs(np.array(tgt_logged) - np.array(tgt_true))[:, 0]

    return TrialGap(
        log_dir=str(log_dir), seed=(meta.get("trial") or {}).get("seed"), steps=len(actor_steps),
        step_period_mean_s=float(np.mean(period)), step_period_max_s=float(np.max(period)),
        setpoint_delay_mean_s=float(np.mean(delay)),
        ekf_position_error_mean_m=float(np.mean(np.hypot(*(p_ekf - p_true)[:, :2].T))),
        ekf_position_error_max_m=float(np.max(np.hypot(*(p_ekf - p_true)[:, :2].T))),
        ekf_velocity_error_mean_mps=float(np.mean(np.hypot(*(v_ekf - v_true)[:, :2].T))),
        start_speed_mps=float(np.hypot(v_true[0, 0], v_true[0, 1])), start_offset_m=start_offset,
        velocity_input_error_mean_mps=float(np.mean(vel_err)), target_input_error_mean_deg=float(np.mean(target_deg)),
        depth_replay_max_code=replay_max, depth_vs_truth_mean_code=float(np.mean(vs_truth_codes)),
        depth_vs_truth_pixels=float(np.mean(vs_truth_pixels)), stack_consistent=consistent,
        action_gap_mean=float(np.mean(action_gaps)) if action_gaps else math.nan,
        clamped_fraction=float(np.mean(clamped)) if clamped else math.nan,
        limiter_change_mean_mps=float(np.mean(change)) if change else math.nan)


def trial_dirs(path: str | Path) -> list[tuple[Path, dict[str, str]]]:
    """The trial folders of an evaluation folder (with their trials.csv rows), or the one trial folder given."""
    path = Path(path)
    table = path / "trials.csv"
    if table.exists():
        with table.open(encoding="utf-8") as f:
            return [(Path(r["log_dir"]), r) for r in csv.DictReader(f) if r.get("log_dir")]
    if (path / "policy.jsonl").exists():
        return [(path, {})]
    raise FileNotFoundError(f"{path}: neither an evaluation folder (trials.csv) nor a trial folder (policy.jsonl)")


_COLUMNS = ("ekf_position_error_mean_m", "ekf_velocity_error_mean_mps", "start_speed_mps", "start_offset_m",
            "velocity_input_error_mean_mps", "target_input_error_mean_deg", "depth_vs_truth_mean_code",
            "depth_vs_truth_pixels",
            "action_gap_mean", "clamped_fraction", "limiter_change_mean_mps", "setpoint_delay_mean_s",
            "step_period_max_s")


def main(argv: list[str] | None = None) -> int:
    """Print one line per trial and the means (or `--json`: one object per trial and the means)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("paths", nargs="+", help="evaluation folders (with trials.csv) or trial log folders")
    parser.add_argument("--env-json", default=None, help="a JSON list of env trial results (policy.evaluate "
                                                         "TrialResult.as_dict) to show each seed's env outcome")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    from benchmarks.machine import describe_machine

    env_outcome: dict[int, str] = {}
    if args.env_json:
        env_outcome = {int(r["seed"]): str(r["outcome"]) for r in json.loads(Path(args.env_json).read_text())}
    gaps, rows = [], []
    bundles: dict[str, ActorBundle] = {}
    for path in args.paths:
        for log_dir, row in trial_dirs(path):
            meta_bundle = read_policy_log(log_dir).meta["bundle"]
            bundle = bundles.setdefault(meta_bundle, ActorBundle.load(meta_bundle))
            gap = trial_gap(log_dir, bundle)
            gaps.append(gap)
            rows.append(row)
            if not args.json:
                figures = " ".join(f"{name}={getattr(gap, name):.3f}" for name in _COLUMNS)
                env = env_outcome.get(gap.seed, "") if gap.seed is not None else ""
                print(f"seed {gap.seed} full={row.get('outcome', '?')} env={env or '?'} steps={gap.steps} "
                      f"stack_ok={gap.stack_consistent} depth_replay_max={gap.depth_replay_max_code} {figures}")
    means = {name: float(np.nanmean([getattr(g, name) for g in gaps])) for name in _COLUMNS}
    means["stack_consistent_all"] = all(g.stack_consistent for g in gaps)
    means["depth_replay_max_code"] = max(g.depth_replay_max_code for g in gaps)
    if args.json:
        print(json.dumps({"trials": [asdict(g) | {"outcome": r.get("outcome")} for g, r in zip(gaps, rows,
                                                                                              strict=True)],
                          "means": means, "machine": describe_machine()}, default=str))
    else:
        print(f"means over {len(gaps)} trials: " + " ".join(f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}"
                                                       for k, v in means.items()))
        print(f"machine: {describe_machine()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
