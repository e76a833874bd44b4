"""SITL dynamics figures: velocity step, hover hold under noise, in-process speed of the Autopilot.

Run: `python benchmarks/sitl.py` (about a minute on a 2-core machine). Prints the machine, then:
* velocity step 0 -> 2 m/s in offboard (truth): 10-90 % rise time, overshoot, steady-state error;
* hover hold (Hold mode) under default sensor noise: RMS of true position minus hold point over 30 s;
* in-process steps/s and real-time factor of the whole Autopilot (physics, sensors, estimator,
  controller, commander, collision check) on one core.
Targets: overshoot <= 10 %, hold error <= 0.2 m RMS, real-time factor >= 50.

Structured as functions so that other figures (e.g. the MAVLink-streaming real-time factor) can be
added by importing this module; `main()` prints everything.
"""

from __future__ import annotations

import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.machine import describe_machine
from sim.autopilot.setpoints import TrajectorySetpoint
from sim.autopilot.stack import Autopilot, NavState
from sim.vehicle.sensors import SensorNoise
from sim.world.mission import Mission, load_mission, parse_mission

# Free space for the dynamics figures (the route missions have obstacles in the way).
OPEN_MISSION_YAML = """
name: open_benchmark
container: {length_m: 60.0, width_m: 30.0, height_m: 15.0}
route: {start: [5.0, 0.0, 2.0], goal: [55.0, 0.0, 2.0]}
obstacles: []
"""


def open_mission() -> Mission:
    """An obstacle-free container for the dynamics figures."""
    return parse_mission(OPEN_MISSION_YAML, source="benchmarks/sitl.py")


def hovering_autopilot(mission: Mission, noise: SensorNoise, seed: int, altitude_m: float = 3.0) -> Autopilot:
    """Boot, arm, take off to `altitude_m` and settle in Hold."""
    ap = Autopilot(mission, seed=seed, noise=noise)
    ap.run_for(1.2)
    if ap.arm() != 0 or ap.takeoff(altitude_m) != 0:
        raise RuntimeError("benchmark: could not arm and take off")
    ap.run_for(11.0)  # PX4's take-off: spool-up, ramp, a gentle climb and the last 0.8 m in Hold
    if ap.nav_state != NavState.AUTO_LOITER:
        raise RuntimeError(f"benchmark: expected AUTO_LOITER after take-off, got {ap.nav_state.name}")
    return ap


@dataclass(frozen=True)
class StepResult:
    rise_time_s: float
    overshoot_frac: float
    steady_state_error_mps: float


def velocity_step(noise: SensorNoise, seed: int = 3, speed_mps: float = 2.0, duration_s: float = 8.0) -> StepResult:
    """Offboard velocity step 0 -> `speed_mps` north from hover; figures from the true velocity."""
    ap = hovering_autopilot(open_mission(), noise, seed)
    ap.set_trajectory_setpoint(TrajectorySetpoint(velocity_ned_mps=(0.0, 0.0, 0.0)))
    if ap.set_px4_mode(6) != 0:
        raise RuntimeError("benchmark: offboard refused")
    v = []
    for k in range(round(duration_s / ap.dt_s)):
        if k % 5 == 0:  # 50 Hz setpoint stream
            ap.set_trajectory_setpoint(TrajectorySetpoint(velocity_ned_mps=(speed_mps, 0.0, 0.0)))
        ap.step()
        v.append(ap.truth.velocity_ned_mps[0])
    vel = np.array(v)
    t = np.arange(len(vel)) * ap.dt_s
    t10 = t[np.argmax(vel >= 0.1 * speed_mps)]
    t90 = t[np.argmax(vel >= 0.9 * speed_mps)]
    last = vel[t >= duration_s - 2.0]
    return StepResult(float(t90 - t10), float((vel.max() - speed_mps) / speed_mps),
                      float(abs(last.mean() - speed_mps)))


def hover_hold_rms(noise: SensorNoise, seed: int, duration_s: float = 30.0) -> tuple[float, float]:
    """3-D and horizontal RMS of (true position - hold point) in Hold over `duration_s`, sampled at 50 Hz."""
    ap = hovering_autopilot(open_mission(), noise, seed)
    target = np.array(ap.hold_position_ned_m)
    err = []
    for k in range(round(duration_s / ap.dt_s)):
        ap.step()
        if k % 5 == 0:
            err.append(ap.truth.position_ned_m - target)
    e = np.array(err)
    return math.sqrt(float((e ** 2).sum(axis=1).mean())), math.sqrt(float((e[:, :2] ** 2).sum(axis=1).mean()))


def autopilot_speed(sim_seconds: float = 20.0, mission_name: str = "train") -> tuple[float, float]:
    """Steps per second and real-time factor of an Autopilot hovering in a bundled mission."""
    ap = hovering_autopilot(load_mission(mission_name), SensorNoise(), seed=0)
    steps = round(sim_seconds / ap.dt_s)
    t0 = time.perf_counter()
    for _ in range(steps):
        ap.step()
    wall = time.perf_counter() - t0
    return steps / wall, sim_seconds / wall


def main() -> None:
    print(f"machine: {describe_machine()}")
    print("velocity step 0 -> 2 m/s (offboard, true velocity):")
    for label, noise in (("no noise", SensorNoise.none()), ("default noise", SensorNoise())):
        r = velocity_step(noise)
        print(f"  {label:14s} rise 10-90 % {r.rise_time_s:.2f} s, overshoot {100 * r.overshoot_frac:.1f} %, "
              f"steady-state error {r.steady_state_error_mps:.3f} m/s (mean of the last 2 s)   [target: <= 10 %]")
    rms = [hover_hold_rms(SensorNoise(), seed) for seed in range(5)]
    r3 = [r[0] for r in rms]
    rh = [r[1] for r in rms]
    print(f"hover hold, default noise, 30 s, seeds 0-4: 3-D RMS {np.mean(r3):.3f} m (max {np.max(r3):.3f}), "
          f"horizontal RMS {np.mean(rh):.3f} m   [target: <= 0.2 m]")
    steps_per_s, rtf = autopilot_speed()
    print(f"Autopilot in process (train mission, hover, dt 1/250 s): {steps_per_s:,.0f} steps/s, "
          f"real-time factor {rtf:.0f}x on one core")
    # The real-time-factor target is for the SITL as clients see it: streaming over MAVLink.
    from benchmarks.sitl_link import realtime_factor

    link = realtime_factor(seconds=30.0, repeats=3)
    cpu = link["cpu_ms_per_sim_s"]
    print(f"SITL --speed max with both MAVLink links streaming PX4's default rates (median of 3): "
          f"{cpu:.2f} ms CPU per simulated s (= {1000.0 / cpu:.0f}x on an idle core), real-time factor "
          f"{link['realtime_factor']:.1f}x wall at load average {os.getloadavg()[0]:.1f}   [target: >= 50x]")


if __name__ == "__main__":
    main()
