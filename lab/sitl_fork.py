"""SITL processes forked from a warm parent: each evaluation trial's own SITL, without the start-up cost.

A fresh `python -m sim.sitl` spends about 1.2 s before it listens: the interpreter, the imports (numba,
scipy, JSBSim) and the first `SitlRunner` (the numba kernels loaded from their cache, the JSBSim model);
a second runner in the same process takes 0.01 s. Full-pipeline evaluation starts one SITL per trial,
so that cost is paid 100 times per scene. Here a fork server (`python -m lab.sitl_fork`, one per
evaluation worker) pays it once: it imports the SITL, builds and flies one throw-away runner for a
fraction of a simulated second (so every kernel has run once), and then forks a child per trial.

Each child is still a separate SITL process of its own, started from nothing the previous trial
touched: `sim.sitl.cli.main(args)` with the trial's arguments (mission, seed, lockstep, ports, truth log),
its stdout and stderr on a pipe to the worker, stopped by SIGINT like `SitlProcess`. What the child
inherits from the server is only modules and compiled code; every piece of simulation state is built
by `main` from the arguments, as in a fresh process (tests/test_evaluate_full.py flies the same seed
both ways and compares the ground-truth logs byte for byte).

`ForkedSitl` has `SitlProcess`'s interface (`start`, `stop`, `output`), so the evaluation uses either.
The server and its children stay in the worker's process group: killing a hung worker's group takes
them with it. Nothing here runs on the companion-computer path (the server imports the SITL in its own
process; the worker imports only this module's client side).
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from pathlib import Path

WARM_UP_SIM_S = 0.2
"""Simulated seconds the server flies its throw-away runner, so the first trial compiles nothing."""
REPLY_TIMEOUT_S = 30.0
"""Wall seconds to wait for the fork server's answer to one request (fork, exit status)."""
_ROOT = Path(__file__).resolve().parent.parent
_MAX_MESSAGE_BYTES = 65536


class ForkServerError(RuntimeError):
    """The fork server did not start or did not answer; the trial falls back to, or fails like, a fresh SITL."""


class SitlForkServer:
    """The client side: starts `python -m lab.sitl_fork` and asks it for SITL children.

    warm_up_mission: the mission (name or path) the server's throw-away runner uses to load everything.
    """

    def __init__(self, warm_up_mission: str, *, startup_timeout_s: float = 60.0) -> None:
        self._sock, child = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(_ROOT), env.get("PYTHONPATH", "")) if p)
        # The server's own messages go to a file, not a pipe nobody reads (a full pipe would block it).
        self._stderr = tempfile.TemporaryFile(mode="w+", encoding="utf-8", errors="replace")  # noqa: SIM115
        self.proc = subprocess.Popen([sys.executable, "-m", "lab.sitl_fork", str(child.fileno()), warm_up_mission],
                                     pass_fds=[child.fileno()], cwd=_ROOT, env=env, stdout=subprocess.DEVNULL,
                                     stderr=self._stderr)
        child.close()
        self._lock = threading.Lock()
        self._request_id = 0
        try:
            reply = self._receive(startup_timeout_s, 0)
        except ForkServerError:
            self.close()
            raise
        if reply.get("ready") is not True:
            self.close()
            raise ForkServerError(f"the SITL fork server did not warm up: {reply.get('error', reply)}")

    def _receive(self, timeout_s: float, request_id: int) -> dict[str, object]:
        """The reply to request `request_id`; replies to earlier requests (one cut short by a trial's
        wall-clock limit) are dropped."""
        deadline = time.monotonic() + timeout_s
        while True:
            self._sock.settimeout(max(0.001, deadline - time.monotonic()))
            try:
                data = self._sock.recv(_MAX_MESSAGE_BYTES)
            except OSError as exc:  # TimeoutError included
                raise ForkServerError(f"no answer from the SITL fork server within {timeout_s:g} s ({exc})"
                                      f"{self._stderr_tail()}") from None
            if not data:
                raise ForkServerError(f"the SITL fork server exited{self._stderr_tail()}")
            reply = json.loads(data.decode("utf-8"))
            if reply.get("id") == request_id:
                return reply

    def _stderr_tail(self) -> str:
        if self.proc.poll() is None or self._stderr.closed:
            return ""
        self._stderr.seek(0)
        return ": " + self._stderr.read()[-2000:]

    def _request(self, request: dict[str, object], fds: Sequence[int] = ()) -> dict[str, object]:
        with self._lock:
            self._request_id += 1
            request_id = self._request_id
            payload = json.dumps({**request, "id": request_id}).encode("utf-8")
            try:
                if fds:
                    socket.send_fds(self._sock, [payload], list(fds))
                else:
                    self._sock.sendall(payload)
            except OSError as exc:
                raise ForkServerError(f"the SITL fork server is gone ({exc}){self._stderr_tail()}") from None
            return self._receive(REPLY_TIMEOUT_S, request_id)

    @property
    def alive(self) -> bool:
        """Whether the server process still runs."""
        return self.proc.poll() is None

    def launch(self, args: Sequence[str]) -> tuple[int, int]:
        """Fork a SITL child running `python -m sim.sitl ARGS`; (its pid, the read end of its output pipe)."""
        read_fd, write_fd = os.pipe()
        try:
            reply = self._request({"fork": list(args)}, [write_fd])
        except ForkServerError:
            os.close(read_fd)
            raise
        finally:
            os.close(write_fd)
        if "pid" not in reply:
            os.close(read_fd)
            raise ForkServerError(f"the SITL fork server could not fork: {reply.get('error', reply)}")
        return int(reply["pid"]), read_fd  # type: ignore[call-overload]

    def wait(self, pid: int, timeout_s: float) -> int | None:
        """The child's exit code once it exited within `timeout_s`, else None (it still runs)."""
        reply = self._request({"wait": pid, "timeout_s": timeout_s})
        code = reply.get("exit_code")
        return None if code is None else int(code)  # type: ignore[call-overload]

    def close(self) -> None:
        """Stop the server (its children are stopped by their owners first)."""
        if self.proc.poll() is None:
            try:
                self._sock.sendall(json.dumps({"quit": True}).encode("utf-8"))
                self.proc.wait(5.0)
            except (OSError, subprocess.TimeoutExpired):
                self.proc.kill()
                self.proc.wait()
        self._sock.close()
        self._stderr.close()


