"""The mission-protocol minimum that ground stations and MAVSDK run at connect, over real UDP (pymavlink).

The SITL stores no mission. QGroundControl downloads the mission, fence and rally plans when it connects
(MISSION_REQUEST_LIST per mission_type) and waits for MISSION_COUNT; an upload (MISSION_COUNT n > 0) gets
an honest MISSION_ACK UNSUPPORTED at once instead of a time-out; clearing (MISSION_CLEAR_ALL, or an upload
of 0 items) succeeds, since the plan is empty. MAVSDK's mission calls are in tests/test_sitl_mavsdk.py.
"""

from __future__ import annotations

from pathlib import Path

from sitl_fixtures import WireClient, free_udp_port, mavlink2, write_empty_mission

from sim.sitl.runner import SitlConfig, SitlServer

M = mavlink2
MISSION_TYPES = (M.MAV_MISSION_TYPE_MISSION, M.MAV_MISSION_TYPE_FENCE, M.MAV_MISSION_TYPE_RALLY)


def _mission_ack(c: WireClient, mission_type: int) -> int:
    ack = c.wait_for(lambda m: m.get_type() == "MISSION_ACK" and m.mission_type == mission_type, 5,
                     f"MISSION_ACK of mission_type {mission_type}")
    assert (ack.target_system, ack.target_component) == (255, 190)  # addressed to the client
    return int(ack.type)


def test_mission_protocol_minimum_answers_every_request(tmp_path: Path) -> None:
    remote = free_udp_port()
    cfg = SitlConfig(mission=str(write_empty_mission(tmp_path)), speed=4.0, offboard_local_port=0,
                     offboard_remote_port=remote, gcs_local_port=None)
    with SitlServer(cfg) as sitl:
        c = WireClient(remote)
        try:
            c.wait_heartbeat()
            for mission_type in MISSION_TYPES:  # download: an empty plan of each type
                c.mav.mission_request_list_send(1, 1, mission_type)
                count = c.wait_for(lambda m, t=mission_type: m.get_type() == "MISSION_COUNT" and m.mission_type == t,
                                   5, f"MISSION_COUNT of mission_type {mission_type}")
                assert count.count == 0 and (count.target_system, count.target_component) == (255, 190)
            # Upload of a real plan: refused at once, honestly.
            c.mav.mission_count_send(1, 1, 3, M.MAV_MISSION_TYPE_MISSION)
            assert _mission_ack(c, M.MAV_MISSION_TYPE_MISSION) == M.MAV_MISSION_UNSUPPORTED
            # Clearing: both ways succeed.
            c.mav.mission_count_send(1, 1, 0, M.MAV_MISSION_TYPE_FENCE)
            assert _mission_ack(c, M.MAV_MISSION_TYPE_FENCE) == M.MAV_MISSION_ACCEPTED
            c.mav.mission_clear_all_send(1, 1, M.MAV_MISSION_TYPE_ALL)
            assert _mission_ack(c, M.MAV_MISSION_TYPE_ALL) == M.MAV_MISSION_ACCEPTED
            # Another system's request is not ours to answer (counted); a later one of ours still is.
            c.mav.mission_request_list_send(7, 1, M.MAV_MISSION_TYPE_MISSION)
            c.mav.mission_request_list_send(1, 1, M.MAV_MISSION_TYPE_MISSION)
            c.wait_for(lambda m: m.get_type() == "MISSION_COUNT", 5, "MISSION_COUNT after a foreign request")
        finally:
            c.close()
        counters = sitl.runner.endpoint.counters()
    assert counters["rx_other_target"] == 1 and counters["rx_rejected_commands"] == 1, counters
