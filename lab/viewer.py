"""Where `--view` streams a recording: a native viewer, a running viewer at a URL, or a web viewer served here.

`choose_view(view_url, environ)` picks the target (docs/viewer.md, "Streaming to a viewer"):

* `--view-url URL` given: connect to the viewer (or Rerun relay) listening there (`rerun+http://HOST:PORT/proxy`;
  a bare `HOST:PORT` or `PORT` is completed to that), checked before anything flies.
* else a display (`DISPLAY` or `WAYLAND_DISPLAY` set, or macOS / Windows): spawn Rerun's native viewer
  (`rerun.spawn`, port 9876; a viewer already listening there is reused) and connect to it.
* else: host a Rerun relay in this process and serve the web viewer beside it (`RelayServerSink` +
  `rerun.serve_web_viewer`), and print the address to open in a browser (and how to reach it over ssh). The
  relay keeps everything logged for late viewers; the command waits for Ctrl-C at the end so that it stays up.

`ViewTarget` carries the choice through a command: `check()` before anything flies (a --view-url that nothing
answers is a one-line error); `open()` starts what it needs (viewer, or relay and web viewer) and prints how to
watch; `recording(...)` is a recording stream logging to it (and to a file with --record); `url` is what another
process connects to (lab.live_recording, for `fly --view`); `hold()` keeps a served viewer up until Ctrl-C.
"""

from __future__ import annotations

import os
import socket
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO
from urllib.parse import quote, urlsplit

from sim.errors import UserInputError

DISPLAY_VARIABLES = ("DISPLAY", "WAYLAND_DISPLAY")
VIEWER_PORT = 9876
"""Rerun's default port of a native viewer and of a relay (gRPC)."""
WEB_VIEWER_PORT = 9090
"""Rerun's default port of the web viewer (HTTP)."""
LOCALHOST = "127.0.0.1"

MODE_CONNECT = "connect"
MODE_SPAWN = "spawn"
MODE_SERVE = "serve"


@dataclass(frozen=True)
class ViewChoice:
    """What `--view` does here: connect to `url`, spawn a native viewer, or serve the web viewer."""

    mode: str
    """MODE_CONNECT (--view-url), MODE_SPAWN (a display) or MODE_SERVE (neither)."""
    url: str | None = None
    """MODE_CONNECT: the viewer's gRPC URL, completed (`rerun+http://HOST:PORT/proxy`)."""


def has_display(environ: Mapping[str, str] | None = None, platform: str | None = None) -> bool:
    """Whether a native viewer can open a window: macOS and Windows always, elsewhere DISPLAY / WAYLAND_DISPLAY."""
    environ = os.environ if environ is None else environ
    platform = sys.platform if platform is None else platform
    if platform == "darwin" or platform.startswith("win"):
        return True
    return any(environ.get(name) for name in DISPLAY_VARIABLES)


def viewer_url(text: str) -> str:
    """A --view-url as Rerun's gRPC URL: `PORT`, `HOST:PORT` and `rerun+http://HOST:PORT` get the `/proxy` path.

    Raises UserInputError for what is no viewer address (another scheme, no port).
    """
    text = text.strip()
    if text.isdigit():
        text = f"{LOCALHOST}:{text}"
    if "://" not in text:
        text = f"rerun+http://{text}"
    parts = urlsplit(text)
    if parts.scheme not in ("rerun", "rerun+http", "rerun+https"):
        raise UserInputError(f"--view-url {text}: a viewer's address is rerun+http://HOST:PORT/proxy (or HOST:PORT, "
                             f"or PORT on this machine)")
    try:
        port = parts.port
    except ValueError:
        port = None
    if not parts.hostname or port is None:
        raise UserInputError(f"--view-url {text}: give the viewer's host and port, e.g. "
                             f"rerun+http://127.0.0.1:{VIEWER_PORT}/proxy")
    path = parts.path if parts.path in ("/proxy", "/relay") else "/proxy"
    return f"{parts.scheme}://{parts.hostname}:{port}{path}"


def choose_view(view_url: str | None, environ: Mapping[str, str] | None = None,
                platform: str | None = None) -> ViewChoice:
    """The target of `--view` (module docstring): --view-url, else a native viewer on a display, else the web."""
    if view_url:
        return ViewChoice(MODE_CONNECT, viewer_url(view_url))
    if has_display(environ, platform):
        return ViewChoice(MODE_SPAWN)
    return ViewChoice(MODE_SERVE)


def port_is_free(port: int, host: str = LOCALHOST) -> bool:
    """Whether nothing listens on TCP `host:port` (so a server of ours can bind it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def free_port(preferred: int, host: str = LOCALHOST) -> int:
    """`preferred` if it is free, else a port the OS picks."""
    if port_is_free(preferred, host):
        return preferred
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def check_reachable(url: str, timeout_s: float = 3.0) -> None:
    """Raise UserInputError unless something accepts TCP connections at the URL's host and port."""
    parts = urlsplit(url)
    try:
        with socket.create_connection((parts.hostname or LOCALHOST, int(parts.port or VIEWER_PORT)),
                                      timeout=timeout_s):
            pass
    except OSError as exc:
        raise UserInputError(f"--view-url {url}: no viewer answers there ({exc.strerror or exc}); start one with "
                             f"`rerun` (native, listens on port {VIEWER_PORT}) or `rerun --serve-web`, or leave "
                             f"--view-url out") from None


