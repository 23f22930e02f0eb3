"""Progress of long work: a line on a terminal's stderr, nothing in pipes (JSON stays clean)."""

from __future__ import annotations

import sys
from collections.abc import Callable

# Called with the fraction done, 0…1.
Progress = Callable[[float], None]


def progress_printer(label: str, enabled: bool) -> Progress | None:
    """A progress line on stderr, or None when not `enabled` (callers pass isatty() and not --quiet)."""
    if not enabled:
        return None
    last = [-1]

    def show(fraction: float) -> None:
        pct = int(100 * min(max(fraction, 0.0), 1.0))
        if pct != last[0]:
            last[0] = pct
            sys.stderr.write(f"\r{label}: {pct:3d} %")
            if pct == 100:
                sys.stderr.write("\n")
            sys.stderr.flush()

    return show


def terminal_progress(label: str, quiet: bool = False) -> Progress | None:
    """progress_printer enabled only when stderr is a terminal and not `quiet`."""
    return progress_printer(label, sys.stderr.isatty() and not quiet)
