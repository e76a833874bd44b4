"""Bridge timing over a real flight against the SITL: telemetry -> setpoint latency, inference, EKF, CPU.

Run: `python benchmarks/bridge.py [--speed 1|max] [--rate-hz 20] [--route-s 30] [--realtime 10] [--slice-ms 2]
[--sitl-cpu 1]` (about a minute at real time). The SITL runs as its own process (`python -m sim.sitl`,
lockstep), the bridge in this one, exactly as `snakefly fly` runs them (`lab.local_flight.LocalSitlFlight`);
the actor is the untrained LSTM actor of `policy.export` (made in a child process, so this process never
imports torch), flown at `--rate-hz` on ts1 until the route time runs out (an untrained actor hovers, so the
flight is long and safe).

Prints the machine, then over the route-following phase:
* latency from reading the telemetry message that triggers a policy step to sending its setpoint
  (p50, p99, max) -- the work of one step: EKF prediction, depth rendering, observation, actor, safety;
* actor inference (p50, p99);
* EKF time per message, by message type, replaying the flight's received messages from its tlog
  through a fresh `TelemetryFusion` (the same code and order as in flight);
* CPU time per step: the bridge thread's CPU from handling the triggering message to sending the
  setpoint (p50, p99) -- the load-independent part of the latency; the rest is waiting for a core;
* Python's garbage collections during the route phase (count and longest, per generation);
* CPU of the bridge process: CPU seconds over wall seconds of the whole flight (100 % = one core).
The policy log and tlog are written as `snakefly fly` writes them. The machine is shared: the load
average is printed before and after. `--realtime PRIORITY` runs the bridge under SCHED_FIFO
(bridge/realtime.py), as a companion computer runs its flight program; the SITL stays a normal process.
Target: latency p99 <= 5 ms at a 20 Hz policy rate.
"""

from __future__ import annotations

import argparse
import gc
import math
import os
import resource
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.machine import describe_machine
from bridge import cli
from bridge.config import FlightConfig
from bridge.depth_source import RenderedDepthSource
from bridge.ekf import PositionVelocityEkf, TelemetryFusion
from bridge.mission_log import MissionLog, read_tlog
from bridge.realtime import DEFAULT_LATENCY_SLICE_S, request_realtime, scheduler_name
from bridge.runtime import PolicyRuntime, bundle_camera
from bridge.sequence import MissionFlight
from lab.local_flight import LocalSitlConfig, LocalSitlFlight
from policy.bundle import ActorBundle
from sim.timebase import parse_speed
from sim.world.mission import load_mission

LATENCY_TARGET_P99_MS = 5.0


def _cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def ekf_times_by_type(tlog_path: Path, mission_name: str) -> dict[str, list[float]]:
    """Seconds per `TelemetryFusion.handle` call, by message type, over the flight's received messages."""
    from pymavlink.dialects.v20 import common as mavlink2

    mission = load_mission(mission_name)
    fusion = TelemetryFusion(PositionVelocityEkf(), home=mission.home.geodetic())
    parser = mavlink2.MAVLink(None, 0, 0)
    parser.robust_parsing = True
    times: dict[str, list[float]] = defaultdict(list)
    for record in read_tlog(tlog_path):
        if record.source != (1, 1):
            continue
        for msg in parser.parse_buffer(record.frame) or []:
            t0 = time.perf_counter()
            fusion.handle(msg)
            times[msg.get_type()].append(time.perf_counter() - t0)
    return times


