"""Real-time scheduling for the processes on the link (``mavguard proxy --realtime``).

Why: the engine is told when each setpoint it forwarded comes into force at the vehicle,
and it decides, per telemetry step, which one the vehicle followed (the last one sent up
to the middle of the step).  On a quiet machine the guard's refresh lands 1-4 ms (vehicle
time) after the sample, 5-8 ms before that middle; a process on the guard -> vehicle path
descheduled for longer than that margin moves the real switch across it, the engine's
expected command is then wrong by the change of the correction between two setpoints
(5-25 m/s^2 just after an attack's onset), the lag-aware filter absorbs the error into
F_hat, and compensation can diverge (docs/proxy.md, "Scheduling").  A companion computer
is a loaded machine: the guard, like the autopilot next to it, should run with a
real-time priority there, so that a CPU-bound job cannot delay it.

``realtime(priority)`` asks for SCHED_RR at ``priority`` (1-99) for the calling thread,
which the threads it starts afterwards inherit (or for the process ``pid``).  It needs
CAP_SYS_NICE (root); without it, it says why and changes nothing.  Linux's real-time
throttling (``kernel.sched_rt_runtime_us``, 95 % by default) keeps a runaway process from
taking the whole machine.
"""

from __future__ import annotations

import os
from typing import Optional

__all__ = ["realtime", "normal", "MAX_PRIORITY"]

MAX_PRIORITY = 99


def realtime(priority: int, pid: int = 0) -> Optional[str]:
    """SCHED_RR at ``priority`` for ``pid`` (0: the calling thread); None, or why it did not."""
    if not 1 <= priority <= MAX_PRIORITY:
        raise ValueError(f"a real-time priority is 1..{MAX_PRIORITY}, not {priority}")
    if not hasattr(os, "sched_setscheduler"):
        return "this system has no sched_setscheduler"
    try:
        os.sched_setscheduler(pid, os.SCHED_RR, os.sched_param(priority))
    except PermissionError:
        return "real-time scheduling needs CAP_SYS_NICE (root)"
    except OSError as exc:
        return f"real-time scheduling refused: {exc.strerror or exc}"
    return None


def normal(pid: int = 0) -> None:
    """Back to the default time-sharing policy (best effort)."""
    if hasattr(os, "sched_setscheduler"):
        try:
            os.sched_setscheduler(pid, os.SCHED_OTHER, os.sched_param(0))
        except OSError:
            pass
