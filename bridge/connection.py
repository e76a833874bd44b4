"""Connection strings: where the bridge's MAVLink link goes, in pymavlink's forms and MAVSDK's URLs.

`parse_connection_string` turns `udpin:0.0.0.0:14540`, `udp://:14540`, `tcp:127.0.0.1:5760`,
`serial:/dev/ttyACM0:921600` and the rest (the table is in docs/conventions.md) into a `ConnectionSpec`
that `bridge.link.MavlinkLink` opens with pymavlink; a bad string is a `ConnectionStringError` that says
which forms exist.
"""

from __future__ import annotations

import re
from dataclasses import dataclass


class ConnectionStringError(ValueError):
    """A connection string that cannot be used; the message names it and shows the accepted forms."""


CONNECTION_FORMS = ("udpin:0.0.0.0:14540", "udpout:127.0.0.1:14580", "tcp:127.0.0.1:5760",
                    "/dev/ttyACM0,57600", "/dev/ttyACM0:57600", "udpin://0.0.0.0:14540", "udp://:14540",
                    "udpout://127.0.0.1:14580", "tcpout://127.0.0.1:5760", "serial:///dev/ttyACM0:57600")

_KINDS = ("udpin", "udpout", "tcp", "serial")
_MAX_BAUD = 10_000_000
_HOST_RE = re.compile(r"^[A-Za-z0-9._-]+$")


@dataclass(frozen=True)
class ConnectionSpec:
    """A parsed connection: UDP listen (`udpin`), UDP send (`udpout`), TCP client (`tcp`) or `serial`.

    host/port for the network kinds; device/baud for serial.
    """

    kind: str
    host: str | None = None
    port: int | None = None
    device: str | None = None
    baud: int | None = None

    @property
    def pymavlink_device(self) -> str:
        """The device string `mavutil.mavlink_connection` takes for this connection."""
        if self.kind == "serial":
            return str(self.device)
        return f"{self.kind}:{self.host}:{self.port}"

    def __str__(self) -> str:
        if self.kind == "serial":
            return f"serial {self.device} at {self.baud} baud"
        return self.pymavlink_device


def _bad(text: str, why: str) -> ConnectionStringError:
    return ConnectionStringError(f"connection string {text!r}: {why}. Use one of: {', '.join(CONNECTION_FORMS)}")


def _port(text: str, value: str) -> int:
    if not value.isdigit():
        raise _bad(text, f"port {value!r} is not a number")
    port = int(value)
    if not 1 <= port <= 65535:
        raise _bad(text, f"port {port} is outside 1..65535")
    return port


def _host_port(text: str, rest: str, *, default_host: str | None) -> tuple[str, int]:
    host, sep, port = rest.rpartition(":")
    if not sep:
        raise _bad(text, "expected HOST:PORT after the scheme")
    if not host:
        if default_host is None:
            raise _bad(text, "the host is missing (only a listening UDP link may leave it out)")
        host = default_host
    if not _HOST_RE.match(host):
        raise _bad(text, f"host {host!r} is not a host name or IPv4 address")
    return host, _port(text, port)


def _baud(text: str, value: str) -> int:
    if not value.isdigit() or not 1 <= int(value) <= _MAX_BAUD:
        raise _bad(text, f"baud rate {value!r} is not a whole number in 1..{_MAX_BAUD}")
    return int(value)


def _serial(text: str, body: str) -> ConnectionSpec:
    # A device path contains no ':' or ',' on Linux/macOS; the baud follows the last one.
    device, sep, baud = max(body.rpartition(","), body.rpartition(":"), key=lambda parts: len(parts[0]))
    if not sep or not device:
        raise _bad(text, "a serial port needs its baud rate, e.g. /dev/ttyACM0:57600")
    return ConnectionSpec("serial", device=device, baud=_baud(text, baud))


def parse_connection_string(text: str) -> ConnectionSpec:
    """Parse a pymavlink connection string or a MAVSDK URL into a `ConnectionSpec`.

    Accepted (docs/conventions.md): `udpin:HOST:PORT`, `udpout:HOST:PORT`, `udp:HOST:PORT` (listen, as
    pymavlink), `tcp:HOST:PORT`, a serial device with baud `/dev/ttyACM0,57600` or `/dev/ttyACM0:57600`
    (also `COM3,57600`); MAVSDK URLs `udpin://HOST:PORT`, `udp://HOST:PORT` (an empty host listens on all
    interfaces: `udp://:14540`), `udpout://HOST:PORT`, `tcpout://HOST:PORT` (also `tcp://`),
    `serial://DEVICE:BAUD` (`serial:///dev/ttyACM0:57600`). Raises `ConnectionStringError` otherwise.
    """
    if not isinstance(text, str):
        raise ConnectionStringError(f"connection string {text!r}: must be text, e.g. udpin://0.0.0.0:14540")
    s = text.strip()
    if not s:
        raise _bad(text, "it is empty")
    if "://" in s:
        scheme, _, rest = s.partition("://")
        scheme = scheme.lower()
        if scheme in ("udpin", "udp"):
            return ConnectionSpec("udpin", *_host_port(text, rest, default_host="0.0.0.0"))
        if scheme == "udpout":
            return ConnectionSpec("udpout", *_host_port(text, rest, default_host=None))
        if scheme in ("tcpout", "tcp"):
            return ConnectionSpec("tcp", *_host_port(text, rest, default_host=None))
        if scheme == "tcpin":
            raise _bad(text, "the bridge connects as a TCP client; listening for TCP (tcpin) is not supported")
        if scheme == "serial":
            return _serial(text, rest)
        raise _bad(text, f"unknown scheme {scheme!r}")
    if s.startswith("/") or re.match(r"^COM\d+[,:]", s, re.IGNORECASE):
        return _serial(text, s)
    scheme, sep, rest = s.partition(":")
    scheme = scheme.lower()
    if not sep:
        raise _bad(text, "no scheme (udpin:, udpout:, tcp:) and not a serial device path")
    if scheme in ("udpin", "udp"):
        return ConnectionSpec("udpin", *_host_port(text, rest, default_host=None))
    if scheme == "udpout":
        return ConnectionSpec("udpout", *_host_port(text, rest, default_host=None))
    if scheme == "tcp":
        return ConnectionSpec("tcp", *_host_port(text, rest, default_host=None))
    if scheme == "serial":
        return _serial(text, rest)
    raise _bad(text, f"unknown scheme {scheme!r}")
