"""The mission checklist: fly one mission with the actor over MAVLink, as a pilot would.

`MissionFlight.run()` reads like the checklist it is::

    connect              first HEARTBEAT of an autopilot on the connection
    wait for health      EKF initialised and healthy, home known, GPS and pre-arm checks good
    arm
    take off             NAV_TAKEOFF to the route start's altitude; done when there and holding
    go to the start      position setpoints streamed, OFFBOARD entered, until at the start and slow
    follow the route     the actor at its fixed rate: EKF state -> depth -> observation -> action ->
                         velocity setpoint (policy.action), through the safety guards
    hold                 zero velocity, then AUTO.LOITER
    land                 NAV_LAND, until the vehicle disarms

Everything runs in one thread around `MavlinkLink.poll()`: every received message goes to the EKF
(`TelemetryFusion`) and the `VehicleMonitor` in the order it arrived (the order the tlog records), and
the actor runs when a vehicle message's time stamp reaches the next policy step. So the steps depend
only on the message stream, and a replay of the tlog reproduces them.

Safety (bridge/safety.py) in every phase after arming: a stale state (no fused measurement for
`max_state_age_s` of local time), an unhealthy EKF or too uncertain a position (`max_position_sigma_m`),
a slow or failed inference, persistent bad actions, leaving the corridor -> one zero-velocity setpoint,
then HOLD, then (by default) land. After a link loss (the stale-state trip)
`SafetyConfig.after_link_loss` may say "resume" instead (`--after-link-loss resume` of `fly` and
`bridge`): the route phase waits up to `link_return_timeout_s` for fresh state and the vehicle holding,
streams zero velocity, re-enters OFFBOARD and lets the actor fly on, at most `max_link_loss_resumes`
times; if the link does not come back in time, it lands as before. A crash (STATUSTEXT "Crash ..." or an
unexpected disarm) stops the sequence; the vehicle leaving OFFBOARD on its own (its failsafe) stops the
actor without fighting the vehicle. PX4's default offboard-loss action (COM_OBL_RC_ACT 0) is Position mode,
which holds where the vehicle stopped: when the bridge's own HOLD was lost with the link, it asks again once
the link is back, and goes on (lands or resumes) from Hold. Ctrl-C holds, then lands; a second Ctrl-C leaves
the vehicle holding or landing on its own.

Why this module is longer than the others: it is one checklist, and its phases share one pump of the
link, one EKF, one watchdog and one result; split into modules, a reader would follow a single flight
across files. What is not the checklist lives elsewhere: the step (`bridge.step`), the guards
(`bridge.safety`), the link (`bridge.link`), the result and progress lines (`bridge.flight_result`).
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from pymavlink.dialects.v20 import common as mavlink2

from bridge.command import PendingCommand
from bridge.config import (
    AFTER_LINK_LOSS_RESUME,
    DEFAULT_EKF_CONFIG,
    DEFAULT_FLIGHT_CONFIG,
    DEFAULT_SAFETY_CONFIG,
    EkfConfig,
    FlightConfig,
    LinkConfig,
    SafetyConfig,
)
from bridge.connection import parse_connection_string
from bridge.depth_source import DepthSource
from bridge.ekf import PositionVelocityEkf, TelemetryFusion
from bridge.flight_result import (
    FINAL_CRASHED,
    FINAL_DISARMED,
    FINAL_FAILSAFE_PREFIX,
    FINAL_HOLDING,
    FINAL_NO_LINK,
    FINAL_STILL_ARMED,
    FlightResult,
    QuietReporter,
    Reporter,
)
from bridge.link import MavlinkLink
from bridge.link_status import LinkEventKind
from bridge.mission_log import MissionLog, frame_source
from bridge.realtime import request_scheduler_slice
from bridge.runtime import PolicyRuntime
from bridge.safety import ActionGuard, Corridor, StateTrip, VehicleMonitor, VelocityLimiter, Watchdog
from bridge.step import PolicyStep, StepSchedule, step_record
from bridge.vehicle_clock import message_vehicle_time_s
from sim.errors import UserInputError
from sim.mavlink.px4 import (
    PX4_MAIN_AUTO,
    PX4_MAIN_POSCTL,
    PX4_SUB_AUTO_LOITER,
    PX4_SUB_AUTO_TAKEOFF,
    px4_custom_mode,
    px4_mode_name,
    px4_mode_parts,
)
from sim.world.frames import mission_to_ned, ned_to_mission
from sim.world.mission import Mission

log = logging.getLogger(__name__)
M = mavlink2

# Messages that carry a position the EKF may fuse: their fusion refreshes the watchdog's state age.
_POSITION_MESSAGES = frozenset({M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_GPS_RAW_INT,
                                M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT})
# SYS_STATUS sensor bits the health check needs (MAV_SYS_STATUS_SENSOR).
_SENSOR_GPS = M.MAV_SYS_STATUS_SENSOR_GPS
_SENSOR_PREARM = M.MAV_SYS_STATUS_PREARM_CHECK
# A local-time cap on each vehicle-time timeout: a SITL slower than real time still gets this much.
_LOCAL_TIMEOUT_FACTOR = 2.0
_LOCAL_TIMEOUT_EXTRA_S = 5.0
BRIDGE_LINK_CONFIG = LinkConfig(max_reads_per_poll=1)
"""The link as the flight loop uses it: one datagram per `poll()`, so that each message is handled (and a
policy step it triggers runs) the moment it is read, not after a burst of later ones. With a lockstep
SITL this also keeps the simulation within about one lockstep period of the bridge."""
_TAKEOFF_MODE_NAME = px4_mode_name(px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_TAKEOFF))
_REFUSAL_TEXT_WAIT_S = 0.5
"""Local seconds to wait for the STATUSTEXT that says why a command was refused."""
_OFFBOARD_AFTER_SETPOINT_S = 0.1
"""Local seconds at most between the first go-to-start setpoint and the OFFBOARD command (which waits for a newer
vehicle message, see `go_to_start`)."""
_MAX_CATCH_UP_READS = 1000
"""Reads at most before a stale state is judged anyway (a vehicle flooding messages the EKF rejects)."""
PROGRESS_PERIOD_S = 2.0
"""Vehicle seconds between progress lines while the actor flies."""


class ConnectError(UserInputError):
    """No autopilot answered on the connection: the address, port or vehicle is wrong (exit code 2)."""


class PreflightError(RuntimeError):
    """The vehicle could not be made ready (health, arming): nothing is armed or flying."""


class _PhaseEnd(Exception):  # noqa: N818 -- a control-flow signal, not an error
    """Internal: end the current phase; the sequence holds and lands (or stops after a crash)."""

    def __init__(self, outcome: str, reason: str) -> None:
        super().__init__(reason)
        self.outcome = outcome
        self.reason = reason


class MissionFlight:
    """One mission flown with one actor over one MAVLink connection; see the module docstring.

    The connection string is checked here (a bad one raises `ConnectionStringError` before anything
    opens). `run()` flies and returns a `FlightResult`; it raises `ConnectError` / `PreflightError`
    only before arming.
    """

    def __init__(self, connection: str, mission: Mission, runtime: PolicyRuntime, depth: DepthSource,
                 log_dir: MissionLog, *, link_config: LinkConfig = BRIDGE_LINK_CONFIG,
                 ekf_config: EkfConfig = DEFAULT_EKF_CONFIG, safety: SafetyConfig = DEFAULT_SAFETY_CONFIG,
                 flight: FlightConfig = DEFAULT_FLIGHT_CONFIG, reporter: Reporter | None = None,
                 clock: Callable[[], float] = time.monotonic, start_m: ArrayLike | None = None) -> None:
        """`start_m`: where (mission frame) the actor takes over; default the route start. Evaluation
        passes the jittered start of each trial."""
        self.connection = parse_connection_string(connection)
        self.mission = mission
        self.runtime = runtime
        self.depth = depth
        self.log = log_dir
        self.link_config = link_config
        self.safety = safety
        self.flight = flight
        self.report: Reporter = reporter if reporter is not None else QuietReporter()
        self._clock = clock
        self.fusion = TelemetryFusion(PositionVelocityEkf(ekf_config), home=mission.home.geodetic())
        self.monitor = VehicleMonitor()
        self.watchdog = Watchdog(safety)
        self.guard = ActionGuard(safety)
        self.limiter = VelocityLimiter(safety)
        self.corridor = Corridor.for_mission(runtime.route, mission.container, safety)
        self.result = FlightResult()
        self.policy_rate_hz = flight.policy_rate_hz if flight.policy_rate_hz is not None else runtime.policy_rate_hz
        self.policy_step = PolicyStep(runtime, depth, watchdog=self.watchdog, guard=self.guard, limiter=self.limiter,
                                      corridor=self.corridor, goal_radius_m=mission.route.goal_radius_m,
                                      flight=flight, policy_rate_hz=self.policy_rate_hz)
        self.schedule = StepSchedule(self.policy_rate_hz)
        self.route_timeout_s = flight.route_timeout_s if flight.route_timeout_s is not None \
            else float(mission.trials.time_limit_s)
        self._start_ned = mission_to_ned(runtime.route.start_m if start_m is None else start_m)
        self._goal_m = runtime.route.goal_m
        self._yaw_ned_rad = runtime.route_yaw_ned_rad
        self.link: MavlinkLink | None = None
        self.rx_count = 0
        self._rx_read_us: deque[int] = deque()
        self._route_active = False
        self._route_stop: _PhaseEnd | None = None
        self._turn_cpu_ns = 0
        self._last_progress_s = -math.inf
        self._holding = False
        self._hold_cmd: PendingCommand | None = None
        """The last HOLD the bridge sent (asked again when it failed and the vehicle is not holding in Hold)."""
        self._link_lost_since_s: float | None = None
        self.scheduler_slice: str | None = None
        """What `run()` got from its scheduler-slice request (FlightConfig.scheduler_slice_s), None before."""

    @property
    def route_active(self) -> bool:
        """Whether the actor is flying the route now (between the route start and the route's end)."""
        return self._route_active

    # ---- the checklist ------------------------------------------------------------------------------

    def run(self) -> FlightResult:
        """Fly the mission: connect, health, arm, take off, start, route, hold, land."""
        if self.flight.scheduler_slice_s is not None:  # this thread runs the loop; children started before keep theirs
            self.scheduler_slice = request_scheduler_slice(self.flight.scheduler_slice_s)
            self._event("scheduler", slice=self.scheduler_slice)
        try:
            self.connect()
            self.wait_for_health()
            self.arm()
            try:
                self.take_off()
                self.go_to_start()
                self._follow_route_resuming()
            except _PhaseEnd as stop:
                self._finish_route(stop)
            except KeyboardInterrupt:
                self.report.warn("Ctrl-C: holding, then landing (Ctrl-C again leaves the vehicle holding)")
                self._finish_route(_PhaseEnd("interrupted", "Ctrl-C"))
            self.hold_and_land()
        finally:
            self._event("end", outcome=self.result.outcome, reason=self.result.reason)
            self.result.mode_changes = list(self.monitor.mode_changes)
            self.result.rejected_actions = self.guard.total_rejections
            if self.link is not None:
                self.link.close()
        return self.result

    def open_link(self) -> MavlinkLink:
        """Open the transport (bind the UDP port) without waiting for anything; `connect()` does it if needed.

        Open it before starting a SITL that sends to this port, so its first HEARTBEAT is not lost.
        """
        if self.link is None:
            self.link = MavlinkLink(self.connection, self.link_config, tlog=self._on_packet, clock=self._clock)
        return self.link

    def connect(self) -> None:
        """Open the link and wait for the autopilot's HEARTBEAT."""
        self.open_link()
        deadline = self._clock() + self.flight.connect_timeout_s
        while self.link.autopilot is None:
            if self._clock() > deadline:
                raise ConnectError(f"no autopilot HEARTBEAT on {self.connection} within "
                                   f"{self.flight.connect_timeout_s:g} s: check the connection string (--connect), "
                                   f"that the vehicle or SITL is running and sends to this address and port")
            self._pump(self.flight.loop_wake_s)
        ap = self.link.autopilot
        self._event("connected", system_id=ap.system_id, component_id=ap.component_id)
        self.report.step(f"connected to autopilot {ap.system_id}/{ap.component_id} on {self.connection}")

    def wait_for_health(self) -> None:
        """Wait for a healthy EKF, the home position, a GPS fix and the vehicle's pre-arm checks."""
        def problems() -> list[str]:
            out = []
            health = self.ekf.health()
            if not health.healthy:
                out.extend(health.reasons)
            if self._link.status.home is None:
                out.append("no HOME_POSITION yet")
            elif not self.fusion.origin_known:
                out.append("the vehicle's local frame origin is not known yet (HOME_POSITION x/y/z, GPS_GLOBAL_ORIGIN)")
            if self.monitor.sensor_healthy(_SENSOR_GPS) is not True:
                out.append("SYS_STATUS: GPS not healthy")
            if self.monitor.sensor_healthy(_SENSOR_PREARM) is not True:
                out.append("SYS_STATUS: pre-arm checks not passed")
            return out

        try:
            self._wait(lambda: not problems(), self.flight.health_timeout_s, "health", armed=False)
        except _PhaseEnd:
            raise PreflightError(f"the vehicle did not become ready within {self.flight.health_timeout_s:g} s: "
                                 f"{'; '.join(problems())}") from None
        self._event("healthy")
        self.report.step("vehicle healthy: EKF initialised and healthy, home known, GPS and pre-arm checks good")

    def arm(self) -> None:
        """Arm; a refusal raises PreflightError with the vehicle's reason."""
        said = len(self.monitor.status_texts)
        cmd = self._command(self._link.arm(wait_ack=False), "arm", armed=False)
        if not cmd.accepted:
            # The reason is the vehicle's STATUSTEXT; PX4 sends it about when it sends the ACK, either side of it.
            deadline = self._clock() + _REFUSAL_TEXT_WAIT_S
            while len(self.monitor.status_texts) == said and self._clock() < deadline:
                self._pump(self.flight.loop_wake_s)
            texts = "; ".join(self.monitor.status_texts[said:][-3:]) or "the vehicle sent no STATUSTEXT"
            raise PreflightError(f"arming denied by the vehicle ({cmd.result_name}): {texts}")
        try:
            self._wait(lambda: bool(self.monitor.armed), 5.0, "armed flag", armed=False)
        except _PhaseEnd:
            raise PreflightError("the vehicle accepted the arm command but its HEARTBEAT never showed it armed; "
                                 "it disarms by itself if it does not take off") from None
        self._event("armed")
        self.report.step("armed")

    def take_off(self) -> None:
        """Take off to the route start's altitude and wait until the vehicle holds there."""
        altitude_m = float(self.runtime.route.start_m[2])
        modes_before = len(self.monitor.mode_changes)
        # NAV_TAKEOFF's altitude is above the vehicle's home, which real PX4 sets where it armed: the mission
        # frame's heights are above the mission's origin.
        home, reference = self._link.status.home, self.fusion.home
        above_home_m = altitude_m if home is None or reference is None else altitude_m + reference.alt_m - home.alt_m
        cmd = self._command(self._link.takeoff(above_home_m, wait_ack=False), "take-off")
        if not cmd.accepted:
            raise _PhaseEnd("stopped", f"take-off refused ({cmd.result_name})")

        def at_altitude() -> bool:
            main, sub = px4_mode_parts(self.monitor.custom_mode or 0)
            if (main, sub) != (PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER):
                return False
            state = self.ekf.state
            if abs(-float(state.position_ned_m[2]) - altitude_m) <= self.flight.altitude_tolerance_m:
                return True
            # PX4 raises a take-off below MIS_TAKEOFF_ALT to it ("Using minimum takeoff altitude"): then the
            # take-off is done where the vehicle holds after it, and the way to the start fixes the altitude.
            took_off = any(name == _TAKEOFF_MODE_NAME for _, name in self.monitor.mode_changes[modes_before:])
            return took_off and abs(float(state.velocity_ned_mps[2])) <= self.flight.start_max_speed_mps

        self._wait(at_altitude, self.flight.takeoff_timeout_s, "take-off")
        reached_m = -float(self.ekf.state.position_ned_m[2])
        self._event("took_off", altitude_m=altitude_m, reached_m=reached_m)
        self.report.step(f"took off to {reached_m:.1f} m")

    def go_to_start(self) -> None:
        """Stream position setpoints at the route start, enter OFFBOARD, wait until there and slow."""
        period = 1.0 / self.flight.setpoint_rate_hz
        last_sent = [-math.inf]

        def stream() -> None:
            t = self._vehicle_time()
            if t is not None and t - last_sent[0] >= period:
                last_sent[0] = t
                n, e, d = self.fusion.to_vehicle_local(self._start_ned)  # the vehicle's local frame
                self._link.send_position_setpoint_ned(n, e, d, yaw_rad=self._yaw_ned_rad)

        stream()
        # That setpoint is stamped with the vehicle time, so it may release a lockstep SITL's boundary; a command
        # sent right after it would race the SITL stepping on (it took effect at that boundary or the next, by
        # the wall clock). So the command goes out once a newer vehicle message came: in the next lockstep
        # period, which then holds until it is handled.
        sent_at, deadline = self._vehicle_time(), self._clock() + _OFFBOARD_AFTER_SETPOINT_S
        while sent_at is not None and (self._vehicle_time() or 0.0) <= sent_at and self._clock() < deadline:
            self._pump(self.flight.loop_wake_s)
        self._command(self._link.start_offboard(wait_ack=False), "OFFBOARD", stream=stream)
        self._wait(lambda: self.monitor.in_offboard, 5.0, "OFFBOARD", stream=stream)
        self.monitor.expect_offboard(True)
        self._event("offboard")
        self.report.step("OFFBOARD: going to the route start")

        def at_start() -> bool:
            s = self.ekf.state
            return float(np.linalg.norm(s.position_ned_m - self._start_ned)) <= self.flight.start_tolerance_m \
                and float(np.linalg.norm(s.velocity_ned_mps)) <= self.flight.start_max_speed_mps

        self._wait(at_start, self.flight.goto_start_timeout_s, "go to start", stream=stream)
        self._event("at_start")
        start = ", ".join(f"{v:.2f}" for v in self.runtime.route.start_m)
        self.report.step(f"at the route start ({start}) m")

    def follow_route(self) -> None:
        """Run the actor at its rate until arrival, a guard, a crash, a failsafe or the time limit."""
        self.policy_step.start(self.ekf.state.velocity_ned_mps)
        self.ekf.pop_innovations()  # the first step logs the gates of its own period only
        self._route_stop = None
        self.schedule.start(self._vehicle_time() or 0.0)
        self._route_active = True
        self.report.step(f"actor flying at {self.policy_rate_hz:g} Hz"
                         + (" (UNTRAINED actor: random weights, expect it to wander or collide)"
                            if self.runtime.untrained else ""))
        self._event("route_start", policy_rate_hz=self.policy_rate_hz)
        start_local = self._clock()
        while self._route_stop is None:
            self._pump(self.flight.loop_wake_s)
            self._check_vehicle()
            self._check_state()
            t = self._vehicle_time()
            start = self.result.route_start_vehicle_s
            if start is not None and t is not None and t - start > self.route_timeout_s:
                self._zero_and_hold()
                raise _PhaseEnd("timeout", f"the goal was not reached within {self.route_timeout_s:g} s")
            if self._clock() - start_local > _LOCAL_TIMEOUT_FACTOR * self.route_timeout_s + _LOCAL_TIMEOUT_EXTRA_S:
                self._zero_and_hold()
                raise _PhaseEnd("timeout", "the route took too long in local time (is the vehicle clock running?)")
        raise self._route_stop

    def _follow_route_resuming(self) -> None:
        """`follow_route`; after a link loss (stale state) resume it when `safety.after_link_loss` says so.

        A link loss has already sent zero velocity and HOLD (they may not have arrived: the vehicle's own
        failsafe holds then). With "resume", wait for fresh state and the vehicle holding, re-enter OFFBOARD
        and fly on; if the link does not come back in time, or on any other stop, the phase ends as before.
        """
        while True:
            try:
                self.follow_route()
                return
            except _PhaseEnd as stop:
                link_loss = stop.outcome == "stopped" and self.watchdog.last_state_trip is StateTrip.STALE
                if not (link_loss and self.safety.after_link_loss == AFTER_LINK_LOSS_RESUME
                        and self.result.resumes < self.safety.max_link_loss_resumes):
                    raise
                self._event("link_loss_hold", reason=stop.reason)
                self.report.warn(f"link loss: {stop.reason}; holding, resuming once the link is back")
                if not self._resume_after_link_loss():
                    raise _PhaseEnd("stopped", f"{stop.reason}; the link did not come back within "
                                               f"{self.safety.link_return_timeout_s:g} s") from None

    def _resume_after_link_loss(self) -> bool:
        """Wait for fresh state and HOLD, then re-enter OFFBOARD; False when the link did not come back in time."""
        deadline = self._clock() + self.safety.link_return_timeout_s
        hold = None
        while True:
            self._pump(self.flight.loop_wake_s)
            self._check_vehicle()
            fresh = self.watchdog.check_state(self._clock(), self.ekf.health()) is None
            if fresh and self._mode_is_loiter():
                break
            if fresh and not self.monitor.in_offboard and not self._mode_is_loiter() \
                    and not self._mode_is_position():
                return False  # the vehicle chose something else (land, return): leave it to it
            if fresh and (hold is None or (hold.done and not hold.accepted)):
                # The first HOLD was lost with the link (the vehicle holds in its failsafe's Position mode
                # meanwhile, or is still in OFFBOARD): ask again.
                hold = self._link.hold(wait_ack=False)
            if self._clock() > deadline:
                return False
        period = 1.0 / self.flight.setpoint_rate_hz
        last_sent = [-math.inf]

        def stream() -> None:  # PX4 enters OFFBOARD only with a fresh setpoint stream: zero velocity
            t = self._vehicle_time()
            if t is not None and t - last_sent[0] >= period:
                last_sent[0] = t
                self._link.send_velocity_setpoint_ned(0.0, 0.0, 0.0, yaw_rad=self._yaw_ned_rad)

        stream()
        cmd = self._command(self._link.start_offboard(wait_ack=False), "OFFBOARD (resume)", stream=stream)
        if not cmd.accepted:
            return False
        self._wait(lambda: self.monitor.in_offboard, 5.0, "OFFBOARD (resume)", stream=stream)
        self._holding = False
        self.monitor.expect_offboard(True)
        self.result.resumes += 1
        self._event("resumed", resumes=self.result.resumes)
        self.report.step("link back: OFFBOARD again, the actor flies on")
        return True

    def hold_and_land(self) -> None:
        """Hold (unless the vehicle crashed), then land and wait for the disarm; say how the vehicle was left.

        A stop ends on the ground: the LAND command is repeated until the vehicle disarms. Only when the
        link stays lost for `safety.link_return_timeout_s` does the bridge stop waiting: the vehicle is
        then in its own failsafe (PX4's offboard-loss action, COM_OBL_RC_ACT), which the result states.
        """
        if self.result.collided or self.link is None:
            self.result.disarmed = not bool(self.monitor.armed)
            self.result.final_state = FINAL_CRASHED if self.result.collided else FINAL_NO_LINK
            return
        if not self.monitor.armed:
            self.result.disarmed = True
            self.result.final_state = FINAL_DISARMED
            return
        if not self._holding:
            self._zero_and_hold()
        land = self.result.outcome == "arrived" or self.safety.land_after_abort
        try:
            self._wait(self._hold_confirmed, self.flight.hold_settle_s + 5.0, "hold", armed=True, watch=False)
        except _PhaseEnd:
            self.report.warn("the vehicle did not confirm HOLD; landing anyway" if land else
                             "the vehicle did not confirm HOLD")
        if self._left_to_failsafe():
            return
        self._wait_vehicle_time(self.flight.hold_settle_s)
        self.report.step(f"holding ({self.monitor.mode_name})")
        if not land:
            self.result.final_state = FINAL_HOLDING
            return
        self.monitor.expect_disarm()
        self._event("land")
        cmd = self._link.land(wait_ack=False)
        deadline_local = self._clock() + _LOCAL_TIMEOUT_FACTOR * self.flight.land_timeout_s + _LOCAL_TIMEOUT_EXTRA_S
        start = self._vehicle_time()
        while self.monitor.armed:
            self._pump(self.flight.loop_wake_s)
            if self._left_to_failsafe():
                return
            if cmd.done and not cmd.accepted and self.monitor.armed:
                cmd = self._link.land(wait_ack=False)  # the link was down or the vehicle busy: ask again
            t = self._vehicle_time()
            if (t is not None and start is not None and t - start > self.flight.land_timeout_s) \
                    or self._clock() > deadline_local:
                self.result.final_state = FINAL_STILL_ARMED
                self.report.warn(f"the vehicle did not land and disarm within {self.flight.land_timeout_s:g} s; it "
                                 f"is still armed ({self.monitor.mode_name}): take over with the ground station")
                return
        self.result.landed = self.result.disarmed = True
        self.result.final_state = FINAL_DISARMED
        self._event("disarmed")
        self.report.step("landed and disarmed")

    def _link_gone(self) -> bool:
        """Whether the vehicle's HEARTBEAT has been missing for `safety.link_return_timeout_s` of local time."""
        if not self._link.link_lost:
            self._link_lost_since_s = None
            return False
        now = self._clock()
        if self._link_lost_since_s is None:
            self._link_lost_since_s = now
        return now - self._link_lost_since_s >= self.safety.link_return_timeout_s

    def _left_to_failsafe(self) -> bool:
        """When the link is gone for good: record and say that the vehicle is in its own failsafe; True then."""
        if not self._link_gone():
            return False
        self.result.final_state = f"{FINAL_FAILSAFE_PREFIX} (last mode seen: {self.monitor.mode_name})"
        self._event("left_to_failsafe", mode=self.monitor.mode_name)
        self.report.warn(f"the link is lost ({self.safety.link_return_timeout_s:g} s without the vehicle's "
                         f"HEARTBEAT): the vehicle is in its own failsafe, PX4's offboard-loss action "
                         f"(COM_OBL_RC_ACT; last mode seen {self.monitor.mode_name}); the bridge can do no more")
        return True

    # ---- the actor step -----------------------------------------------------------------------------

    def _route_step(self, t_s: float, read_us: int) -> None:
        """One policy step at vehicle time t_s, triggered by a message read at `read_us` (Unix µs).

        The step itself is `PolicyStep.run` (bridge/step.py, shared with the replay); here it is sent
        first and logged after, so that logging never adds to the telemetry -> setpoint latency.
        """
        self.schedule.advance(t_s)
        if self.result.route_start_vehicle_s is None:
            self.result.route_start_vehicle_s = t_s
        out = self.policy_step.run(self.fusion, t_s, self._clock())
        velocity = out.velocity_ned_mps
        self._link.send_velocity_setpoint_ned(float(velocity[0]), float(velocity[1]), float(velocity[2]),
                                              yaw_rad=out.yaw_ned_rad)
        sent_us = time.time_ns() // 1000
        cpu_us = (time.thread_time_ns() - self._turn_cpu_ns) // 1000
        if out.trip is not None:
            self._command_hold()
            self._route_active = False
            self._route_stop = _PhaseEnd("stopped", out.trip)
        elif out.arrival is not None:
            self._route_active = False
            distance_m = float(np.linalg.norm(ned_to_mission(out.position_ned_m) - self._goal_m))
            radius_m = self.policy_step.acceptance.acceptance_radius_m
            self._route_stop = _PhaseEnd("arrived", f"{out.arrival} ({radius_m:g} m; the estimate "
                                                    f"{distance_m:.2f} m from the goal)")
        step = self.result.steps
        self.result.latencies_us.append(sent_us - read_us)
        self.result.step_cpu_us.append(cpu_us)
        if out.actor is not None:
            self.result.inference_s.append(out.actor.inference_s)
        self.result.steps += 1
        # Everything below is after the setpoint (and a HOLD) left.
        stack = out.depth_stack
        depth_index = self.log.policy.write_depth(stack) if stack is not None and self.log.policy is not None \
            else None
        record = step_record(out, ekf=self.ekf, watchdog=self.watchdog, guard=self.guard, corridor=self.corridor,
                             step=step, rx_count=self.rx_count, read_us=read_us, sent_us=sent_us,
                             depth_index=depth_index, cpu_us=cpu_us)
        if self.log.policy is not None:
            self.log.policy.write_step(record)
        if out.rejected is not None:
            self.report.warn(f"step {step}: action rejected ({out.rejected}): zero velocity sent")
        if t_s - self._last_progress_s >= PROGRESS_PERIOD_S:
            self._last_progress_s = t_s
            pos, vel = out.state.position_ned_m, out.state.velocity_ned_mps
            to_goal = float(np.linalg.norm(ned_to_mission(pos) - self._goal_m))
            self.report.info(f"  t {t_s - self.result.route_start_vehicle_s:5.1f} s  step {step:4d}  "
                             f"{to_goal:5.1f} m to the goal  speed {float(np.linalg.norm(vel)):.2f} m/s")

    # ---- guards outside the actor step --------------------------------------------------------------

    def _check_vehicle(self) -> None:
        """Raise _PhaseEnd on a crash or the vehicle's own failsafe."""
        if self.monitor.crash_reason is not None:
            self._route_active = False
            raise _PhaseEnd("collision", self.monitor.crash_reason)
        if self.monitor.failsafe_reason is not None:
            self._route_active = False
            raise _PhaseEnd("failsafe", self.monitor.failsafe_reason)

    def _check_state(self) -> None:
        """Zero velocity and HOLD when the state is stale or the EKF unhealthy (also between actor steps).

        Stale means stale after reading what has arrived: when this loop itself fell behind (the machine
        was busy), the newest measurements are still waiting on the link, so they are read and handled
        first, in order, before the age is judged.
        """
        reason = self.watchdog.check_state(self._clock(), self.ekf.health())
        reads = 0
        while self.watchdog.last_state_trip is StateTrip.STALE and reads < _MAX_CATCH_UP_READS \
                and self._link.input_waiting():
            self._pump(0.0)
            reads += 1
            reason = self.watchdog.check_state(self._clock(), self.ekf.health())
        if reason is not None:
            self._route_active = False
            self._zero_and_hold()
            raise _PhaseEnd("stopped", reason)

    def _zero_and_hold(self) -> None:
        """One zero-velocity setpoint (if in OFFBOARD), then the HOLD command."""
        if self.link is None or self.link.autopilot is None:
            return
        if self.monitor.in_offboard:
            self._link.send_velocity_setpoint_ned(0.0, 0.0, 0.0, yaw_rad=self._yaw_ned_rad)
        self._command_hold()

    def _command_hold(self) -> None:
        if self._holding:
            return
        self._holding = True
        self.monitor.expect_offboard(False)
        self._hold_cmd = self._link.hold(wait_ack=False)
        self.result.hold_commanded_unix_us = time.time_ns() // 1000
        self._event("hold_commanded")

    def _finish_route(self, stop: _PhaseEnd) -> None:
        """Record how the route phase ended; make sure the vehicle is told to stop (except after a crash)."""
        self._route_active = False
        if self.monitor.crash_reason is not None and stop.outcome != "collision":
            stop = _PhaseEnd("collision", self.monitor.crash_reason)
        self.result.outcome = stop.outcome
        self.result.reason = stop.reason
        self.result.arrived = stop.outcome == "arrived"
        self.result.collided = stop.outcome == "collision"
        self.result.route_end_vehicle_s = self._vehicle_time()
        self._event("route_end", outcome=stop.outcome, reason=stop.reason)
        if stop.outcome == "arrived":
            self.report.step("arrived at the goal")
        elif stop.outcome == "collision":
            self.report.warn(f"collision: {stop.reason}")
        else:
            self.report.warn(f"{stop.outcome}: {stop.reason}")
        if stop.outcome != "collision":
            self._zero_and_hold()

    # ---- plumbing -----------------------------------------------------------------------------------

    @property
    def _link(self) -> MavlinkLink:
        if self.link is None:
            raise RuntimeError("the link is not open: connect() first")
        return self.link

    @property
    def ekf(self) -> PositionVelocityEkf:
        """The bridge's estimator."""
        return self.fusion.ekf

    def _vehicle_time(self) -> float | None:
        return None if self.link is None else self.link.status.latest_vehicle_time_s

    def _mode_is_loiter(self) -> bool:
        return px4_mode_parts(self.monitor.custom_mode or 0) == (PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER)

    def _mode_is_position(self) -> bool:
        """POSCTL: where PX4's offboard-loss failsafe (COM_OBL_RC_ACT 0, its default) holds the vehicle."""
        return px4_mode_parts(self.monitor.custom_mode or 0)[0] == PX4_MAIN_POSCTL

    def _hold_confirmed(self) -> bool:
        """The vehicle is in Hold (or the link is gone for good). In the offboard-loss failsafe's Position mode
        after a HOLD that was lost with the link, HOLD is asked again."""
        if self._mode_is_loiter() or self._link_gone():
            return True
        cmd = self._hold_cmd
        if self._mode_is_position() and not self._link.link_lost and (cmd is None or (cmd.done and not cmd.accepted)):
            self._hold_cmd = self._link.hold(wait_ack=False)
        return False

    def _on_packet(self, unix_us: int, frame: bytes) -> None:
        """The link's tlog hook: log every packet; remember when each received one was read."""
        self.log.tlog.write(unix_us, frame)
        if frame_source(frame) != (self.link_config.system_id, self.link_config.component_id):
            self._rx_read_us.append(unix_us)

    def _pump(self, timeout_s: float) -> None:
        """Receive and handle every message that arrived (in order), then the link's events."""
        link = self._link
        messages = link.poll(timeout_s)
        for msg in messages:
            read_us = self._rx_read_us.popleft() if self._rx_read_us else time.time_ns() // 1000
            self.rx_count += 1
            self._turn_cpu_ns = time.thread_time_ns()
            self._handle(msg, read_us)
        for event in link.pop_events():
            self._event("link", kind=event.kind.value, detail=event.detail)
            if event.kind == LinkEventKind.VEHICLE_RESTARTED:
                self.fusion.reset()
                self.report.warn(f"vehicle restarted: {event.detail}; EKF reset")
            elif event.kind == LinkEventKind.LINK_LOST:
                self.report.warn(f"link lost: {event.detail}")
        self.log.flush()  # the end of a loop turn: what it read, sent and logged goes to the files

    def _handle(self, msg: mavlink2.MAVLink_message, read_us: int) -> None:
        ap = self._link.autopilot
        if ap is None or (msg.get_srcSystem(), msg.get_srcComponent()) != (ap.system_id, ap.component_id):
            return
        msg_id = msg.get_msgId()
        accepted = self.ekf.counters["accepted"]
        self.fusion.handle(msg)
        if msg_id in _POSITION_MESSAGES and self.ekf.counters["accepted"] > accepted:
            self.watchdog.note_fused(self._clock())
        self.monitor.handle(msg, self._vehicle_time())
        if self._route_active and self.ekf.initialized:
            stamp = message_vehicle_time_s(msg)
            if stamp is not None and self.schedule.due(stamp):
                self._route_step(stamp, read_us)

    def _wait(self, done: Callable[[], bool], timeout_s: float, what: str, *, armed: bool = True,
              stream: Callable[[], None] | None = None, watch: bool = True) -> None:
        """Pump until `done()`; _PhaseEnd on timeout (vehicle time, capped in local time) or, when armed, a guard."""
        start_v = self._vehicle_time()
        deadline_local = self._clock() + _LOCAL_TIMEOUT_FACTOR * timeout_s + _LOCAL_TIMEOUT_EXTRA_S
        while True:
            if self.ekf.initialized and done():
                return
            self._pump(self.flight.loop_wake_s)
            if armed and watch:
                self._check_vehicle()
                self._check_state()
            if stream is not None:
                stream()
            t = self._vehicle_time()
            if start_v is None:
                start_v = t
            if (t is not None and start_v is not None and t - start_v > timeout_s) or self._clock() > deadline_local:
                if armed and watch:
                    self._zero_and_hold()
                raise _PhaseEnd("timeout", f"{what}: not done within {timeout_s:g} s")

    def _wait_vehicle_time(self, duration_s: float) -> None:
        start = self._vehicle_time()
        deadline_local = self._clock() + _LOCAL_TIMEOUT_FACTOR * duration_s + _LOCAL_TIMEOUT_EXTRA_S
        while self._clock() < deadline_local:
            t = self._vehicle_time()
            if start is None:
                start = t
            elif t is not None and t - start >= duration_s:
                return
            self._pump(self.flight.loop_wake_s)

    def _command(self, cmd: PendingCommand, what: str, *, armed: bool = True,
                 stream: Callable[[], None] | None = None) -> PendingCommand:
        """Wait for a command's COMMAND_ACK while handling telemetry (never blocking in the link)."""
        self._event("command", command=what)
        while not cmd.done:
            self._pump(self.flight.loop_wake_s)
            if armed:
                self._check_vehicle()
                self._check_state()
            if stream is not None:
                stream()
        self._event("command_done", command=what, result=cmd.result_name)
        if not cmd.accepted:
            self.report.warn(f"{what}: {cmd}")
        return cmd

    def _event(self, name: str, **fields: Any) -> None:
        record = {"event": name, "t_vehicle_s": self._vehicle_time(), "t_local_s": self._clock(),
                  "unix_us": time.time_ns() // 1000, "rx_count": self.rx_count, **fields}
        self.log.event(record)
        log.debug("flight event %s", record)
