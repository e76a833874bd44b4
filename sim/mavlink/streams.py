"""Which periodic messages a MAVLink instance sends, and when: PX4's default stream rates and their schedule.

The rate tables are PX4's per-mode defaults (src/modules/mavlink/mavlink_main.cpp, configure_streams_to_default:
MAVLINK_MODE_ONBOARD on the offboard-API link, MAVLINK_MODE_NORMAL on the ground-station link);
`StreamScheduler` is each stream's interval as MavlinkStream keeps it, changed with the Message Interval
microservice's MAV_CMD_SET_MESSAGE_INTERVAL semantics (mavlink_receiver.cpp, set_message_interval). What
each message contains is `sim.mavlink.telemetry`'s.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

from pymavlink.dialects.v20 import common as mavlink2

from sim.validation import require_positive

M = mavlink2  # short alias for the tables below
MAVLINK_MSG_ID_TIMESYNC = M.MAVLINK_MSG_ID_TIMESYNC
MAVLINK_MSG_ID_HEARTBEAT = M.MAVLINK_MSG_ID_HEARTBEAT

# PX4's MAVLINK_MODE_ONBOARD defaults (src/modules/mavlink/mavlink_main.cpp, configure_streams_to_default),
# the mode PX4 SITL runs on its offboard-API link (14580 -> 14540). GPS_RAW_INT is "unlimited" there, i.e.
# sent on every new fix: it is polled at 20 Hz and sent only when the fix is new.
ONBOARD_RATES_HZ: Mapping[int, float] = {
    M.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    M.MAVLINK_MSG_ID_TIMESYNC: 10.0,
    M.MAVLINK_MSG_ID_HIGHRES_IMU: 50.0,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0,
    M.MAVLINK_MSG_ID_ATTITUDE: 100.0,
    M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 50.0,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 50.0,
    M.MAVLINK_MSG_ID_GPS_RAW_INT: 20.0,
    M.MAVLINK_MSG_ID_SYS_STATUS: 5.0,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0,
    M.MAVLINK_MSG_ID_BATTERY_STATUS: 0.5,
    M.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    M.MAVLINK_MSG_ID_ESTIMATOR_STATUS: 1.0,
    M.MAVLINK_MSG_ID_ALTITUDE: 10.0,
    M.MAVLINK_MSG_ID_VFR_HUD: 10.0,
    M.MAVLINK_MSG_ID_ATTITUDE_TARGET: 10.0,
    M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: 10.0,
    M.MAVLINK_MSG_ID_ODOMETRY: 30.0,
}

# PX4's MAVLINK_MODE_NORMAL defaults, the mode of PX4 SITL's ground-station link (18570 -> 14550).
NORMAL_RATES_HZ: Mapping[int, float] = {
    M.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    M.MAVLINK_MSG_ID_ATTITUDE: 15.0,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 5.0,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 1.0,
    M.MAVLINK_MSG_ID_GPS_RAW_INT: 1.0,
    M.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
    M.MAVLINK_MSG_ID_BATTERY_STATUS: 0.5,
    M.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    M.MAVLINK_MSG_ID_ESTIMATOR_STATUS: 0.5,
}

# Float sums of intervals land a hair before the due time; within this they count as due.
_SCHEDULE_EPS_S = 1e-9


class StreamScheduler:
    """Which periodic messages are due at a simulated time, with per-message intervals.

    Intervals follow SET_MESSAGE_INTERVAL's convention: -1 disables a stream, 0 restores its default,
    a positive value is the interval in microseconds. Times are simulated seconds, so fast mode sends
    the same messages per simulated second as real time.
    """

    def __init__(self, default_rates_hz: Mapping[int, float]) -> None:
        for msg_id, rate in default_rates_hz.items():
            require_positive("StreamScheduler", f"default_rates_hz[{msg_id}]", rate, unit="Hz")
        self._default_interval_s = {int(k): 1.0 / v for k, v in default_rates_hz.items()}
        self._interval_s: dict[int, float] = dict(self._default_interval_s)
        self._next_due_s: dict[int, float] = dict.fromkeys(self._interval_s, 0.0)
        self._earliest_s = 0.0

    def set_interval_us(self, msg_id: int, interval_us: float, now_s: float) -> None:
        """Apply SET_MESSAGE_INTERVAL semantics (-1 off, 0 default, > 0 microseconds)."""
        msg_id = int(msg_id)
        if interval_us < 0:
            self._interval_s.pop(msg_id, None)
            self._next_due_s.pop(msg_id, None)
        else:
            if interval_us == 0:
                default = self._default_interval_s.get(msg_id)
                if default is None:
                    self._interval_s.pop(msg_id, None)
                    self._next_due_s.pop(msg_id, None)
                    self._update_earliest()
                    return
                interval_s = default
            else:
                interval_s = interval_us * 1e-6
            self._interval_s[msg_id] = interval_s
            self._next_due_s[msg_id] = now_s
        self._update_earliest()

    def interval_us(self, msg_id: int) -> int:
        """Current interval of a message in microseconds, -1 when it is not streamed."""
        interval = self._interval_s.get(int(msg_id))
        return -1 if interval is None else round(interval * 1e6)

    def streamed_ids(self) -> list[int]:
        """The message ids streamed now."""
        return list(self._interval_s)

    def due(self, now_s: float) -> list[int]:
        """Messages due at `now_s`; advances their next due time. Empty most of the time (cheap check)."""
        if now_s + _SCHEDULE_EPS_S < self._earliest_s:
            return []
        out = []
        for msg_id, next_s in self._next_due_s.items():
            if now_s + _SCHEDULE_EPS_S >= next_s:
                out.append(msg_id)
                nxt = next_s + self._interval_s[msg_id]
                # After a pause (lockstep wait, time jump) restart the period instead of bursting.
                self._next_due_s[msg_id] = nxt if nxt > now_s else now_s + self._interval_s[msg_id]
        self._update_earliest()
        return out

    def _update_earliest(self) -> None:
        self._earliest_s = min(self._next_due_s.values(), default=math.inf)