class ForkedSitl:
    """One trial's SITL, forked by a `SitlForkServer`; `SitlProcess`'s interface (start, stop, output)."""

    def __init__(self, server: SitlForkServer, args: Sequence[str], *, startup_timeout_s: float = 60.0) -> None:
        self.server = server
        self.args = list(args)
        self.startup_timeout_s = startup_timeout_s
        self.output: list[str] = []
        self.pid: int | None = None
        self.returncode: int | None = None
        self._reader: threading.Thread | None = None
        self._ready = threading.Event()
        self._ended = threading.Event()

    def start(self) -> ForkedSitl:
        """Fork and wait until the SITL listens; raises RuntimeError with its output if it does not."""
        from sim.sitl.runner import READY_LINE  # standard library and numpy only; the SITL itself runs in the child

        self.pid, read_fd = self.server.launch(self.args)
        stream = os.fdopen(read_fd, "r", encoding="utf-8", errors="replace")
        self._reader = threading.Thread(target=self._read, args=(stream, READY_LINE), name="sitl-output",
                                        daemon=True)
        self._reader.start()
        if not self._ready.wait(self.startup_timeout_s) or self._ended.is_set():
            self.stop()
            raise RuntimeError(f"forked SITL did not get ready within {self.startup_timeout_s:g} s (exit code "
                               f"{self.returncode}):\n" + "".join(self.output))
        return self

    def _read(self, stream: object, ready_line: str) -> None:
        with stream:  # type: ignore[attr-defined]
            for line in stream:  # type: ignore[attr-defined]
                self.output.append(line)
                if line.startswith(ready_line):
                    self._ready.set()
        self._ended.set()
        self._ready.set()  # the child ended: wake start()

    def stop(self, timeout_s: float = 15.0) -> int:
        """SIGINT (as Ctrl-C), wait, and return the exit code; kills the child if it does not stop."""
        if self.pid is None:
            return 0
        if self.returncode is not None:
            return self.returncode
        code: int | None = None
        try:
            _signal(self.pid, signal.SIGINT)
            code = self.server.wait(self.pid, timeout_s)
            if code is None:
                _signal(self.pid, signal.SIGKILL)
                code = self.server.wait(self.pid, 5.0)
        except ForkServerError:  # the server is gone: make sure the child is too (it is reaped by init)
            _signal(self.pid, signal.SIGKILL)
        if self._reader is not None:
            self._reader.join(5.0)
        self.returncode = -int(signal.SIGKILL) if code is None else code
        return self.returncode


def _signal(pid: int, signum: int) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.kill(pid, signum)


# ---------------------------------------------------------------------------------------------------
# The server process
# ---------------------------------------------------------------------------------------------------


