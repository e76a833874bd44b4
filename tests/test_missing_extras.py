"""Without the optional extras, a command that needs one says so in one line and exits with code 2.

The companion computer's install (`pip install .`) has no JSBSim, Gymnasium, torch, onnx, TensorBoard or Rerun.
Building such a venv here would take minutes, so the real command line (`python -m snakefly`, the same
`snakefly.cli:main` as the `snakefly` entry point) runs in a child process with an import blocker in
front: a directory first on PYTHONPATH whose `sitecustomize.py` (run by every interpreter at start-up)
puts a `sys.meta_path` finder first that raises ModuleNotFoundError for those packages, as if they were
not installed, while everything else imports as usual. The children run in a temporary directory, so a
command that went further than it should would leave nothing in the work tree.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from sitl_fixtures import free_udp_port

ROOT = Path(__file__).resolve().parent.parent
EXTRA_PACKAGES = ("gymnasium", "jsbsim", "torch", "onnx", "tensorboard", "rerun")

_BLOCKER = '''\
"""Simulate the companion install: the optional extras' packages cannot be imported."""
import sys

BLOCKED = {blocked!r}


class _Blocker:
    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] in BLOCKED:
            raise ModuleNotFoundError(f"No module named {{name!r}}", name=name)
        return None


sys.meta_path.insert(0, _Blocker())
'''


def _blocker_dir(directory: Path, blocked: tuple[str, ...]) -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    (directory / "sitecustomize.py").write_text(_BLOCKER.format(blocked=set(blocked)), encoding="utf-8")
    return directory


def _run(blocker: Path, cwd: Path, *args: str, module: str = "snakefly") -> subprocess.CompletedProcess[str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join((str(blocker), str(ROOT)))
    return subprocess.run([sys.executable, "-m", module, *args], capture_output=True, text=True, cwd=cwd, env=env,
                          timeout=60)


@pytest.fixture(scope="module")
def companion(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The blocker for every extra's package, checked to work."""
    blocker = _blocker_dir(tmp_path_factory.mktemp("companion"), EXTRA_PACKAGES)
    for package in EXTRA_PACKAGES:
        probe = subprocess.run([sys.executable, "-c", f"import {package}"], capture_output=True, text=True,
                               env=dict(os.environ, PYTHONPATH=str(blocker)), timeout=60)
        assert probe.returncode != 0 and f"No module named '{package}'" in probe.stderr, probe.stderr
    return blocker


# (the command line, the extra it needs, the package it misses first)
NEEDS_AN_EXTRA = [
    (["evaluate", "--policy", "w_smooth", "--mission", "ts1", "--trials", "1"], "sim", "gymnasium"),
    (["evaluate", "--policy", "w_smooth", "--mission", "ts1", "--trials", "1", "--pipeline", "full"], "sim",
     "jsbsim"),  # the SITLs it starts need JSBSim: told before the first one fails
    (["train", "--mission", "train", "--variant", "w_smooth", "--out", "run"], "train", "torch"),
    (["train", "--help"], "train", "torch"),  # its options come from the training code
    (["sitl", "--duration", "1", "--no-gcs", "--offboard-port", "0", "--offboard-remote-port", "{port}"], "sim",
     "jsbsim"),
    (["fly", "--mission", "ts1"], "sim", "jsbsim"),
    (["export", "run", "-o", "actor.snakefly"], "train", "torch"),
    (["reproduce", "table1", "--out", "repro", "--use-shipped", "--trials", "1"], "sim", "jsbsim"),
    (["view", "flight.rrd"], "view", "rerun"),
    (["replay", "some_log_dir", "--record", "flight.rrd"], "view", "rerun"),  # told before the replay runs
    (["replay", "some_log_dir", "--view"], "view", "rerun"),
    (["bridge", "--connect", "udpin:0.0.0.0:14540", "--mission", "ts1", "--policy", "w_smooth", "--view"], "view",
     "rerun"),  # the lab's --view around the companion computer's command: told before it connects
]


@pytest.mark.parametrize(("argv", "extra", "package"), NEEDS_AN_EXTRA,
                         ids=["evaluate", "evaluate-full", "train", "train-help", "sitl", "fly", "export", "reproduce",
                              "view", "replay-record", "replay-view", "bridge-view"])
def test_a_command_without_its_extra_says_which_in_one_line(companion: Path, tmp_path: Path, argv: list[str],
                                                            extra: str, package: str) -> None:
    argv = [a.replace("{port}", str(free_udp_port())) for a in argv]
    proc = _run(companion, tmp_path, *argv)
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    (line,) = lines
    assert line.startswith(f"snakefly: error: `snakefly {argv[0]}` needs "), line
    assert f"({package} is not installed)" in line, line
    assert f"pip install 'snakefly[{extra}]'" in line and f"pip install '.[{extra}]'" in line, line
    assert "Traceback" not in proc.stdout
    assert list(tmp_path.iterdir()) == [], "the command went on without its extra"


@pytest.mark.parametrize("argv", [["--help"], ["scene", "list"], ["scene", "check", str(ROOT / "missions/ts1.yaml")],
                                  ["bridge", "--help"], ["replay", "--help"], ["fly", "--help"]],
                         ids=["help", "scene-list", "scene-check", "bridge-help", "replay-help", "fly-help"])
def test_commands_that_need_no_extra_still_work_without_them(companion: Path, tmp_path: Path,
                                                             argv: list[str]) -> None:
    proc = _run(companion, tmp_path, *argv)
    assert proc.returncode == 0, proc.stderr
    assert "not installed" not in proc.stderr
    if argv == ["scene", "list"]:
        assert "ts1" in proc.stdout and "ts3" in proc.stdout


def test_the_training_extra_alone_is_named_when_the_simulator_is_there(tmp_path: Path) -> None:
    blocker = _blocker_dir(tmp_path / "no_train", ("torch", "onnx", "tensorboard"))
    work = tmp_path / "work"
    work.mkdir()
    proc = _run(blocker, work, "export", "run", "-o", "actor.snakefly")
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip().splitlines() == [
        "snakefly: error: `snakefly export` needs the training extra (torch is not installed): "
        "pip install 'snakefly[train]' (from a clone: pip install '.[train]')"]


def test_a_missing_module_that_is_no_extra_is_a_bug_with_its_traceback(tmp_path: Path) -> None:
    # matplotlib is a base dependency: missing, it is a broken install, not a user's mistake.
    blocker = _blocker_dir(tmp_path / "no_matplotlib", ("matplotlib",))
    work = tmp_path / "work"
    work.mkdir()
    proc = _run(blocker, work, "scene", "plot", "ts1", "-o", str(work / "ts1.png"))
    assert proc.returncode == 1, proc.stderr
    assert "Traceback" in proc.stderr and "ModuleNotFoundError: No module named 'matplotlib'" in proc.stderr
    assert "pip install" not in proc.stderr


@pytest.mark.parametrize("pipeline", ["env", "full"])
def test_evaluate_view_trial_without_the_viewer_extra_is_told_before_any_trial(tmp_path: Path, pipeline: str) -> None:
    blocker = _blocker_dir(tmp_path / "no_rerun", ("rerun",))
    work = tmp_path / "work"
    work.mkdir()
    proc = _run(blocker, work, "evaluate", "--policy", "w_smooth", "--mission", "ts1", "--trials", "1",
                "--pipeline", pipeline, "--view-trial", "0", "--record", "trial.rrd")
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    assert proc.stderr.strip().splitlines() == [
        "snakefly: error: `snakefly evaluate` needs the viewer extra (rerun is not installed): "
        "pip install 'snakefly[view]' (from a clone: pip install '.[view]')"]
    assert proc.stdout == "" and list(work.iterdir()) == [], "a trial flew without the viewer extra"
