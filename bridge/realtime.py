"""Run the flight program ahead of everything else on the companion computer: real-time scheduling.

The actor step costs about a millisecond of CPU (benchmarks/bridge.py), but on a machine whose cores
are busy with other work (a mapping process, a logger, or here the training runs and the SITL) the
normal scheduler lets other processes run first for a time slice (4 ms at 250 Hz) when the telemetry
arrives or in the middle of a step: that, not the step, is the latency tail. Under SCHED_FIFO the
flight loop runs as soon as its message is there and until it waits for the next one (the loop blocks
in select between messages, so it never holds a core it does not use; the kernel's real-time
throttling keeps 5 % for everything else in any case).

Measured on the shared 2-core machine (docs/bridge.md, "Performance"): latency p99 10.7 ms under the
normal scheduler, 3.3 ms under SCHED_FIFO, at a load average near 4.

Without the privilege, `request_scheduler_slice` asks EEVDF (Linux 6.12+) for a slice that covers a loop
turn, so that a step is not preempted half way: latency p99 1.9-2.3 ms against 3.3-5.2 ms with the kernel's
default slice, at a load average of 3.4-4 (MissionFlight does it by default, FlightConfig.scheduler_slice_s).

This needs the privilege to raise priority (root, CAP_SYS_NICE, or an rtprio limit in
/etc/security/limits.conf); `request_realtime` says what it got and never fails the flight over it.
Child processes (a SITL started by `snakefly fly`) keep the normal scheduler (SCHED_RESET_ON_FORK).
"""

from __future__ import annotations

import os

DEFAULT_REALTIME_PRIORITY = 10
"""SCHED_FIFO priority (1-99) of the flight loop: above every normal process, below the kernel's own
real-time threads (50 and up on PREEMPT_RT kernels)."""


def scheduler_name(pid: int = 0) -> str:
    """'SCHED_FIFO', 'SCHED_RR' or 'normal' for a process (0 = this one)."""
    policy = os.sched_getscheduler(pid) & ~getattr(os, "SCHED_RESET_ON_FORK", 0)
    return {os.SCHED_FIFO: "SCHED_FIFO", os.SCHED_RR: "SCHED_RR"}.get(policy, "normal")


def request_realtime(priority: int = DEFAULT_REALTIME_PRIORITY) -> str:
    """Put this process under SCHED_FIFO at `priority`; a line saying what it runs under now.

    Raises ValueError for a priority outside 1..99 (the user's input); a missing privilege is not an
    error: the process stays under the normal scheduler and the line says why.
    """
    if isinstance(priority, bool) or not isinstance(priority, int) or not 1 <= priority <= 99:
        raise ValueError(f"real-time priority {priority!r}: give a whole number from 1 to 99")
    if not hasattr(os, "sched_setscheduler"):
        return "normal scheduler (this platform has no SCHED_FIFO)"
    flags = getattr(os, "SCHED_RESET_ON_FORK", 0)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO | flags, os.sched_param(priority))
    except PermissionError:
        return ("normal scheduler: SCHED_FIFO needs the privilege to raise priority (root, CAP_SYS_NICE or an "
                "rtprio limit); the latency tail then depends on the machine's load")
    except OSError as exc:
        return f"normal scheduler: SCHED_FIFO refused ({exc})"
    return f"SCHED_FIFO priority {priority} (children keep the normal scheduler)"


# ---------------------------------------------------------------------------------------------------
# Without privilege: an EEVDF slice that fits the step
# ---------------------------------------------------------------------------------------------------

DEFAULT_LATENCY_SLICE_S = 0.002
"""Scheduler slice (sched_attr.sched_runtime) the flight loop asks for under the normal scheduler: about the
p99 of one loop turn's CPU time in flight (1.6-1.9 ms, benchmarks/bridge.py), as the kernel asks of a
latency-sensitive task ("its periodic runtime at a high confidence interval"); shorter slices let other tasks
preempt the step half way (measured)."""
SLICE_RANGE_S = (0.0001, 0.1)
"""The kernel clamps a requested fair-task slice to 0.1-100 ms."""
_SYS_SCHED_SETATTR = {"x86_64": 314, "aarch64": 274, "armv7l": 380, "armv6l": 380}
"""sched_setattr's system call number by machine (Python has no wrapper for it)."""


def _sched_attr_type() -> type:
    import ctypes

    class SchedAttr(ctypes.Structure):  # include/uapi/linux/sched/types.h, SCHED_ATTR_SIZE_VER0
        _fields_ = [("size", ctypes.c_uint32), ("sched_policy", ctypes.c_uint32), ("sched_flags", ctypes.c_uint64),
                    ("sched_nice", ctypes.c_int32), ("sched_priority", ctypes.c_uint32),
                    ("sched_runtime", ctypes.c_uint64), ("sched_deadline", ctypes.c_uint64),
                    ("sched_period", ctypes.c_uint64)]

    return SchedAttr


def current_slice_s() -> float | None:
    """This thread's scheduler slice in seconds (/proc/thread-self/sched `se.slice`); None where the kernel has none."""
    try:
        with open("/proc/thread-self/sched", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("se.slice"):
                    return int(line.split(":")[1]) * 1e-9
    except (OSError, ValueError):
        return None
    return None


def request_scheduler_slice(slice_s: float = DEFAULT_LATENCY_SLICE_S) -> str:
    """Ask the kernel's EEVDF scheduler (Linux 6.12+) for this thread's slice; a line saying what it got.

    EEVDF lets a running task finish its slice before a task that woke with a later virtual deadline takes
    the core (RUN_TO_PARITY). With the default slice (0.7 ms times 1 + log2(CPUs): 1.4 ms here) a loop
    turn of 1.3-1.9 ms of CPU outlives it, and the step is preempted half way by a process that was
    waiting, for that process's slice; with a slice that covers the turn, the step runs to its setpoint.
    No privilege is needed and the CPU shares stay fair (the weight, i.e. nice, is unchanged). The setting
    is per thread: call it from the thread that runs the flight loop, after starting child processes (they
    would inherit it). Raises ValueError for a slice outside 0.1-100 ms; a kernel without per-task slices
    or a real-time scheduler is not an error: the line says so.
    """
    low, high = SLICE_RANGE_S
    if isinstance(slice_s, bool) or not isinstance(slice_s, int | float) or not low <= slice_s <= high:
        raise ValueError(f"scheduler slice {slice_s!r} s: give a number of seconds from {low:g} to {high:g}")
    if scheduler_name() != "normal":
        return f"{scheduler_name()}: no slice needed"
    number = _SYS_SCHED_SETATTR.get(os.uname().machine)
    if number is None or current_slice_s() is None:
        return "normal scheduler, default slice (this kernel has no per-task slice: EEVDF, Linux 6.12+)"
    import ctypes

    attr = _sched_attr_type()()
    attr.size = ctypes.sizeof(attr)
    attr.sched_policy = 0  # SCHED_NORMAL
    attr.sched_nice = os.getpriority(os.PRIO_PROCESS, 0)
    attr.sched_runtime = round(slice_s * 1e9)
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.syscall(number, 0, ctypes.byref(attr), 0) != 0:
        return f"normal scheduler, default slice: sched_setattr refused ({os.strerror(ctypes.get_errno())})"
    got = current_slice_s()
    return f"normal scheduler, slice {1e3 * got:.2f} ms (EEVDF)" if got else "normal scheduler, slice requested"
