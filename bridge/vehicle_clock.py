"""The vehicle's clock as the bridge sees it: message stamps, PX4's TIMESYNC offset, vehicle restarts.

`message_vehicle_time_s` reads the boot-time stamp a message carries; `TimeSync` estimates the offset
between the vehicle's boot clock and the local monotonic clock as PX4's timesync does; `RestartDetector`
notices the vehicle's boot clock jumping back (a reboot). The link, the EKF and the replay all use them.
"""

from __future__ import annotations

import logging
import math

from pymavlink.dialects.v20 import common as mavlink2

from bridge.config import DEFAULT_LINK_CONFIG, LinkConfig

log = logging.getLogger(__name__)

M = mavlink2
MAVMessage = mavlink2.MAVLink_message


# Messages that carry the vehicle's boot time, and the field and its unit.
_TIME_FIELDS: dict[int, tuple[str, float]] = {
    M.MAVLINK_MSG_ID_HIGHRES_IMU: ("time_usec", 1e-6),
    M.MAVLINK_MSG_ID_GPS_RAW_INT: ("time_usec", 1e-6),
    M.MAVLINK_MSG_ID_ATTITUDE: ("time_boot_ms", 1e-3),
    M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: ("time_boot_ms", 1e-3),
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: ("time_boot_ms", 1e-3),
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: ("time_boot_ms", 1e-3),
    M.MAVLINK_MSG_ID_SYSTEM_TIME: ("time_boot_ms", 1e-3),
}
# A time_usec above this is Unix time, not boot time (MAVLink allows both): 2001-09-09 in microseconds.
_UNIX_TIME_USEC_MIN = 1_000_000_000_000_000


def message_vehicle_time_s(msg: MAVMessage) -> float | None:
    """The vehicle's boot time (seconds) a message is stamped with, or None if it carries none."""
    spec = _TIME_FIELDS.get(msg.get_msgId())
    if spec is None:
        return None
    name, scale = spec
    raw = int(getattr(msg, name))
    if scale == 1e-6 and raw >= _UNIX_TIME_USEC_MIN:
        return None
    return raw * scale


class TimeSync:
    """PX4's TIMESYNC offset estimator (src/modules/mavlink/mavlink_timesync / lib/timesync).

    offset_s = vehicle boot time - local monotonic time, from request/answer round trips: a request
    leaves at local t0 (its ts1), the vehicle stamps tc1 on receipt, the answer arrives at local t3;
    sample = tc1 - (t0 + t3) / 2, used only if the round trip t3 - t0 is short. The first sample sets
    the estimate; later ones go through an exponential filter whose gain falls from alpha_initial to
    alpha_final; a run of samples far from the estimate resets it (the vehicle's clock jumped).

    In the SITL's fast or lockstep mode the vehicle's clock is simulated time, which does not run at
    the local clock's rate: there the offset is not constant and the message stamps are the clock to use.
    """

    def __init__(self, config: LinkConfig = DEFAULT_LINK_CONFIG) -> None:
        self.config = config
        self.resets = 0
        """Times a run of far-off samples reset the estimate (kept across `reset()`)."""
        self.reset()

    def reset(self) -> None:
        """Forget the estimate (after a vehicle restart)."""
        self.offset_s: float | None = None
        self.last_rtt_s: float | None = None
        self.samples = 0
        self.rejected_rtt = 0
        self._high_deviation_count = 0

    @property
    def synced(self) -> bool:
        """Whether an offset estimate exists."""
        return self.offset_s is not None

    def add_round_trip(self, sent_local_s: float, vehicle_s: float, received_local_s: float) -> bool:
        """Add one TIMESYNC round trip; returns True when the sample was used."""
        rtt = received_local_s - sent_local_s
        self.last_rtt_s = rtt
        cfg = self.config
        if not (0.0 <= rtt < cfg.timesync_max_rtt_s):
            self.rejected_rtt += 1
            return False
        sample = vehicle_s - 0.5 * (sent_local_s + received_local_s)
        if self.offset_s is None:
            self.offset_s = sample
            self.samples = 1
            return True
        if abs(sample - self.offset_s) > cfg.timesync_max_deviation_s:
            self._high_deviation_count += 1
            if self._high_deviation_count > cfg.timesync_max_consecutive_deviations:
                # Once is news (the vehicle's clock jumped); a SITL faster than real time drifts by design
                # and would repeat it every few seconds, so later resets are only counted and logged at debug.
                self.resets += 1
                log.log(logging.WARNING if self.resets == 1 else logging.DEBUG,
                        "TIMESYNC: %d samples in a row off by more than %.3f s: resetting the estimate (reset %d; "
                        "repeated resets are expected when the vehicle's clock runs faster than real time, as "
                        "a SITL at --speed above 1 does, and then the message stamps are the clock)",
                        self._high_deviation_count, cfg.timesync_max_deviation_s, self.resets)
                self.reset()
                self.offset_s = sample
                self.samples = 1
                return True
            return False
        progress = min(1.0, self.samples / cfg.timesync_convergence_samples)
        p = 1.0 if progress >= 1.0 else 1.0 - math.exp(0.5 * (1.0 - 1.0 / (1.0 - progress)))
        alpha = p * cfg.timesync_alpha_final + (1.0 - p) * cfg.timesync_alpha_initial
        self.offset_s = alpha * sample + (1.0 - alpha) * self.offset_s
        self.samples += 1
        self._high_deviation_count = 0
        return True

    def vehicle_time_s(self, local_s: float) -> float | None:
        """The vehicle's boot time at a local monotonic time, or None before the first sample."""
        return None if self.offset_s is None else local_s + self.offset_s


class RestartDetector:
    """Detects a vehicle restart from its boot-time stamps going back, per message type.

    Different message types are stamped at slightly different moments, so each type is compared only
    with itself; a step back larger than the tolerance means the vehicle's clock restarted.
    """

    def __init__(self, tolerance_s: float) -> None:
        self.tolerance_s = tolerance_s
        self._last_s: dict[int, float] = {}

    def reset(self) -> None:
        """Forget all stamps."""
        self._last_s.clear()

    def observe(self, msg_id: int, vehicle_time_s: float) -> bool:
        """Record a stamp; True when it went back by more than the tolerance (a restart)."""
        last = self._last_s.get(msg_id)
        if last is not None and vehicle_time_s < last - self.tolerance_s:
            self._last_s = {msg_id: vehicle_time_s}
            return True
        if last is None or vehicle_time_s > last:
            self._last_s[msg_id] = vehicle_time_s
        return False
