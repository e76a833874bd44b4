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
