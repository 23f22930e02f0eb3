"""Facts about this process that the service and the replays report (Linux /proc), and the
collector's pause over a command's start-up (stdlib only, a leaf below every layer, like
``companion.errors``)."""

from __future__ import annotations

import gc
import os

_gc_paused = False  # the cyclic collector disabled by pause_gc, not by someone else


def pause_gc() -> None:
    """Disable the cyclic collector for the start-up of a command (its imports and set-up).

    Loading the modules (numpy, the MAVLink dialect, the config's classes) allocates ~35,000
    objects that live as long as the process; the collections they set off found next to nothing
    and cost ~30 ms of `companion run`'s start-up (15 paired starts on the benchmark machine).  The
    command calls ``resume_gc`` when its start-up is done.  A collector someone else disabled is
    left alone."""
    global _gc_paused
    if gc.isenabled():
        gc.disable()
        _gc_paused = True


def resume_gc() -> None:
    """Enable the collector again if ``pause_gc`` disabled it (no effect otherwise)."""
    global _gc_paused
    if _gc_paused:
        _gc_paused = False
        gc.enable()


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
