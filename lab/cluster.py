"""Where trials and training runs execute: worker processes on this machine, or a Ray cluster.

    executor = executor_for(None, workers=2)                  # processes here (RAY_ADDRESS unset)
    executor = executor_for("10.0.0.5:6379")                   # the Ray cluster at that address
    rows = executor.map(job, specs, on_result)                 # every spec's result, in spec order

A `Job` says what one task is. `runner()` makes, in a worker, the callable that runs one spec (once per worker
process, as its first task starts, so that it keeps what it loads: bundles, envs, a warm SITL fork server).
`failed(spec, outcome, reason, wall_s)` is the result of a task that could not give its own: its worker died on
both tries (outcome "failed"), or it passed its hard wall-clock limit `timeout_s(spec)` plus the executor's grace
("hung"). That limit counts from the task's start in its worker, never from its submission: the time a task waits
for a free CPU of a busy cluster, or for its worker process to start, is not the task's. For a worker on another
machine, `inputs(spec)` names the files a task reads and `output_dir(spec)` the directory it writes; `relocate`
points a spec at the worker's copies and `restore` points its result back at the caller's paths. Specs, jobs
and results are pickled.

* `LocalExecutor`: spawned worker processes here, each in a process group of its own (what a task starts, a
  SITL included, goes with its worker when that is killed), one task at a time each.
* `RayExecutor`: one Ray task (1 CPU) per spec, at most as many in flight as the cluster has CPUs (or
  `max_in_flight`). A task with a limit tells a small actor of the executor (`_Starts`, no CPU) when it starts;
  the executor counts the limit from when it hears that. The code reaches the workers as the runtime
  environment's py_modules: the snakefly packages, without caches and the shipped actors. Each input file goes
  through Ray's object store once and is written to a cache on the worker's node; the output directory comes back
  as a gzipped tar and is unpacked where a local run writes it, so a run's files look the same wherever it ran.
  Ray is imported only here, only when a cluster is asked for; without the extra, `ModuleNotFoundError` names
  `pip install 'snakefly[cluster]'`.

Both: a task whose worker dies (killed, out of memory, its node lost) costs that task one try: it runs once more
and, if its worker dies again, its result is `failed(...)`, a row like any other, never a lost one (`retried`
lists such tasks). An exception raised by a runner is a bug: the other tasks stop and `TaskError` carries its
traceback. Ctrl-C drops the tasks not started, stops the running ones (killed; for a job with `stop_politely`,
sent SIGINT and awaited, so that a training run checkpoints and returns) and raises `Interrupted`, a
KeyboardInterrupt that holds what finished.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib
import io
import logging
import os
import shutil
import signal
import socket
import tarfile
import tempfile
import time
import traceback
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from multiprocessing import get_context
from multiprocessing.connection import Connection, wait
from pathlib import Path
from typing import Any

from sim.errors import UserInputError
from sim.machine import usable_cores

CLUSTER_ENV = "RAY_ADDRESS"
"""Set to a Ray cluster's address, it sends the work there as --cluster ADDRESS does."""
EXTRA_HINT = "pip install 'snakefly[cluster]'"
CODE_PACKAGES = ("sim", "policy", "bridge", "harness", "lab", "missions", "snakefly")
"""The packages shipped to Ray workers (py_modules of the runtime environment)."""
CODE_EXCLUDES = ("__pycache__", "*.pyc", "*.snakefly", "*.egg-info")
"""Left out of what is shipped: byte-code and numba caches (rebuilt on each node) and the shipped actors (a
task gets the bundle it flies as an input file)."""
MAX_TRIES = 2
"""A task whose worker dies is run this many times in all before it counts as failed."""
DEFAULT_KILL_GRACE_S = 30.0
"""Wall seconds past a task's own limit before the executor stops waiting and kills it."""
NODE_CACHE_DIR = "snakefly-cluster"
"""Under the worker node's temporary directory: the input files, by content."""

