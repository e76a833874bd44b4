"""The bridge's constants, one frozen dataclass per concern; units in every name.

Where a number copies PX4 or MAVSDK behaviour the source is named next to it, so that the next engineer
can check it against the upstream code. docs/bridge-ekf.md explains the EKF's numbers.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

from pymavlink.dialects.v20 import common as mavlink2

from bridge.realtime import DEFAULT_LATENCY_SLICE_S, SLICE_RANGE_S
from sim.mavlink.signing import SigningSetup
from sim.validation import (
    require_fields_positive,
    require_non_negative,
    require_positive,
    require_whole_number,
)

# The messages the bridge needs and the rates it asks for with SET_MESSAGE_INTERVAL. The EKF predicts
# with every HIGHRES_IMU and needs an attitude at about the same rate; the position sources are updates.
_DEFAULT_MESSAGE_RATES_HZ: Mapping[int, float] = MappingProxyType({
    mavlink2.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mavlink2.MAVLINK_MSG_ID_HIGHRES_IMU: 50.0,
    mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 50.0,
    mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0,
    mavlink2.MAVLINK_MSG_ID_GPS_RAW_INT: 10.0,
    mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 10.0,
    mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0,
})


@dataclass(frozen=True)
class LinkConfig:
    """How the bridge talks MAVLink: identity, heartbeat, health limits, command retries, rates.

    Identity: PX4 counts a HEARTBEAT of type ONBOARD_CONTROLLER as its companion computer only when it
    comes from the vehicle's own system id (MavlinkReceiver::handle_message_heartbeat checks
    `msg->sysid == mavlink_system.sysid`), and the MAVLink microservice convention gives all components
    of one vehicle the same system id. So the bridge is system 1 (PX4's default MAV_SYS_ID), component
    MAV_COMP_ID_ONBOARD_COMPUTER (191). Set `system_id` to the vehicle's MAV_SYS_ID if it is not 1.
    """

    system_id: int = 1
    component_id: int = mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER
    heartbeat_period_s: float = 1.0
    link_lost_timeout_s: float = 3.0
    """No vehicle HEARTBEAT for this long -> link lost (MAVSDK's heartbeat timeout is 3 s)."""
    command_timeout_s: float = 0.5
    """Wait this long for a COMMAND_ACK before re-sending (MAVSDK's default command timeout)."""
    command_retries: int = 3
    """Re-sends after the first try (MAVSDK's MavlinkCommandSender retries 3 times)."""
    command_in_progress_timeout_s: float = 3.0
    """After a COMMAND_ACK IN_PROGRESS, wait this long for the final answer (MAVSDK waits 3 s)."""
    timesync_period_s: float = 1.0
    """How often a TIMESYNC request is sent (PX4's mavlink module sends one per second)."""
    timesync_max_rtt_s: float = 0.010
    """Round trips longer than this are not used for the offset (PX4 and MAVSDK: 10 ms)."""
    timesync_alpha_initial: float = 0.05
    timesync_alpha_final: float = 0.003
    timesync_convergence_samples: int = 500
    """PX4's Timesync filter: the gain falls from alpha_initial to alpha_final over this many samples."""
    timesync_max_deviation_s: float = 0.1
    timesync_max_consecutive_deviations: int = 5
    """This many samples in a row further than max_deviation_s from the estimate -> reset (PX4)."""
    time_jump_back_tolerance_s: float = 0.05
    """A vehicle timestamp of one message type going back by more than this means the vehicle rebooted."""
    message_rates_hz: Mapping[int, float] = field(default_factory=lambda: _DEFAULT_MESSAGE_RATES_HZ)
    """Message id -> rate requested with SET_MESSAGE_INTERVAL after discovery and after every restart."""
    max_read_bytes: int = 65535
    """Bytes asked of the transport per read (one UDP datagram, or a chunk of a TCP/serial stream)."""
    max_reads_per_poll: int = 512
    """Reads per `poll()` at most, so a flood cannot hold the caller forever."""
    signing: SigningSetup | None = None
    """MAVLink 2 signing (`--signing-key`): sign everything sent, reject unsigned and wrongly signed packets.
    The link's timestamp file is `signing.state_path(SIGNING_ROLE)`; None = no signing."""

    def __post_init__(self) -> None:
        for name in ("system_id", "component_id"):
            value = getattr(self, name)
            if not (isinstance(value, int) and 1 <= value <= 255):
                raise ValueError(f"LinkConfig.{name} = {value!r}: must be a MAVLink id in 1..255")
        require_fields_positive(self, ("heartbeat_period_s", "link_lost_timeout_s", "command_timeout_s",
                                       "command_in_progress_timeout_s", "timesync_period_s", "timesync_max_rtt_s",
                                       "timesync_max_deviation_s", "time_jump_back_tolerance_s"), unit="seconds")
        require_whole_number("LinkConfig", "command_retries", self.command_retries)
        for msg_id, rate in self.message_rates_hz.items():
            require_positive("LinkConfig", f"message_rates_hz[{msg_id}]", rate, unit="Hz")


EKF_SOURCES = ("local_position", "gps", "global_position")


@dataclass(frozen=True)
class EkfConfig:
    """Noise, gates and health limits of the bridge's position/velocity EKF (docs/bridge-ekf.md).

    Noise defaults follow PX4 EKF2's parameter defaults where EKF2 has the same quantity
    (EKF2_ACC_NOISE, EKF2_ACC_B_NOISE, EKF2_GPS_P_NOISE, EKF2_GPS_V_NOISE, EKF2_*_GATE).
    """

    accel_noise_mps2_per_rthz: float = 0.35
    """White acceleration noise density driving velocity (EKF2_ACC_NOISE 0.35); also covers attitude error."""
    accel_bias_noise_mps3_per_rthz: float = 3.0e-3
    """Random walk of the accelerometer bias (EKF2_ACC_B_NOISE 3e-3)."""
    initial_accel_bias_sigma_mps2: float = 0.2
    """Prior standard deviation of each accelerometer bias (EKF2_ABIAS_INIT 0.2)."""
    initial_velocity_sigma_mps: float = 0.5
    """Velocity prior when the filter is initialised from a position-only measurement."""
    local_position_sigma_m: float = 0.1
    """LOCAL_POSITION_NED carries no covariance; this is the standard deviation assumed for its position."""
    local_velocity_sigma_mps: float = 0.1
    gps_position_sigma_min_m: float = 0.5
    """Lower bound on GPS position noise; a receiver's h_acc below it is raised to it (EKF2_GPS_P_NOISE)."""
    gps_vertical_sigma_min_m: float = 0.8
    gps_velocity_sigma_min_mps: float = 0.3
    """Lower bound on GPS velocity noise (EKF2_GPS_V_NOISE)."""
    global_position_sigma_m: float = 0.5
    """GLOBAL_POSITION_INT (the vehicle's own fused estimate) carries no covariance; assumed sigma."""
    global_velocity_sigma_mps: float = 0.2
    gate_sigma: float = 5.0
    """Innovation gate in standard deviations (EKF2_GPS_P_GATE = EKF2_GPS_V_GATE = 5)."""
    max_measurement_age_s: float = 0.5
    """A measurement older than the filter's time by more than this is stale and dropped."""
    max_accel_hold_s: float = 0.1
    """An IMU sample stands for at most this long around its time; beyond it the prediction assumes zero
    acceleration (constant velocity), so a lost IMU stream cannot integrate a stale acceleration."""
    max_time_without_position_s: float = 1.0
    """Health: an accepted position update is needed at least this often."""
    max_position_variance_m2: float = 4.0
    """Health: every position variance below this (2 m standard deviation)."""
    diverged_position_variance_m2: float = 100.0
    """Divergence: a position variance above this (10 m standard deviation) latches `diverged`."""
    diverged_consecutive_rejections: int = 20
    """Divergence: this many rejected position updates in a row (about 0.5 s of LOCAL_POSITION_NED at 30 Hz
    plus GPS at 10 Hz) latches `diverged`."""
    sources: tuple[str, ...] = ("local_position", "gps")
    """Measurements `TelemetryFusion` fuses: "local_position" (LOCAL_POSITION_NED), "gps" (GPS_RAW_INT),
    "global_position" (GLOBAL_POSITION_INT). LOCAL_POSITION_NED and GLOBAL_POSITION_INT are the same
    vehicle estimate in two frames, so fusing both would count it twice; the default takes the local one."""
    max_innovation_records: int = 4096
    """Innovation records kept for the logger between two `pop_innovations()` calls (oldest dropped)."""
    gps_aiding_timeout_s: float = 0.5
    """The vehicle's LOCAL_POSITION_NED counts as GPS-aided while the bridge accepted a GPS_RAW_INT position
    within this many vehicle seconds (5 fixes at 10 Hz). Beyond it (GPS lost, no 3D fix, or every fix
    rejected by the gate) the vehicle is dead-reckoning, and its local position is fused as such (below)."""
    vehicle_dead_reckoning_accel_error_mps2: float = 0.2
    """Acceleration error the vehicle's inertial dead reckoning is assumed to integrate (about 1.2 deg of tilt
    error times g): t seconds after the last accepted GPS fix its local position sigma is
    sqrt(local_position_sigma_m^2 + (a t^2 / 2)^2), its velocity sigma sqrt(local_velocity_sigma_mps^2 +
    (a t)^2), and the EKF's variance is kept at least at that (docs/bridge-ekf.md, "Dead reckoning")."""

    def __post_init__(self) -> None:
        for name in ("accel_noise_mps2_per_rthz", "accel_bias_noise_mps3_per_rthz", "initial_accel_bias_sigma_mps2",
                     "initial_velocity_sigma_mps", "local_position_sigma_m", "local_velocity_sigma_mps",
                     "gps_position_sigma_min_m", "gps_vertical_sigma_min_m", "gps_velocity_sigma_min_mps",
                     "global_position_sigma_m", "global_velocity_sigma_mps", "gate_sigma", "max_measurement_age_s",
                     "max_accel_hold_s", "max_time_without_position_s", "max_position_variance_m2",
                     "diverged_position_variance_m2", "gps_aiding_timeout_s",
                     "vehicle_dead_reckoning_accel_error_mps2"):
            require_positive("EkfConfig", name, getattr(self, name))
        if self.diverged_position_variance_m2 <= self.max_position_variance_m2:
            raise ValueError(f"EkfConfig: diverged_position_variance_m2 ({self.diverged_position_variance_m2}) must "
                             f"exceed max_position_variance_m2 ({self.max_position_variance_m2})")
        unknown = [name for name in self.sources if name not in EKF_SOURCES]
        if unknown or not self.sources:
            raise ValueError(f"EkfConfig.sources = {self.sources!r}: use one or more of {', '.join(EKF_SOURCES)}")
        require_whole_number("EkfConfig", "diverged_consecutive_rejections", self.diverged_consecutive_rejections,
                             minimum=1)


DEFAULT_LINK_CONFIG = LinkConfig()
DEFAULT_EKF_CONFIG = EkfConfig()

AFTER_LINK_LOSS_LAND = "land"
AFTER_LINK_LOSS_RESUME = "resume"
AFTER_LINK_LOSS_CHOICES = (AFTER_LINK_LOSS_LAND, AFTER_LINK_LOSS_RESUME)


@dataclass(frozen=True)
class SafetyConfig:
    """Limits of the bridge's watchdog and guards (bridge/safety.py, docs/bridge.md "Safety").

    The state-age limit is wall-clock time on the companion computer: telemetry that stops arriving
    stops the vehicle clock the bridge sees too, so only the local clock can notice it.
    """

    max_state_age_s: float = 0.35
    """Local seconds since the newest measurement the EKF fused arrived; older -> zero velocity, then HOLD.
    With the 0.02 s loop wake this commands HOLD within 0.4 s of the last received message."""
    max_inference_s: float = 0.1
    """Actor inference longer than this (a 10 Hz policy period: the step would be late) -> zero velocity, then
    HOLD. A fault detector for a hung actor, not a performance target (that is benchmarks/bridge.py's)."""
    max_horizontal_speed_mps: float = 3.0
    """Clamp on the commanded horizontal speed (above the actor's 2 m/s full scale, so it only catches faults)."""
    max_vertical_speed_mps: float = 1.0
    """Clamp on the commanded climb/sink rate (the altitude hold's own limit)."""
    max_acceleration_mps2: float | None = None
    """Rate limit of the commanded velocity, |v_k - v_{k-1}| <= this * dt; None (default): none, as in the env
    the actors trained in, where the vehicle's tilt limit alone bounds the acceleration. The shipped actors
    reverse their 2 m/s command within one 0.1 s step; 6 m/s^2 changed 62 % of their setpoints and cost 20
    points of ts1 success in the full pipeline (benchmarks/pipeline_gap.py, docs/results.md)."""
    corridor_half_width_m: float | None = None
    """Distance from the route segment beyond which the vehicle is out of its corridor -> HOLD. None (default):
    the corridor is the mission's geofence (the container less 1 m on its walls and ceiling), whatever the
    container's width (the actors train in 7-20 m wide ones); a number narrows it to a tube round the route."""
    fence_braking_mps2: float = 3.0
    """With the mission's geofence as the corridor: the braking its prediction assumes (PX4's MPC_ACC_HOR default,
    as the built-in autopilot's fence predicts). PX4 v1.16.1 itself stops from 2 m/s in 1.2-1.4 m (docs/px4.md),
    so there it ends about 0.6 m past the fence, 0.4 m from the wall; lower it for more room."""
    max_consecutive_bad_actions: int = 3
    """NaN or out-of-range actions in a row before the bridge gives up and commands HOLD (each -> zero velocity)."""
    land_after_abort: bool = True
    """After a HOLD (watchdog, guard, vehicle failsafe or Ctrl-C), land where the vehicle holds."""
    max_position_sigma_m: float = 1.0
    """Largest 1-sigma of the EKF's position (north, east or down) the actor may fly on; above it -> zero
    velocity, then HOLD (Watchdog.check_state). 1 m is about a third of the clearance the training scenes
    leave between obstacles and well inside the corridor; the EKF's own health limit (2 m) is looser.
    A GPS loss reaches it about 3.2 s after the last accepted fix (EkfConfig's dead-reckoning model)."""
    after_link_loss: str = "land"
    """What follows the HOLD after a link loss (state stale: no telemetry fused for max_state_age_s):
    "land" (default, as after every other abort with land_after_abort) or "resume": once fresh state is back
    and the vehicle holds, re-enter OFFBOARD and let the actor fly on, at most max_link_loss_resumes times."""
    link_return_timeout_s: float = 15.0
    """With after_link_loss = "resume": local seconds to wait for the link to come back before landing."""
    max_link_loss_resumes: int = 3
    """With after_link_loss = "resume": resumes per flight; a further link loss lands."""

    def __post_init__(self) -> None:
        if self.after_link_loss not in AFTER_LINK_LOSS_CHOICES:
            raise ValueError(f"SafetyConfig.after_link_loss = {self.after_link_loss!r}: use one of "
                             f"{', '.join(AFTER_LINK_LOSS_CHOICES)}")
        require_whole_number("SafetyConfig", "max_link_loss_resumes", self.max_link_loss_resumes)
        require_fields_positive(self, ("max_state_age_s", "max_inference_s", "max_horizontal_speed_mps",
                                       "max_vertical_speed_mps", "max_position_sigma_m", "fence_braking_mps2",
                                       "link_return_timeout_s"))
        require_positive("SafetyConfig", "max_acceleration_mps2", self.max_acceleration_mps2, allow_none=True,
                         none_means="no rate limit")
        require_positive("SafetyConfig", "corridor_half_width_m", self.corridor_half_width_m, allow_none=True,
                         none_means="the mission's geofence")
        require_whole_number("SafetyConfig", "max_consecutive_bad_actions", self.max_consecutive_bad_actions,
                             minimum=1)


@dataclass(frozen=True)
class FlightConfig:
    """The mission checklist's tolerances and timeouts (bridge/sequence.py, docs/bridge.md).

    Timeouts of flight phases are in vehicle time (the SITL's may run faster than real time); the
    connection and command timeouts are local time.
    """

    connect_timeout_s: float = 15.0
    """Local seconds to wait for the autopilot's first HEARTBEAT."""
    health_timeout_s: float = 30.0
    """Vehicle seconds to wait for a valid position, the home and a healthy EKF."""
    takeoff_timeout_s: float = 40.0
    altitude_tolerance_m: float = 0.3
    """Take-off is done when the altitude is within this of the route start's and the vehicle holds."""
    arrival_margin_m: float = 0.3
    """Goal radius less the acceptance radius within which the estimate ends the route (bridge.step.GoalAcceptance).
    Covers the estimate's error against the truth, on which success is judged: 0.3 m is 5 times its 0.06 m
    horizontal standard deviation in full-pipeline ts1 trials (0.15 m left 3 of 100 just outside); the capture
    setpoint carries the vehicle from the ball's edge to it (docs/bridge.md, "Arrival")."""
    capture_speed_mps: float = 0.5
    """Speed of the final approach, straight at the goal, once the estimate is inside the goal ball but not yet
    within the acceptance radius (the actors stop at the ball's edge, where their training episodes ended)."""
    goto_start_timeout_s: float = 30.0
    start_tolerance_m: float = 0.1
    """At the start point when within this distance of it ... (the actor takes over at rest there, as its training
    episodes began; at 0.4 m and 0.3 m/s it took over while PX4's take-off still climbed, bending the route's
    first metres: 0.23 1/m of curvature on a straight flight against 0.07)"""
    start_max_speed_mps: float = 0.1
    """... and slower than this."""
    setpoint_rate_hz: float = 10.0
    """Rate of the position setpoints streamed on the way to the start (PX4 needs > 2 Hz)."""
    policy_rate_hz: float | None = None
    """Actor steps per vehicle second; None = the bundle manifest's `policy_rate_hz` (what it trained at)."""
    route_timeout_s: float | None = None
    """Vehicle seconds of route following before giving up; None = the mission's trials.time_limit_s."""
    hold_settle_s: float = 1.0
    """Vehicle seconds of HOLD after arrival before the LAND command."""
    land_timeout_s: float = 60.0
    """Vehicle seconds from the LAND command to the disarm."""
    loop_wake_s: float = 0.02
    """Longest local wait for telemetry in one loop turn, so the watchdog runs at least this often."""
    scheduler_slice_s: float | None = DEFAULT_LATENCY_SLICE_S
    """EEVDF slice the flight loop's thread asks for under the normal scheduler (bridge.realtime, Linux 6.12+, no
    privilege): about the p99 of a loop turn's CPU, so a step is not preempted half way; None = kernel default."""

    def __post_init__(self) -> None:
        require_fields_positive(self, ("connect_timeout_s", "health_timeout_s", "takeoff_timeout_s",
                                       "altitude_tolerance_m", "goto_start_timeout_s", "start_tolerance_m",
                                       "start_max_speed_mps", "setpoint_rate_hz", "hold_settle_s", "land_timeout_s",
                                       "loop_wake_s", "capture_speed_mps"))
        require_fields_positive(self, ("policy_rate_hz", "route_timeout_s"), allow_none=True,
                                none_means="the bundle's or the mission's")
        low, high = SLICE_RANGE_S
        if self.scheduler_slice_s is not None and (isinstance(self.scheduler_slice_s, bool) or not (
                isinstance(self.scheduler_slice_s, int | float) and low <= self.scheduler_slice_s <= high)):
            raise ValueError(f"FlightConfig.scheduler_slice_s = {self.scheduler_slice_s!r}: must be seconds from "
                             f"{low:g} to {high:g} (the kernel's range), or None for the kernel's default")
        require_non_negative("FlightConfig", "arrival_margin_m", self.arrival_margin_m, unit="metres")


DEFAULT_SAFETY_CONFIG = SafetyConfig()
DEFAULT_FLIGHT_CONFIG = FlightConfig()
