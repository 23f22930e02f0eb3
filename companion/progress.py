"""Progress lines for long work (replay, calibrate, allan, layout, acceptance).

Shown on stderr only when stderr is a terminal, so pipes, files and ``--json`` output stay clean.
One helper for every command: ``progress_printer(label, enabled)`` returns a callable taking the
fraction done (0…1), or None when nothing is to be shown (callers pass it on as an optional
callback).
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import TextIO

Progress = Callable[[float], None]


def on_terminal(stream: TextIO | None = None) -> bool:
    """True when `stream` (stderr by default) is an interactive terminal."""
    s = sys.stderr if stream is None else stream
    isatty = getattr(s, "isatty", None)
    return bool(isatty is not None and isatty())


def progress_printer(label: str, enabled: bool = True, stream: TextIO | None = None) -> Progress | None:
    """A ``label:  42 %`` line redrawn in place, or None unless `enabled` and on a terminal.

    The line is redrawn only when the whole percentage changes, and ends with a newline at 100 %.
    """
    out = sys.stderr if stream is None else stream
    if not (enabled and on_terminal(out)):
        return None
    last = [-1]

    def show(fraction: float) -> None:
        pct = int(100 * min(max(fraction, 0.0), 1.0))
        if pct != last[0]:
            last[0] = pct
            out.write(f"\r{label}: {pct:3d} %")
            if pct == 100:
                out.write("\n")
            out.flush()

    return show


def scaled(progress: Progress | None, start: float, stop: float) -> Progress | None:
    """The part [start, stop] of an overall progress, for work done in stages."""
    if progress is None:
        return None
    span = stop - start

    def show(fraction: float) -> None:
        progress(start + span * min(max(fraction, 0.0), 1.0))

    return show


def terminal_progress(label: str, quiet: bool = False) -> Progress | None:
    """progress_printer for a command's --quiet flag."""
    return progress_printer(label, not quiet)
