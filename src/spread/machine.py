"""The machine's CPU cores: how many this process may use, and how many other work leaves free."""

from __future__ import annotations

import os
import time


def usable_cores() -> int:
    """The CPU cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def free_cores() -> int:
    """The cores other work leaves free, at least one: `spread quickstart`'s torch threads.

    torch's default (one per core) collapses on a busy machine: at load average ~10 on 2 cores a
    training step took 6.0 s with 2 threads and 0.7 s with 1 (threads spin-wait for each other).
    "Busy" is measured now (CPU time over half a second), not by the load average, which still
    counts the `pip install` that README's command ran just before.
    """
    cores = usable_cores()
    busy = busy_cores()
    return max(1, min(cores, round(cores - busy)))


def busy_cores(interval: float = 0.5) -> float:
    """How many cores other processes keep busy, from two reads of /proc/stat (Linux); else the
    1-minute load average."""

    def read() -> tuple[int, int] | None:
        try:
            with open("/proc/stat") as f:
                fields = [int(v) for v in f.readline().split()[1:]]
        except (OSError, ValueError):
            return None
        idle = fields[3] + (fields[4] if len(fields) > 4 else 0)  # idle + iowait
        return sum(fields), idle

    first = second = read()
    if first is not None:
        time.sleep(interval)
        second = read()
    if second is None:
        return os.getloadavg()[0] if hasattr(os, "getloadavg") else 0.0
    total, idle = second[0] - first[0], second[1] - first[1]
    n_cpus = os.cpu_count() or 1
    return n_cpus * (total - idle) / total if total > 0 else 0.0