log = logging.getLogger(__name__)


class TaskError(RuntimeError):
    """A runner raised (a bug, not a trial's failure): the message holds its traceback."""


class Interrupted(KeyboardInterrupt):
    """Ctrl-C during `Executor.map`: `results` maps spec index to the result of every task that finished."""

    def __init__(self, results: Mapping[int, Any]) -> None:
        super().__init__("interrupted")
        self.results = dict(results)


class Job:
    """What one task is (module docstring); subclasses are small picklable dataclasses."""

    stop_politely = False
    """Ctrl-C sends the running tasks SIGINT and waits for their results instead of killing them."""

    def runner(self) -> Callable[[Any], Any]:
        """In the worker, once: the callable that runs a spec (it may have `close()`)."""
        raise NotImplementedError

    def failed(self, spec: Any, outcome: str, reason: str, wall_s: float) -> Any:
        """The result of a task that gave none: outcome "failed" (its worker died twice) or "hung"."""
        raise NotImplementedError

    def timeout_s(self, spec: Any) -> float | None:
        """The task's own wall-clock limit (the executor kills it after this plus its grace); None: none."""
        return None

    def inputs(self, spec: Any) -> Sequence[str]:
        """Files the task reads (absolute paths here), for a worker on another machine."""
        return ()

    def output_dir(self, spec: Any) -> str | None:
        """The directory the task writes (absolute, here), or None."""
        return None

    def relocate(self, spec: Any, files: Mapping[str, str], out_dir: str | None) -> Any:
        """The spec with each input path replaced by `files[path]` and its output directory by `out_dir`."""
        return spec

    def restore(self, spec: Any, result: Any) -> Any:
        """A relocated task's result with the worker's paths replaced by the spec's own."""
        return result

    def label(self, spec: Any) -> str:
        """How the task is named in messages."""
        return str(spec)


class Executor:
    """Runs a job's specs (module docstring)."""

    description = ""
    """Where the tasks run, for the output (e.g. "2 worker processes on this machine")."""
    slots = 1
    """How many tasks run at once."""

    def __init__(self) -> None:
        self.retried: list[str] = []
        """Labels of the tasks run once more because their worker died."""

    def map(self, job: Job, specs: Sequence[Any], on_result: Callable[[int, Any], None] | None = None) -> list[Any]:
        """Every spec's result, in spec order; `on_result(index, result)` as each one finishes."""
        raise NotImplementedError


def cluster_address(cluster: str | None) -> str | None:
    """The Ray cluster asked for: --cluster ADDRESS, else RAY_ADDRESS, else None (run here)."""
    address = cluster if cluster is not None else os.environ.get(CLUSTER_ENV)
    address = (address or "").strip()
    return address or None


def executor_for(cluster: str | None = None, workers: int | None = None,
                 kill_grace_s: float = DEFAULT_KILL_GRACE_S) -> Executor:
    """A `RayExecutor` on `cluster_address(cluster)`, or a `LocalExecutor` of `workers` (default: the usable cores).

    With a cluster, `workers` caps the tasks in flight (default: the cluster's CPUs).
    """
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise UserInputError(f"--workers {workers!r}: give a whole number of worker processes >= 1")
    address = cluster_address(cluster)
    if address is not None:
        return RayExecutor(address, max_in_flight=workers, kill_grace_s=kill_grace_s)
    return LocalExecutor(workers if workers is not None else usable_cores(), kill_grace_s=kill_grace_s)


def add_cluster_argument(parser: Any, what: str = "the trials") -> None:
    """--cluster ADDRESS on a command line (the default: RAY_ADDRESS, else this machine)."""
    parser.add_argument("--cluster", default=None, metavar="ADDRESS",
                        help=f"run {what} on the Ray cluster at ADDRESS (host:port of its head, or ray://...; "
                             f"default: ${CLUSTER_ENV} if set, else processes on this machine; needs the cluster "
                             f"extra: {EXTRA_HINT}; docs/cluster.md)")


