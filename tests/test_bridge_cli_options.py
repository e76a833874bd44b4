"""`snakefly fly` / `snakefly bridge` options `--after-link-loss land|resume` and `--realtime [PRIORITY]`.

The options are parsed by the real command line (lab.cli.register_fly and bridge.cli.register on a fresh
parser, as `snakefly` does), bad values exit with code 2 and a message naming the option, the value and
what to give, and the choice reaches the flight: `prepare_inputs` and `build_flight` (what `fly` and
`bridge` run before they connect) build the real MissionFlight, whose SafetyConfig and policy-log meta
record must carry it, without opening its link. Then two whole `fly --json` runs (lockstep SITL, a
constant forward actor in an open corridor, about 6 s each) show the options end to end.

`--realtime` really asks the kernel for SCHED_FIFO, in child processes (the test process itself stays
under the normal scheduler): once with the privilege taken away (RLIMIT_RTPRIO 0 and, for root,
CAP_SYS_NICE dropped from the bounding set before exec), where the flight must go on with a warning,
and once with it, where the process must run under SCHED_FIFO and its own children must not. The
privileged cases are skipped (not passed) on a machine that gives this user no SCHED_FIFO.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import resource
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest
from bundles import write_constant_bundle, write_open_mission

from bridge import cli
from bridge.config import AFTER_LINK_LOSS_RESUME, DEFAULT_SAFETY_CONFIG
from bridge.flight_result import QuietReporter
from bridge.mission_log import read_policy_log
from bridge.realtime import DEFAULT_REALTIME_PRIORITY
from lab import cli as lab_cli

ROOT = Path(__file__).resolve().parent.parent
PR_CAPBSET_DROP = 24
"""prctl option (linux/prctl.h): remove a capability from the bounding set (lost at the next exec)."""
CAP_SYS_NICE = 23
"""linux/capability.h: the capability that allows SCHED_FIFO regardless of RLIMIT_RTPRIO."""


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="snakefly")
    subparsers = parser.add_subparsers(dest="command", required=True)
    lab_cli.register_fly(subparsers)
    cli.register(subparsers)
    return parser


def _bridge_argv(*extra: str) -> list[str]:
    return ["bridge", "--connect", "udpin:127.0.0.1:14540", "--mission", "ts1", "--policy", "x.snakefly", *extra]


@pytest.mark.parametrize("command", ["fly", "bridge"])
def test_options_parse_with_their_defaults(command: str) -> None:
    base = ["fly", "--mission", "ts1"] if command == "fly" else _bridge_argv()
    args = _parser().parse_args(base)
    assert args.after_link_loss == DEFAULT_SAFETY_CONFIG.after_link_loss == "land"
    assert args.realtime is None
    args = _parser().parse_args([*base, "--after-link-loss", "resume", "--realtime"])
    assert args.after_link_loss == AFTER_LINK_LOSS_RESUME
    assert args.realtime == DEFAULT_REALTIME_PRIORITY
    # --realtime takes an optional value; an option after it is not taken for one.
    args = _parser().parse_args([*base, "--realtime", "42", "--after-link-loss", "land"])
    assert args.realtime == 42 and args.after_link_loss == "land"
    options = (lab_cli.FlyOptions if command == "fly" else cli.BridgeOptions).from_args(args)
    assert options.realtime == 42 and cli.safety_config(options) == DEFAULT_SAFETY_CONFIG


@pytest.mark.parametrize(("extra", "expected"), [
    (["--after-link-loss", "hover"], ["--after-link-loss", "'hover'", "'land'", "'resume'"]),
    (["--after-link-loss"], ["--after-link-loss", "expected one argument"]),
    (["--realtime", "0"], ["--realtime", "'0'", "1 to 99"]),
    (["--realtime", "100"], ["--realtime", "'100'", "1 to 99"]),
    (["--realtime", "fast"], ["--realtime", "'fast'", "1 to 99"]),
])
@pytest.mark.parametrize("command", ["fly", "bridge"])
def test_bad_values_exit_2_naming_option_and_fix(command: str, extra: list[str], expected: list[str],
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    base = ["fly", "--mission", "ts1"] if command == "fly" else _bridge_argv()
    with pytest.raises(SystemExit) as exit_info:
        (lab_cli if command == "fly" else cli).main([*base, *extra])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    for text in expected:
        assert text in err, err


def _build(tmp_path: Path, *extra: str) -> cli.MissionFlight:
    """What `snakefly bridge` does before it connects: check the inputs, build the flight (its link stays shut)."""
    tmp_path.mkdir(parents=True, exist_ok=True)
    mission = write_open_mission(tmp_path)
    bundle = write_constant_bundle(tmp_path / "constant.snakefly", (0.5, 0.0))
    log_dir = tmp_path / "log"
    args = _parser().parse_args(["bridge", "--connect", "udpin:127.0.0.1:14540", "--mission", str(mission),
                                 "--policy", str(bundle), "--log-dir", str(log_dir), *extra])
    options = cli.BridgeOptions.from_args(args)
    mission_obj, log_dir, runtime, note = cli.prepare_inputs(options, "bridge")
    flight, mission_log = cli.build_flight(options.connect, mission_obj, runtime, log_dir, QuietReporter(), note,
                                           None, cli.safety_config(options))
    mission_log.close()
    assert flight.link is None  # nothing was opened
    return flight


def test_after_link_loss_reaches_the_flight_and_its_log(tmp_path: Path) -> None:
    flight = _build(tmp_path / "resume", "--after-link-loss", "resume")
    assert flight.safety.after_link_loss == AFTER_LINK_LOSS_RESUME
    # Only the choice changes: every other limit stays the default.
    assert flight.safety == replace(DEFAULT_SAFETY_CONFIG, after_link_loss=AFTER_LINK_LOSS_RESUME)
    meta = read_policy_log(tmp_path / "resume" / "log").meta
    assert meta["safety_config"]["after_link_loss"] == AFTER_LINK_LOSS_RESUME
    default = _build(tmp_path / "default")
    assert default.safety.after_link_loss == "land"
    assert read_policy_log(tmp_path / "default" / "log").meta["safety_config"]["after_link_loss"] == "land"


# The child: parse `fly --realtime 10` with the real parser, apply it as run_fly does, say what happened.
_REALTIME_CHILD = """
import json, subprocess, sys, argparse
from bridge import cli
from bridge.realtime import scheduler_name
from lab import cli as lab_cli

