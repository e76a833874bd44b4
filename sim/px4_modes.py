"""PX4's custom-mode word of HEARTBEAT: the one encoding the SITL and the bridge both use."""


def px4_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    """HEARTBEAT.custom_mode of a PX4 main/sub mode: main in bits 16-23, sub in bits 24-31."""
    return ((int(main_mode) & 0xFF) << 16) | ((int(sub_mode) & 0xFF) << 24)


def px4_mode_parts(custom_mode: int) -> tuple[int, int]:
    """(main, sub) of a PX4 HEARTBEAT.custom_mode; inverse of `px4_custom_mode`."""
    return (int(custom_mode) >> 16) & 0xFF, (int(custom_mode) >> 24) & 0xFF
