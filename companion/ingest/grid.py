"""Put the gyro and accelerometer streams on the filter's sample grid, by timestamp.

The grid is the accelerometer sample times (the array runs at ``filter.sample_rate_hz``, e.g.
5 kHz); the gyro (e.g. 1 kHz, its samples stamped at the centre of their averaging period) is
linearly interpolated to each grid time.  A grid sample is complete, and leaves the resampler, once
gyro samples bracket it (one at or before it, one at or after it), so the grid lags the newest
gyro sample by at most one gyro period.

Irregularities, all counted in ``GridCounters``:

* a gap in the accelerometer times (lost ACCEL_ARRAY messages) of up to ``max_gap_us`` is
  filled on the grid: the gyro is interpolated as usual and the accelerometer values are bridged
  linearly; those samples are flagged ``filled`` (the caller decides whether the filter may use
  them) and counted as dropped;
* a longer gap, or accelerometer times off the grid (a board reset), is a discontinuity: the
  next block starts with ``restart`` set and the caller must re-align;
* samples arriving after their grid time was emitted are late (dropped); repeats of a time
  already seen are duplicates (dropped); out-of-order batches still waiting for their gyro
  bracket are simply sorted into place;
* missing gyro samples (time steps above 1.5 gyro periods) are counted as gyro drops; the
  interpolation bridges them;
* a stream whose time jumps back by more than ``max_gap_us`` (a sensor reboot) restarts: its
  buffer is dropped and, for the accelerometers, the grid starts again (``restart``);
* samples with a non-finite value are dropped on arrival (and counted): a NaN would otherwise
  poison the filter.

Everything is vectorised per call; the per-sample path has no Python loop (gaps and
discontinuities are handled per gap, and they are rare).
"""

from __future__ import annotations

from collections import deque
from dataclasses import fields
from types import ModuleType
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from companion.config import Config
from companion.ingest.phase import FAIL_FACTOR
from companion.records import mutable_record
from companion.timing.median import median

_gridfast: ModuleType | None
try:
    # The usual case of every advance (checks and the gyro's interpolation) compiled; the same
    # results as the numpy code below, which handles everything else (and all of it without it).
    from companion.ingest import _gridfast
except ImportError:  # built without a C compiler (setup.py: optional)
    _gridfast = None
# What the resampler calls: the compiled module, or None for the numpy code alone (tests set it).
_fast = _gridfast

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

# A gyro step above this many nominal periods counts as missing samples.
_GYRO_GAP_FACTOR = 1.5
# Smoothing of the gyro period estimate (per chunk median), so jitter does not move it.
_GYRO_PERIOD_SMOOTHING = 0.1
# Without a gyro bracket, accelerometer samples are kept this long (µs) before being discarded.
_MAX_PENDING_US = 2_000_000
# Bridged gaps remembered, so that their samples arriving later are counted late (each is a gap
# of at most max_gap_us; the newest few are the ones a late batch can still belong to).
_FILLED_KEPT = 64
# Without accelerometer samples, gyro samples are kept this long (µs).
_MAX_GYRO_HISTORY_US = 2_000_000


class GridBlock(NamedTuple):
    """Consecutive grid samples: uniform spacing, no discontinuity inside."""

    t_us: IntArray  # (n,) sensor time of each sample
    gyro_rad_s: Array  # (n, 3) gyro interpolated to t_us
    accel_m_s2: Array  # (n, m)
    filled: BoolArray  # (n,) True where the accelerometer value bridges a gap
    restart: bool  # True: not continuous with the previous block (or the first block)


@mutable_record
class GridCounters:
    gyro_samples_in: int = 0
    accel_samples_in: int = 0
    grid_samples: int = 0  # emitted, filled ones included
    accel_dropped: int = 0  # grid positions without an accelerometer sample (gaps)
    gyro_dropped: int = 0  # gyro samples missing from the gyro time series
    late: int = 0  # arrived after their grid time had been emitted
    duplicates: int = 0  # a time stamp seen before
    skipped: int = 0  # could not be bracketed by the gyro (start-up, no gyro, buffer overflow)
    discontinuities: int = 0  # gaps too long to fill, times off the grid, or time running backwards
    non_finite: int = 0  # samples with a NaN or infinite value (dropped on arrival)

    def as_dict(self) -> dict[str, int]:
        return {f.name: int(getattr(self, f.name)) for f in fields(self)}


def _usual(t: IntArray, values: Array, after: int | None) -> bool:
    """Finite values, times strictly increasing and after `after` (None: any): nothing for the
    resampler to drop, sort or count (False also where the compiled check is not built)."""
    return _fast is not None and bool(_fast.clean_after(t, values, values.shape[1], after))


