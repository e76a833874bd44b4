"""Short seeded fuzz runs of the two MAVLink inputs: the REAL SITL endpoint and the bridge's link.

The SITL runs for real (JSBSim, the Autopilot, its UDP endpoint on 127.0.0.1); every input (random bytes,
valid frames of every common message with extreme and NaN fields, CRC-repaired mutations) goes to its
offboard port and must be followed by an answered PING. The bridge's `MavlinkLink` listens on a real UDP
port; every input must be followed by a sentinel that `poll()` hands back. The long run is
`python benchmarks/fuzz.py --target sitl-endpoint --target bridge-link --count 100000`.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterator

import numpy as np

from harness.bridge_target import AUTOPILOT_SYSTEM_ID, BridgeLinkTarget, bridge_link_inputs
from harness.fuzz import FuzzReport, Target, fuzz_target
from harness.fuzz_frames import valid_frames
from harness.fuzz_targets import SitlEndpointTarget, as_sender, frame_inputs

CI_INPUTS = 2000
SEED = 5
MAX_MOVE_M = 0.1


def _run(target: Target, inputs: Iterator[bytes], name: str) -> FuzzReport:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # numpy overflow warnings while building extreme values
        return fuzz_target(target, inputs, timeout_s=2.0, name=name)


def test_sitl_endpoint_survives_a_seeded_fuzz_run_and_the_vehicle_stays_put() -> None:
    with SitlEndpointTarget() as target:
        report = _run(target, frame_inputs(np.random.default_rng(SEED), CI_INPUTS), "sitl-endpoint")
        moved_m, armed = target.vehicle_state()
        counters = target.counters()
    assert report.inputs == CI_INPUTS
    assert report.crashes == 0 and report.hangs == 0, [f.error for f in report.findings]
    assert moved_m < MAX_MOVE_M and not armed, (moved_m, armed)
    # The inputs reached the endpoint and were sorted, not silently lost: hostile ones were counted,
    # valid ones were parsed (at least one per input: the PING).
    assert counters["rx_datagrams"] >= 3 * CI_INPUTS
    assert counters["rx_messages"] >= CI_INPUTS
    assert counters["rx_bad_crc"] + counters["rx_bad_data"] + counters["rx_truncated"] > CI_INPUTS // 10
    assert counters["rx_errors"] == 0, counters


def test_bridge_link_survives_a_seeded_fuzz_run() -> None:
    with BridgeLinkTarget() as target:
        report = _run(target, bridge_link_inputs(np.random.default_rng(SEED), CI_INPUTS), "bridge-link")
        problems = target.after_run_problems()
        counters = target.link.counters
    assert report.inputs == CI_INPUTS
    assert report.crashes == 0 and report.hangs == 0, [f.error for f in report.findings]
    assert problems == []
    assert counters.rx_messages >= CI_INPUTS and counters.rx_bad_data > CI_INPUTS // 10


def test_as_sender_readdresses_and_keeps_the_frame_valid() -> None:
    from pymavlink.dialects.v20 import common as mavlink2

    parser = mavlink2.MAVLink(None)
    frame = next(valid_frames(np.random.default_rng(0), 1))
    (msg,) = parser.parse_buffer(as_sender(frame, AUTOPILOT_SYSTEM_ID, 1))
    assert msg.get_type() != "BAD_DATA" and (msg.get_srcSystem(), msg.get_srcComponent()) == (AUTOPILOT_SYSTEM_ID, 1)
    assert as_sender(b"not a frame", 1, 1) == b"not a frame"
