"""`lab.local_flight`: the SITL's command line of a local flight, built in one place, and what is made before it flies.

The flights themselves (`snakefly fly`, the full-pipeline trials, benchmarks/bridge.py) are flown end to end in
tests/test_bridge_flight.py, tests/test_evaluate_full.py and the others; here only what needs no SITL.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from lab.local_flight import LocalSitlConfig, LocalSitlFlight, sitl_arguments
from sim.mavlink.signing import SigningSetup


def test_fly_arguments(tmp_path: Path) -> None:
    config = LocalSitlConfig(mission="ts1", log_dir=tmp_path / "log", bridge_port=14999, seed=3)
    assert sitl_arguments(config) == ["--mission", "ts1", "--speed", "max", "--lockstep", "--seed", "3",
                                      "--log", str((tmp_path / "log").resolve()), "--offboard-port", "0",
                                      "--offboard-remote-port", "14999", "--no-gcs"]


def test_evaluation_arguments_carry_the_lockstep_timeout(tmp_path: Path) -> None:
    config = LocalSitlConfig(mission="/m.yaml", log_dir=tmp_path, bridge_port=15000, lockstep_timeout_s=5.0, seed=7)
    args = sitl_arguments(config)
    assert args[:7] == ["--mission", "/m.yaml", "--speed", "max", "--lockstep", "--lockstep-timeout", "5.0"]
    assert args[args.index("--seed") + 1] == "7"


def test_speed_without_lockstep_and_signing(tmp_path: Path) -> None:
    key = tmp_path / "vehicle.key"
    config = LocalSitlConfig(mission="ts1", log_dir=tmp_path, bridge_port=15001, speed=2.0, lockstep=False,
                             lockstep_timeout_s=5.0, signing=SigningSetup(key, tmp_path / "state"))
    args = sitl_arguments(config)
    assert args[2:4] == ["--speed", "2.0"]
    assert "--lockstep" not in args and "--lockstep-timeout" not in args  # the timeout only with lockstep
    state = str((tmp_path / "state").resolve())
    assert args[-4:] == ["--signing-key", str(key.resolve()), "--signing-state-dir", state]


def test_the_port_must_be_chosen(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="bridge_port"):
        sitl_arguments(LocalSitlConfig(mission="ts1", log_dir=tmp_path))


def test_a_local_flight_picks_a_free_port_and_makes_its_sitl_unstarted(tmp_path: Path) -> None:
    local = LocalSitlFlight(LocalSitlConfig(mission="ts1", log_dir=tmp_path))
    port = local.config.bridge_port
    assert port is not None and port > 0
    assert local.connection == f"udpin:127.0.0.1:{port}"
    assert local.sitl_args[local.sitl_args.index("--offboard-remote-port") + 1] == str(port)
    assert local.sitl.proc is None  # a fresh SitlProcess, not started
    assert local.sitl.args[-len(local.sitl_args):] == local.sitl_args
    made: list[list[str]] = []
    other = LocalSitlFlight(LocalSitlConfig(mission="ts1", log_dir=tmp_path, bridge_port=15002),
                            launcher=lambda args: made.append(args) or "sitl")
    assert other.sitl == "sitl" and made == [other.sitl_args]


class _FakeSitl:
    """Stands in for the SITL process: records what is done to it."""

    def __init__(self, args: list[str], calls: list[str], fail_start: bool = False) -> None:
        self.args, self.calls, self.fail_start = args, calls, fail_start
        self.output = ["snakefly sitl: ready\n"]

    def start(self) -> _FakeSitl:
        self.calls.append("sitl.start")
        if self.fail_start:
            raise RuntimeError("SITL exited with code 1")
        return self

    def stop(self, timeout_s: float = 15.0) -> int:
        self.calls.append(f"sitl.stop({timeout_s:g})")
        self.output.append("  truth log: /tmp/truth.csv\n")
        return 0


class _FakeFlight:
    """Stands in for MissionFlight: its link, its checklist and its log."""

    def __init__(self, calls: list[str], raises: BaseException | None = None) -> None:
        self.calls, self.raises = calls, raises
        self.log = self

    def open_link(self) -> None:
        self.calls.append("open_link")

    def run(self) -> str:
        self.calls.append("run")
        if self.raises is not None:
            raise self.raises
        return "result"

    def close(self) -> None:
        self.calls.append("log.close")


def _local(tmp_path: Path, calls: list[str], **kwargs: object) -> LocalSitlFlight:
    fail = bool(kwargs.pop("fail_start", False))
    return LocalSitlFlight(LocalSitlConfig(mission="ts1", log_dir=tmp_path, bridge_port=15003),
                           launcher=lambda args: _FakeSitl(args, calls, fail), stop_timeout_s=5.0,
                           output_path=tmp_path / "sitl_output.txt", **kwargs)  # type: ignore[arg-type]


def test_fly_opens_the_link_first_and_cleans_up_in_order(tmp_path: Path) -> None:
    calls: list[str] = []
    local = _local(tmp_path, calls)
    flown = local.fly(_FakeFlight(calls), started=lambda sitl: calls.append("started"),  # type: ignore[arg-type]
                      stopping=lambda: calls.append("stopping"))
    assert calls == ["open_link", "sitl.start", "started", "run", "stopping", "log.close", "sitl.stop(5)"]
    assert flown.result == "result" and flown.not_ready is None
    assert flown.truth_log == Path("/tmp/truth.csv") and flown.sitl_args == local.sitl_args
    assert (tmp_path / "sitl_output.txt").read_text() == "".join(flown.sitl_output)


def test_a_vehicle_never_ready_is_a_result_and_other_errors_propagate_after_the_clean_up(tmp_path: Path) -> None:
    from bridge.sequence import PreflightError

    calls: list[str] = []
    flown = _local(tmp_path, calls).fly(_FakeFlight(calls, PreflightError("no GPS")))  # type: ignore[arg-type]
    assert flown.result is None and str(flown.not_ready) == "no GPS"
    calls.clear()
    with pytest.raises(KeyboardInterrupt):
        _local(tmp_path, calls).fly(_FakeFlight(calls, KeyboardInterrupt()))  # type: ignore[arg-type]
    assert calls[-2:] == ["log.close", "sitl.stop(5)"]


def test_a_sitl_that_does_not_start(tmp_path: Path) -> None:
    from sim.errors import UserInputError

    calls: list[str] = []
    with pytest.raises(UserInputError, match="the SITL did not start: SITL exited with code 1"):
        _local(tmp_path, calls, fail_start=True).fly(_FakeFlight(calls))  # type: ignore[arg-type]
    assert "run" not in calls and calls[-1] == "sitl.stop(5)"
    trial = _local(tmp_path, [], fail_start=True, start_failure_is_user_error=False)
    with pytest.raises(RuntimeError, match=r"^SITL exited with code 1$"):  # a trial's failure, not the user's
        trial.fly(_FakeFlight([]))  # type: ignore[arg-type]
