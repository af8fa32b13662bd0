"""Facts about the machine this process runs on, for defaults that scale with it."""

from __future__ import annotations

import os


def usable_cpus() -> int:
    """CPUs this process may run on: its affinity mask where the OS has one (Linux), so a job
    pinned by ``taskset``, a cgroup cpuset or a batch scheduler gets its share, not the host's
    core count; ``os.cpu_count()`` elsewhere; at least 1."""
    affinity = getattr(os, "sched_getaffinity", None)
    if affinity is not None:
        try:
            return max(1, len(affinity(0)))
        except OSError:
            pass
    return max(1, os.cpu_count() or 1)
