"""Is a process still there, and is it still the same one? One answer for the writer lock, the Ray watchdog and
the trainer's stale-temp clean-up.

A PID is reused once its process is gone, so "alive" alone can name a stranger: the start time (field 22 of
``/proc/PID/stat``, Linux) tells the original from a successor. Without ``/proc`` the start time is unknown
(``None``) and callers give a live PID the benefit of the doubt.
"""

from __future__ import annotations

import os
from pathlib import Path


def pid_alive(pid: int) -> bool:
    """Whether a process with this PID exists (possibly owned by another user)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def start_ticks(pid: int) -> int | None:
    """When ``pid`` started, in clock ticks since boot (None: no such process, or no /proc)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        return int(stat.rsplit(")", 1)[1].split()[19])  # after "pid (comm)": field 3 is index 0
    except (OSError, ValueError, IndexError):
        return None


def start_time(pid: int) -> float | None:
    """When ``pid`` started, in epoch seconds (boot time + ``start_ticks``); None where unknown."""
    ticks = start_ticks(pid)
    if ticks is None:
        return None
    try:
        boot = next(
            float(line.split()[1])
            for line in Path("/proc/stat").read_text().splitlines()
            if line.startswith("btime")
        )
    except (OSError, ValueError, IndexError, StopIteration):
        return None
    return boot + ticks / os.sysconf("SC_CLK_TCK")
