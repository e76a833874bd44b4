"""Real-time factor of the SITL at `--speed max` while it streams PX4's default rates to a client.

Run: `python benchmarks/sitl_link.py [--seconds 30]`. The vehicle hovers at MIS_TAKEOFF_ALT over the
bundled `train` mission while both links stream their default rates (offboard link: PX4's onboard
profile, ATTITUDE 100 Hz, HIGHRES_IMU 50, GLOBAL_POSITION_INT 50, ...; ground-station link: PX4's
normal profile). A separate process receives and counts the offboard link's datagrams, so the figure
includes real sends to a real socket. The same flight without the endpoint is timed for comparison.
Target: real-time factor >= 50 on the project's 2-core machine.

The machine is shared (training runs, other jobs), so the wall-clock real-time factor depends on its
load. The load-independent figure is the CPU time the SITL loop's thread spends per simulated second
(`time.thread_time`), printed first, with the real-time factor it would give on an idle core
(1000 / CPU ms). Each figure is the median of `--repeats` runs.
"""

from __future__ import annotations

import argparse
import math
import os
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.machine import describe_machine
from sim.sitl.runner import SitlConfig, SitlRunner, build_autopilot  # after the path set-up

WARMUP_S = 3.0
"""Simulated seconds before arming: GPS fix and estimator start."""
CLIMB_S = 10.0
"""Simulated seconds for the take-off climb before the measured hover (PX4's take-off: spool-up, ramp and a
gentle climb, about 8 s to 90 % of MIS_TAKEOFF_ALT)."""

_RECEIVER = r"""
import socket, sys, time
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
s.bind(("127.0.0.1", 0))
print(s.getsockname()[1], flush=True)
s.settimeout(30.0)
n = 0
try:
    s.recv(65535)
    n = 1
    s.settimeout(1.5)
    while True:
        s.recv(65535)
        n += 1
except socket.timeout:
    pass
print(n, time.process_time(), flush=True)
"""
"""Counts datagrams until 1.5 s of silence; prints their number and its own CPU seconds."""


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _fly_to_hover(runner: SitlRunner) -> None:
    """Boot, arm and climb through the Autopilot API (the benchmark is about the loop, not commands)."""
    ap = runner.autopilot
    ap.run_for(WARMUP_S)
    for action in (ap.arm, ap.takeoff):
        result = action()
        if int(result) != 0:
            raise RuntimeError(f"{action.__name__} was refused (MAV_RESULT {int(result)}); cannot benchmark")
    ap.run_for(CLIMB_S)


def _one_run(seconds: float, mission: str) -> dict[str, float]:
    """One timed hover of `seconds` simulated at --speed max with both links streaming."""
    receiver = subprocess.Popen([sys.executable, "-c", _RECEIVER], stdout=subprocess.PIPE, text=True)
    try:
        assert receiver.stdout is not None
        client_port = int(receiver.stdout.readline())
        config = SitlConfig(mission=mission, speed=math.inf, duration_s=seconds,
                            offboard_local_port=0, offboard_remote_port=client_port,
                            gcs_local_port=0, gcs_remote_port=_free_udp_port())
        runner = SitlRunner(config)
        try:
            _fly_to_hover(runner)
            cpu0 = time.thread_time()
            stats = runner.run()
            cpu_s = time.thread_time() - cpu0
            counters = runner.endpoint.counters()
            offboard = runner.endpoint.link("offboard").counters
        finally:
            runner.close()
        received_text, receiver_cpu_text = [*receiver.stdout.readline().split(), "0", "nan"][:2]
    finally:
        receiver.wait(10)

    alone = build_autopilot(SitlConfig(mission=mission))
    alone.run_for(WARMUP_S)
    alone.arm()
    alone.takeoff()
    alone.run_for(CLIMB_S)
    t0, cpu0 = time.perf_counter(), time.thread_time()
    alone.run_for(seconds)
    alone_cpu_s = time.thread_time() - cpu0
    alone_wall_s = time.perf_counter() - t0
    sim_s = stats.sim_time_s
    return {
        "sim_s": sim_s,
        "wall_s": stats.wall_time_s,
        "realtime_factor": stats.realtime_factor,
        "cpu_ms_per_sim_s": 1000.0 * cpu_s / sim_s,
        "steps_per_wall_s": stats.steps / stats.wall_time_s,
        "tx_messages": float(counters["tx_messages"]),
        "tx_per_sim_s": counters["tx_messages"] / sim_s,
        "tx_datagrams_per_sim_s": counters["tx_datagrams"] / sim_s,
        "offboard_tx_per_sim_s": offboard.tx_messages / sim_s,
        "offboard_datagrams_per_sim_s": offboard.tx_datagrams / sim_s,
        "offboard_received": float(received_text),
        "offboard_sent": float(offboard.tx_datagrams),
        "receiver_cpu_ms_per_sim_s": 1000.0 * float(receiver_cpu_text) / sim_s,
        "tx_errors": float(counters["tx_errors"]),
        "autopilot_alone_realtime_factor": seconds / alone_wall_s,
        "autopilot_alone_cpu_ms_per_sim_s": 1000.0 * alone_cpu_s / seconds,
    }


