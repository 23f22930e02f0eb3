"""Count a source's samples on its nominal grid from the stamps of its batches.

A source (the flight controller's IMU, the accelerometer board) sends batches of ``count``
consecutive samples, stamped with the time of the first one in the source's clock (integer µs).
The stamps are not exactly on the nominal grid: firmware rounds a float down to the µs, stamps
jitter by tens of µs, the source's oscillator runs up to a few hundred ppm off its nominal rate,
and the clock jumps back when the source reboots.  What the estimator needs is the sample
*index*: which sample of a uniformly spaced series a batch starts with.

The counter predicts the stamp of the next expected sample from a straight-line fit of the
stamps against their sample index (exponentially forgotten least squares, so the interval
estimate follows a source that runs 200 ppm fast) and rounds the difference to whole samples:

* within ± half an interval of the prediction: the next sample (``NEXT``); jitter and
  rounding, being far below half an interval, never make a discontinuity;
* k whole intervals ahead: a genuine gap of k missing samples (``GAP``, counted);
* behind: a batch already seen (``DUPLICATE``) or one that arrives after its successors
  (``LATE``, UDP reordering) — neither moves the grid;
* more than ``max_gap_us`` ahead or ``max_back_us`` behind, or ``max_consecutive_late``
  batches in a row behind: the source's clock jumped (a reboot) and the counter re-synchronises
  on this batch (``RESET``: a new epoch whose index restarts at 0).  The interval estimate is
  kept across a reset: the oscillator is the same.

``stamp_us(index)`` is the fitted (de-jittered) stamp of a sample index in the current epoch:
what a clock map should be fed, and what the sample's time is in the source's clock.
"""

from __future__ import annotations

import enum
import math
from collections import deque
from dataclasses import fields
from types import ModuleType
from typing import TYPE_CHECKING, NamedTuple

from companion.records import mutable_record

_clockfast: ModuleType | None
try:
    from companion.timing import _clockfast
except ImportError:  # built without a C compiler (setup.py: optional)
    _clockfast = None

# Default bounds, µs and ppm.
DEFAULT_MAX_GAP_US = 2_000_000  # a longer silence re-synchronises (too long to count through)
DEFAULT_MAX_BACK_US = 500_000  # further back than any reordering: the clock jumped back
DEFAULT_MAX_PPM = 1000.0  # the interval estimate is kept within this of nominal
DEFAULT_MEMORY_S = 30.0  # time constant of the interval fit's forgetting
DEFAULT_MAX_CONSECUTIVE_LATE = 10
# Weight of the prior interval in the fit, as a co-moment Σ(k − k̄)²: about four batches spread
# over 100 samples.  Negligible after a second of data, decisive for the first few batches.
_PRIOR_COMOMENT = 4.0 * 100.0**2 / 12.0
_RECENT = 64  # first indices of recently accepted batches kept (to tell duplicates from late)


class Kind(enum.Enum):
    FIRST = "first"  # the first batch: the counter synchronised on it (epoch 0, index 0)
    NEXT = "next"  # the expected next batch
    GAP = "gap"  # after `missing` missing samples
    LATE = "late"  # behind the grid, not seen before (reordered); index is where it belongs
    DUPLICATE = "duplicate"  # behind the grid, a batch already accepted
    RESET = "reset"  # the clock jumped: re-synchronised on this batch (new epoch, index 0)
    # Refused by the source's clock model (``timebase.SourceClock``), the counter untouched: a
    # stamp ahead of its own arrival, or a jump that nothing after it has confirmed yet.
    IMPLAUSIBLE = "implausible"


class Verdict(NamedTuple):
    """What the counter made of one batch (immutable; a tuple: one is made per received message,
    and a frozen dataclass costs three times as much to build)."""

    kind: Kind
    epoch: int  # increments at every RESET
    index: int  # type: ignore[assignment]  # sample index of the batch's first sample in this epoch (shadows tuple.index)
    missing: int  # samples missing before this batch (GAP), else 0
    deviation_us: float  # stamp minus the predicted stamp of the next expected sample

    @property
    def accepted(self) -> bool:
        """The batch extends the grid (FIRST, NEXT, GAP, RESET); LATE/DUPLICATE do not."""
        return self.kind in (Kind.FIRST, Kind.NEXT, Kind.GAP, Kind.RESET)


