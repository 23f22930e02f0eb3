"""Is a recording's `t_s` one sample grid?

`replay --input` and `calibrate --input` take the samples as consecutive on a uniform grid: the
filter's time is the sample index over the rate.  Stamps may jitter around that grid (a logger's
clock, float32 rounding of the stamp: the samples themselves are still taken one step apart), but
a gap (samples lost), a repeated or a backward stamp would be filtered as if nothing had happened,
integrating the wrong rotation.  Those are refused here, naming the row.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator

import numpy as np
from numpy.typing import NDArray

from companion.errors import InputDataError
from companion.timing.median import median

Array = NDArray[np.float64]

# A step outside (1 ± GRID_TOLERANCE) grid steps is not the grid's (a gap starts at 1.5 steps: one
# sample missing is a step of 2).
GRID_TOLERANCE = 0.5
# The rate over the whole recording must match the expected one to this (relative).
RATE_TOLERANCE = 1e-3

ONE_GRID = "samples must be on one grid"


def check_grid(t_chunks: Iterable[Array], sample_rate_hz: float | None, source: str) -> None:
    """Raise InputDataError unless the stamps, given in consecutive chunks, lie on one grid at
    `sample_rate_hz` (each step within GRID_TOLERANCE of a grid step, the whole span within
    RATE_TOLERANCE of the rate).  None: the rate is the recording's own, its typical step (the
    median over the first HEAD_SAMPLES), and the span is not checked against it.
    One pass; memory is one chunk (and the first HEAD_SAMPLES)."""
    step = math.nan if sample_rate_hz is None else 1.0 / float(sample_rate_hz)
    first: float | None = None
    prev: float | None = None
    rows = 0
    for t in _head_first(t_chunks):
        if first is None:
            first = float(t[0])
            steps = np.diff(t)
            finite = steps[np.isfinite(steps)]
            if sample_rate_hz is None:
                typical = median(finite) if finite.shape[0] else math.nan
                if not typical > 0:
                    raise InputDataError(f"{source}: t_s does not increase (its typical step is {typical:g} s); "
                                         f"{ONE_GRID}")
                step = typical
            elif finite.shape[0]:  # a wholly different rate is said as such, not as a gap at row 1
                _check_typical_step(median(finite), sample_rate_hz, source)
        dt = np.diff(t, prepend=t[0] if prev is None else prev)
        if prev is None:
            dt[0] = step  # the first sample has no step before it
        off = (dt <= (1.0 - GRID_TOLERANCE) * step) | (dt >= (1.0 + GRID_TOLERANCE) * step) | ~np.isfinite(dt)
        if off.any():
            i = int(np.argmax(off))
            before = float(t[i - 1]) if i > 0 else float(prev if prev is not None else t[0])
            raise InputDataError(_off_grid(source, rows + i, float(t[i]), before, step))
        prev = float(t[-1])
        rows += t.shape[0]
    if sample_rate_hz is not None and first is not None and prev is not None and rows >= 2:
        span_rate = (rows - 1) / (prev - first)
        if abs(span_rate - sample_rate_hz) > RATE_TOLERANCE * sample_rate_hz:
            raise InputDataError(f"{source}: samples are at {span_rate:.6g} Hz over the whole recording but "
                                 f"filter.sample_rate_hz is {sample_rate_hz:g}; resample or change the config")


# The typical step (whether the rate is the config's at all) is the median over this many stamps.
HEAD_SAMPLES = 1000


def _head_first(t_chunks: Iterable[Array]) -> Iterator[Array]:
    """The stamps as 1-D float chunks, the first one at least HEAD_SAMPLES long (or all of them)."""
    head: list[Array] = []
    size = 0
    for chunk in t_chunks:
        t = np.asarray(chunk, dtype=float).reshape(-1)
        if t.shape[0] == 0:
            continue
        if size < HEAD_SAMPLES:
            head.append(t)
            size += t.shape[0]
            if size >= HEAD_SAMPLES:
                yield np.concatenate(head)
            continue
        yield t
    if 0 < size < HEAD_SAMPLES:
        yield np.concatenate(head)


def _check_typical_step(dt: float, sample_rate_hz: float, source: str) -> None:
    step = 1.0 / sample_rate_hz
    if not (1.0 - GRID_TOLERANCE) * step < dt < (1.0 + GRID_TOLERANCE) * step:
        rate = f"{1.0 / dt:.6g} Hz" if dt != 0.0 and np.isfinite(dt) else f"a step of {dt:g} s"
        raise InputDataError(f"{source}: samples are at {rate} but filter.sample_rate_hz is "
                             f"{sample_rate_hz:g}; resample or change the config")


def _off_grid(source: str, row: int, t: float, before: float, step: float) -> str:
    dt = t - before
    if not np.isfinite(dt) or dt <= 0.0:
        # Stamps that float32 holds exactly are most likely float32: too coarse for a long recording.
        as_float32 = bool(np.float32(t) == t and np.float32(before) == before
                          and float(np.spacing(np.float32(t))) >= GRID_TOLERANCE * step)
        hint = " (a float32 t_s cannot hold this recording's stamps: store it as float64)" if as_float32 else ""
        return f"{source}: t_s does not increase at row {row} ({t:.6f} s after {before:.6f} s); {ONE_GRID}{hint}"
    if dt > step:
        missing = round(dt / step) - 1
        samples = "1 sample" if missing == 1 else f"{missing} samples"
        return (f"{source}: t_s jumps by {dt:.4g} s at row {row} ({samples} missing at {1.0 / step:g} Hz); "
                f"{ONE_GRID}: split the recording at the gap (a recording of the service "
                "replays from its tlog, `replay --tlog`, which bridges gaps)")
    return (f"{source}: t_s steps by only {dt:.3g} s at row {row} against the grid's {step:.3g} s; {ONE_GRID}")