# ---------------------------------------------------------------------------------------------------
# Processes on this machine
# ---------------------------------------------------------------------------------------------------


def _local_worker(conn: Connection, job: Job) -> None:
    """A local worker: a process group of its own (the parent kills it with what it started; the terminal's Ctrl-C
    is the parent's to hand on), tasks until told to stop. Each task says "started" first (its limit counts from
    then); the job's runner is made as the first one starts."""
    os.setpgrp()
    runner: Callable[[Any], Any] | None = None
    try:
        while True:
            try:
                spec = conn.recv()
            except EOFError:
                return
            if spec is None:
                return
            conn.send(("started", None))
            try:
                if runner is None:
                    runner = job.runner()
                conn.send(("done", runner(spec)))
            except KeyboardInterrupt:
                conn.send(("interrupted", None))
            except Exception:
                conn.send(("error", traceback.format_exc()))
    finally:
        close = getattr(runner, "close", None)
        if close is not None:
            close()


@dataclass
class _Worker:
    process: Any
    conn: Connection
    index: int | None = None
    sent_s: float = 0.0
    """When its task was handed to it."""
    started_s: float | None = None
    """When its task said it started (None: not yet); the task's limit counts from then."""


class LocalExecutor(Executor):
    """Spawned worker processes on this machine, one task at a time each (module docstring)."""

    def __init__(self, workers: int, kill_grace_s: float = DEFAULT_KILL_GRACE_S) -> None:
        super().__init__()
        self.workers = int(workers)
        self.slots = self.workers
        self.kill_grace_s = kill_grace_s
        self.description = f"{self.workers} worker process{'es' if self.workers != 1 else ''} on this machine"
        self._ctx = get_context("spawn")

    def _start(self, job: Job) -> _Worker:
        parent, child = self._ctx.Pipe()
        process = self._ctx.Process(target=_local_worker, args=(child, job), daemon=True)
        process.start()
        child.close()
        return _Worker(process, parent)

    def _kill(self, worker: _Worker) -> None:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(worker.process.pid, signal.SIGKILL)
        worker.process.join(5.0)
        worker.conn.close()

    def map(self, job: Job, specs: Sequence[Any], on_result: Callable[[int, Any], None] | None = None) -> list[Any]:
        specs = list(specs)
        results: dict[int, Any] = {}
        tries = [0] * len(specs)
        pending = deque(range(len(specs)))
        workers = [self._start(job) for _ in range(min(self.workers, len(specs)))]
        interrupted = False

        def finish(i: int, result: Any) -> None:
            results[i] = result
            if on_result is not None:
                on_result(i, result)

        try:
            try:
                while pending or any(w.index is not None for w in workers):
                    for w in workers:
                        if w.index is None and pending and not interrupted:
                            w.index, w.sent_s, w.started_s = pending.popleft(), time.monotonic(), None
                            tries[w.index] += 1
                            w.conn.send(specs[w.index])
                    self._collect(job, specs, workers, tries, pending, finish, interrupted)
                    if interrupted:
                        pending.clear()
            except KeyboardInterrupt:
                if not job.stop_politely:
                    raise
                # Hand the Ctrl-C on to the running tasks and wait for what they return (a second one kills them).
                interrupted = True
                pending.clear()
                for w in workers:
                    if w.index is not None:
                        with contextlib.suppress(ProcessLookupError):
                            os.kill(w.process.pid, signal.SIGINT)
                while any(w.index is not None for w in workers):
                    self._collect(job, specs, workers, tries, pending, finish, interrupted)
                raise
        except KeyboardInterrupt:
            raise Interrupted(results) from None
        finally:
            self._close(workers)
        return [results[i] for i in range(len(specs))]

    def _collect(self, job: Job, specs: list[Any], workers: list[_Worker], tries: list[int], pending: deque[int],
                 finish: Callable[[int, Any], None], interrupted: bool) -> None:
        """Wait up to half a second for the busy workers; take their results, replace the dead and the hung."""
        busy = [w for w in workers if w.index is not None]
        ready = wait([w.conn for w in busy] + [w.process.sentinel for w in busy], timeout=0.5)
        for n, w in enumerate(workers):
            if w.index is None:
                continue
            i, spec = w.index, specs[w.index]
            if w.conn in ready:
                try:
                    kind, payload = w.conn.recv()
                except (EOFError, OSError):
                    kind, payload = "died", None
                if kind == "started":
                    w.started_s = time.monotonic()
                    continue
                if kind == "done":
                    w.index = None
                    finish(i, payload)
                    continue
                if kind == "interrupted":
                    w.index = None
                    continue
                if kind == "error":
                    raise TaskError(f"{job.label(spec)}: the task raised:\n{payload}")
            now = time.monotonic()
            elapsed = now - (w.started_s if w.started_s is not None else w.sent_s)
            died = not w.process.is_alive()
            limit = job.timeout_s(spec)
            if not died and (limit is None or w.started_s is None or elapsed <= limit + self.kill_grace_s):
                continue
            code = w.process.exitcode
            self._kill(w)
            w.index = None
            workers[n] = self._start(job)
            if interrupted:
                continue
            if died and tries[i] < MAX_TRIES:
                self.retried.append(job.label(spec))
                log.warning("%s: its worker died (exit code %s); running it once more", job.label(spec), code)
                pending.appendleft(i)
            elif died:
                finish(i, job.failed(spec, "failed", f"its worker process died on both tries (exit code {code})",
                                     elapsed))
            else:
                finish(i, job.failed(spec, "hung", f"no result within {limit:g} s + {self.kill_grace_s:g} s: the "
                                                   f"worker and what it started were killed", elapsed))

    def _close(self, workers: list[_Worker]) -> None:
        """Stop every worker (politely when idle, else by killing its process group)."""
        for w in workers:
            if w.index is None and w.process.is_alive():
                with contextlib.suppress(OSError, BrokenPipeError):
                    w.conn.send(None)
                w.process.join(5.0)
            if w.process.is_alive():
                self._kill(w)


