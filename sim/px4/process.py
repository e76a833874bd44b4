"""Starting the PX4 SITL binary: a fresh working directory, the airframe, parameters, and a sure stop.

PX4 is started as its own SITL scripts start it (README of the build, PX4's `etc/init.d-posix/rcS`):

    cd WORKDIR && PX4_SIM_MODEL=none_iris PX4_PARAM_NAME=VALUE ... bin/px4 -i INSTANCE -d etc/

`none_iris` (airframe 10016) is PX4's generic quad X that starts `simulator_mavlink`, PX4's side of the
simulator link: it connects to TCP 127.0.0.1:4560 + INSTANCE (`sim.px4.simulator`). Every parameter in the
environment as PX4_PARAM_<NAME> is set by rcS before the airframe's defaults, which are only defaults.
The working directory gets PX4's parameters.bson, dataman and log/ (the ULog files); a fresh one per run,
so no parameter of an earlier run survives.

PX4 runs in a session of its own (so its process group can be ended as one) and is told by the kernel to
stop when the process that started it dies (PR_SET_PDEATHSIG), so no PX4 outlives a killed snakefly.
"""

from __future__ import annotations

import contextlib
import ctypes
import fcntl
import os
import signal
import socket
import subprocess
import sys
import threading
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import IO

from sim.px4.build import Px4Build

PX4_SIM_MODEL = "none_iris"
"""PX4's generic quad X airframe for an external simulator (SYS_AUTOSTART 10016)."""
SIMULATOR_TCP_PORT = 4560
"""PX4's simulator port; instance N uses 4560 + N."""
MAX_INSTANCE = 9
"""Above 9 PX4 gives every instance the same offboard port (14549), so snakefly stays at 0..9."""
PX4_LOCK_PATH = "/tmp/px4_lock-{instance}"
"""The lock file a running PX4 daemon of an instance holds (PX4's posix main.cpp)."""


def px4_ports(instance: int) -> dict[str, int]:
    """The ports of a PX4 SITL instance (PX4's etc/init.d-posix/px4-rc.mavlink): the simulator's TCP port,
    and for each MAVLink link PX4's local UDP port and the remote port it sends to on 127.0.0.1."""
    return {"simulator_tcp": SIMULATOR_TCP_PORT + instance,
            "offboard_local": 14580 + instance, "offboard_remote": 14540 + instance,
            "gcs_local": 18570 + instance, "gcs_remote": 14550,
            "onboard_local": 14280 + instance, "onboard_remote": 14030 + instance}


def instance_in_use(instance: int) -> str | None:
    """Why PX4 instance `instance` cannot be started here now (a PX4 holds its lock, one of its own ports is
    taken), or None. The remote ports are where clients listen, so they are not checked."""
    try:
        fd = os.open(PX4_LOCK_PATH.format(instance=instance), os.O_RDONLY)
    except OSError:
        fd = -1
    if fd >= 0:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            fcntl.flock(fd, fcntl.LOCK_UN)
        except OSError:
            return f"a PX4 of instance {instance} is running ({PX4_LOCK_PATH.format(instance=instance)} is locked)"
        finally:
            os.close(fd)
    ports = px4_ports(instance)
    checks = [(socket.SOCK_STREAM, ports["simulator_tcp"])] + [
        (socket.SOCK_DGRAM, ports[k]) for k in ("offboard_local", "gcs_local", "onboard_local")]
    for kind, port in checks:
        with socket.socket(socket.AF_INET, kind) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                return f"{'TCP' if kind == socket.SOCK_STREAM else 'UDP'} port {port} of instance {instance} is taken"
    return None


def free_instance(first: int = 0) -> int:
    """The lowest PX4 instance >= `first` that nothing uses now; RuntimeError if none of 0..9 is free."""
    for instance in range(first, MAX_INSTANCE + 1):
        if instance_in_use(instance) is None:
            return instance
    raise RuntimeError(f"every PX4 SITL instance {first}..{MAX_INSTANCE} is in use on this machine")


