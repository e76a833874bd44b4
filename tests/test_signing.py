"""MAVLink 2 signing between two real pymavlink MAVLink objects over a real UDP socket pair on 127.0.0.1.

The receiver parses every datagram as the SITL endpoint does (common dialect, robust parsing); a command
is "acted on" when the parser hands back a COMMAND_LONG message.
"""

from __future__ import annotations

import os
import socket
import stat
import warnings

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from harness.fuzz_frames import repair_crc
from sim.mavlink.signing import (
    KEY_BYTES,
    KeyFilePermissionWarning,
    SigningConfig,
    SigningError,
    SigningPolicy,
    TimestampStore,
    create_key_file,
    load_key,
    timestamp_now,
)

ARM = mavlink2.MAV_CMD_COMPONENT_ARM_DISARM


def command_long(confirmation: int = 0) -> mavlink2.MAVLink_command_long_message:
    return mavlink2.MAVLink_command_long_message(1, 1, ARM, confirmation, 1, 0, 0, 0, 0, 0, 0)


def radio_status() -> mavlink2.MAVLink_radio_status_message:
    return mavlink2.MAVLink_radio_status_message(200, 190, 100, 40, 35, 0, 0)


class Side:
    """One end of the link: a UDP socket and a pymavlink MAVLink object."""

    def __init__(self, system: int, component: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(1.0)
        self.mav = mavlink2.MAVLink(None, srcSystem=system, srcComponent=component)
        self.mav.robust_parsing = True
        self.commands: list[mavlink2.MAVLink_message] = []
        self.radio: list[mavlink2.MAVLink_message] = []
        self.bad: list[mavlink2.MAVLink_message] = []

    @property
    def address(self) -> tuple[str, int]:
        return self.sock.getsockname()

    def encode(self, msg: mavlink2.MAVLink_message) -> bytes:
        data = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return data

    def send_bytes(self, data: bytes, to: Side) -> None:
        self.sock.sendto(data, to.address)

    def receive(self, count: int) -> None:
        """Read `count` datagrams and sort what the parser returns."""
        for _ in range(count):
            data, _ = self.sock.recvfrom(4096)
            for m in self.mav.parse_buffer(data) or []:
                if m.get_type() == "COMMAND_LONG":
                    self.commands.append(m)
                elif m.get_type() == "RADIO_STATUS":
                    self.radio.append(m)
                elif m.get_type() == "BAD_DATA":
                    self.bad.append(m)

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def keys(tmp_path):
    good = create_key_file(tmp_path / "link.key")
    other = create_key_file(tmp_path / "other.key")
    return good, other


def signed_pair(tmp_path, key_path, config: SigningConfig | None = None):
    """A companion (255/190) and a vehicle (1/1), both signing with the key, state files apart."""
    companion, vehicle = Side(255, 190), Side(1, 1)
    p_comp = SigningPolicy.from_key_file(key_path, config, state_path=tmp_path / "companion.state")
    p_veh = SigningPolicy.from_key_file(key_path, config, state_path=tmp_path / "vehicle.state")
    p_comp.apply(companion.mav)
    p_veh.apply(vehicle.mav)
    return companion, vehicle, p_comp, p_veh


def test_signed_command_long_is_accepted(tmp_path, keys) -> None:
    companion, vehicle, _, p_veh = signed_pair(tmp_path, keys[0])
    try:
        for i in range(20):
            companion.send_bytes(companion.encode(command_long(i)), vehicle)
        vehicle.receive(20)
    finally:
        companion.close()
        vehicle.close()
    assert [m.confirmation for m in vehicle.commands] == list(range(20))
    assert all(m.get_signed() for m in vehicle.commands)
    assert p_veh.counters.accepted_signed == 20
    assert p_veh.counters.rejected == 0


def test_unsigned_and_wrongly_signed_commands_are_all_rejected_and_counted(tmp_path, keys) -> None:
    good_key, other_key = keys
    companion, vehicle, p_comp, p_veh = signed_pair(tmp_path, good_key)
    intruder_plain, intruder_keyed = Side(255, 190), Side(255, 190)  # same ids as the genuine companion
    SigningPolicy.from_key_file(other_key, state_path=tmp_path / "intruder.state").apply(intruder_keyed.mav)
    n = 1000
    try:
        for i in range(n):
            intruder_plain.send_bytes(intruder_plain.encode(command_long(i % 256)), vehicle)
            intruder_keyed.send_bytes(intruder_keyed.encode(command_long(i % 256)), vehicle)
            # A genuine packet altered in flight (parameter changed, CRC repaired so it reaches the check).
            genuine = bytearray(companion.encode(command_long(i % 256)))
            genuine[10 + 4] ^= 0x40
            vehicle.sock.sendto(repair_crc(bytes(genuine)), vehicle.address)
            if i % 20 == 19:  # read as we go, so no socket buffer overflows
                vehicle.receive(60)
        # Allow-listed RADIO_STATUS: accepted unsigned, but not with a bad signature.
        intruder_plain.send_bytes(intruder_plain.encode(radio_status()), vehicle)
        intruder_keyed.send_bytes(intruder_keyed.encode(radio_status()), vehicle)
        # The genuine companion still gets through after all that.
        companion.send_bytes(companion.encode(command_long(7)), vehicle)
        vehicle.receive(3)
    finally:
        for side in (companion, vehicle, intruder_plain, intruder_keyed):
            side.close()
    c = p_veh.counters
    assert c.rejected_unsigned == n
    assert c.rejected_bad_signature == 2 * n + 1
    assert c.rejected_replay == 0
    assert c.accepted_unsigned == 1 and len(vehicle.radio) == 1
    assert c.accepted_signed == 1
    assert len(vehicle.commands) == 1 and vehicle.commands[0].confirmation == 7
    assert len(vehicle.bad) == 3 * n + 1
    assert all("Invalid signature" in m.reason for m in vehicle.bad)
    assert p_comp.counters.rejected == 0


def test_replayed_packet_is_rejected_live_and_after_restart(tmp_path, keys) -> None:
    companion, vehicle, _, p_veh = signed_pair(tmp_path, keys[0])
    captured = companion.encode(command_long(1))
    try:
        companion.send_bytes(captured, vehicle)
        companion.send_bytes(companion.encode(command_long(2)), vehicle)
        companion.send_bytes(captured, vehicle)  # an attacker replays the recorded bytes later
        vehicle.receive(3)
        p_veh.close()
    finally:
        vehicle.close()
    assert [m.confirmation for m in vehicle.commands] == [1, 2]
    assert p_veh.counters.rejected_replay == 1

    # The vehicle restarts (new objects, same files); the capture is replayed within a minute, which a
    # fresh pymavlink parser alone would accept as the first packet of a new stream.
    restarted = Side(1, 1)
    p_new = SigningPolicy.from_key_file(keys[0], state_path=tmp_path / "vehicle.state")
    p_new.apply(restarted.mav)
    try:
        companion.send_bytes(captured, restarted)
        companion.send_bytes(companion.encode(command_long(3)), restarted)
        restarted.receive(2)
    finally:
        companion.close()
        restarted.close()
    assert [m.confirmation for m in restarted.commands] == [3]
    assert p_new.counters.rejected_replay == 1
    assert p_new.counters.accepted_signed == 1


def test_forged_future_timestamp_does_not_lock_out_the_genuine_sender(tmp_path, keys) -> None:
    good_key, other_key = keys
    companion, vehicle, _, p_veh = signed_pair(tmp_path, good_key)
    forger = Side(255, 190)
    SigningPolicy.from_key_file(other_key, state_path=tmp_path / "forger.state").apply(forger.mav)
    forger.mav.signing.timestamp = (1 << 48) - 10  # far future, same stream (link 0, 255, 190)
    try:
        companion.send_bytes(companion.encode(command_long(1)), vehicle)
        forger.send_bytes(forger.encode(command_long(66)), vehicle)
        companion.send_bytes(companion.encode(command_long(2)), vehicle)
        vehicle.receive(3)
    finally:
        for side in (companion, vehicle, forger):
            side.close()
    assert [m.confirmation for m in vehicle.commands] == [1, 2]
    assert p_veh.counters.rejected_bad_signature == 1
    assert p_veh.counters.rejected_replay == 0


def test_timestamp_persists_across_restart_and_never_goes_back(tmp_path, keys) -> None:
    key = keys[0]
    state = tmp_path / "companion.state"
    companion, vehicle, p_comp, p_veh = signed_pair(tmp_path, key)
    # The companion adopted a timestamp an hour ahead of the clock (pymavlink follows the newest accepted
    # incoming timestamp, e.g. from a vehicle whose GPS clock runs ahead); after a restart the clock alone
    # would be an hour behind what the vehicle has seen.
    ahead = timestamp_now() + 3600 * 100_000
    companion.mav.signing.timestamp = ahead
    last = companion.encode(command_long(1))
    last_ts = int.from_bytes(last[-12:-6], "little")
    try:
        companion.send_bytes(last, vehicle)
        vehicle.receive(1)
        p_comp.close()
        p_veh.close()
    finally:
        companion.close()
    assert last_ts == ahead
    assert TimestampStore(state).load().timestamp > last_ts

    restarted = Side(255, 190)
    p_new = SigningPolicy.from_key_file(key, state_path=state)
    p_new.apply(restarted.mav)
    assert restarted.mav.signing.timestamp > last_ts
    p_new.refresh()  # the clock is behind the restored timestamp: refresh must not move it back
    assert restarted.mav.signing.timestamp > last_ts
    try:
        restarted.send_bytes(restarted.encode(command_long(2)), vehicle)
        vehicle.receive(1)
    finally:
        restarted.close()
        vehicle.close()
    assert [m.confirmation for m in vehicle.commands] == [1, 2]
    assert p_veh.counters.rejected == 0


def test_refresh_follows_the_clock_and_saves_on_interval(tmp_path, keys) -> None:
    side = Side(1, 1)
    store = TimestampStore(tmp_path / "s.json")
    policy = SigningPolicy(load_key(keys[0]), store, SigningConfig(save_interval_s=5.0))
    policy.apply(side.mav)
    side.close()
    side.mav.signing.timestamp -= 10 * 100_000  # as if 10 s of sending only advanced it by the packet count
    saved = store.load().timestamp
    policy.refresh(monotonic_s=1e9)
    assert side.mav.signing.timestamp >= timestamp_now() - 100_000
    assert store.load().timestamp == side.mav.signing.timestamp > saved - 10 * 100_000
    before = store.load().timestamp
    side.mav.signing.timestamp += 1000
    policy.refresh(monotonic_s=1e9 + 1.0)  # within the interval: no write
    assert store.load().timestamp == before
    policy.refresh(monotonic_s=1e9 + 6.0)
    assert store.load().timestamp == side.mav.signing.timestamp


def test_key_file_creation_and_loading(tmp_path) -> None:
    path = create_key_file(tmp_path / "k.key")
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    text = path.read_text()
    assert len(text.strip()) == 2 * KEY_BYTES
    assert load_key(path) == bytes.fromhex(text.strip())
    assert load_key(create_key_file(tmp_path / "k2.key")) != load_key(path)
    with pytest.raises(SigningError, match="already exists"):
        create_key_file(path)
    raw = tmp_path / "raw.key"
    raw.write_bytes(bytes(range(32)))
    os.chmod(raw, 0o600)
    assert load_key(raw) == bytes(range(32))


def test_key_file_errors_are_clear(tmp_path) -> None:
    with pytest.raises(SigningError, match="no such key file"):
        load_key(tmp_path / "missing.key")
    short = tmp_path / "short.key"
    short.write_text("00" * 16 + "\n")
    os.chmod(short, 0o600)
    with pytest.raises(SigningError, match="16 bytes"):
        load_key(short)
    junk = tmp_path / "junk.key"
    junk.write_text("this is not a key\n")
    os.chmod(junk, 0o600)
    with pytest.raises(SigningError, match="not a key file"):
        load_key(junk)
    readable = create_key_file(tmp_path / "open.key")
    os.chmod(readable, 0o644)
    with pytest.warns(KeyFilePermissionWarning, match="chmod 600"):
        load_key(readable)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_key(create_key_file(tmp_path / "closed.key"))  # 0600: no warning


def test_corrupt_state_file_is_a_clear_error(tmp_path, keys) -> None:
    state = tmp_path / "bad.state"
    state.write_text('{"timestamp": -5}')
    with pytest.raises(SigningError, match="delete it to restart from the clock"):
        SigningPolicy.from_key_file(keys[0], state_path=state).apply(mavlink2.MAVLink(None))
    assert TimestampStore(tmp_path / "absent.state").load().timestamp == 0
