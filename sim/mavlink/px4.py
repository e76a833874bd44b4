"""PX4's MAVLink vocabulary: the numbers the SITL (`sim/`) and the companion computer (`bridge/`) both speak.

* Custom modes. PX4 reports its mode in HEARTBEAT.custom_mode and takes it in DO_SET_MODE / SET_MODE as a
  main mode and a sub mode, numbered by PX4's src/modules/commander/px4_custom_mode.h (enum
  PX4_CUSTOM_MAIN_MODE, PX4_CUSTOM_SUB_MODE_AUTO, PX4_CUSTOM_SUB_MODE_POSCTL); the union px4_custom_mode of
  that header packs them as main << 16 | sub << 24 (`px4_custom_mode`, `px4_mode_parts`). No MAVLink
  dialect defines these numbers; pymavlink's `mavutil` names most of them, and they are taken from there.
  `px4_base_mode` is HEARTBEAT.base_mode as PX4's commander fills it, and
  `px4_mode_name` the mode as PX4, QGroundControl and MAVSDK show it ("OFFBOARD", "AUTO.LOITER").
* Offboard setpoints. The SET_POSITION_TARGET_LOCAL_NED type_mask bits (POSITION_TARGET_TYPEMASK), the
  frames PX4's mavlink_receiver accepts for it (MAV_FRAME), the SET_ATTITUDE_TARGET type_mask bits
  (ATTITUDE_TARGET_TYPEMASK), all pymavlink's own common-dialect constants under short names, and the
  named masks built from them (velocity + yaw = 2503, as MAVSDK's set_velocity_ned sends it).
* AUTOPILOT_VERSION.flight_sw_version as PX4 encodes a release (`px4_version_word`).

It imports nothing but pymavlink, so the bridge uses it without loading the SITL.
"""

from __future__ import annotations

from enum import IntEnum

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

# ---------------------------------------------------------------------------------------------------
# Custom modes (px4_custom_mode.h)
# ---------------------------------------------------------------------------------------------------


class Px4MainMode(IntEnum):
    """PX4's custom main modes (enum PX4_CUSTOM_MAIN_MODE); the member names are the names PX4 shows.

    pymavlink's `mavutil.PX4_CUSTOM_MAIN_MODE_*` numbers where it has them; TERMINATION it lacks.
    """

    MANUAL = mavutil.PX4_CUSTOM_MAIN_MODE_MANUAL
    ALTCTL = mavutil.PX4_CUSTOM_MAIN_MODE_ALTCTL
    POSCTL = mavutil.PX4_CUSTOM_MAIN_MODE_POSCTL
    AUTO = mavutil.PX4_CUSTOM_MAIN_MODE_AUTO
    ACRO = mavutil.PX4_CUSTOM_MAIN_MODE_ACRO
    OFFBOARD = mavutil.PX4_CUSTOM_MAIN_MODE_OFFBOARD
    STABILIZED = mavutil.PX4_CUSTOM_MAIN_MODE_STABILIZED
    RATTITUDE = mavutil.PX4_CUSTOM_MAIN_MODE_RATTITUDE  # PX4_CUSTOM_MAIN_MODE_RATTITUDE_LEGACY
    TERMINATION = 10    # px4_custom_mode.h; 9, SIMPLE, is reserved and never reported


class Px4AutoSubMode(IntEnum):
    """PX4's sub modes of AUTO (enum PX4_CUSTOM_SUB_MODE_AUTO): pymavlink's numbers, and PX4's for the rest."""

    READY = mavutil.PX4_CUSTOM_SUB_MODE_AUTO_READY
    TAKEOFF = mavutil.PX4_CUSTOM_SUB_MODE_AUTO_TAKEOFF
    LOITER = mavutil.PX4_CUSTOM_SUB_MODE_AUTO_LOITER
    MISSION = mavutil.PX4_CUSTOM_SUB_MODE_AUTO_MISSION
    RTL = mavutil.PX4_CUSTOM_SUB_MODE_AUTO_RTL
    LAND = mavutil.PX4_CUSTOM_SUB_MODE_AUTO_LAND
    FOLLOW_TARGET = mavutil.PX4_CUSTOM_SUB_MODE_AUTO_FOLLOW_TARGET  # 7 (RTGS) is reserved in PX4 now
    PRECLAND = 9        # px4_custom_mode.h (pymavlink does not name it)
    VTOL_TAKEOFF = 10   # px4_custom_mode.h (pymavlink does not name it)


class Px4PosctlSubMode(IntEnum):
    """PX4's sub modes of POSCTL (enum PX4_CUSTOM_SUB_MODE_POSCTL)."""

    POSCTL = 0
    ORBIT = 1
    SLOW = 2


