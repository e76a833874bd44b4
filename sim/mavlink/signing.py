"""MAVLink 2 message signing: the key file, the persisted timestamp, and the policy put on a pymavlink parser.

What the MAVLink signing guide (mavlink.io/en/guide/message_signing.html) asks, and where it is done here:

- a 32-byte secret key shared by the vehicle and its companion/ground station: `create_key_file` writes a
  random one (hex, mode 0600), `load_key` reads hex or raw 32-byte files with clear errors;
- the timestamp is 48 bits of 10 us units since 1 January 2015 GMT; it must never go backwards, so it is
  stored at least once a minute and on shutdown, and restored at start as max(stored, clock):
  `TimestampStore` (a small JSON file next to the key, written atomically);
- signing itself (SHA-256, 48-bit signature, per-stream timestamps) is pymavlink's: `SigningPolicy.apply`
  only fills in `MAVLink.signing` (secret_key, link_id, timestamp, sign_outgoing, allow_unsigned_callback);
- unsigned packets are accepted only for an explicit allow-list of message ids (default: RADIO_STATUS,
  which radios inject unsigned, the example the guide gives); everything else unsigned is rejected.

Two things pymavlink 2.4.50 does not do and this module adds, around its `check_signature`:

1. It records a packet's timestamp for its (link, system, component) stream *before* it checks the
   signature, so one forged packet with a far-future timestamp makes every genuine packet of that stream
   look like a replay (the C library checks the signature first). The policy restores the stream's
   timestamp when a check fails for any reason other than an old timestamp.
2. It counts bad signatures and replays together (`badsig_count`) and counts rejected unsigned packets
   only when an allow-unsigned callback is set. The policy keeps `SigningCounters` with each reason apart.

It also persists the per-stream timestamps, so a packet captured before a restart cannot be replayed
to the restarted receiver (pymavlink accepts a new stream's first packet up to one minute old).

A rejected packet never reaches the caller as a message: pymavlink raises `MAVError("Invalid signature")`,
or with `robust_parsing` returns a `MAVLink_bad_data` whose reason says so.
"""

from __future__ import annotations

import json
import os
import secrets
import stat
import time
import warnings
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from sim.errors import UserInputError

KEY_BYTES = 32
# 1 January 2015 00:00:00 GMT as a Unix time; the signing timestamp counts from there.
SIGNING_EPOCH_UNIX_S = 1_420_070_400
TIMESTAMP_UNITS_PER_S = 100_000  # 10 us units
TIMESTAMP_MAX = (1 << 48) - 1
# pymavlink accepts the first packet of a new stream if it is at most this much older than its own clock.
NEW_STREAM_WINDOW_UNITS = 6000 * 1000
STATE_SUFFIX = ".timestamp.json"


class SigningError(UserInputError):
    """A key or timestamp file that cannot be used; the message names the file, the problem and the fix."""


class KeyFilePermissionWarning(UserWarning):
    """The key file can be read by other users of this machine."""


def timestamp_now(unix_time_s: float | None = None) -> int:
    """The signing timestamp (10 us units since 2015-01-01 GMT) of `unix_time_s` (default: now)."""
    t = time.time() if unix_time_s is None else unix_time_s
    return max(0, int((t - SIGNING_EPOCH_UNIX_S) * TIMESTAMP_UNITS_PER_S))


# ------------------------------------------------------------------------------------------ key files


def create_key_file(path: str | Path, overwrite: bool = False) -> Path:
    """Write a new random 32-byte key as 64 hex digits to `path`, readable by its owner only (0600).

    Refuses to replace an existing file unless `overwrite`: a replaced key locks out every vehicle
    that still has the old one.
    """
    path = Path(path)
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if overwrite else os.O_EXCL)
    try:
        fd = os.open(path, flags, 0o600)
    except FileExistsError:
        raise SigningError(f"{path}: a key file already exists; keep it, or delete it first if every vehicle "
                           f"and ground station is to get a new key") from None
    except OSError as exc:
        raise SigningError(f"{path}: cannot create the key file ({exc.strerror}); choose a writable path") from None
    with os.fdopen(fd, "w", encoding="ascii") as f:
        f.write(secrets.token_bytes(KEY_BYTES).hex() + "\n")
    # O_CREAT's mode is filtered by the umask and ignored for an existing file: set it explicitly.
    os.chmod(path, 0o600)
    return path