def _die_with_parent() -> None:  # pragma: no cover - runs in the child between fork and exec
    """PR_SET_PDEATHSIG(SIGTERM): the kernel ends PX4 when its parent dies."""
    with contextlib.suppress(Exception):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM, 0, 0, 0)


class Px4Process:
    """One PX4 SITL binary in `workdir` (created if missing; give a fresh one per run)."""

    def __init__(self, build: Px4Build, workdir: str | Path, *, instance: int = 0,
                 params: Mapping[str, float] | None = None, model: str = PX4_SIM_MODEL,
                 on_line: Callable[[str], None] | None = None) -> None:
        """`on_line` is told every line of PX4's console as it comes (from a reader thread)."""
        self.build = build
        self.workdir = Path(workdir)
        self.instance = int(instance)
        self.params = dict(params or {})
        self.model = model
        self.proc: subprocess.Popen[bytes] | None = None
        self.log_path = self.workdir / "px4.log"
        """PX4's console (stdout and stderr)."""
        self._log: IO[bytes] | None = None
        self._on_line = on_line
        self._reader: threading.Thread | None = None

    def environment(self) -> dict[str, str]:
        """The environment PX4 starts with: this one, the model, and PX4_PARAM_<NAME> per parameter."""
        env = {k: v for k, v in os.environ.items() if not k.startswith("PX4_")}
        env["PX4_SIM_MODEL"] = self.model
        for name, value in self.params.items():
            number = float(value)
            env[f"PX4_PARAM_{name}"] = str(int(number)) if number.is_integer() else repr(number)
        return env

    def start(self) -> Px4Process:
        """Start PX4 (it then connects to the simulator, which must already listen)."""
        self.workdir.mkdir(parents=True, exist_ok=True)
        self._log = self.log_path.open("wb")
        args = [str(self.build.binary), "-i", str(self.instance), "-d", str(self.build.etc)]
        preexec = _die_with_parent if sys.platform.startswith("linux") else None
        self.proc = subprocess.Popen(args, cwd=self.workdir, env=self.environment(), stdin=subprocess.DEVNULL,
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True,
                                     preexec_fn=preexec)
        self._reader = threading.Thread(target=self._copy_console, name="px4-console", daemon=True)
        self._reader.start()
        return self

    def _copy_console(self) -> None:
        """PX4's console into `log_path` (flushed per line) and to `on_line`."""
        assert self.proc is not None and self.proc.stdout is not None and self._log is not None
        log = self._log
        for raw in self.proc.stdout:
            with contextlib.suppress(ValueError, OSError):  # the log closed under a late line
                log.write(raw)
                log.flush()
            if self._on_line is not None:
                with contextlib.suppress(Exception):
                    self._on_line(raw.decode("utf-8", errors="replace").rstrip())

    @property
    def pid(self) -> int | None:
        """PX4's process id (None before `start`)."""
        return None if self.proc is None else self.proc.pid

    def exit_code(self) -> int | None:
        """PX4's exit code once it has ended, else None."""
        return None if self.proc is None else self.proc.poll()

    def log_tail(self, lines: int = 30) -> str:
        """The last lines of PX4's console."""
        try:
            text = self.log_path.read_text(encoding="utf-8", errors="replace")
        except OSError:
            return ""
        return "\n".join(text.splitlines()[-lines:])

    def stop(self, timeout_s: float = 10.0) -> int | None:
        """SIGTERM to PX4's process group, then SIGKILL after `timeout_s`; its exit code. Idempotent."""
        proc = self.proc
        if proc is not None and proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        if self._reader is not None:
            self._reader.join(5.0)
            self._reader = None
        if self._log is not None:
            self._log.close()
            self._log = None
        return None if proc is None else proc.returncode

    def __enter__(self) -> Px4Process:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
