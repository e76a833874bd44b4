"""Fuzzing the mission loader (it may only raise MissionError), and the fuzz harness itself.

The seeded run and the regression inputs below fail while sim/world/mission.py lets other exceptions out; the
inputs are the ones the fuzzer found (see docs/reliability.md).
"""

from __future__ import annotations

import socket
import threading
import time
import warnings

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from harness.fuzz import Outcome, fuzz_target
from harness.fuzz_documents import mission_texts, mutated_files
from harness.fuzz_frames import message_classes, mutated_frames, random_bytes, repair_crc, valid_frames
from harness.fuzz_targets import UdpPingConfig, UdpPingTarget, frame_inputs, mission_target
from sim.world.mission import BUNDLED_DIR, MissionError

FUZZ_SEED = 2024
FUZZ_INPUTS = 1500
TIMEOUT_S = 1.0


def test_mission_loader_survives_a_seeded_fuzz_run(tmp_path) -> None:
    # Warm up first: the first valid mission loads the geometry kernels (numba's cache or JIT), which is
    # start-up cost, not a hang of the loader.
    mission_target((BUNDLED_DIR / "train.yaml").read_bytes())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # numpy warnings from extreme geometry are not findings
        report = fuzz_target(mission_target, mission_texts(np.random.default_rng(FUZZ_SEED), FUZZ_INPUTS),
                             timeout_s=TIMEOUT_S, expected=(MissionError,), name="mission", save_dir=tmp_path)
    assert report.inputs == FUZZ_INPUTS
    # The generator must reach both the happy path and the validation errors, or it tests nothing.
    assert report.counts[Outcome.OK] > 20 and report.counts[Outcome.EXPECTED] > 1000
    details = "\n".join(f"#{f.index} {f.outcome.value}: {f.error[:160]}; input {f.data[:120]!r}"
                        for f in report.findings)
    assert report.crashes == 0 and report.hangs == 0, f"{report.summary()} {report.error_types}\n{details}"


def _mission_with(obstacle: str) -> str:
    return ("name: x\ncontainer: {length_m: 20.0, width_m: 15.0, height_m: 15.0}\n"
            "route: {start: [2.0, 0.0, 5.0], goal: [18.0, 0.0, 5.0]}\n"
            f"obstacles:\n  - {obstacle}\n")


FOUND_INPUTS = {
    "deep_list_nesting": "name: x\nobstacles: " + "[" * 1000 + "]" * 1000 + "\n",
    "unclosed_deep_nesting": "[" * 1000,
    "integer_over_4300_digits": "name: x\ncontainer: {length_m: " + "9" * 5000 + "}\n",
    "obstacle_at_1e308": _mission_with("{shape: hex_prism, center: [8.3, 1.0e+308], diameter_m: 2.55, height_m: 15, "
                                  "yaw_deg: 30}"),
    "denormal_box_size": _mission_with("{shape: box, center: [5.0, 0.3, 5.0], size_m: [5.0e-324, 2.2, 2.2]}"),
}


@pytest.mark.parametrize("name", sorted(FOUND_INPUTS))
def test_inputs_found_by_the_fuzzer_give_a_mission_error(name: str) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        with pytest.raises(MissionError):
            mission_target(FOUND_INPUTS[name].encode())


# ------------------------------------------------------------------------------------------ the harness


def test_runner_classifies_ok_expected_crash_and_hang(tmp_path) -> None:
    def target(data: bytes) -> None:
        if data == b"bad":
            raise MissionError("expected")
        if data == b"boom":
            raise KeyError("unexpected")
        if data == b"loop":
            while True:  # an endless loop: the per-call timer must interrupt it
                pass
        if data == b"slow":
            time.sleep(0.15)  # finishes, but over the limit

    inputs = [b"fine", b"bad", b"boom", b"loop", b"slow", b"fine"]
    report = fuzz_target(target, inputs, timeout_s=0.1, expected=(MissionError,), name="t", save_dir=tmp_path)
    assert report.counts == {Outcome.OK: 2, Outcome.EXPECTED: 1, Outcome.CRASH: 1, Outcome.HANG: 2}
    assert report.error_types == {"KeyError": 1}
    crash = next(f for f in report.findings if f.outcome is Outcome.CRASH)
    assert crash.index == 2 and crash.saved_to.read_bytes() == b"boom"
    assert "KeyError" in crash.saved_to.with_suffix(".txt").read_text()
    assert sorted(f.index for f in report.findings if f.outcome is Outcome.HANG) == [3, 4]
    assert report.elapsed_s < 2.0