def load_key(path: str | Path) -> bytes:
    """Read a key file: 64 hex digits (whitespace around them allowed) or exactly 32 raw bytes.

    Warns (`KeyFilePermissionWarning`) if group or others may read it; raises `SigningError` if the
    file is missing, unreadable or not a 32-byte key.
    """
    path = Path(path)
    try:
        mode = path.stat().st_mode
        data = path.read_bytes()
    except FileNotFoundError:
        raise SigningError(f"{path}: no such key file; create one with sim.mavlink.signing.create_key_file "
                           f"(`snakefly keygen`) and copy it to the vehicle and the companion") from None
    except OSError as exc:
        raise SigningError(f"{path}: cannot read the key file ({exc.strerror})") from None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        warnings.warn(f"{path}: the signing key is accessible to other users (mode {stat.S_IMODE(mode):04o}); "
                      f"run `chmod 600 {path}`", KeyFilePermissionWarning, stacklevel=2)
    if len(data) == KEY_BYTES:
        return data
    text = data.strip()
    try:
        key = bytes.fromhex(text.decode("ascii"))
    except (UnicodeDecodeError, ValueError):
        raise SigningError(f"{path}: not a key file ({len(data)} bytes that are neither 64 hex digits nor "
                           f"{KEY_BYTES} raw bytes); create one with create_key_file") from None
    if len(key) != KEY_BYTES:
        raise SigningError(f"{path}: the key has {len(key)} bytes ({len(text)} hex digits), a MAVLink key has "
                           f"{KEY_BYTES} (64 hex digits); create one with create_key_file")
    return key


# ------------------------------------------------------------------------------------------ timestamps


@dataclass
class SigningState:
    """What must survive a restart: our newest signing timestamp and the newest one seen per stream."""

    timestamp: int = 0
    stream_timestamps: dict[tuple[int, int, int], int] = field(default_factory=dict)


