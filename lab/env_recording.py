"""One trial of `snakefly evaluate --pipeline env` flown again in the env, as a Rerun recording (file or viewer).

`record_env_trial(bundle, mission, seed, trial, out_path, view)` re-flies trial `trial` exactly as `snakefly
evaluate` flies it (`policy.evaluate.run_trial` with env seed `sim.world.trials.trial_seed(seed, trial)`, in the
env the bundle's manifest describes) and logs, to a file and/or a viewer (lab/viewer.py), on lab/recording.py's
`vehicle_time` timeline (here the env's clock, seconds since the episode's start), with lab/recording.py's
entity paths where the meaning is the same:

* the mission's static geometry (`lab.recording.log_mission`);
* `world/truth/vehicle`, `world/truth/position`, `truth/position_m`: the true pose and position
  (`info["true_position_m"]`) after the reset and after every step; `world/truth/path`: the path so far, after
  every step; `world/truth/trail` (static): all of it;
* `actor/action`: the action the env was given (two scalars in [-1, 1]), and `setpoint/velocity_mps`: the velocity
  setpoint it commanded (`info["setpoint_velocity_mps"]`, mission frame), at each step's start;
  `world/setpoint`: that setpoint as an arrow from the true position;
* `reward/<term>`: each of the paper's reward terms of the step (`info["reward_<term>"]`, policy/rewards.py:
  margin, towards, smooth, goal, collision, forward, and total), at the step's end;
* `world/camera` (at the true pose) and `world/camera/depth`: the newest frame of the observation's depth stack,
  in metres, after the reset and after every step;
* `metrics/...` and one `events` line: the trial's metrics (the evaluation's, `TrialResult.metrics`, over its
  true trajectory and setpoints), as lab/recording.py's `log_metrics` logs a flight's.

Its default blueprint is lab/recording.py's with the reward terms among the plots (`env_blueprint`).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import rerun as rr
from numpy.typing import NDArray

from lab.recording import (
    ENTITY_ACTION,
    ENTITY_CAMERA,
    ENTITY_DEPTH,
    ENTITY_DEPTH_STACK,
    ENTITY_SETPOINT,
    ENTITY_SETPOINT_ARROW,
    ENTITY_TRUTH_PATH,
    ENTITY_TRUTH_POSITION,
    ENTITY_TRUTH_SCALARS,
    ENTITY_TRUTH_TRAIL,
    ENTITY_TRUTH_VEHICLE,
    SETPOINT_COLOR,
    TIMELINE,
    TRUTH_COLOR,
    TRUTH_TRAIL_COLOR,
    GrowingPath,
    body_quaternion_mission_xyzw,
    close_stream,
    flight_blueprint,
    log_metrics,
    log_mission,
    open_stream,
)
from policy.bundle import ActorBundle
from policy.env import NavEnv
from policy.evaluate import TrialResult, evaluation_env, run_trial
from policy.observation import DEPTH_KEY
from sim.world.frames import mission_to_ned
from sim.world.mission import Mission
from sim.world.render import uint8_to_depth
from sim.world.trials import trial_seed

if TYPE_CHECKING:
    from lab.viewer import ViewTarget

ENTITY_REWARD = "reward"
"""`reward/<term>`: one scalar per step for each reward term."""
_REWARD_PREFIX = "reward_"


class _RecordingEnv:
    """The env as `run_trial` flies it, logging every reset and step to a recording stream."""

    def __init__(self, env: NavEnv, rec: rr.RecordingStream) -> None:
        self._env = env
        self._rec = rec
        self._full_scale_m = float(env.observation_spec.depth_full_scale_m)
        self._time_s = 0.0
        self.path = GrowingPath(ENTITY_TRUTH_PATH, TRUTH_COLOR, period_s=0.0)
        self.steps = 0

    @property
    def trail(self) -> list[NDArray[np.float64]]:
        """The true positions so far: after the reset and after every step."""
        return self.path.points

    def __getattr__(self, name: str) -> Any:  # mission, scene, ... for run_trial
        return getattr(self._env, name)

    def reset(self, **kwargs: Any) -> tuple[dict[str, Any], dict[str, Any]]:
        obs, info = self._env.reset(**kwargs)
        log_mission(self._rec, self._env.mission)
        camera = self._env.config.camera
        self._rec.log(ENTITY_CAMERA, rr.Pinhole(focal_length=camera.focal_px, width=camera.width_px,
                                                height=camera.height_px, camera_xyz=rr.ViewCoordinates.FRD,
                                                image_plane_distance=0.5), static=True)
        self._log_state(obs, info)
        return obs, info

    def step(self, action: NDArray[np.float32]) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self._env.step(action)
        rec = self._rec
        rec.set_time(TIMELINE, duration=self._time_s)  # the step's start: when its setpoint was commanded
        setpoint = np.asarray(info["setpoint_velocity_mps"], dtype=np.float64)
        rec.log(ENTITY_ACTION, rr.Scalars(np.asarray(action, dtype=np.float64)))
        rec.log(ENTITY_SETPOINT, rr.Scalars(setpoint))
        rec.log(ENTITY_SETPOINT_ARROW, rr.Arrows3D(vectors=[setpoint], origins=[self.trail[-1]],
                                                   colors=[SETPOINT_COLOR]))
        self._log_state(obs, info)
        for key, value in info.items():
            if key.startswith(_REWARD_PREFIX):
                rec.log(f"{ENTITY_REWARD}/{key[len(_REWARD_PREFIX):]}", rr.Scalars([float(value)]))
        self.steps += 1
        return obs, reward, terminated, truncated, info

    def _log_state(self, obs: Mapping[str, Any], info: Mapping[str, Any]) -> None:
        """The true pose and position, the camera and the newest depth frame, at the env's time after a step."""
        rec = self._rec
        self._time_s = float(info["time_s"])
        rec.set_time(TIMELINE, duration=self._time_s)
        position = np.array(info["true_position_m"], dtype=np.float64)
        self.path.add(rec, self._time_s, position)
        vehicle = self._env.autopilot.vehicle
        q_wxyz = np.asarray(vehicle.quaternion_wxyz(), dtype=np.float64)
        rec.log(ENTITY_TRUTH_VEHICLE, rr.Transform3D(translation=position,
                                                     quaternion=rr.Quaternion(xyzw=body_quaternion_mission_xyzw(q_wxyz))))
        rec.log(ENTITY_TRUTH_POSITION, rr.Points3D([position], colors=[TRUTH_COLOR], radii=[0.08]))
        rec.log(ENTITY_TRUTH_SCALARS, rr.Scalars(position))
        origin, axes = self._env.renderer.camera_pose_mission(mission_to_ned(position), q_wxyz)
        rec.log(ENTITY_CAMERA, rr.Transform3D(translation=origin, mat3x3=axes))
        stack = np.asarray(obs[DEPTH_KEY])  # oldest first, newest last
        rec.log(ENTITY_DEPTH, rr.DepthImage(uint8_to_depth(stack[-1], self._full_scale_m), meter=1.0,
                                            depth_range=(0.0, self._full_scale_m)))
        rec.log(ENTITY_DEPTH_STACK, rr.DepthImage(uint8_to_depth(np.hstack(list(stack)), self._full_scale_m),
                                                  meter=1.0, depth_range=(0.0, self._full_scale_m)))


