"""PX4's MAVLink vocabulary (sim/mavlink/px4.py) against sources outside this project.

Every other test names modes and type masks through the vocabulary; this one holds it to what PX4,
pymavlink and MAVSDK publish, so a wrong number there cannot hide behind tests that share it.
"""

from __future__ import annotations

from pymavlink import mavutil

from sim.mavlink import px4

# The masks MAVSDK's offboard plugin sends (MAVSDK src/mavsdk/plugins/offboard/offboard_impl.cpp), as the
# numbers a MAVLink log shows: velocity + yaw (set_velocity_ned), velocity + yaw rate (set_velocity_body
# without yaw), position + yaw (set_position_ned).
MAVSDK_VELOCITY_NED_TYPE_MASK = 2503
MAVSDK_VELOCITY_YAW_RATE_TYPE_MASK = 1479
MAVSDK_POSITION_NED_TYPE_MASK = 2552


def test_every_mode_pymavlink_maps_has_the_same_numbers_and_name_here() -> None:
    names = {"LOITER": "AUTO.LOITER", "MISSION": "AUTO.MISSION", "RTL": "AUTO.RTL", "LAND": "AUTO.LAND",
             "RTGS": None, "FOLLOWME": "AUTO.FOLLOW_TARGET", "TAKEOFF": "AUTO.TAKEOFF"}
    for name, (_base, main, sub) in mavutil.px4_map.items():
        ours = names.get(name, name)
        if ours is None:  # AUTO.RTGS is reserved in current PX4
            continue
        assert px4.px4_mode_name(px4.px4_custom_mode(main, sub)) == ours, name
        assert px4.px4_mode_parts(px4.px4_custom_mode(main, sub)) == (main, sub)


def test_custom_mode_packing_is_px4s_union() -> None:
    """px4_custom_mode.h: main_mode in byte 2, sub_mode in byte 3 of the 32-bit custom_mode."""
    assert px4.px4_custom_mode(px4.PX4_MAIN_AUTO, px4.PX4_SUB_AUTO_LOITER) == 4 << 16 | 3 << 24
    assert px4.px4_mode_name(4 << 16 | 3 << 24) == "AUTO.LOITER"
    assert px4.px4_mode_name(px4.px4_custom_mode(42, 1)) == "UNKNOWN(main=42, sub=1)"


def test_type_masks_are_the_ones_mavsdk_sends() -> None:
    assert px4.VELOCITY_YAW_TYPE_MASK == MAVSDK_VELOCITY_NED_TYPE_MASK
    assert px4.VELOCITY_YAW_RATE_TYPE_MASK == MAVSDK_VELOCITY_YAW_RATE_TYPE_MASK
    assert px4.POSITION_YAW_TYPE_MASK == MAVSDK_POSITION_NED_TYPE_MASK