# The same numbers as plain ints, as the header's names without the CUSTOM_ (PX4_CUSTOM_MAIN_MODE_AUTO is
# PX4_MAIN_AUTO, PX4_CUSTOM_SUB_MODE_AUTO_LOITER is PX4_SUB_AUTO_LOITER).
PX4_MAIN_MANUAL = int(Px4MainMode.MANUAL)
PX4_MAIN_ALTCTL = int(Px4MainMode.ALTCTL)
PX4_MAIN_POSCTL = int(Px4MainMode.POSCTL)
PX4_MAIN_AUTO = int(Px4MainMode.AUTO)
PX4_MAIN_ACRO = int(Px4MainMode.ACRO)
PX4_MAIN_OFFBOARD = int(Px4MainMode.OFFBOARD)
PX4_MAIN_STABILIZED = int(Px4MainMode.STABILIZED)
PX4_MAIN_RATTITUDE = int(Px4MainMode.RATTITUDE)
PX4_MAIN_TERMINATION = int(Px4MainMode.TERMINATION)
PX4_SUB_AUTO_READY = int(Px4AutoSubMode.READY)
PX4_SUB_AUTO_TAKEOFF = int(Px4AutoSubMode.TAKEOFF)
PX4_SUB_AUTO_LOITER = int(Px4AutoSubMode.LOITER)
PX4_SUB_AUTO_MISSION = int(Px4AutoSubMode.MISSION)
PX4_SUB_AUTO_RTL = int(Px4AutoSubMode.RTL)
PX4_SUB_AUTO_LAND = int(Px4AutoSubMode.LAND)
PX4_SUB_AUTO_FOLLOW_TARGET = int(Px4AutoSubMode.FOLLOW_TARGET)
PX4_SUB_AUTO_PRECLAND = int(Px4AutoSubMode.PRECLAND)
PX4_SUB_AUTO_VTOL_TAKEOFF = int(Px4AutoSubMode.VTOL_TAKEOFF)
PX4_SUB_POSCTL_POSCTL = int(Px4PosctlSubMode.POSCTL)
PX4_SUB_POSCTL_ORBIT = int(Px4PosctlSubMode.ORBIT)
PX4_SUB_POSCTL_SLOW = int(Px4PosctlSubMode.SLOW)

# Names by number, as PX4 / QGroundControl / MAVSDK show them.
PX4_MAIN_MODES: dict[int, str] = {int(m): m.name for m in Px4MainMode}
PX4_AUTO_SUB_MODES: dict[int, str] = {int(m): m.name for m in Px4AutoSubMode}
PX4_POSCTL_SUB_MODES: dict[int, str] = {int(m): m.name for m in Px4PosctlSubMode}


def px4_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    """HEARTBEAT.custom_mode of a PX4 main/sub mode: main in bits 16-23, sub in bits 24-31."""
    return ((int(main_mode) & 0xFF) << 16) | ((int(sub_mode) & 0xFF) << 24)


def px4_mode_parts(custom_mode: int) -> tuple[int, int]:
    """(main, sub) of a PX4 HEARTBEAT.custom_mode; inverse of `px4_custom_mode`."""
    return (int(custom_mode) >> 16) & 0xFF, (int(custom_mode) >> 24) & 0xFF


def px4_mode_name(custom_mode: int) -> str:
    """Readable PX4 mode: "OFFBOARD", "AUTO.LOITER", "POSCTL", or "UNKNOWN(main=.., sub=..)"."""
    main, sub = px4_mode_parts(custom_mode)
    name = PX4_MAIN_MODES.get(main)
    if name is None:
        return f"UNKNOWN(main={main}, sub={sub})"
    if main == PX4_MAIN_AUTO:
        return f"AUTO.{PX4_AUTO_SUB_MODES.get(sub, f'UNKNOWN({sub})')}"
    if main == PX4_MAIN_POSCTL and sub != 0:
        return f"POSCTL.{PX4_POSCTL_SUB_MODES.get(sub, f'UNKNOWN({sub})')}"
    return name


def px4_base_mode(main_mode: int, armed: bool) -> int:
    """HEARTBEAT.base_mode as PX4's commander fills it (get_mavlink_mode_state): custom flag, armed flag,
    and the legacy manual/stabilize/guided/auto flags of the main mode."""
    flags = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if armed:
        flags |= mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
    if main_mode in (Px4MainMode.MANUAL, Px4MainMode.ACRO):
        flags |= mavlink2.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
    elif main_mode in (Px4MainMode.STABILIZED, Px4MainMode.ALTCTL):
        flags |= mavlink2.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | mavlink2.MAV_MODE_FLAG_STABILIZE_ENABLED
    elif main_mode == Px4MainMode.POSCTL:
        flags |= (mavlink2.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | mavlink2.MAV_MODE_FLAG_STABILIZE_ENABLED
                  | mavlink2.MAV_MODE_FLAG_GUIDED_ENABLED)
    elif main_mode in (Px4MainMode.AUTO, Px4MainMode.OFFBOARD):
        flags |= (mavlink2.MAV_MODE_FLAG_AUTO_ENABLED | mavlink2.MAV_MODE_FLAG_STABILIZE_ENABLED
                  | mavlink2.MAV_MODE_FLAG_GUIDED_ENABLED)
    return flags