class TimestampStore:
    """The JSON file that holds a `SigningState` (by default the key file's path + '.timestamp.json')."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)

    @classmethod
    def next_to(cls, key_path: str | Path) -> TimestampStore:
        """The store conventionally kept beside a key file."""
        return cls(Path(str(key_path) + STATE_SUFFIX))

    def load(self) -> SigningState:
        """The stored state; an empty one if the file does not exist yet (first start)."""
        try:
            raw = json.loads(self.path.read_text(encoding="utf-8"))
            streams = {}
            for key, value in raw.get("stream_timestamps", {}).items():
                link_id, system, component = (int(v) for v in key.split(","))
                streams[(link_id, system, component)] = _checked_timestamp(value)
            return SigningState(_checked_timestamp(raw["timestamp"]), streams)
        except FileNotFoundError:
            return SigningState()
        except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError, AttributeError) as exc:
            raise SigningError(f"{self.path}: unreadable signing timestamp file ({type(exc).__name__}: {exc}); "
                               f"if the system clock is right, delete it to restart from the clock") from None

    def save(self, state: SigningState) -> None:
        """Write the state atomically (a crash leaves the old file or the new one, never half of one)."""
        payload = {"timestamp": state.timestamp,
                   "stream_timestamps": {f"{k[0]},{k[1]},{k[2]}": v
                                         for k, v in sorted(state.stream_timestamps.items())}}
        tmp = self.path.with_name(self.path.name + ".tmp")
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                json.dump(payload, f)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, self.path)
        except OSError as exc:
            raise SigningError(f"{self.path}: cannot save the signing timestamp ({exc.strerror}); the timestamp "
                               f"could go backwards after a restart, so fix the path or its permissions") from None


def _checked_timestamp(value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= TIMESTAMP_MAX:
        raise ValueError(f"timestamp {value!r} is not a 48-bit whole number")
    return value


# ------------------------------------------------------------------------------------------ the policy


@dataclass(frozen=True)
class SigningConfig:
    """How a link signs and what it accepts."""

    link_id: int = 0                      # this side's link id (the guide: normally the channel number)
    sign_outgoing: bool = True
    # Message ids accepted unsigned. RADIO_STATUS is injected by telemetry radios that have no key.
    allow_unsigned_ids: frozenset[int] = frozenset({mavlink2.MAVLINK_MSG_ID_RADIO_STATUS})
    save_interval_s: float = 10.0         # the guide asks for at least once a minute

    def __post_init__(self) -> None:
        if not 0 <= self.link_id <= 255:
            raise SigningError(f"link_id = {self.link_id}: give a link id in 0..255")
        if not 0.0 < self.save_interval_s <= 60.0:
            raise SigningError(f"save_interval_s = {self.save_interval_s}: give 0 < interval <= 60 s "
                               f"(the signing guide asks for a save at least once a minute)")


@dataclass
class SigningCounters:
    """Why packets were accepted or rejected by one policy."""

    accepted_signed: int = 0
    accepted_unsigned: int = 0        # unsigned, on the allow-list
    rejected_unsigned: int = 0        # unsigned, not on the allow-list
    rejected_bad_signature: int = 0   # signed with another key, or altered after signing
    rejected_replay: int = 0          # timestamp not newer than the stream's newest (a replayed or stale packet)

    @property
    def rejected(self) -> int:
        """All rejected packets."""
        return self.rejected_unsigned + self.rejected_bad_signature + self.rejected_replay


class SigningPolicy:
    """Signing for one pymavlink `MAVLink` object, with its key, persisted timestamp and counters.

    ::

        policy = SigningPolicy.from_key_file("vehicle.key", SigningConfig(link_id=0))
        policy.apply(mav)                  # mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        ...  every second or so:  policy.refresh()
        policy.close()                     # on shutdown: saves the timestamp
    """

    def __init__(self, key: bytes, store: TimestampStore, config: SigningConfig | None = None) -> None:
        if len(key) != KEY_BYTES:
            raise SigningError(f"signing key has {len(key)} bytes; a MAVLink key has {KEY_BYTES}")
        self.config = config or SigningConfig()
        self.store = store
        self.counters = SigningCounters()
        self._key = bytes(key)
        self._mav: mavlink2.MAVLink | None = None
        self._last_check_failed = False
        self._last_save_monotonic = -float("inf")

    @classmethod
    def from_key_file(cls, key_path: str | Path, config: SigningConfig | None = None,
                      state_path: str | Path | None = None) -> SigningPolicy:
        """A policy with the key from `key_path` and its state beside it (or at `state_path`)."""
        store = TimestampStore(state_path) if state_path is not None else TimestampStore.next_to(key_path)
        return cls(load_key(key_path), store, config)

    @property
    def mav(self) -> mavlink2.MAVLink:
        """The MAVLink object this policy was applied to."""
        if self._mav is None:
            raise RuntimeError("SigningPolicy.apply(mav) has not been called")
        return self._mav

    def apply(self, mav: mavlink2.MAVLink) -> None:
        """Turn on signing on `mav`: key, link id, restored timestamp and streams, and the checks."""
        if self._mav is not None:
            raise RuntimeError("a SigningPolicy serves one MAVLink object; make one policy per link")
        state = self.store.load()
        s = mav.signing
        s.secret_key = self._key
        s.link_id = self.config.link_id
        s.sign_outgoing = self.config.sign_outgoing
        # Restart rule of the guide: start from the larger of the stored timestamp and the clock.
        s.timestamp = max(state.timestamp + 1, timestamp_now())
        s.stream_timestamps = dict(state.stream_timestamps)
        s.allow_unsigned_callback = self._allow_unsigned
        # Wrap this instance's check_signature (pymavlink calls it as self.check_signature).
        original_check: Callable[[bytearray, int, int], bool] = mav.check_signature

        def check_signature(msgbuf: bytearray, src_system: int, src_component: int) -> bool:
            return self._check(original_check, msgbuf, src_system, src_component)

        mav.check_signature = check_signature
        self._mav = mav
        self.save()

    def refresh(self, monotonic_s: float | None = None) -> None:
        """Advance the outgoing timestamp to the clock, and save the state if `save_interval_s` has passed.

        pymavlink adds 1 per packet sent and otherwise never moves the timestamp, so a link that has been
        up for an hour would sign an hour in the past, and a peer that restarts (its own clock now) would
        refuse the first packet of this stream as more than a minute old. Call this about once a second.
        """
        s = self.mav.signing
        s.timestamp = max(s.timestamp, timestamp_now())
        now = time.monotonic() if monotonic_s is None else monotonic_s
        if now - self._last_save_monotonic >= self.config.save_interval_s:
            self.save(now)

    def save(self, monotonic_s: float | None = None) -> None:
        """Write the current timestamp and stream timestamps to the store."""
        s = self.mav.signing
        self.store.save(SigningState(s.timestamp, dict(s.stream_timestamps)))
        self._last_save_monotonic = time.monotonic() if monotonic_s is None else monotonic_s

    def close(self) -> None:
        """Save on shutdown (the guide: store the timestamp on shutdown, restore it at startup)."""
        if self._mav is not None:
            self.save()

    def __enter__(self) -> SigningPolicy:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def counters_dict(self) -> dict[str, int]:
        """The counters as a plain dict (for logs and status messages)."""
        return asdict(self.counters)

    # -------------------------------------------------------------- called from inside pymavlink's decode

    def _check(self, original: Callable[[bytearray, int, int], bool], msgbuf: bytearray,
               src_system: int, src_component: int) -> bool:
        streams = self.mav.signing.stream_timestamps
        stream = (msgbuf[-13], src_system, src_component)
        before = streams.get(stream)
        # Signature block: link id (1 byte), timestamp (6 bytes, little endian), signature (6 bytes).
        timestamp = int.from_bytes(bytes(msgbuf[-12:-6]), "little")
        ok = original(msgbuf, src_system, src_component)
        if ok:
            self.counters.accepted_signed += 1
            self._last_check_failed = False
            return True
        self._last_check_failed = True
        known_and_old = before is not None and timestamp <= before
        new_and_too_old = before is None and timestamp + NEW_STREAM_WINDOW_UNITS < self.mav.signing.timestamp
        if known_and_old or new_and_too_old:
            self.counters.rejected_replay += 1
        else:
            # A bad signature: undo the timestamp pymavlink recorded before it checked the signature.
            self.counters.rejected_bad_signature += 1
            if before is None:
                streams.pop(stream, None)
            else:
                streams[stream] = before
        return False

    def _allow_unsigned(self, mav: mavlink2.MAVLink, msg_id: int) -> bool:
        # pymavlink also asks this after a *failed* signature check; a signed packet that failed is already
        # counted and stays rejected, even for an allow-listed id (an attacker must not get in by signing badly).
        if self._last_check_failed:
            self._last_check_failed = False
            return False
        if msg_id in self.config.allow_unsigned_ids:
            self.counters.accepted_unsigned += 1
            return True
        self.counters.rejected_unsigned += 1
        return False


# ------------------------------------------------------------------------------------------ one side's setup


@dataclass(frozen=True)
class SigningSetup:
    """Signing as a program turns it on from the command line (`--signing-key FILE [--signing-state-dir DIR]`).

    Every link gets its own `SigningPolicy` (pymavlink keeps one `signing` state per MAVLink object) and
    its own timestamp file, named after the key and the link's role, in `state_dir` (default: the key's
    folder): `vehicle.key.offboard.timestamp.json`, `vehicle.key.bridge.timestamp.json`. One file per link,
    so that two links, or a SITL and a bridge sharing a key file on one machine, never overwrite each
    other's state.
    """

    key_path: Path
    state_dir: Path | None = None
    reject_log_period_s: float = 1.0
    """Rejected packets are logged at most once per this many seconds per link (a flood must not flood the log)."""

    def state_path(self, role: str) -> Path:
        """The timestamp file of the link with this role ("offboard", "gcs", "bridge")."""
        folder = self.state_dir if self.state_dir is not None else Path(self.key_path).parent
        return Path(folder) / f"{Path(self.key_path).name}.{role}{STATE_SUFFIX}"

    def check(self) -> None:
        """Raise `SigningError` now (before anything flies) if the key or the state folder cannot be used."""
        load_key(self.key_path)
        folder = self.state_dir if self.state_dir is not None else Path(self.key_path).parent
        if not Path(folder).is_dir():
            raise SigningError(f"{folder}: the signing-state folder does not exist; create it or give another "
                               f"with --signing-state-dir")

    def policy(self, role: str, link_id: int, sign_outgoing: bool = True) -> SigningPolicy:
        """A new policy for one link (apply it to that link's parser)."""
        return SigningPolicy.from_key_file(self.key_path, SigningConfig(link_id=link_id, sign_outgoing=sign_outgoing),
                                           state_path=self.state_path(role))


class RejectionLog:
    """Logs a link's signing rejections at most once per period, with the counts since the last line."""

    def __init__(self, logger: Any, link_name: str, period_s: float = 1.0) -> None:
        self._log = logger
        self._name = link_name
        self._period_s = period_s
        self._logged = SigningCounters()
        self._last_log_monotonic = -float("inf")

    def update(self, counters: SigningCounters, monotonic_s: float) -> None:
        """Call after parsing; logs a WARNING if there are new rejections and the period has passed."""
        if counters.rejected == self._logged.rejected or monotonic_s - self._last_log_monotonic < self._period_s:
            return
        old = self._logged
        self._log.warning("link %s: MAVLink signing rejected %d unsigned, %d badly signed, %d replayed packet(s) "
                          "since the last report (totals %d / %d / %d)", self._name,
                          counters.rejected_unsigned - old.rejected_unsigned,
                          counters.rejected_bad_signature - old.rejected_bad_signature,
                          counters.rejected_replay - old.rejected_replay, counters.rejected_unsigned,
                          counters.rejected_bad_signature, counters.rejected_replay)
        self._logged = SigningCounters(**asdict(counters))
        self._last_log_monotonic = monotonic_s


def sync_rejection_counters(policy: SigningCounters, counters: Any, rejection_log: RejectionLog | None) -> None:
    """Copy a policy's rejection counts into a link's counters (`rx_unsigned_rejected`, `rx_bad_signature`,
    `rx_replay_rejected`) when they changed, and let the rejection log report them."""
    if policy.rejected != counters.rx_unsigned_rejected + counters.rx_bad_signature + counters.rx_replay_rejected:
        counters.rx_unsigned_rejected = policy.rejected_unsigned
        counters.rx_bad_signature = policy.rejected_bad_signature
        counters.rx_replay_rejected = policy.rejected_replay
        if rejection_log is not None:
            rejection_log.update(policy, time.monotonic())


def share_signing(parser: mavlink2.MAVLink, encoder: mavlink2.MAVLink) -> None:
    """Make `encoder` sign with the state of `parser` (after `SigningPolicy.apply(parser)`).

    pymavlink signs in `MAVLink_message.pack(mav)` with `mav.signing` and checks in `parser.decode` with
    `parser.signing`. A link that parses with one MAVLink object and encodes with another must give both the
    same `signing` object: one key, one outgoing timestamp (the one the policy persists), one set of streams.
    """
    encoder.signing = parser.signing


def allow_list(names: Iterable[str]) -> frozenset[int]:
    """Message ids of the given message names (e.g. ["RADIO_STATUS"]), with a clear error for a typo."""
    ids = set()
    for name in names:
        value = getattr(mavlink2, f"MAVLINK_MSG_ID_{name.upper()}", None)
        if not isinstance(value, int):
            raise SigningError(f"unknown MAVLink message name {name!r} in the unsigned allow-list; use names "
                               f"like RADIO_STATUS from the common dialect")
        ids.add(value)
    return frozenset(ids)
