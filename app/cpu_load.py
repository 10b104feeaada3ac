"""How many CPU cores other processes are using right now, to size torch's thread pool.

The 1-minute load average lags: two training jobs started within a minute of each other both
see an idle machine and both take every core, and torch's threads then wait on each other
(one thread was measured 10-17x faster than two on a loaded 2-core machine). Two samples of
/proc/stat a fraction of a second apart say what the CPUs are doing now.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

PROC_STAT = Path("/proc/stat")


def _cpu_times() -> tuple[int, int] | None:
    """(busy, total) jiffies over all CPUs, or None where /proc/stat is not there."""
    try:
        fields = PROC_STAT.read_text().splitlines()[0].split()
    except (OSError, IndexError):
        return None
    if not fields or fields[0] != "cpu":
        return None
    values = [int(v) for v in fields[1:]]
    idle = values[3] + (values[4] if len(values) > 4 else 0)  # idle + iowait
    # guest time is already counted in user/nice: leave it out of the total
    total = sum(values[:8])
    return total - idle, total


def busy_cores(interval: float = 0.3) -> float:
    """Cores busy over the next `interval` seconds (the caller sleeps meanwhile, so it is
    everyone else's use); the 1-minute load average where /proc/stat is unavailable."""
    cores = os.cpu_count() or 1
    first = _cpu_times()
    if first is not None:
        time.sleep(interval)
        second = _cpu_times()
        if second is not None and second[1] > first[1]:
            return cores * (second[0] - first[0]) / (second[1] - first[1])
    return os.getloadavg()[0] if hasattr(os, "getloadavg") else 0.0
