"""A real local Ray cluster for tests: a head on 127.0.0.1 with N CPUs, started and always stopped by the caller.

    with local_ray_cluster(tmp_path, cpus=2) as cluster:
        executor_for(cluster.address)                   # lab.cluster connects to it

The head is `ray start --head --block` in a session of its own, its temporary directory (sockets, logs, the
shipped code) under `directory`, every port it listens on chosen free, and a token of its own (Ray's token
authentication, which this process gets in RAY_AUTH_TOKEN while the cluster runs). Stopping it: disconnect
this process, SIGTERM to the head (which stops what it started), after 10 s SIGKILL to its process group, then
SIGKILL to whatever of its session is left, found by the session directory in the command line (or as the head's
descendant), so that no Ray process outlives the test.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

STARTUP_TIMEOUT_S = 120.0


def _start_time(pid: int) -> str:
    """A process's start time (clock ticks since boot; '' if it is gone)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[19]
    except (OSError, IndexError):
        return ""


def _free_tcp_ports(count: int) -> list[int]:
    """`count` distinct free ports: every socket stays bound until all are chosen, so the OS cannot hand the
    same port out twice (Ray refuses to start when two of its components are given one port)."""
    with contextlib.ExitStack() as stack:
        sockets = [stack.enter_context(socket.socket(socket.AF_INET, socket.SOCK_STREAM)) for _ in range(count)]
        for s in sockets:
            s.bind(("127.0.0.1", 0))
        return [int(s.getsockname()[1]) for s in sockets]


@dataclass
class LocalRayCluster:
    """A running local head: its address (host:port) and its processes."""

    address: str
    directory: Path
    head: subprocess.Popen[bytes]

    def session_processes(self) -> list[int]:
        """Process ids whose command line names this cluster's directory (its raylet, workers, agents)."""
        pids = []
        marker = str(self.directory).encode()
        for entry in Path("/proc").iterdir():
            if not entry.name.isdigit() or int(entry.name) == os.getpid():
                continue
            with contextlib.suppress(OSError):
                if marker in (entry / "cmdline").read_bytes():
                    pids.append(int(entry.name))
        return pids

    def descendants(self) -> dict[int, str]:
        """Every process started by the head, however deep (raylet, agents, workers, what workers started), with
        its start time (so that a pid the system gives to another process later is not taken for it)."""
        return {int(e.name): _start_time(int(e.name)) for e in Path("/proc").iterdir()
                if e.name.isdigit() and int(e.name) != self.head.pid and self._belongs(int(e.name))}

    def worker_processes(self, task_name: str) -> list[int]:
        """This cluster's Ray workers that run a task of that function now (their title is ray::NAME)."""
        out = []
        for entry in Path("/proc").iterdir():
            if not entry.name.isdigit():
                continue
            with contextlib.suppress(OSError):
                if (entry / "cmdline").read_bytes().startswith(f"ray::{task_name}".encode()) \
                        and self._belongs(int(entry.name)):
                    out.append(int(entry.name))
        return sorted(out)

    def _belongs(self, pid: int) -> bool:
        """Whether a process descends from this cluster's head."""
        while pid > 1:
            if pid == self.head.pid:
                return True
            try:
                stat = Path(f"/proc/{pid}/stat").read_text()
            except OSError:
                return False
            pid = int(stat.rsplit(")", 1)[1].split()[1])
        return False


@contextlib.contextmanager
def local_ray_cluster(directory: Path, cpus: int = 2) -> Iterator[LocalRayCluster]:
    """Start a head on 127.0.0.1 with `cpus` CPUs; stop it and everything of its session at the end."""
    directory = Path(directory).resolve()
    directory.mkdir(parents=True, exist_ok=True)
    token = secrets.token_hex(32)
    port, client, agent_http, agent_grpc, metrics, runtime_env, dashboard = _free_tcp_ports(7)
    ray_cli = Path(sys.executable).with_name("ray")
    args = [str(ray_cli), "start", "--head", "--block", f"--port={port}", f"--num-cpus={cpus}", "--num-gpus=0",
            "--node-ip-address=127.0.0.1", f"--temp-dir={directory}", "--include-dashboard=false",
            "--disable-usage-stats", f"--ray-client-server-port={client}",
            f"--dashboard-agent-listen-port={agent_http}", f"--dashboard-agent-grpc-port={agent_grpc}",
            f"--metrics-export-port={metrics}", f"--runtime-env-agent-port={runtime_env}",
            f"--dashboard-port={dashboard}"]
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    env["RAY_AUTH_TOKEN"] = token
    previous = {k: os.environ.get(k) for k in ("RAY_AUTH_TOKEN", "RAY_ADDRESS")}
    log = (directory / "head.log").open("wb")
    head = subprocess.Popen(args, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    cluster = LocalRayCluster(f"127.0.0.1:{port}", directory, head)
    try:
        os.environ["RAY_AUTH_TOKEN"] = token
        os.environ.pop("RAY_ADDRESS", None)
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        while True:  # the head is up once its GCS port answers and it says so
            if head.poll() is not None:
                raise RuntimeError(f"ray start exited with {head.returncode}: {(directory / 'head.log').read_text()}")
            with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), timeout=1.0):
                if b"Ray runtime started" in (directory / "head.log").read_bytes():
                    break
            if time.monotonic() > deadline:
                raise RuntimeError(f"the Ray head did not start within {STARTUP_TIMEOUT_S:g} s")
            time.sleep(0.5)
        yield cluster
    finally:
        from lab.cluster import disconnect

        disconnect()
        family = cluster.descendants()  # before the head goes: its workers then lose their ancestry
        with contextlib.suppress(ProcessLookupError):
            os.killpg(head.pid, signal.SIGTERM)
        try:
            head.wait(10.0)  # it stops its processes one by one, with timeouts of its own: the rest are killed below
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(head.pid, signal.SIGKILL)
            head.wait(10.0)
        for _ in range(20):  # what SIGTERM left (workers in process groups of their own)
            left = cluster.session_processes() + [pid for pid, born in family.items() if born and
                                                  _start_time(pid) == born]
            if not left:
                break
            for pid in left:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
            time.sleep(0.25)
        log.close()
        for key, value in previous.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