# ---------------------------------------------------------------------------------------------------
# A Ray cluster
# ---------------------------------------------------------------------------------------------------


def import_ray() -> Any:
    """The ray module; without it, ModuleNotFoundError naming the extra that brings it."""
    try:
        import ray
    except ModuleNotFoundError as exc:
        if exc.name != "ray":
            raise
        raise ModuleNotFoundError(f"No module named 'ray': running on a cluster needs the cluster extra: "
                                  f"{EXTRA_HINT}", name="ray") from None
    return ray


def runtime_env() -> dict[str, Any]:
    """The Ray runtime environment of snakefly's tasks: its packages as py_modules, without caches."""
    return {"py_modules": [importlib.import_module(name) for name in CODE_PACKAGES],
            "excludes": list(CODE_EXCLUDES)}


_CONNECTED: str | None = None


def connect(address: str) -> Any:
    """Connect this process to the Ray cluster at `address` (once; again for another address); the ray module."""
    global _CONNECTED
    ray = import_ray()
    if ray.is_initialized():
        if address == _CONNECTED:
            return ray
        ray.shutdown()
    _check_reachable(address)
    try:
        ray.init(address=address, runtime_env=runtime_env(), namespace="snakefly", log_to_driver=False,
                 logging_level=logging.WARNING)
    except ConnectionError as exc:  # Ray's AuthenticationError among them
        raise UserInputError(f"--cluster {address}: cannot connect to the Ray cluster there ({exc}); docs/cluster.md "
                             f"says how to start one and share its token") from None
    _CONNECTED = address
    return ray