class Recorder:
    def __init__(self): self.steps, self.warnings = [], []
    def step(self, text): self.steps.append(text)
    def info(self, text): pass
    def warn(self, text): self.warnings.append(text)

parser = argparse.ArgumentParser()
lab_cli.register_fly(parser.add_subparsers(dest="command", required=True))
args = parser.parse_args(["fly", "--mission", "ts1", "--realtime", "10"])
rec = Recorder()
line = cli.apply_realtime(lab_cli.FlyOptions.from_args(args), rec)
child = subprocess.run([sys.executable, "-c", "from bridge.realtime import scheduler_name; print(scheduler_name())"],
                       capture_output=True, text=True, check=True).stdout.strip()
print(json.dumps({"line": line, "steps": rec.steps, "warnings": rec.warnings, "scheduler": scheduler_name(),
                  "child_scheduler": child}))
"""


def _run_realtime_child(preexec: object = None) -> dict[str, object]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH", "")) if p)
    proc = subprocess.run([sys.executable, "-c", _REALTIME_CHILD], capture_output=True, text=True, cwd=ROOT, env=env,
                          preexec_fn=preexec, timeout=120)  # type: ignore[arg-type]
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _without_realtime_privilege() -> None:
    """In the child before exec: no rtprio allowance, and (root) no CAP_SYS_NICE after the exec."""
    resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
    if os.geteuid() == 0:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(PR_CAPBSET_DROP, CAP_SYS_NICE, 0, 0, 0) != 0:
            os._exit(97)  # the child cannot lose the privilege: say so by its exit code, never test with it


def test_realtime_without_privilege_warns_and_goes_on() -> None:
    out = _run_realtime_child(_without_realtime_privilege)
    assert out["scheduler"] == "normal"
    assert str(out["line"]).startswith("normal scheduler")
    assert "privilege" in str(out["line"])
    assert out["warnings"] == [f"scheduler: {out['line']}"] and out["steps"] == []


def _has_realtime_privilege() -> bool:
    return os.geteuid() == 0 or resource.getrlimit(resource.RLIMIT_RTPRIO)[0] >= 10


def test_realtime_with_privilege_runs_under_sched_fifo_and_children_do_not() -> None:
    if not _has_realtime_privilege():
        pytest.skip("this machine gives no SCHED_FIFO to this user (not root, RLIMIT_RTPRIO < 10)")
    out = _run_realtime_child()
    assert out["scheduler"] == "SCHED_FIFO"
    assert out["line"] == "SCHED_FIFO priority 10 (children keep the normal scheduler)"
    assert out["steps"] == [f"scheduler: {out['line']}"] and out["warnings"] == []
    assert out["child_scheduler"] == "normal"  # a SITL started by `fly` competes as a normal process


@pytest.mark.parametrize("privileged", [False, True], ids=["without_privilege", "with_privilege"])
def test_fly_with_the_options_arrives_and_reports_them(tmp_path: Path, privileged: bool) -> None:
    """A whole `fly --json` (lockstep SITL, constant forward actor, obstacle-free corridor): with or without
    the privilege for SCHED_FIFO, the flight arrives; the JSON and the policy log carry the choices."""
    if privileged and not _has_realtime_privilege():
        pytest.skip("this machine gives no SCHED_FIFO to this user (not root, RLIMIT_RTPRIO < 10)")
    mission = write_open_mission(tmp_path)
    bundle = write_constant_bundle(tmp_path / "forward.snakefly", (1.0, 0.0))
    choice = "land" if privileged else AFTER_LINK_LOSS_RESUME
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH", "")) if p)
    proc = subprocess.run([sys.executable, "-m", "lab.cli", "fly", "--json", "--mission", str(mission), "--policy",
                           str(bundle), "--log-dir", str(tmp_path / "log"), "--after-link-loss", choice, "--realtime"],
                          capture_output=True, text=True, cwd=ROOT, env=env, timeout=300,
                          preexec_fn=None if privileged else _without_realtime_privilege)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["success"] and summary["bridge"]["outcome"] == "arrived"
    assert summary["after_link_loss"] == choice
    if privileged:
        assert summary["scheduler"] == "SCHED_FIFO priority 10 (children keep the normal scheduler)"
    else:
        assert summary["scheduler"].startswith("normal scheduler")
    assert read_policy_log(tmp_path / "log").meta["safety_config"]["after_link_loss"] == choice