def realtime_factor(seconds: float = 30.0, mission: str = "train", repeats: int = 1) -> dict[str, float]:
    """Fly `seconds` of simulated hover at --speed max with both links streaming, `repeats` times; return
    the median of each figure (the counts are the same in every run)."""
    if repeats < 1:
        raise ValueError(f"repeats = {repeats}: give at least 1")
    runs = [_one_run(seconds, mission) for _ in range(repeats)]
    return {key: statistics.median(run[key] for run in runs) for key in runs[0]}


def main(argv: list[str] | None = None) -> int:
    """Print the real-time factor and the streaming figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=30.0, help="simulated seconds to time (default 30)")
    parser.add_argument("--mission", default="train", help="mission name or file (default train)")
    parser.add_argument("--repeats", type=int, default=3, help="runs; each figure is their median (default 3)")
    args = parser.parse_args(argv)
    machine_before = describe_machine()
    r = realtime_factor(args.seconds, args.mission, max(1, args.repeats))
    print(f"machine: {machine_before}")
    print(f"machine after the runs: load average {os.getloadavg()[0]:.1f}" if hasattr(os, "getloadavg") else "")
    print(f"SITL --speed max, hover, both links streaming PX4 default rates, {r['sim_s']:.1f} s simulated, "
          f"median of {max(1, args.repeats)} runs:")
    cpu = r["cpu_ms_per_sim_s"]
    print(f"  CPU time of the SITL loop  {cpu:.2f} ms per simulated s  (= {1000.0 / cpu:.1f}x on an idle core; "
          f"load-independent; target <= 20 ms = 50x)")
    print(f"  real-time factor (wall)    {r['realtime_factor']:.1f}x   (target >= 50x; depends on the load)")
    print(f"  wall time                  {r['wall_s']:.2f} s, {r['steps_per_wall_s']:.0f} physics steps/s")
    print(f"  messages sent              {r['tx_messages']:.0f} ({r['tx_per_sim_s']:.0f} per simulated s in "
          f"{r['tx_datagrams_per_sim_s']:.0f} datagrams; offboard link {r['offboard_tx_per_sim_s']:.0f} messages "
          f"in {r['offboard_datagrams_per_sim_s']:.0f} datagrams), send errors {r['tx_errors']:.0f}")
    print(f"  offboard link delivered    {r['offboard_received']:.0f} of {r['offboard_sent']:.0f} datagrams "
          f"to the receiver process (its CPU: {r['receiver_cpu_ms_per_sim_s']:.2f} ms per simulated s)")
    print(f"  autopilot alone (no MAVLink): {r['autopilot_alone_cpu_ms_per_sim_s']:.2f} ms CPU per simulated s, "
          f"{r['autopilot_alone_realtime_factor']:.1f}x wall")
    return 0


if __name__ == "__main__":
    sys.exit(main())