def _check_reachable(address: str, timeout_s: float = 5.0) -> None:
    """A HOST:PORT address must accept a TCP connection (Ray itself waits minutes for a head that is not there)."""
    host, sep, port = address.rpartition(":")
    if not sep or "://" in address or not port.isdigit():
        return  # ray://..., auto: Ray's own forms
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s):
            pass
    except OSError as exc:
        raise UserInputError(f"--cluster {address}: no Ray cluster answers there ({exc.strerror or exc}); start one "
                             f"with `ray start --head` (docs/cluster.md) or give its head's address") from None


def disconnect() -> None:
    """Disconnect from the cluster (if connected)."""
    global _CONNECTED
    if _CONNECTED is not None:
        import_ray().shutdown()
        _CONNECTED = None


def _pack(directory: Path) -> bytes:
    """A directory's files as a gzipped tar (paths relative to it)."""
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode="w:gz", compresslevel=3) as tar:
        for path in sorted(directory.rglob("*")):
            tar.add(path, arcname=str(path.relative_to(directory)), recursive=False)
    return buffer.getvalue()


def _unpack(data: bytes, directory: Path) -> None:
    """Unpack `_pack`'s tar into `directory` (created)."""
    directory.mkdir(parents=True, exist_ok=True)
    with tarfile.open(fileobj=io.BytesIO(data), mode="r:gz") as tar:
        tar.extractall(directory, filter="data")


def is_node_copy(path: str, original: str) -> bool:
    """Whether `path` names a worker node's cached copy of the file `original` here (`_node_file`: by content).

    A run trained on a cluster records such paths for the files its settings name."""
    copy, here = Path(path), Path(original)
    if len(copy.parts) < 3 or copy.parts[-3] != NODE_CACHE_DIR or copy.name != here.name or not here.is_file():
        return False
    return copy.parent.name == hashlib.sha256(here.read_bytes()).hexdigest()


_RUNNERS: dict[tuple[str, str], Callable[[Any], Any]] = {}
"""In a Ray worker process: the runner of each job, made by its first task (Ray reuses worker processes)."""


def _job_runner(job: Job) -> Callable[[Any], Any]:
    key = (f"{type(job).__module__}.{type(job).__qualname__}", repr(job))
    if key not in _RUNNERS:
        _RUNNERS[key] = job.runner()
    return _RUNNERS[key]


def _node_file(data: bytes, sha: str, name: str) -> str:
    """An input file on this node (written once, by content)."""
    path = Path(tempfile.gettempdir()) / NODE_CACHE_DIR / sha / name
    if not path.is_file():
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{name}.{os.getpid()}.tmp")
        tmp.write_bytes(data)
        os.replace(tmp, path)
    return str(path)


class _Starts:
    """A Ray actor (no CPU) of the executor: the tokens of the tasks that said they started, until taken."""

    def __init__(self) -> None:
        self._tokens: list[str] = []

    def started(self, token: str) -> None:
        self._tokens.append(token)

    def take(self) -> list[str]:
        tokens, self._tokens = self._tokens, []
        return tokens


def _ray_task(job: Job, spec: Any, starts: Any, token: str, names: list[tuple[str, str, str]],
              out_tar: bytes | None, *blobs: bytes) -> tuple[Any, bytes | None]:
    """One task in a Ray worker: it says it started (to `starts`, when it has a limit), then the inputs on this
    node, the output in a temporary directory, the runner."""
    if starts is not None:
        starts.started.remote(token)  # not awaited: the executor polls the actor
    files = {original: _node_file(data, sha, name) for (original, sha, name), data in zip(names, blobs, strict=True)}
    work = Path(tempfile.mkdtemp(prefix="snakefly-task-")) if job.output_dir(spec) is not None else None
    try:
        out_dir = None
        if work is not None:
            out_dir = work / "out"
            if out_tar is not None:
                _unpack(out_tar, out_dir)
            else:
                out_dir.mkdir()
        result = _job_runner(job)(job.relocate(spec, files, None if out_dir is None else str(out_dir)))
        return result, (_pack(out_dir) if out_dir is not None else None)
    finally:
        if work is not None:
            shutil.rmtree(work, ignore_errors=True)


