"""How many cores this process may use: the one fact about the machine that the core reads (for the
calibration NMF's threads, whose result does not depend on their number) and the daemon's workers share."""

from __future__ import annotations

import os


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity, which taskset and container limits narrow), else the
    machine's."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1