@mutable_record
class CounterStats:
    batches: int = 0
    samples: int = 0  # samples in accepted batches
    gaps: int = 0
    missing: int = 0  # samples missing in the gaps, net of late batches that filled them
    late: int = 0
    duplicates: int = 0
    resets: int = 0
    max_abs_deviation_us: float = 0.0  # worst |stamp − prediction| of a NEXT batch

    def as_dict(self) -> dict[str, float | int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


class _CounterState:
    """The counter's state, as its core holds it (members of the compiled core, slots of
    ``_PyCore``): named here once for the type checker."""

    __slots__ = ()

    nominal_us: float
    max_rel: float
    memory_us: float
    _lo_us: float
    _hi_us: float
    _interval: float
    _prior_us: float
    _w: float
    _mk: float
    _ms: float
    _ckk: float
    _cks: float
    _lam: float
    max_gap_us: int
    max_back_us: int
    max_consecutive_late: int
    epoch: int
    _origin_us: int
    _next: int
    _consecutive_late: int
    _last_k: int
    _lam_step: int
    _st_batches: int
    _st_samples: int
    _st_gaps: int
    _st_missing: int
    _st_late: int
    _st_duplicates: int
    _st_resets: int
    _st_max_abs_deviation_us: float


class _PyCore(_CounterState):
    """The counter's per-batch arithmetic: what ``_clockfast.CounterCore`` does compiled, here
    operation for operation in the same order (the same doubles to the bit; the tests run both).
    Its state is the members named below; ``SampleCounter`` sets them."""

    __slots__ = (
        "_ckk",
        "_cks",
        "_consecutive_late",
        "_hi_us",
        "_interval",
        "_lam",
        "_lam_step",
        "_last_k",
        "_lo_us",
        "_mk",
        "_ms",
        "_next",
        "_origin_us",
        "_prior_us",
        "_recent",
        "_st_batches",
        "_st_duplicates",
        "_st_gaps",
        "_st_late",
        "_st_max_abs_deviation_us",
        "_st_missing",
        "_st_resets",
        "_st_samples",
        "_w",
        "epoch",
        "max_back_us",
        "max_consecutive_late",
        "max_gap_us",
        "max_rel",
        "memory_us",
        "nominal_us",
    )


    def __init__(self) -> None:
        self._recent: deque[int] = deque(maxlen=_RECENT)

    def _sync(self, stamp: int, count: int, kind: Kind, deviation: float) -> Verdict:
        raise NotImplementedError  # SampleCounter's

    def stamp_us(self, index: float) -> float:
        """Fitted (de-jittered) stamp of sample `index` of the current epoch, µs of the source."""
        if self._w == 0.0:
            return self._origin_us + index * self._interval
        return self._origin_us + self._ms + self._interval * (index - self._mk)

    def observe_deviation(self, stamp_us: int, count: int, deviation_us: float) -> Verdict:
        """``observe`` on a synchronised counter, with the batch's ``deviation_us`` already taken
        (a caller that checked it first: the same verdict without computing it twice)."""
        stamp, count = int(stamp_us), int(count)
        if count < 1:
            raise ValueError(f"count must be >= 1, got {count}")
        self._st_batches += 1
        deviation = float(deviation_us)
        T = self._interval
        if deviation > self.max_gap_us or deviation < -self.max_back_us:
            return self._sync(stamp, count, Kind.RESET, deviation)
        steps = math.floor(deviation / T + 0.5)
        if steps < 0:
            index = self._next + steps
            self._consecutive_late += 1
            if self._consecutive_late > self.max_consecutive_late:
                # Behind, batch after batch: the clock went back by less than max_back_us.
                return self._sync(stamp, count, Kind.RESET, deviation)
            if index in self._recent:
                self._st_duplicates += 1
                return Verdict(Kind.DUPLICATE, self.epoch, index, 0, deviation)
            self._st_late += 1
            self._st_missing = max(0, self._st_missing - count)  # it fills (part of) a gap counted before
            return Verdict(Kind.LATE, self.epoch, index, 0, deviation)
        self._consecutive_late = 0
        index = self._next + steps
        if steps == 0:
            kind = Kind.NEXT
            self._st_max_abs_deviation_us = max(self._st_max_abs_deviation_us, abs(deviation))
        else:
            kind = Kind.GAP
            self._st_gaps += 1
            self._st_missing += steps
        self._accept(index, stamp, count)
        return Verdict(kind, self.epoch, index, steps, deviation)

    def _accept(self, index: int, stamp: int, count: int) -> None:
        k, s = float(index), float(stamp - self._origin_us)
        # Forget by elapsed source time (≈ index distance × interval), not per batch.  The step is
        # nearly always the batch size: its factor is kept (the same exp of the same argument).
        if self._w:
            step = max(0, index - self._last_k)
            if step != self._lam_step:
                self._lam_step = step
                self._lam = math.exp(-step * self.nominal_us / self.memory_us)
            lam = self._lam
        else:
            lam = 0.0
        w = lam * self._w + 1.0
        dk_old, ds_old = k - self._mk, s - self._ms
        self._mk += dk_old / w
        self._ms += ds_old / w
        # Co-moments: C = λC + (x − x̄_old)(y − ȳ_new), exact for exponential weights.
        self._ckk = lam * self._ckk + dk_old * (k - self._mk)
        self._cks = lam * self._cks + dk_old * (s - self._ms)
        self._w = w
        self._last_k = index
        # The interval: the fit's slope with the prior's weight, kept within max_ppm of nominal.
        slope = (self._cks + self._prior_us * _PRIOR_COMOMENT) / (self._ckk + _PRIOR_COMOMENT)
        self._interval = min(max(slope, self._lo_us), self._hi_us)
        self._next = index + count
        self._recent.append(index)
        self._st_samples += count

    def _recent_clear(self) -> None:
        self._recent.clear()



if TYPE_CHECKING or _clockfast is None:
    _Core = _PyCore
else:
    _clockfast.bind(Kind, Verdict)
    _Core = _clockfast.CounterCore


def compiled() -> bool:
    """Whether ``SampleCounter`` runs on the compiled core (``_clockfast``, built by setup.py)."""
    return _Core is not _PyCore


class _Counter(_CounterState):
    """One source's sample index from its batch stamps (see the module docstring); the per-batch
    arithmetic is its core's (``_PyCore`` or the compiled one)."""

    # The core's methods (mypy's view: the class is built on a core below).

    if TYPE_CHECKING:
        def stamp_us(self, index: float) -> float: ...
        def observe_deviation(self, stamp_us: int, count: int, deviation_us: float) -> Verdict: ...
        def _accept(self, index: int, stamp: int, count: int) -> None: ...
        def _recent_clear(self) -> None: ...

    def __init__(self, interval_us: float, *, max_gap_us: int = DEFAULT_MAX_GAP_US,
                 max_back_us: int = DEFAULT_MAX_BACK_US, max_ppm: float = DEFAULT_MAX_PPM,
                 memory_s: float = DEFAULT_MEMORY_S,
                 max_consecutive_late: int = DEFAULT_MAX_CONSECUTIVE_LATE) -> None:
        super().__init__()
        if not interval_us > 0:
            raise ValueError(f"interval_us must be > 0, got {interval_us}")
        if not max_gap_us > interval_us:
            raise ValueError(f"max_gap_us must exceed the interval, got {max_gap_us}")
        self.nominal_us = float(interval_us)
        self.max_gap_us = int(max_gap_us)
        self.max_back_us = int(max_back_us)
        self.max_rel = max_ppm * 1e-6
        self.memory_us = memory_s * 1e6
        self.max_consecutive_late = int(max_consecutive_late)
        self._lo_us = self.nominal_us * (1.0 - self.max_rel)
        self._hi_us = self.nominal_us * (1.0 + self.max_rel)
        self._interval = self.nominal_us
        for name in ("_st_batches", "_st_samples", "_st_gaps", "_st_missing", "_st_late", "_st_duplicates",
                     "_st_resets"):
            setattr(self, name, 0)
        self._st_max_abs_deviation_us = 0.0
        self.epoch = -1  # no batch yet
        self._prior_us = self.nominal_us
        self._origin_us = 0  # stamp of index 0 in this epoch
        self._next = 0  # index of the next expected sample
        self._consecutive_late = 0
        self._recent_clear()
        self._clear_fit()

    def _clear_fit(self) -> None:
        # Exponentially weighted least squares of s = stamp − origin against k = index.
        self._w = 0.0
        self._mk = 0.0
        self._ms = 0.0
        self._ckk = 0.0
        self._cks = 0.0
        self._last_k = 0
        self._lam_step = -1  # the index step whose forgetting factor _lam is
        self._lam = 0.0

    # -----------------------------------------------------------------------------------------

    @property
    def stats(self) -> CounterStats:
        """The counts so far (a snapshot)."""
        return CounterStats(self._st_batches, self._st_samples, self._st_gaps, self._st_missing, self._st_late,
                            self._st_duplicates, self._st_resets, self._st_max_abs_deviation_us)

    @property
    def missing(self) -> int:
        """``stats.missing`` without the snapshot (read per received batch)."""
        return self._st_missing

    @property
    def synced(self) -> bool:
        return self.epoch >= 0

    @property
    def interval_us(self) -> float:
        """Current estimate of the true sample interval in the source's µs."""
        return self._interval

    @property
    def rate_ppm(self) -> float:
        """How far the source's sample interval is from nominal, in ppm of its own clock."""
        return (self.interval_us / self.nominal_us - 1.0) * 1e6

    @property
    def next_index(self) -> int:
        return self._next

    @property
    def origin_us(self) -> int:
        return self._origin_us

    # -----------------------------------------------------------------------------------------

    def deviation_us(self, stamp_us: int) -> float:
        """Stamp minus the predicted stamp of the next expected sample (0 before the first batch)."""
        return 0.0 if not self.synced else float(int(stamp_us) - self.stamp_us(self._next))

    def would_reset(self, stamp_us: int) -> bool:
        """Would `observe` re-synchronise on this stamp (too far ahead of or behind the grid)?"""
        d = self.deviation_us(stamp_us)
        return self.synced and (d > self.max_gap_us or d < -self.max_back_us)

    def resync(self, stamp_us: int, count: int = 1) -> Verdict:
        """Re-synchronise on this batch whatever its stamp (a jump confirmed by later batches)."""
        if count < 1:
            raise ValueError(f"count must be >= 1, got {count}")
        self._st_batches += 1
        return self._sync(int(stamp_us), count, Kind.RESET, self.deviation_us(stamp_us))

    def observe(self, stamp_us: int, count: int = 1) -> Verdict:
        """Classify one batch of `count` samples whose first sample is stamped `stamp_us`."""
        if count < 1:
            raise ValueError(f"count must be >= 1, got {count}")
        stamp = int(stamp_us)
        if not self.synced:
            self._st_batches += 1
            return self._sync(stamp, count, Kind.FIRST, 0.0)
        return self.observe_deviation(stamp, count, stamp - self.stamp_us(self._next))

    def _sync(self, stamp: int, count: int, kind: Kind, deviation: float) -> Verdict:
        if self.synced:
            self._prior_us = self.interval_us  # the same oscillator after the jump
            self._st_resets += 1
        self.epoch += 1
        self._origin_us = stamp
        self._next = 0
        self._consecutive_late = 0
        self._recent_clear()
        self._clear_fit()
        self._accept(0, stamp, count)
        return Verdict(kind, self.epoch, 0, 0, deviation)


# A counter on either core (what a caller may pass where one is taken).
AnySampleCounter = _Counter


class PySampleCounter(_Counter, _PyCore):
    """``SampleCounter`` on the Python core (the reference the compiled core is tested against)."""


class SampleCounter(_Counter, _Core):
    """One source's sample index from its batch stamps (see the module docstring), on the compiled
    core where it was built."""