@dataclass
class _InFlight:
    index: int
    token: str
    submitted_s: float
    started_s: float | None = None
    """When the executor heard that the task started in its worker (None: not yet, or it has no limit)."""


class RayExecutor(Executor):
    """Ray tasks on a cluster (module docstring)."""

    def __init__(self, address: str, *, max_in_flight: int | None = None,
                 kill_grace_s: float = DEFAULT_KILL_GRACE_S) -> None:
        super().__init__()
        self.address = address
        self.kill_grace_s = kill_grace_s
        self._ray = connect(address)
        cpus = int(self._ray.cluster_resources().get("CPU", 0))
        nodes = sum(1 for n in self._ray.nodes() if n.get("Alive"))
        if cpus < 1:
            raise UserInputError(f"--cluster {address}: the cluster has no CPUs to run tasks on")
        self.cpus = cpus
        self.slots = min(cpus, max_in_flight) if max_in_flight is not None else cpus
        self.description = f"Ray cluster {address} ({nodes} node{'s' if nodes != 1 else ''}, {cpus} CPUs)"
        self._remote = self._ray.remote(num_cpus=1, max_retries=0)(_ray_task)
        self._blobs: dict[str, tuple[Any, str, str]] = {}
        self._starts: Any = None
        """The `_Starts` actor, made when the first task with a limit is submitted."""
        self._poll: Any = None
        """Its pending `take()`."""
        self._submitted = 0

    def _blob(self, path: str) -> tuple[Any, str, str]:
        """An input file in the object store, once per file: (its ref, sha256, file name)."""
        if path not in self._blobs:
            data = Path(path).read_bytes()
            self._blobs[path] = (self._ray.put(data), hashlib.sha256(data).hexdigest(), Path(path).name)
        return self._blobs[path]

    def _submit(self, job_ref: Any, job: Job, spec: Any, index: int) -> tuple[Any, _InFlight]:
        blobs = [(p, *self._blob(p)) for p in dict.fromkeys(job.inputs(spec))]
        out = job.output_dir(spec)
        out_tar = _pack(Path(out)) if out is not None and Path(out).is_dir() and any(Path(out).iterdir()) else None
        self._submitted += 1
        token = f"{index}:{self._submitted}"
        starts = None
        if job.timeout_s(spec) is not None:
            if self._starts is None:
                self._starts = self._ray.remote(num_cpus=0, max_restarts=0)(_Starts).remote()
            starts = self._starts
        ref = self._remote.remote(job_ref, spec, starts, token, [(p, sha, name) for p, _ref, sha, name in blobs],
                                  out_tar, *[ref for _p, ref, _sha, _name in blobs])
        return ref, _InFlight(index, token, time.monotonic())

    def _note_starts(self, flying: Mapping[Any, _InFlight]) -> None:
        """Mark the tasks that said they started since the last look (at most one `take()` in flight)."""
        ray = self._ray
        if self._starts is None:
            return
        if self._poll is None:
            self._poll = self._starts.take.remote()
            return
        ready, _ = ray.wait([self._poll], timeout=0)
        if not ready:
            return
        now = time.monotonic()
        try:
            tokens = set(ray.get(self._poll))
        except ray.exceptions.RayError as exc:  # the actor is gone (its node lost): count from now, make another
            log.warning("the executor's start-time actor was lost (%s); the running tasks' limits count from now",
                        type(exc).__name__)
            tokens = {entry.token for entry in flying.values()}
            self._starts = None
        self._poll = None
        for entry in flying.values():
            if entry.started_s is None and entry.token in tokens:
                entry.started_s = now

    def map(self, job: Job, specs: Sequence[Any], on_result: Callable[[int, Any], None] | None = None) -> list[Any]:
        ray = self._ray
        lost = (ray.exceptions.WorkerCrashedError, ray.exceptions.NodeDiedError, ray.exceptions.ObjectLostError,
                ray.exceptions.OwnerDiedError, ray.exceptions.LocalRayletDiedError, ray.exceptions.RaySystemError)
        specs = list(specs)
        results: dict[int, Any] = {}
        tries = [0] * len(specs)
        pending = deque(range(len(specs)))
        flying: dict[Any, _InFlight] = {}
        job_ref = ray.put(job)

        def take(i: int, value: tuple[Any, bytes | None]) -> None:
            result, tar = value
            out = job.output_dir(specs[i])
            if out is not None and tar is not None:
                shutil.rmtree(out, ignore_errors=True)
                _unpack(tar, Path(out))
            results[i] = job.restore(specs[i], result)
            if on_result is not None:
                on_result(i, results[i])

        try:
            while pending or flying:
                while pending and len(flying) < self.slots:
                    i = pending.popleft()
                    tries[i] += 1
                    ref, entry = self._submit(job_ref, job, specs[i], i)
                    flying[ref] = entry
                ready, _ = ray.wait(list(flying), num_returns=1, timeout=0.5)
                for ref in ready:
                    entry = flying.pop(ref)
                    i, spec = entry.index, specs[entry.index]
                    try:
                        value = ray.get(ref)
                    except ray.exceptions.RayTaskError as exc:
                        raise TaskError(f"{job.label(spec)}: the task raised:\n{exc}") from None
                    except lost as exc:
                        if tries[i] < MAX_TRIES:
                            self.retried.append(job.label(spec))
                            log.warning("%s: its worker was lost (%s); running it once more", job.label(spec),
                                        type(exc).__name__)
                            pending.appendleft(i)
                        else:
                            take(i, (job.failed(spec, "failed", f"its Ray worker was lost on both tries "
                                                                f"({type(exc).__name__})",
                                                time.monotonic() - (entry.started_s or entry.submitted_s)), None))
                        continue
                    take(i, value)
                self._note_starts(flying)
                now = time.monotonic()
                for ref, entry in list(flying.items()):
                    limit = job.timeout_s(specs[entry.index])
                    # The limit counts from the task's start in its worker: waiting for a CPU is not running.
                    if limit is not None and entry.started_s is not None \
                            and now - entry.started_s > limit + self.kill_grace_s:
                        ray.cancel(ref, force=True)
                        del flying[ref]
                        take(entry.index, (job.failed(specs[entry.index], "hung",
                                                      f"no result within {limit:g} s + {self.kill_grace_s:g} s: the "
                                                      f"Ray task was cancelled (its worker killed)",
                                                      now - entry.started_s), None))
        except KeyboardInterrupt:
            pending.clear()
            self._stop(job, flying, take, lost)
            raise Interrupted(results) from None
        except BaseException:
            for ref in flying:
                ray.cancel(ref, force=True)
            raise
        return [results[i] for i in range(len(specs))]

    def _stop(self, job: Job, flying: dict[Any, _InFlight], take: Callable[[int, Any], None],
              lost: tuple[type[BaseException], ...]) -> None:
        """Ctrl-C: cancel what runs (SIGINT and wait, for a polite job; a second Ctrl-C kills)."""
        ray = self._ray
        if not job.stop_politely:
            for ref in flying:
                ray.cancel(ref, force=True)
            return
        for ref in flying:
            ray.cancel(ref, force=False)  # a running task gets SIGINT; a queued one is dropped
        try:
            for ref, entry in flying.items():
                try:
                    take(entry.index, ray.get(ref))
                except (ray.exceptions.TaskCancelledError, ray.exceptions.RayTaskError, *lost):
                    continue
        except KeyboardInterrupt:
            for ref in flying:
                ray.cancel(ref, force=True)