class _GcWatch:
    """Times Python's garbage collections (gc.callbacks) while the flight's actor is active."""

    def __init__(self, flight: MissionFlight) -> None:
        self.flight = flight
        self.route_durations_s: dict[int, list[float]] = defaultdict(list)
        self._t0 = 0.0
        gc.callbacks.append(self._callback)

    def _callback(self, phase: str, info: dict[str, int]) -> None:
        if phase == "start":
            self._t0 = time.perf_counter()
        elif self.flight.route_active:
            self.route_durations_s[int(info["generation"])].append(time.perf_counter() - self._t0)

    def close(self) -> None:
        """Stop watching."""
        gc.callbacks.remove(self._callback)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--speed", default="1", help="SITL speed: 1 (real time, default) or max")
    parser.add_argument("--rate-hz", type=float, default=20.0, help="policy rate (default 20 Hz)")
    parser.add_argument("--route-s", type=float, default=30.0, help="route-following time (default 30 s)")
    parser.add_argument("--mission", default="ts1")
    parser.add_argument("--realtime", type=int, default=None, metavar="PRIORITY",
                        help="run the bridge under SCHED_FIFO at this priority (1-99; needs CAP_SYS_NICE; "
                             "bridge/realtime.py); the SITL child stays a normal process")
    parser.add_argument("--slice-ms", type=float, default=1e3 * DEFAULT_LATENCY_SLICE_S,
                        help="FlightConfig.scheduler_slice_s in ms: the EEVDF slice the flight loop asks for under the "
                             f"normal scheduler (Linux 6.12+, no privilege; default {1e3 * DEFAULT_LATENCY_SLICE_S:g} "
                             "ms; 0 = the kernel's default)")
    parser.add_argument("--sitl-cpu", type=int, default=None, metavar="CPU",
                        help="pin the SITL to this CPU and the bridge to the others, as if the autopilot were hardware "
                             "of its own (default: both free to run anywhere)")
    args = parser.parse_args()
    print(f"machine: {describe_machine()}")
    if args.realtime is not None:
        print(f"bridge scheduler: {request_realtime(args.realtime)}")
    else:
        print(f"bridge scheduler: {scheduler_name()}")

    work = Path(tempfile.mkdtemp(prefix="snakefly_bench_bridge_"))
    bundle = ActorBundle.load(cli.make_untrained_bundle_file(work / cli.UNTRAINED_BUNDLE_NAME, seed=0))
    mission = load_mission(args.mission)
    runtime = PolicyRuntime(bundle, mission, bundle_camera(bundle))
    depth = RenderedDepthSource(mission, runtime.camera)
    local = LocalSitlFlight(LocalSitlConfig(mission=args.mission, log_dir=work, speed=parse_speed(args.speed)))
    log = MissionLog(work)
    flight = MissionFlight(local.connection, mission, runtime, depth, log,
                           flight=FlightConfig(policy_rate_hz=args.rate_hz, route_timeout_s=args.route_s,
                                               scheduler_slice_s=args.slice_ms * 1e-3 if args.slice_ms > 0 else None))
    log.start_policy_log(cli.flight_meta(mission, runtime, flight, "untrained (benchmark)"), runtime.spec.depth_shape)
    gc_events = _GcWatch(flight)
    start: dict[str, float] = {}

    def started(_sitl: object) -> None:
        if args.sitl_cpu is not None:
            others = os.sched_getaffinity(0) - {args.sitl_cpu}
            os.sched_setaffinity(local.sitl.proc.pid, {args.sitl_cpu})
            os.sched_setaffinity(0, others)
            print(f"pinned: SITL to CPU {args.sitl_cpu}, bridge to CPU {', '.join(map(str, sorted(others)))}")
        print(f"load average before: {', '.join(f'{v:.2f}' for v in os.getloadavg())}")
        start["cpu_s"], start["wall_s"] = _cpu_s(), time.monotonic()

    def stopping() -> None:
        print(f"bridge slice: {flight.scheduler_slice or 'kernel default'}")
        gc_events.close()

    flown = local.fly(flight, started=started, stopping=stopping)
    if flown.not_ready is not None:
        raise flown.not_ready  # the vehicle never became ready: nothing was flown
    result = flown.result
    cpu_s, wall_s = _cpu_s() - start["cpu_s"], time.monotonic() - start["wall_s"]
    lat_ms = np.asarray(result.latencies_us, dtype=np.float64) * 1e-3
    inf_ms = np.asarray(result.inference_s, dtype=np.float64) * 1e3
    print(f"flight: {args.mission}, SITL speed {args.speed} (lockstep), actor {bundle.depth_shape} untrained LSTM "
          f"at {args.rate_hz:g} Hz, {result.steps} steps, outcome {result.outcome} ({result.reason})")
    if lat_ms.size == 0:
        print("no actor steps were flown: nothing to measure")
        return 1
    p50, p99 = np.percentile(lat_ms, [50, 99])
    print(f"telemetry -> setpoint latency: p50 {p50:.3f} ms, p99 {p99:.3f} ms, max {lat_ms.max():.3f} ms "
          f"(target p99 <= {LATENCY_TARGET_P99_MS:g} ms: {'met' if p99 <= LATENCY_TARGET_P99_MS else 'NOT met'})")
    i50, i99 = np.percentile(inf_ms, [50, 99])
    print(f"actor inference (onnxruntime, 1 thread): p50 {i50:.3f} ms, p99 {i99:.3f} ms")
    cpu_ms = np.asarray(result.step_cpu_us, dtype=np.float64) * 1e-3
    c50, c99 = np.percentile(cpu_ms, [50, 99])
    print(f"CPU time per step (EKF on the triggering message + step + send, this thread): p50 {c50:.3f} ms, "
          f"p99 {c99:.3f} ms, max {cpu_ms.max():.3f} ms")
    for generation, durations in sorted(gc_events.route_durations_s.items()):
        print(f"garbage collections of generation {generation} in the route phase: {len(durations)}, longest "
              f"{1e3 * max(durations):.3f} ms")
    if not gc_events.route_durations_s:
        print("garbage collections in the route phase: none")
    times = ekf_times_by_type(log.tlog_path, args.mission)
    for kind in ("HIGHRES_IMU", "LOCAL_POSITION_NED", "GPS_RAW_INT", "ATTITUDE_QUATERNION"):
        if times.get(kind):
            t = np.asarray(times[kind]) * 1e6
            print(f"EKF per {kind}: p50 {np.percentile(t, 50):.1f} us, p99 {np.percentile(t, 99):.1f} us "
                  f"({t.size} messages)")
    total = sum(sum(v) for v in times.values())
    count = sum(len(v) for v in times.values())
    print(f"EKF over all {count} received messages: {total:.3f} s of CPU")
    print(f"bridge process CPU: {cpu_s:.2f} s over {wall_s:.2f} s wall = {100.0 * cpu_s / wall_s:.1f} % of one core "
          f"(whole flight: connect to disarm)")
    print(f"logs: {work}; load average after: {', '.join(f'{v:.2f}' for v in os.getloadavg())}")
    return 0 if math.isfinite(p99) else 1


if __name__ == "__main__":
    sys.exit(main())