def test_valid_frames_cover_every_common_message_and_decode() -> None:
    classes = message_classes()
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    seen = set()
    for frame in valid_frames(np.random.default_rng(1), len(classes)):
        messages = parser.parse_buffer(frame) or []
        assert len(messages) == 1 and messages[0].get_type() != "BAD_DATA", messages
        seen.add(messages[0].get_msgId())
    assert seen == {c.id for c in classes}


def test_valid_frames_carry_special_float_values() -> None:
    parser = mavlink2.MAVLink(None)
    values = []
    for frame in valid_frames(np.random.default_rng(3), 400):
        for m in parser.parse_buffer(frame) or []:
            values += [v for v in m.to_dict().values() if isinstance(v, float)]
    assert any(np.isnan(v) for v in values) and np.inf in values and -np.inf in values


def test_mutated_frames_pass_the_crc_check_so_they_reach_handlers() -> None:
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    decoded = crc_failures = 0
    originals = list(valid_frames(np.random.default_rng(5), 500))
    mutated = list(mutated_frames(np.random.default_rng(5), 500))
    assert sum(a != b for a, b in zip(originals, mutated, strict=True)) > 450
    for frame in mutated:
        for m in parser.parse_buffer(frame) or []:
            if m.get_type() == "BAD_DATA":
                crc_failures += "CRC" in m.reason
            else:
                decoded += 1
    assert crc_failures == 0
    assert decoded > 400


def test_repair_crc_fixes_a_flipped_payload_byte() -> None:
    frame = bytearray(mavlink2.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3).pack(mavlink2.MAVLink(None, 1, 1)))
    frame[10] ^= 0xFF
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    assert "CRC" in parser.parse_buffer(bytes(frame))[0].reason
    assert parser.parse_buffer(repair_crc(bytes(frame)))[0].get_type() == "HEARTBEAT"


def test_generators_are_repeatable_under_a_seed() -> None:
    examples = [p.read_bytes() for p in sorted(BUNDLED_DIR.glob("*.yaml"))]
    for make in (lambda r: random_bytes(r, 50), lambda r: valid_frames(r, 50), lambda r: mutated_frames(r, 50),
                 lambda r: mission_texts(r, 50), lambda r: mutated_files(r, 50, examples)):
        a, b = list(make(np.random.default_rng(9))), list(make(np.random.default_rng(9)))
        c = list(make(np.random.default_rng(10)))
        assert a == b and a != c


class PingResponder:
    """A real UDP MAVLink peer that answers PING requests as PX4 does (and can be stopped to play dead)."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        self.mav.robust_parsing = True
        self.answering = threading.Event()
        self.answering.set()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                data, source = self.sock.recvfrom(65536)
            except TimeoutError:
                continue
            for m in self.mav.parse_buffer(data) or []:
                if m.get_type() == "PING" and m.target_system == 0 and self.answering.is_set():
                    reply = mavlink2.MAVLink_ping_message(m.time_usec, m.seq, m.get_srcSystem(), m.get_srcComponent())
                    self.sock.sendto(reply.pack(self.mav), source)

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self.sock.close()


def test_udp_ping_target_passes_while_the_peer_answers_and_flags_it_when_it_stops() -> None:
    responder = PingResponder()
    target = UdpPingTarget(UdpPingConfig(responder.sock.getsockname(), answer_timeout_s=0.3))
    try:
        report = fuzz_target(target, frame_inputs(np.random.default_rng(4), 60), timeout_s=1.0, name="peer")
        assert report.counts[Outcome.OK] == 60
        responder.answering.clear()  # the peer "hangs": it still receives but no longer answers
        dead = fuzz_target(target, [b"\xfd\x00"], timeout_s=1.0, name="peer")
    finally:
        target.close()
        responder.close()
    assert dead.crashes == 1 and "no PING answer" in dead.findings[0].error