def px4_version_word(major: int, minor: int, patch: int) -> int:
    """AUTOPILOT_VERSION.flight_sw_version as PX4 encodes a release: major, minor, patch, 0xFF (release)."""
    return (major << 24) | (minor << 16) | (patch << 8) | 0xFF


# ---------------------------------------------------------------------------------------------------
# Offboard setpoints: type masks and frames (MAVLink common, as PX4's mavlink_receiver reads them)
# ---------------------------------------------------------------------------------------------------

# SET_POSITION_TARGET_LOCAL_NED.type_mask bits (POSITION_TARGET_TYPEMASK): a set bit ignores that field.
PT_IGNORE_X = mavlink2.POSITION_TARGET_TYPEMASK_X_IGNORE
PT_IGNORE_Y = mavlink2.POSITION_TARGET_TYPEMASK_Y_IGNORE
PT_IGNORE_Z = mavlink2.POSITION_TARGET_TYPEMASK_Z_IGNORE
PT_IGNORE_VX = mavlink2.POSITION_TARGET_TYPEMASK_VX_IGNORE
PT_IGNORE_VY = mavlink2.POSITION_TARGET_TYPEMASK_VY_IGNORE
PT_IGNORE_VZ = mavlink2.POSITION_TARGET_TYPEMASK_VZ_IGNORE
PT_IGNORE_AX = mavlink2.POSITION_TARGET_TYPEMASK_AX_IGNORE
PT_IGNORE_AY = mavlink2.POSITION_TARGET_TYPEMASK_AY_IGNORE
PT_IGNORE_AZ = mavlink2.POSITION_TARGET_TYPEMASK_AZ_IGNORE
PT_FORCE_SET = mavlink2.POSITION_TARGET_TYPEMASK_FORCE_SET
PT_IGNORE_YAW = mavlink2.POSITION_TARGET_TYPEMASK_YAW_IGNORE
PT_IGNORE_YAW_RATE = mavlink2.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
PT_IGNORE_POSITION = PT_IGNORE_X | PT_IGNORE_Y | PT_IGNORE_Z
PT_IGNORE_VELOCITY = PT_IGNORE_VX | PT_IGNORE_VY | PT_IGNORE_VZ
PT_IGNORE_ACCELERATION = PT_IGNORE_AX | PT_IGNORE_AY | PT_IGNORE_AZ

# The setpoints the bridge sends (MAVSDK's set_velocity_ned and set_position_ned send the yaw forms).
VELOCITY_YAW_TYPE_MASK = PT_IGNORE_POSITION | PT_IGNORE_ACCELERATION | PT_IGNORE_YAW_RATE  # 2503
VELOCITY_YAW_RATE_TYPE_MASK = PT_IGNORE_POSITION | PT_IGNORE_ACCELERATION | PT_IGNORE_YAW  # 1479
POSITION_YAW_TYPE_MASK = PT_IGNORE_VELOCITY | PT_IGNORE_ACCELERATION | PT_IGNORE_YAW_RATE  # 2552
POSITION_YAW_RATE_TYPE_MASK = PT_IGNORE_VELOCITY | PT_IGNORE_ACCELERATION | PT_IGNORE_YAW  # 1528

# SET_POSITION_TARGET_LOCAL_NED.coordinate_frame values PX4 accepts.
MAV_FRAME_LOCAL_NED = mavlink2.MAV_FRAME_LOCAL_NED
MAV_FRAME_LOCAL_OFFSET_NED = mavlink2.MAV_FRAME_LOCAL_OFFSET_NED
MAV_FRAME_BODY_NED = mavlink2.MAV_FRAME_BODY_NED
MAV_FRAME_BODY_OFFSET_NED = mavlink2.MAV_FRAME_BODY_OFFSET_NED
POSITION_TARGET_FRAMES = (MAV_FRAME_LOCAL_NED, MAV_FRAME_LOCAL_OFFSET_NED, MAV_FRAME_BODY_NED,
                          MAV_FRAME_BODY_OFFSET_NED)

# SET_ATTITUDE_TARGET.type_mask bits (ATTITUDE_TARGET_TYPEMASK): a set bit ignores that field.
AT_IGNORE_ROLL_RATE = mavlink2.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
AT_IGNORE_PITCH_RATE = mavlink2.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
AT_IGNORE_YAW_RATE = mavlink2.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE
AT_IGNORE_THROTTLE = mavlink2.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE
AT_IGNORE_ATTITUDE = mavlink2.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
AT_IGNORE_BODY_RATES = AT_IGNORE_ROLL_RATE | AT_IGNORE_PITCH_RATE | AT_IGNORE_YAW_RATE

# An attitude and a collective thrust, the body rates ignored.
ATTITUDE_THRUST_TYPE_MASK = AT_IGNORE_BODY_RATES  # 7