def web_viewer_address(web_port: int, grpc_url: str, host: str = LOCALHOST) -> str:
    """The address that opens Rerun's web viewer on `grpc_url`."""
    return f"http://{host}:{web_port}/?url={quote(grpc_url, safe='')}"


def _rerun_executable() -> str | None:
    """The `rerun` program of this interpreter's environment (the [view] extra installs it beside python)."""
    candidate = Path(sys.executable).with_name("rerun")
    return str(candidate) if candidate.is_file() else None


class ViewTarget:
    """The `--view` of one command: opened once, then used by the recording streams that log to it."""

    def __init__(self, choice: ViewChoice, stream: TextIO | None = None) -> None:
        self.choice = choice
        self.stream = sys.stdout if stream is None else stream
        self.url: str | None = choice.url
        """The gRPC URL to stream to (after `open()`); for MODE_SERVE the relay hosted here."""
        self.web_address: str | None = None
        self._relay_holder: Any = None
        self._opened = False

    @property
    def serves(self) -> bool:
        """Whether this process hosts the viewer (MODE_SERVE): it must stay up for the viewer to work."""
        return self.choice.mode == MODE_SERVE

    def check(self) -> None:
        """Before anything flies: a --view-url that nothing answers is the user's mistake (UserInputError)."""
        if self.choice.mode == MODE_CONNECT:
            assert self.choice.url is not None
            check_reachable(self.choice.url)

    def open(self, application_id: str, recording_id: str) -> None:
        """Start the viewer (MODE_SPAWN) or the relay and web viewer (MODE_SERVE), and say where to watch.

        MODE_SERVE hosts the relay in this process, held by an otherwise empty stream of the recording's
        application and recording id (so that it merges with the recording in the viewer, and outlives the
        streams that log to it, here or in another process: lab.live_recording for `fly --view`).
        """
        import rerun as rr

        if self._opened:
            return
        self._opened = True
        mode = self.choice.mode
        if mode == MODE_CONNECT:
            print(f"viewer: streaming to {self.url}", file=self.stream, flush=True)
        elif mode == MODE_SPAWN:
            executable = _rerun_executable()
            rr.spawn(port=VIEWER_PORT, connect=False, hide_welcome_screen=True,
                     **({"executable_path": executable} if executable else {}))
            self.url = f"rerun+http://{LOCALHOST}:{VIEWER_PORT}/proxy"
            print(f"viewer: streaming to the native viewer ({self.url})", file=self.stream, flush=True)
        else:
            relay_port = free_port(VIEWER_PORT)
            holder = rr.RecordingStream(application_id, recording_id=recording_id)
            holder.set_sinks(rr.RelayServerSink(LOCALHOST, relay_port))
            self._relay_holder = holder
            self.url = f"rerun+http://{LOCALHOST}:{relay_port}/proxy"
            web_port = free_port(WEB_VIEWER_PORT)
            rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=self.url)
            self.web_address = web_viewer_address(web_port, self.url)
            print(serve_message(self.web_address, self.url, web_port, relay_port), file=self.stream, flush=True)

    def recording(self, application_id: str, recording_id: str, record_path: Path | None = None) -> Any:
        """A `rerun.RecordingStream` logging to the viewer (opened now if not yet) and, with --record, a file."""
        import rerun as rr

        self.open(application_id, recording_id)
        assert self.url is not None
        rec = rr.RecordingStream(application_id, recording_id=recording_id)
        sinks: list[Any] = [] if record_path is None else [rr.FileSink(str(record_path))]
        rec.set_sinks(*sinks, rr.GrpcSink(self.url))
        return rec

    def hold(self, poll_s: float = 0.5) -> None:
        """MODE_SERVE: keep the web viewer and relay up until Ctrl-C; otherwise return at once."""
        if not self.serves:
            return
        print(f"viewer: still serving {self.web_address} (relay {self.url}); press Ctrl-C to stop",
              file=self.stream, flush=True)
        try:
            while True:
                time.sleep(poll_s)
        except KeyboardInterrupt:
            pass

    def close(self) -> None:
        """Shut a relay held for another process down (its stream's sinks go with it)."""
        if self._relay_holder is not None:
            self._relay_holder.disconnect()
            self._relay_holder = None


def serve_message(web_address: str, relay_url: str, web_port: int, relay_port: int) -> str:
    """What `--view` prints without a display and without --view-url: where the web viewer is and how to reach it."""
    return (f"viewer: no display here (neither DISPLAY nor WAYLAND_DISPLAY is set) and no --view-url: serving "
            f"Rerun's web viewer on this machine.\n"
            f"  open {web_address} in a browser here;\n"
            f"  from another machine: ssh -L {web_port}:{LOCALHOST}:{web_port} "
            f"-L {relay_port}:{LOCALHOST}:{relay_port} THIS_HOST, then open the same address there;\n"
            f"  or watch in a native viewer: rerun --connect {relay_url}")


def view_target(args: Any, stream: TextIO | None = None) -> ViewTarget | None:
    """The ViewTarget of a parsed command's --view / --view-url (None without --view), checked (`check()`).

    --view-url without --view is taken as --view. Imports Rerun first, so that without the [view] extra the
    command stops with its one line before anything runs.
    """
    view, url = bool(getattr(args, "view", False)), getattr(args, "view_url", None)
    if not view and url is None:
        return None
    import rerun  # noqa: F401  (ModuleNotFoundError without the [view] extra: snakefly.cli says which extra)

    target = ViewTarget(choose_view(url), stream)
    target.check()
    return target