def _strictly_increasing(t: IntArray) -> bool:
    return t.shape[0] < 2 or bool((t[1:] > t[:-1]).all())


def _steps(t: IntArray, before: int) -> IntArray:
    """``np.diff(t, prepend=before)`` without its per-call cost (it runs on every advance)."""
    d = np.empty_like(t)
    if t.shape[0]:
        d[0] = t[0] - before
        np.subtract(t[1:], t[:-1], out=d[1:])
    return d


def _sorted_unique(t: IntArray, values: Array) -> tuple[IntArray, Array, int]:
    """Sort by time (stable) and keep the first of equal times; returns the number removed."""
    if _strictly_increasing(t):
        return t, values, 0
    order = np.argsort(t, kind="stable")
    t, values = t[order], values[order]
    keep = np.ones(t.shape[0], dtype=bool)
    keep[1:] = t[1:] != t[:-1]
    removed = int(t.shape[0] - np.count_nonzero(keep))
    return t[keep], values[keep], removed


class GridResampler:
    """Gyro and accelerometer samples in (any chunking, any order), grid blocks out."""

    def __init__(self, channels: int, interval_us: int, *, max_gap_us: int) -> None:
        if interval_us < 1:
            raise ValueError(f"interval_us must be >= 1, got {interval_us}")
        self.channels = channels
        self.interval_us = int(interval_us)
        self.max_gap_us = int(max_gap_us)
        # Count missing, late and duplicate gyro samples from their times (off when another part
        # counts them on the source's own stamps).
        self.count_gyro_gaps = True
        self.counters = GridCounters()
        self.reset()

    def reset(self) -> None:
        """Forget all buffered samples and the grid phase (the next block is a restart)."""
        # Gyro times as float64 µs: exact below 2**53 µs (285 years), and what np.interp wants.
        self._g_t = np.empty(0)
        self._g_w = np.empty((0, 3))
        self._g_period_us: float | None = None
        self._p_t = np.empty(0, dtype=np.int64)
        self._p_a = np.empty((0, self.channels))
        self._last_t: int | None = None  # newest emitted grid time
        self._last_a: Array | None = None
        # Grid times emitted as bridged (first, last) of each filled gap, the newest few: a sample
        # arriving there later is late, not a duplicate.
        self._filled: deque[tuple[int, int]] = deque(maxlen=_FILLED_KEPT)

    # -----------------------------------------------------------------------------------------

    @property
    def newest_gyro_t_us(self) -> int | None:
        return round(float(self._g_t[-1])) if self._g_t.size else None

    @property
    def pending_accel(self) -> int:
        return int(self._p_t.shape[0])

    def add_gyro(self, t_us: IntArray, omega_rad_s: Array) -> None:
        n = len(t_us)
        if n == 0:
            return
        t = np.asarray(t_us, dtype=np.int64).reshape(-1)
        w = np.asarray(omega_rad_s, dtype=float).reshape(n, 3)
        self.counters.gyro_samples_in += n
        if not self.count_gyro_gaps and self._g_t.size and _usual(t, w, int(self._g_t[-1])):
            # The usual case: new samples after the newest, nothing to drop or count.
            self._append_gyro(t, w)
            return
        t, w = self._finite(t, w)
        if t.size == 0:
            return
        t, w, dup = _sorted_unique(t, w)
        # With two clocks the gyro's late and duplicate samples are its own counter's (on its
        # stamps); here a sample's grid time moves with the clock maps' refits.
        own = self.count_gyro_gaps
        self.counters.duplicates += dup if own else 0
        if self._g_t.size and int(t[-1]) < int(self._g_t[-1]) - self.max_gap_us:
            # The gyro's clock went back (a reboot): its old samples bracket nothing any more.
            self.counters.discontinuities += 1
            self._g_t, self._g_w, self._g_period_us = np.empty(0), np.empty((0, 3)), None
        if self._g_t.size:
            last = int(self._g_t[-1])
            if int(t[0]) <= last:
                old = t <= last
                if own:
                    seen = np.isin(t[old], self._g_t)
                    self.counters.duplicates += int(np.count_nonzero(seen))
                    self.counters.late += int(np.count_nonzero(~seen))
                t, w = t[~old], w[~old]
                if t.size == 0:
                    return
            if self.count_gyro_gaps:
                self._count_gyro_gaps(_steps(t, last), int(t[-1]) - last)
        elif self.count_gyro_gaps:
            self._count_gyro_gaps(np.diff(t), int(t[-1]) - int(t[0]))
        self._append_gyro(t, w)

    def _append_gyro(self, t: IntArray, w: Array) -> None:
        self._g_t = np.concatenate((self._g_t, t))
        self._g_w = np.concatenate((self._g_w, w))
        if self._last_t is None and self._g_t[-1] - self._g_t[0] > _MAX_GYRO_HISTORY_US:
            keep = self._g_t >= self._g_t[-1] - _MAX_GYRO_HISTORY_US
            self._g_t, self._g_w = self._g_t[keep], self._g_w[keep]

    def _finite(self, t: IntArray, values: Array) -> tuple[IntArray, Array]:
        if bool(np.isfinite(values).all()):
            return t, values
        ok = np.isfinite(values).all(axis=1)
        self.counters.non_finite += int(t.shape[0] - np.count_nonzero(ok))
        return t[ok], values[ok]

    def _count_gyro_gaps(self, steps: IntArray, span_us: int) -> None:
        """Count missing gyro samples; learn the gyro period from gap-free chunks."""
        if steps.size == 0 or not self.count_gyro_gaps:
            return
        period = self._g_period_us
        if period is None:
            if steps.size >= 3:
                self._g_period_us = median(steps)
            return
        limit = _GYRO_GAP_FACTOR * period
        if int(steps.max()) > limit:
            gaps = steps[steps > limit]
            self.counters.gyro_dropped += int(np.sum(np.round(gaps / period) - 1))
        elif steps.size >= 3:
            # Gap free: the mean step is the period (smoothed, so jitter does not move it).
            self._g_period_us = period + _GYRO_PERIOD_SMOOTHING * (span_us / steps.size - period)

    def add_accel(self, t_us: IntArray, accel_m_s2: Array) -> None:
        t = np.asarray(t_us, dtype=np.int64).reshape(-1)
        if t.size == 0:
            return
        a = np.asarray(accel_m_s2, dtype=float).reshape(t.shape[0], self.channels)
        self.counters.accel_samples_in += int(t.shape[0])
        newest = int(self._p_t[-1]) if self._p_t.size else self._last_t
        if _usual(t, a, newest):
            # The usual case: after every sample taken or waiting, nothing to drop or count.
            if self._p_t.size:
                t, a = np.concatenate((self._p_t, t)), np.concatenate((self._p_a, a))
            self._keep_pending(t, a)
            return
        t, a = self._finite(t, a)
        if t.size == 0:
            return
        if self._last_t is not None and int(t.max()) < self._last_t - self.max_gap_us:
            # The board's clock went back (a reboot): start a new grid.
            self.counters.discontinuities += 1
            self._p_t, self._p_a = np.empty(0, dtype=np.int64), np.empty((0, self.channels))
            self._last_t, self._last_a = None, None
            self._filled.clear()
        if self._last_t is not None:
            old = t <= self._last_t
            if old.any():
                t_old = t[old]
                on_grid = (self._last_t - t_old) % self.interval_us == 0
                bridged = np.zeros(t_old.shape[0], dtype=bool)
                for lo, hi in self._filled:
                    bridged |= (t_old >= lo) & (t_old <= hi)
                repeat = on_grid & ~bridged
                self.counters.duplicates += int(np.count_nonzero(repeat))
                self.counters.late += int(np.count_nonzero(~repeat))
                t, a = t[~old], a[~old]
        if t.size == 0:
            return
        if self._p_t.size:
            t = np.concatenate((self._p_t, t))
            a = np.concatenate((self._p_a, a))
        t, a, dup = _sorted_unique(t, a)
        self.counters.duplicates += dup
        self._keep_pending(t, a)

    def _keep_pending(self, t: IntArray, a: Array) -> None:
        """The samples waiting for their gyro bracket (in order, unique), at most the newest
        _MAX_PENDING_US of them while no gyro sample is newer than their first."""
        if t[-1] - t[0] > _MAX_PENDING_US and (self._g_t.size == 0 or t[0] > self._g_t[-1]):
            # No gyro to bracket these: keep the newest only (the stream waits for the gyro).
            keep = t >= t[-1] - _MAX_PENDING_US
            self.counters.skipped += int(np.count_nonzero(~keep))
            t, a = t[keep], a[keep]
        self._p_t, self._p_a = t, a

    # -----------------------------------------------------------------------------------------

    def take(self) -> list[GridBlock]:
        """Every grid sample that became complete, as blocks of consecutive samples."""
        if self._g_t.size == 0 or self._p_t.size == 0:
            return []
        g_first, g_last = int(self._g_t[0]), int(self._g_t[-1])
        if self._last_t is None:
            early = self._p_t < g_first
            if early.any():
                # Before the first gyro sample: nothing to interpolate from (start-up).
                self.counters.skipped += int(np.count_nonzero(early))
                self._p_t, self._p_a = self._p_t[~early], self._p_a[~early]
        ready = int(self._p_t.searchsorted(g_last, side="right"))
        if ready == 0:
            return []
        t, a = self._p_t[:ready], self._p_a[:ready]
        self._p_t, self._p_a = self._p_t[ready:], self._p_a[ready:]
        blocks = [self._interpolate(*part) for part in self._split(t, a)]
        self._last_t = int(t[-1])
        self._last_a = a[-1].copy()
        # Keep the gyro from the last sample at or before the newest grid time (the next bracket).
        i0 = max(0, int(self._g_t.searchsorted(self._last_t, side="right")) - 1)
        self._g_t, self._g_w = self._g_t[i0:], self._g_w[i0:]
        for b in blocks:
            self.counters.grid_samples += int(b.t_us.shape[0])
        return blocks

    def _split(self, t: IntArray, a: Array) -> list[tuple[IntArray, Array, BoolArray, bool]]:
        """Cut at discontinuities and fill the short gaps."""
        step = self.interval_us
        if self._last_t is None:
            prev_t, prev_a, restart = int(t[0]) - step, a[0], True
        else:
            assert self._last_a is not None
            prev_t, prev_a, restart = self._last_t, self._last_a, False
        if _fast is not None and _fast.regular(t, prev_t, step):
            return [(t, a, np.zeros(t.shape[0], dtype=bool), restart)]
        d = _steps(t, prev_t)
        if int(d.min()) == step == int(d.max()):
            return [(t, a, np.zeros(t.shape[0], dtype=bool), restart)]
        irregular = np.flatnonzero(d != step)
        parts: list[tuple[IntArray, Array, BoolArray, bool]] = []
        cur_t: list[IntArray] = []
        cur_a: list[Array] = []
        cur_f: list[BoolArray] = []
        start = 0

        def flush(is_restart: bool) -> None:
            if cur_t:
                parts.append((np.concatenate(cur_t), np.concatenate(cur_a), np.concatenate(cur_f), is_restart))
            cur_t.clear()
            cur_a.clear()
            cur_f.clear()

        block_restart = restart
        for gap_index in irregular:
            i = int(gap_index)
            if i > start:
                cur_t.append(t[start:i])
                cur_a.append(a[start:i])
                cur_f.append(np.zeros(i - start, dtype=bool))
            before_t: int = int(t[i - 1]) if i > 0 else prev_t
            before_a = a[i - 1] if i > 0 else prev_a
            gap = int(t[i]) - before_t
            missing = round(gap / step) - 1
            if gap % step != 0 or gap > self.max_gap_us:
                self.counters.discontinuities += 1
                self.counters.accel_dropped += max(0, missing)
                flush(block_restart)
                block_restart = True
            else:
                k = np.arange(1, missing + 1, dtype=np.int64)
                frac = (k / (missing + 1))[:, None]
                cur_t.append(before_t + k * step)
                cur_a.append(before_a[None, :] + frac * (a[i] - before_a)[None, :])
                cur_f.append(np.ones(missing, dtype=bool))
                self.counters.accel_dropped += missing
                if missing > 0:
                    self._filled.append((before_t + step, before_t + missing * step))
            start = i
        cur_t.append(t[start:])
        cur_a.append(a[start:])
        cur_f.append(np.zeros(t.shape[0] - start, dtype=bool))
        flush(block_restart)
        return parts

    def _interpolate(self, t: IntArray, a: Array, filled: BoolArray, restart: bool) -> GridBlock:
        gt, gw = self._g_t, self._g_w
        g = np.empty((t.shape[0], 3))
        if _fast is not None and gt.shape[0] >= 2:
            _fast.interp3(t, gt, gw, g)  # np.interp per axis, the same doubles
            return GridBlock(t, g, a, filled, restart)
        tf = t.astype(np.float64)
        for axis in range(3):
            g[:, axis] = np.interp(tf, gt, gw[:, axis])
        return GridBlock(t, g, a, filled, restart)


def resampler_for(cfg: Config) -> GridResampler:
    """The resampler the service and the tlog replay build from a config: the grid interval from
    filter.sample_rate_hz, discontinuity beyond the failure silence (10x service.stale_timeout_s)."""
    interval_us = round(1e6 / cfg.filter.sample_rate_hz)
    max_gap_us = round(FAIL_FACTOR * cfg.service.stale_timeout_s * 1e6)
    return GridResampler(len(cfg.array.accelerometers), interval_us, max_gap_us=max_gap_us)
