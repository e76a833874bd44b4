"""`snakefly train`, `evaluate` and `export` as a user runs them: the CI smoke test and the bad inputs.

The smoke run is real (the env's JSBSim vehicle, the LSTM-DDPG agent, ONNX export, onnxruntime): a few
hundred env steps with a small batch and buffer so that it stays well under a minute on two cores.
The commands are parsed and run exactly as `snakefly` does (policy.cli.register on a fresh parser).
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from policy import cli
from policy.action import ActionConfig
from policy.bundle import ActorBundle
from policy.config import PAPER_VARIANTS
from policy.ddpg import DDPGAgent
from policy.env import EnvConfig, NavEnv, env_deployment
from policy.run_config import (
    MOVED_KEYS,
    RUN_FORMAT_VERSION,
    RunConfig,
    load_run_config,
    read_config_file,
    resume_config,
    translate_v1_sections,
)
from sim.errors import UserInputError
from sim.world.render import CameraConfig
from sim.world.scenegen import SceneGenConfig

SMOKE_OPTIONS = ["--steps", "300", "--learning-starts", "100", "--batch-size", "32", "--buffer-size", "3000",
                 "--log-every-steps", "100", "--eval-every-steps", "300", "--checkpoint-every-steps", "100",
                 "--eval-episodes", "1", "--seed", "3", "--update-threads", "1"]


def snakefly(*argv: str) -> int:
    """Parse and run one policy command the way the `snakefly` entry point does."""
    parser = argparse.ArgumentParser(prog="snakefly")
    cli.register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args([str(a) for a in argv])
    return args.func(args)


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    run_dir = tmp_path_factory.mktemp("runs") / "smoke"
    assert snakefly("train", "--mission", "train", "--out", run_dir, *SMOKE_OPTIONS) == 0
    return run_dir


def _rows(run_dir: Path) -> list[dict[str, str]]:
    with (run_dir / "progress.csv").open(newline="") as f:
        return list(csv.DictReader(f))


def test_smoke_run_writes_logs_checkpoints_config_curve_and_bundle(smoke_run: Path) -> None:
    for name in ("config.json", "progress.csv", "checkpoints/latest.pt", "checkpoints/latest.json",
                 "checkpoints/best.pt", "checkpoints/best.json", "actor.snakefly", "curve.png"):
        assert (smoke_run / name).is_file(), name
    rows = _rows(smoke_run)
    assert [int(r["step"]) for r in rows] == [100, 200, 300]
    assert int(rows[-1]["updates"]) == 200  # update_to_data 1 after learning_starts 100
    assert float(rows[-1]["critic_loss"]) >= 0.0 and np.isfinite(float(rows[-1]["critic_loss"]))
    assert rows[-1]["eval_train_success_rate"] != "" and rows[0]["eval_train_success_rate"] == ""
    assert 0.0 <= float(rows[-1]["eval_train_cac_percent"]) <= 100.0
    config = json.loads((smoke_run / "config.json").read_text())
    assert config["sections"]["ddpg"]["batch_size"] == 32 and config["sections"]["ddpg"]["seed"] == 3
    assert config["sections"]["rewards"]["use_smoothness"] is True  # the w_smooth variant
    assert config["env"]["camera"]["width_px"] == 32 and isinstance(config["command"], list)
    assert config["version"] == RUN_FORMAT_VERSION and config["sections"]["camera"]["width_px"] == 32
    assert config["sections"]["env"] == {"policy_rate_hz": 10.0, "stack_size": 4, "stack_stride": 1,
                                         "sensor_noise": True, "stall_window_s": 0.0}
    assert (smoke_run / "curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert DDPGAgent.load(smoke_run / "checkpoints" / "latest.pt").env_steps == 300


def test_tensorboard_events_hold_the_logged_scalars(smoke_run: Path) -> None:
    event_accumulator = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")
    acc = event_accumulator.EventAccumulator(str(smoke_run / "tb"))
    acc.Reload()
    returns = acc.Scalars("train/return_recent")
    assert [e.step for e in returns][-1] == 300
    assert [e.step for e in acc.Scalars("eval/train_success_rate")] == [300]


def test_bundle_matches_the_torch_actor_on_recorded_observations(smoke_run: Path) -> None:
    bundle = ActorBundle.load(smoke_run / "actor.snakefly")
    agent = DDPGAgent.load(smoke_run / "checkpoints" / "best.pt")
    env = NavEnv(load_run_config(smoke_run).env_config())
    obs, _ = env.reset(seed=5)
    worst = 0.0
    for _ in range(30):
        action = bundle.act(obs)
        worst = max(worst, float(np.abs(action - agent.act(obs)).max()))
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            obs, _ = env.reset()
    assert worst <= 1e-5


def test_export_command_writes_a_loadable_bundle(smoke_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "latest.snakefly"
    assert snakefly("export", smoke_run, "-o", out, "--checkpoint", "latest") == 0
    bundle = ActorBundle.load(out)
    assert bundle.manifest["training"]["checkpoint"] == "latest"
    assert bundle.manifest["training"]["env_steps"] == 300
    assert bundle.depth_shape == (4, 12, 32)


def test_evaluate_json_of_the_exported_bundle(smoke_run: Path, capsys: pytest.CaptureFixture[str]) -> None:
    capsys.readouterr()
    code = snakefly("evaluate", "--policy", smoke_run / "actor.snakefly", "--mission", "train", "--trials", "2",
                    "--seed", "7", "--json")
    assert code == 0
    report = json.loads(capsys.readouterr().out)
    for key in ("trials", "success_rate", "avg_acceleration_mps2", "avg_curvature_per_m", "cac_percent",
                "path_length_m", "min_clearance_m", "missions"):
        assert key in report, key
    assert report["trials"] == 2 and report["seed"] == 7 and report["pipeline"] == "env"
    assert 0.0 <= report["success_rate"] <= 1.0
    assert 0.0 <= report["cac_percent"] <= 100.0
    assert sum(report["outcomes"].values()) == 2
    assert report["min_clearance_m"] is not None and report["min_clearance_m"] < 10.0
    for key in ("avg_acceleration_mps2", "avg_curvature_per_m"):  # NA (None) unless a trial succeeded
        assert (report[key] is None) == (report["success_rate"] == 0.0)
    assert report["missions"]["train"]["trials"] == 2


def test_resume_continues_the_step_counter_and_the_logs(smoke_run: Path, tmp_path: Path) -> None:
    run_dir = tmp_path / "resumed"
    shutil.copytree(smoke_run, run_dir)
    assert snakefly("train", "--mission", "train", "--out", run_dir, "--resume", "--steps", "400") == 0
    assert DDPGAgent.load(run_dir / "checkpoints" / "latest.pt").env_steps == 400
    rows = _rows(run_dir)
    assert [int(r["step"]) for r in rows] == [100, 200, 300, 400]
    # The refill after a resume (max(learning_starts, batch) = 100 steps) runs no updates.
    assert int(rows[-1]["updates"]) == 200 and int(rows[-1]["updates_skipped"]) == 100
    config = json.loads((run_dir / "config.json").read_text())
    assert config["sections"]["train"]["steps"] == 400  # the raised total; the resume is recorded too
    assert config["resumes"][-1]["steps"] == 400


def test_wall_time_budget_ends_the_run_normally(smoke_run: Path, tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    run_dir = tmp_path / "budget"
    shutil.copytree(smoke_run, run_dir)
    spent = json.loads((run_dir / "checkpoints" / "latest.json").read_text())["wall_time_s"]
    assert spent > 0.0
    capsys.readouterr()
    # The smoke run's wall clock already exceeds this budget: the resumed run ends at once, exporting normally.
    assert snakefly("train", "--mission", "train", "--out", run_dir, "--resume", "--steps", "400",
                    "--wall-time-budget-s", str(spent / 2)) == 0
    assert "wall-time budget spent at step 300" in capsys.readouterr().out
    assert DDPGAgent.load(run_dir / "checkpoints" / "latest.pt").env_steps == 300
    assert (run_dir / "actor.snakefly").is_file()


def test_fine_tune_from_a_checkpoint_selecting_on_held_out_generated_scenes(smoke_run: Path,
                                                                           tmp_path: Path) -> None:
    run_dir = tmp_path / "fine_tune"
    options = list(SMOKE_OPTIONS)
    options[options.index("--steps") + 1] = "200"
    options[options.index("--eval-every-steps") + 1] = "100"
    assert snakefly("train", "--mission", "generated", "--out", run_dir, *options, "--init-from",
                    smoke_run / "checkpoints" / "latest.pt", "--actor-lr", "1e-5", "--eval-missions",
                    "generated,ts1", "--select-missions", "generated") == 0
    rows = _rows(run_dir)
    assert rows[0]["eval_generated_success_rate"] != "" and rows[0]["eval_ts1_success_rate"] != ""
    best = json.loads((run_dir / "checkpoints" / "best.json").read_text())
    assert set(best["reports"]) == {"generated", "ts1"}
    # The best checkpoint is chosen on the generated scenes alone: its score is theirs, not the mean with ts1.
    assert best["score"] == [best["reports"]["generated"]["success_rate"], best["reports"]["generated"]["cac_percent"]]
    assert DDPGAgent.load(run_dir / "checkpoints" / "latest.pt").warm_started
    # The bundle says what chose it and carries the checkpoint's own figures, besides the whole run's.
    training = ActorBundle.load(run_dir / "actor.snakefly").manifest["training"]
    assert training["checkpoint"] == "best" and training["selected_on"] == ["generated"]
    assert training["episodes"] == best["episodes"] and training["wall_time_s"] == best["wall_time_s"]
    assert training["episodes"] <= training["run_episodes"]
    assert 0.0 < training["wall_time_s"] <= training["run_wall_time_s"]


def _error(capsys: pytest.CaptureFixture[str], *argv: str) -> str:
    capsys.readouterr()
    assert snakefly(*argv) == 2
    return capsys.readouterr().err


def test_bad_inputs_exit_2_with_a_clear_message(tmp_path: Path, smoke_run: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    assert "no_such_scene" in _error(capsys, "train", "--mission", "no_such_scene", "--out", out)
    err = _error(capsys, "train", "--variant", "w_smoth", "--out", out)
    assert "w_smoth" in err and "wo_smooth" in err
    assert "--gamma" in _error(capsys, "train", "--gamma", "high", "--out", out)
    assert "gamma" in _error(capsys, "train", "--gamma", "1.5", "--out", out)
    assert "already holds a run" in _error(capsys, "train", "--out", smoke_run, *SMOKE_OPTIONS)
    assert "no such directory" in _error(capsys, "export", tmp_path / "missing", "-o", tmp_path / "a.snakefly")
    assert "no such directory" in _error(capsys, "train", "--out", tmp_path / "empty", "--resume")
    err = _error(capsys, "train", "--out", smoke_run, "--resume", "--gamma", "0.5")
    assert "cannot change on resume" in err and "ddpg.gamma" in err

    bad_field = tmp_path / "bad_field.yaml"
    bad_field.write_text("ddpg:\n  actor_learning_rate: 0.001\n")
    err = _error(capsys, "train", "--config", bad_field, "--out", out)
    assert "ddpg.actor_learning_rate" in err and "actor_lr" in err
    bad_yaml = tmp_path / "bad.yaml"
    bad_yaml.write_text("ddpg: [unclosed\n")
    assert "not valid YAML" in _error(capsys, "train", "--config", bad_yaml, "--out", out)
    bad_value = tmp_path / "bad_value.yaml"
    bad_value.write_text("train:\n  steps: lots\n")
    assert "train.steps" in _error(capsys, "train", "--config", bad_value, "--out", out)
    err = _error(capsys, "train", "--config", tmp_path / "none.yaml", "--out", out)
    assert "none.yaml" in err and "cannot read" in err
    err = _error(capsys, "train", "--out", out, "--eval-missions", "ts1", "--select-missions", "ts2")
    assert "select_missions" in err and "ts2" in err
    err = _error(capsys, "train", "--out", out, "--scene-door-probability", "1.5")
    assert "door_probability" in err and "1.5" in err
    err = _error(capsys, "train", "--out", out, "--camera-hfov-deg", "200")
    assert "hfov_deg" in err and "200" in err
    err = _error(capsys, "train", "--out", out, "--camera-mount-rpy-deg", "0,10")
    assert "camera.mount_rpy_deg" in err and "3 numbers" in err
    err = _error(capsys, "train", "--out", out, "--eval-stall-s", "-5")
    assert "eval_stall_s" in err and "-5" in err
    err = _error(capsys, "train", "--out", out, "--init-from", tmp_path / "nothing.pt")
    assert "init_from" in err and "nothing.pt" in err
    err = _error(capsys, "train", "--out", out, "--init-from", smoke_run / "checkpoints" / "latest.pt",
                 "--lstm-hidden", "64")
    assert "lstm_hidden" in err and "same network settings" in err
    assert not out.exists()  # nothing was created by a refused command

    # This test drives policy/cli.py's parser alone; the full pipeline is routed by `snakefly evaluate`.
    assert "needs the bridge" in _error(capsys, "evaluate", "--policy", smoke_run / "actor.snakefly", "--mission",
                                     "train", "--trials", "1", "--pipeline", "full")
    assert "no_such_actor" in _error(capsys, "evaluate", "--policy", "no_such_actor", "--mission", "train")
    assert "nowhere" in _error(capsys, "evaluate", "--policy", smoke_run / "actor.snakefly", "--mission",
                               "nowhere", "--trials", "1")


def test_config_file_sets_fields_and_options_win(tmp_path: Path) -> None:
    path = tmp_path / "variant.yaml"
    path.write_text("train:\n  variant: deep_dist\n  eval_missions: [ts1, ts2]\nrewards:\n  r_goal: 80\n"
                    "ddpg:\n  actor_lr: 1e-4\n  lstm_hidden: 64\n")
    overrides = read_config_file(path)
    overrides["ddpg.lstm_hidden"] = 32  # as a command-line option would
    run = RunConfig.build(overrides)
    assert run.train.eval_missions == ("ts1", "ts2")
    assert run.rewards.depth_mode == "deep" and run.rewards.target_encoding == "distance"
    assert run.rewards.use_smoothness is False and run.rewards.r_goal == 80.0
    assert run.ddpg.actor_lr == 1e-4 and run.ddpg.lstm_hidden == 32
    assert run.ddpg.target_dim == 1  # derived from the distance variant


def test_scene_door_probability_reaches_the_training_scenes_only() -> None:
    run = RunConfig.build({"train.mission": "generated", "train.eval_missions": ("generated", "ts3"),
                           "scenes.door_probability": 0.3})
    training = run.env_config().generator
    assert training is not None and training.shape_probabilities[-1] == 0.3
    default = SceneGenConfig().shape_probabilities
    # The other shapes keep their proportions (prisms stay the commonest) and everything sums to 1.
    assert training.shape_probabilities[0] / training.shape_probabilities[1] == pytest.approx(default[0] / default[1])
    assert sum(training.shape_probabilities) == pytest.approx(1.0)
    # Held-out evaluation scenes are the standard distribution, so runs stay comparable.
    assert run.env_config("generated").generator == SceneGenConfig()
    assert RunConfig.build({"train.mission": "train"}).env_config().generator is None


def test_train_help_lists_the_dataclass_fields_with_their_docs(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        snakefly("train", "--help")
    assert exit_info.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "--actor-lr" in text and "Adam learning rate of the actor" in text
    assert "--c1-margin-soft" in text and "--eval-missions" in text and "--no-use-smoothness" in text
    assert "--stall-window-s FLOAT Experimental training rule" in text and "(default: 0.0)" in text
    assert "--r-stall FLOAT R_stall" in text and "(default: -50.0)" in text


def test_the_stall_termination_is_set_for_the_training_env_only() -> None:
    run = RunConfig.build({"env.stall_window_s": 10.0, "rewards.r_stall": -20.0})
    assert run.env_config().stall_window_s == 10.0 and run.rewards.r_stall == -20.0
    # The evaluation envs end by train.eval_stall_s alone; the contract is the default run's.
    assert run.env_config("ts1").stall_window_s == 0.0 and run.env_config("ts1").rewards.r_stall == -20.0
    assert env_deployment(run.env_config()) == env_deployment(RunConfig.build({}).env_config())
    assert RunConfig.build({}).env_config().stall_window_s == 0.0
    with pytest.raises(UserInputError, match="stall_window_s"):
        RunConfig.build({"env.stall_window_s": -1.0})
    with pytest.raises(UserInputError, match="r_stall"):
        RunConfig.build({"rewards.r_stall": 5.0})


# ---- the run's sections, old keys and version-1 runs ----------------------------------------------

# Every env setting a run had before the sections, each at a value other than its default (new keys).
NON_DEFAULT_ENV = {"env.policy_rate_hz": 25.0, "action.speed_limit_mps": 1.5, "camera.width_px": 40,
                   "camera.height_px": 16, "camera.hfov_deg": 100.0, "env.stack_stride": 3, "env.stack_size": 6,
                   "env.sensor_noise": False, "scenes.door_probability": 0.3,
                   "scenes.screened_door_probability": 0.4}


def _doors(p: float, screened: float) -> SceneGenConfig:
    base = SceneGenConfig()
    others = base.shape_probabilities[:-1]
    scale = (1.0 - p) / sum(others)  # the other shapes keep their proportions
    return SceneGenConfig(shape_probabilities=(*(q * scale for q in others), p), screened_door_probability=screened)


def test_the_env_built_from_the_sections_equals_the_env_config_it_stands_for() -> None:
    assert RunConfig.build({}).env_config() == EnvConfig()  # the default run trains in the default env
    generated = {"train.mission": "generated", "train.eval_missions": ("ts1",)}
    assert RunConfig.build(generated).env_config() == EnvConfig(mission="generated", scene_generator=SceneGenConfig())
    run = RunConfig.build({**generated, **NON_DEFAULT_ENV})
    expected = EnvConfig(mission="generated", policy_rate_hz=25.0, action=ActionConfig(speed_limit_mps=1.5),
                         stack_size=6, stack_stride=3, camera=CameraConfig(width_px=40, height_px=16, hfov_deg=100.0),
                         rewards=PAPER_VARIANTS["w_smooth"], sensor_noise=False, scene_generator=_doors(0.3, 0.4))
    assert run.env_config() == expected
    assert run.env_config("ts1") == replace(expected, mission="ts1", scene_generator=None)
    # The agent's inputs follow the env, never given twice.
    assert run.ddpg.depth_shape == (6, 16, 40) and run.ddpg.velocity_scale_mps == 1.5 and run.ddpg.seed == 1
    err = "unknown setting 'ddpg.depth_width_px'"
    with pytest.raises(UserInputError, match=err):
        RunConfig.build({"ddpg.depth_width_px": 40})
    with pytest.raises(UserInputError, match=r"train.camera_width_px is now camera.width_px"):
        RunConfig.build({"train.camera_width_px": 40})


def test_a_config_file_with_an_old_key_names_the_file_the_key_and_the_new_key(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for text, old, new in (("train:\n  camera_width_px: 40\n", "train.camera_width_px", "camera.width_px"),
                           ("train: {scene_door_probability: 0.3}\n", "train.scene_door_probability",
                            "scenes.door_probability"),
                           ("ddpg:\n  stack_k: 6\n", "ddpg.stack_k", "env.stack_size")):
        path = tmp_path / "old.yaml"
        path.write_text(text)
        err = _error(capsys, "train", "--config", path, "--out", tmp_path / "run")
        assert str(path) in err and old in err and new in err
    path.write_text("env: {policy_rate_hz: 25}\ncamera: {hfov_deg: 100, mount_rpy_deg: [0, 10, 0]}\n"
                    "scenes: {door_probability: 0.3}\n")
    run = RunConfig.build(read_config_file(path))
    assert run.env.policy_rate_hz == 25.0 and run.camera.hfov_deg == 100.0 and run.scenes.door_probability == 0.3
    assert run.camera.mount_rpy_deg == (0.0, 10.0, 0.0)
    assert not (tmp_path / "run").exists()


# The flat train section of a version-1 config.json: its keys as that version wrote them.
V1_TRAIN_KEYS = ("camera_height_px", "camera_hfov_deg", "camera_width_px", "checkpoint_every_steps", "eval_episodes",
                 "eval_every_steps", "eval_missions", "eval_seed", "eval_stall_s", "init_from", "log_every_steps",
                 "mission", "policy_rate_hz", "recent_episodes", "scene_door_probability",
                 "scene_screened_door_probability", "seed", "select_missions", "sensor_noise", "speed_limit_mps",
                 "stack_stride", "steps", "variant", "wall_time_budget_s")


def _as_version_1(sections: dict[str, dict]) -> dict[str, dict]:
    """Sections of the current version written as version 1 wrote them (env settings flat in train)."""
    train = {**sections["train"], **{f"camera_{k}": sections["camera"][k] for k in ("width_px", "height_px",
                                                                                   "hfov_deg")},
             "speed_limit_mps": sections["action"]["speed_limit_mps"],
             "scene_door_probability": sections["scenes"]["door_probability"],
             "scene_screened_door_probability": sections["scenes"]["screened_door_probability"],
             **{k: sections["env"][k] for k in ("policy_rate_hz", "stack_stride", "sensor_noise")}}
    assert sorted(train) == sorted(V1_TRAIN_KEYS)
    return {"train": train, "rewards": sections["rewards"], "ddpg": sections["ddpg"]}


def test_version_1_sections_translate_to_the_same_run() -> None:
    for overrides in ({}, {"train.mission": "generated", "train.eval_missions": ("ts1", "generated"),
                           **NON_DEFAULT_ENV}):
        run = RunConfig.build(overrides)
        v1 = json.loads(json.dumps(_as_version_1(run.as_dict())))  # as config.json holds it
        assert RunConfig.from_record({"format": "snakefly-train-run", "version": 1, "sections": v1}, "v1") == run
    # Every moved key lands in a section that has the field.
    sections = translate_v1_sections({"train": {k.partition(".")[2]: 1 for k in MOVED_KEYS if k.startswith("train.")},
                                      "ddpg": {"stack_k": 6}})
    assert set(sections) == {"train", "env", "camera", "action", "scenes", "ddpg"} and sections["train"] == {}
    assert sections["env"]["stack_size"] == 6 and sections["ddpg"] == {"stack_k": 6}
    with pytest.raises(UserInputError, match="version 3"):
        RunConfig.from_record({"format": "snakefly-train-run", "version": 3, "sections": {}}, "config.json")


def test_a_version_1_run_resumes_and_exports(smoke_run: Path, tmp_path: Path) -> None:
    run_dir = tmp_path / "v1"
    shutil.copytree(smoke_run, run_dir)
    record = json.loads((run_dir / "config.json").read_text())
    record.update(version=1, sections=_as_version_1(record["sections"]))
    (run_dir / "config.json").write_text(json.dumps(record))
    assert load_run_config(run_dir) == load_run_config(smoke_run)
    assert resume_config(run_dir, {"train.steps": 400}).train.steps == 400
    out = tmp_path / "v1.snakefly"
    assert snakefly("export", run_dir, "-o", out, "--checkpoint", "latest") == 0
    assert ActorBundle.load(out).depth_shape == (4, 12, 32)


# The options of `snakefly train` before its settings were split into sections: the same names, the same defaults.
KNOWN_OPTIONS = {"--policy-rate-hz": "10.0", "--speed-limit-mps": "2.0", "--camera-width-px": "32",
                 "--camera-height-px": "12", "--camera-hfov-deg": "120.0", "--stack-stride": "1",
                 "--sensor-noise": "True", "--scene-door-probability": "0.1",
                 "--scene-screened-door-probability": "0.0", "--stack-k": "4", "--steps": "300000",
                 "--mission": "train", "--variant": "w_smooth", "--eval-missions": "none", "--actor-lr": "0.0003"}


def test_train_options_keep_their_names_and_defaults(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        snakefly("train", "--help")
    text = capsys.readouterr().out
    for option, default in KNOWN_OPTIONS.items():
        entry = text.split(f"\n  {option}", 1)[1].split("\n\n")[0].split("\n  --")[0]
        assert f"(default: {default})" in " ".join(entry.split()), option
    assert "--no-sensor-noise" in text and "--camera-max-range-m" in text
