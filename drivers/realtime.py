"""Scheduling helpers for a control-rate loop: ask the OS for priority, wait without oversleeping.

On Linux a process may ask for the real-time `SCHED_FIFO` class only as root or with
CAP_SYS_NICE (or an rtprio limit); otherwise a negative nice value needs the same privilege.
`raise_priority` tries each and says what it got, so a benchmark can report it beside its
figures. With the kernel's autogroup scheduling, nice values only rank tasks of one session
against each other, so niceness is a weaker fallback than it looks.
"""

from __future__ import annotations

import contextlib
import os
import time
from dataclasses import dataclass
from typing import Literal

Priority = Literal["auto", "fifo", "nice", "none"]


@dataclass(frozen=True)
class PriorityRequest:
    policy: Priority = "auto"  # auto: SCHED_FIFO, else nice, else unchanged
    fifo: int = 20  # SCHED_FIFO priority (1-99); the mock controller stands in for hard real time above it
    nice: int = -10


def raise_priority(req: PriorityRequest = PriorityRequest()) -> str:
    """Raise this thread's scheduling priority (threads started later inherit it); returns what was
    obtained, in words: "SCHED_FIFO 20", "nice -10" or "normal (...)". Never raises."""
    if req.policy == "none":
        return "normal (not asked)"
    if req.policy in ("auto", "fifo") and hasattr(os, "sched_setscheduler"):
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(req.fifo))
            return f"SCHED_FIFO {req.fifo}"
        except (OSError, ValueError):
            pass
    if req.policy in ("auto", "nice", "fifo"):
        try:
            os.setpriority(os.PRIO_PROCESS, 0, req.nice)
            return f"nice {req.nice}"
        except (OSError, AttributeError):
            pass
    return "normal (no privilege for SCHED_FIFO or a negative nice)"


def lower_priority(nice: int = 5) -> None:
    """Be nicer (any process may): for helpers that must not compete with a control loop."""
    with contextlib.suppress(OSError, AttributeError):
        os.setpriority(os.PRIO_PROCESS, 0, nice)


def sleep_until(deadline: float, spin: float = 0.0) -> None:
    """Sleep until `deadline` (time.monotonic), the last `spin` seconds busy-waiting.

    `time.sleep` wakes up late by the scheduler's latency (tens of microseconds idle, milliseconds
    under load); spinning the last part trades CPU for a punctual wake-up.
    """
    coarse = deadline - spin - time.monotonic()
    if coarse > 0:
        time.sleep(coarse)
    while time.monotonic() < deadline:
        pass