def env_blueprint(mission: Mission | None = None) -> Any:
    """The default layout of an env trial's recording: lab.recording's, with the reward terms beside the actor."""
    return flight_blueprint([("actor output (route frame, -1..1)", [ENTITY_ACTION]),
                             ("setpoint (m/s)", [ENTITY_SETPOINT]),
                             ("reward terms", [f"{ENTITY_REWARD}/**"])], mission=mission)


def record_env_trial(bundle: ActorBundle, mission: str | Mission, seed: int, trial: int, out_path: Path | None,
                     view: ViewTarget | None = None) -> tuple[TrialResult, Path | None]:
    """Fly trial `trial` of `snakefly evaluate --seed seed` again in the env; write it to `out_path` and/or stream it
    to `view` (lab.viewer).

    Returns the trial's result (the same as `evaluate`'s for that trial) and the recording's path.
    """
    out_path = None if out_path is None else Path(out_path)
    env = evaluation_env(bundle, mission)
    label = mission if isinstance(mission, str) else mission.name
    s = trial_seed(seed, trial)
    rec = open_stream(f"{label}:env:seed{seed}:trial{trial}", out_path, view,
                      env_blueprint(None if isinstance(mission, str) else mission))
    try:
        recording_env = _RecordingEnv(env, rec)
        result = run_trial(bundle, recording_env, s, label)  # type: ignore[arg-type]  # a NavEnv that records
        recording_env.path.log(rec)
        if len(recording_env.trail) >= 2:
            rec.log(ENTITY_TRUTH_TRAIL, rr.LineStrips3D([np.asarray(recording_env.trail)],
                                                        colors=[TRUTH_TRAIL_COLOR], radii=[0.015]), static=True)
        log_metrics(rec, result.metrics, result.trajectory, result.setpoints, env.mission,
                    "the env's true trajectory")
    finally:
        close_stream(rec)
    return result, out_path


def record_env_trial_line(bundle: ActorBundle, mission: str | Mission, seed: int, trial: int, out_path: Path | None,
                          view: ViewTarget | None = None) -> str:
    """`record_env_trial`, and the one line `snakefly evaluate` prints about it (a web viewer served for `view`
    stays up until Ctrl-C before it returns; the line is then what it says)."""
    result, path = record_env_trial(bundle, mission, seed, trial, out_path, view)
    what = f"trial {trial}, seed {result.seed}, {result.steps} steps, {result.outcome}"
    line = f"recording: {path} ({what}); open it with snakefly view {path}" if path is not None else \
        f"viewer: streamed the trial ({what})"
    if view is not None and view.serves:
        print(line, file=view.stream, flush=True)
        view.hold()
        view.close()
        return "viewer: stopped"
    return line