def _warm_up(mission: str) -> None:
    """Build and fly one throw-away runner, so that the children find every module and kernel loaded."""
    import argparse

    from sim.sitl import cli as sitl_cli
    from sim.sitl import runner as sitl

    parser = argparse.ArgumentParser()
    sitl_cli.add_arguments(parser)
    args = parser.parse_args(["--mission", mission, "--speed", "max", "--no-gcs", "--offboard-port", "0",
                              "--offboard-remote-port", "9", "--duration", repr(WARM_UP_SIM_S)])
    runner = sitl.SitlRunner(sitl_cli.config_from_args(args))
    try:
        runner.run()
    finally:
        runner.close()


def _child(args: list[str], output_fd: int, server_sock: socket.socket) -> None:
    """In the forked child: the trial's SITL, output to the pipe; never returns."""
    code = 1
    try:
        server_sock.close()
        signal.signal(signal.SIGINT, signal.default_int_handler)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        signal.signal(signal.SIGCHLD, signal.SIG_DFL)
        os.dup2(output_fd, 1)
        os.dup2(output_fd, 2)
        os.close(output_fd)
        sys.stdout = open(1, "w", encoding="utf-8", buffering=1, closefd=False)  # noqa: SIM115 -- lives until _exit
        sys.stderr = open(2, "w", encoding="utf-8", buffering=1, closefd=False)  # noqa: SIM115
        from sim.sitl import cli as sitl_cli

        code = sitl_cli.main(args)
    except KeyboardInterrupt:
        code = 130
    except BaseException:  # the child must end here, whatever happened: report it on its output
        import traceback

        traceback.print_exc()
    finally:
        try:
            sys.stdout.flush()
            sys.stderr.flush()
        finally:
            os._exit(int(code) if isinstance(code, int) else 1)


def _wait_child(pid: int, timeout_s: float) -> int | None:
    deadline = time.monotonic() + max(0.0, timeout_s)
    delay = 0.0005
    while True:
        try:
            done, status = os.waitpid(pid, os.WNOHANG)
        except ChildProcessError:
            return -1
        if done:
            return os.waitstatus_to_exitcode(status)
        if time.monotonic() >= deadline:
            return None
        time.sleep(delay)
        delay = min(delay * 2.0, 0.01)


def serve(sock_fd: int, warm_up_mission: str) -> int:
    """The server loop: warm up, then answer fork / wait / quit requests on the socket until told to quit."""
    sock = socket.socket(fileno=sock_fd)
    try:
        _warm_up(warm_up_mission)
    except BaseException as exc:
        sock.sendall(json.dumps({"ready": False, "error": f"{type(exc).__name__}: {exc}"}).encode("utf-8"))
        return 1
    sock.sendall(json.dumps({"ready": True, "id": 0}).encode("utf-8"))
    children: set[int] = set()

    def reply(request_id: object, **fields: object) -> None:
        sock.sendall(json.dumps({**fields, "id": request_id}).encode("utf-8"))

    try:
        while True:
            try:
                data, fds, _flags, _addr = socket.recv_fds(sock, _MAX_MESSAGE_BYTES, 4)
            except OSError:
                return 0
            if not data:
                return 0  # the worker is gone
            request = json.loads(data.decode("utf-8"))
            request_id = request.get("id")
            if "fork" in request:
                if len(fds) != 1:
                    for fd in fds:
                        os.close(fd)
                    reply(request_id, error=f"a fork request needs one output fd, got {len(fds)}")
                    continue
                pid = os.fork()
                if pid == 0:
                    _child([str(a) for a in request["fork"]], fds[0], sock)
                os.close(fds[0])
                children.add(pid)
                reply(request_id, pid=pid)
            elif "wait" in request:
                pid = int(request["wait"])
                code = _wait_child(pid, float(request.get("timeout_s", 0.0)))
                if code is not None:
                    children.discard(pid)
                reply(request_id, exit_code=code)
            elif request.get("quit"):
                return 0
    finally:
        for pid in children:  # a trial cut short may have left its SITL: it must not fly on alone
            _signal(pid, signal.SIGKILL)
            _wait_child(pid, 5.0)


def main(argv: Sequence[str] | None = None) -> int:
    """`python -m lab.sitl_fork SOCKET_FD WARM_UP_MISSION` (started by `SitlForkServer`)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the worker stops the server; Ctrl-C is the parent's
    return serve(int(argv[0]), argv[1])


if __name__ == "__main__":
    sys.exit(main())
