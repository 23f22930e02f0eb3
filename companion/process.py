"""Facts about this process that the service and the replays report (Linux /proc; stdlib only, a
leaf below every layer, like ``companion.errors``)."""

from __future__ import annotations

import os


def process_age_s() -> float | None:
    """Seconds since this process started (Linux /proc, clock-tick resolution), None where unknown."""
    try:
        with open("/proc/self/stat", encoding="ascii") as f:
            start_ticks = int(f.read().rsplit(")", 1)[1].split()[19])
        with open("/proc/uptime", encoding="ascii") as f:
            uptime_s = float(f.read().split()[0])
        return uptime_s - start_ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None
