"""Stand-ins for a Rerun viewer, without a display, for the tests of `--view` (lab/viewer.py).

`SavingViewer` is Rerun's own program (the `rerun` binary the [view] extra installs), started as
`rerun --port P --save FILE.rrd`: it listens where a native viewer would and writes whatever it is sent to a file,
so a test can stream to it with `--view-url` and read the stream back with `rerun.chunk.RrdReader`.
`pull_from_relay` is the same program as a client, `rerun --connect URL --save FILE.rrd`: it copies what a relay
(the web viewer's, which `--view` serves without a display) holds into a file.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import time
from pathlib import Path

import rerun_cli

RERUN = str(Path(rerun_cli.__file__).with_name("rerun"))
ENV = dict(os.environ, RERUN_ANALYTICS="0")


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that is free now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _listening(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.5):
            return True
    except OSError:
        return False


class SavingViewer:
    """`rerun --port P --save FILE`: a viewer-less server on a free port that saves what it receives."""

    def __init__(self, path: Path, timeout_s: float = 30.0) -> None:
        self.path = Path(path)
        self.port = free_tcp_port()
        self.url = f"rerun+http://127.0.0.1:{self.port}/proxy"
        self.proc = subprocess.Popen([RERUN, "--port", str(self.port), "--save", str(self.path)], env=ENV,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + timeout_s
        while not _listening(self.port):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.proc.kill()
                raise RuntimeError(f"rerun --port {self.port} --save did not start")
            time.sleep(0.1)

    def stop(self, timeout_s: float = 30.0) -> Path:
        """Stop it (Ctrl-C: it finishes the file) and return the file."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return self.path


def pull_from_relay(url: str, path: Path, seconds: float) -> Path:
    """Copy what the relay at `url` holds into `path`: `rerun --connect URL --save PATH` for `seconds`."""
    proc = subprocess.Popen([RERUN, "--connect", url, "--save", str(path)], env=ENV, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    time.sleep(seconds)
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(30)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    return path
