"""The two clocks on the live path: each source's samples counted on its own grid, the array's
samples put into the flight controller's time base (docs/design.md §7.5).

The grid resampler works in *grid time*: the array's samples counted by ``SampleCounter``
(k = 0, 1, 2 … of the board's current epoch) at exactly the nominal interval,
``g = base + k · interval`` (integer µs), so stamp jitter, µs rounding and crystal drift never
look like gaps.  ``base`` starts at the flight controller's time of the first sample and, after
a board reboot, continues the grid by the number of samples the flight controller's clock says
were missed, so a reboot is a gap (bridged on the gyro, the estimate kept), not a restart.

The gyro, stamped in the flight controller's clock, enters grid time through the composed clock
maps (``TimeBase.fc_to_array_index``); the grid's samples leave it in flight-controller time
(``TimeBase.array_to_fc_us``), which is what every output is stamped with.  The maps are fitted
once per advance (not per message).

Without a board of its own (stock hardware: the accelerometer channels are flight-controller
IMU messages) both streams share one clock and grid time is flight-controller time.
"""

from __future__ import annotations

from types import ModuleType
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from companion.estimator.delay import DelayEstimate, DelayTracker
from companion.estimator.geometry import ArrayModel
from companion.ingest import grid as grid_module
from companion.ingest.grid import GridBlock
from companion.records import mutable_record
from companion.timing.clockmap import ClockMap
from companion.timing.counter import DEFAULT_MAX_PPM, Kind, PySampleCounter, SampleCounter, Verdict
from companion.timing.median import median
from companion.timing.timebase import AnySourceClock, PySourceClock, SourceClock, TimeBase, status_text
from companion.timing.timesync import RoundTrip

_clockfast: ModuleType | None
try:
    from companion.timing import _clockfast
except ImportError:  # built without a C compiler (setup.py: optional)
    _clockfast = None

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]


# Batches whose grid → FC map is kept (8 s at 500 batches/s: pending grid samples are younger).
_PIECES = 4096
# The pieces are kept in buffers of this many, the newest _PIECES of them contiguous and oldest
# first (a view, where a ring would be copied into order on every conversion); when the buffers
# are full the newest are moved to their start.
_PIECE_BUFFER = 2 * _PIECES
# Gyro stamps observed before the flight controller's sample grid is set (learnt_interval_us).
_LEARN_GYRO_SAMPLES = 64
# The lag (in stamps) of the differences whose median is the learnt interval.
_LEARN_LAG = 8
# How far the FC's counter may move its interval from the learnt one (ppm): the learning's own
# uncertainty (within 1 % under ±30 % jitter, tests/test_gyro_interval_learning.py) on top of any
# oscillator's; the counter's fit then finds the interval itself.
_LEARNT_MAX_PPM = 20_000.0


@mutable_record
class ClockCounters:
    array_batches_late: int = 0  # batches behind the grid (may still fill a gap)
    array_batches_duplicate: int = 0  # dropped
    array_missing: int = 0  # samples the counter found missing (gaps), net of late fills
    array_reboots: int = 0
    fc_reboots: int = 0
    unmapped_samples: int = 0  # arrived before both clocks had a map (start-up)
    # Refused by the source's clock model and never confirmed as a jump (dropped): gyro messages,
    # ACCEL_ARRAY batches.
    fc_implausible: int = 0
    array_implausible: int = 0


def learnt_interval_us(stamps: list[int]) -> float:
    """A stream's sample interval (µs) from its first stamps: the median of the differences
    _LEARN_LAG stamps apart, over the stamps that go forward, divided by the lag.

    Only forward stamps count: a duplicated packet (two links to one vehicle, a router forwarding
    twice) or a reordered one says nothing of the interval.  One step carries the jitter of two
    stamps; a difference over L steps carries the same jitter over L intervals, so its median is
    L times as precise (the median of single steps of 16 stamps was up to 8 % off under ±30 %
    jitter, and the counter's grid could not follow).  A lost packet lengthens the L differences
    across it by one interval: the median ignores them while they are a minority."""
    kept: list[int] = []
    for stamp in stamps:
        if not kept or stamp > kept[-1]:
            kept.append(int(stamp))
    if len(kept) < 2:
        return 1000.0
    t = np.asarray(kept, dtype=np.float64)
    lag = min(_LEARN_LAG, max(1, (t.shape[0] - 1) // 4))
    d = t[lag:] - t[:-lag]
    interval = median(d) / lag
    # Without the differences that span a lost packet (lag + 1 intervals, where jitter leaves the
    # others within ±0.6 of one interval of lag): the median of the rest is unbiased again.
    clean = d[d < (lag + 0.5) * interval]
    if clean.shape[0] >= max(2, d.shape[0] // 2):
        interval = median(clean) / lag
    return max(float(interval), 1.0)


def _source_clock(interval_us: float, *, compiled: bool = True, clock: ClockMap | None = None,
                  max_ppm: float = DEFAULT_MAX_PPM) -> AnySourceClock:
    """A source clock on the compiled cores, or (compiled=False: PyClockModel's) on the Python ones."""
    if not compiled:
        return PySourceClock(interval_us, counter=PySampleCounter(interval_us, max_ppm=max_ppm),
                             clock=clock if clock is not None else ClockMap(compiled=False))
    return SourceClock(interval_us, counter=SampleCounter(interval_us, max_ppm=max_ppm), clock=clock)


def _learnt_clock(stamps: list[int], clock: ClockMap, *, compiled: bool = True) -> AnySourceClock:
    """The source clock of a stream whose interval is learnt from `stamps`: its counter may move
    the interval by the learning's uncertainty (_LEARNT_MAX_PPM)."""
    return _source_clock(learnt_interval_us(stamps), compiled=compiled, clock=clock, max_ppm=_LEARNT_MAX_PPM)


class StampGate:
    """Plausibility of one stream's stamps where no clock model is kept for it (stock hardware:
    the flight controller's IMU messages, gyro and accelerometer channels on its one clock): a
    ``SourceClock`` of its own, on the sample interval learnt from its first stamps, refusing what
    that refuses (a stamp ahead of its arrival, an unconfirmed jump)."""

    def __init__(self) -> None:
        self._learning: list[tuple[int, float]] | None = []
        self._clock = ClockMap()
        self.source: AnySourceClock | None = None

    @property
    def implausible(self) -> int:
        return 0 if self.source is None else self.source.implausible

    def admit(self, t_us: int, local_us: float) -> bool:
        """Is this sample's stamp plausible (False: drop the sample)?"""
        if self._learning is not None:
            self._learning.append((t_us, local_us))
            self._clock.add_arrival(float(t_us), local_us)
            if len(self._learning) < _LEARN_GYRO_SAMPLES:
                return True
            self.source = _learnt_clock([t for t, _ in self._learning], self._clock)
            learnt, self._learning = self._learning, None
            v: Verdict | None = None
            for t, local in learnt:
                v = self.source.on_batch(t, 1, local)
            return v is None or v.kind is not Kind.IMPLAUSIBLE
        assert self.source is not None
        return self.source.on_batch(t_us, 1, local_us).kind is not Kind.IMPLAUSIBLE


class _PyModel:
    """The clock model's per-message entries: what ``_clockfast.ModelCore`` does compiled for the
    usual message, here the Python forms for every one."""

    __slots__ = ("_base_us", "_delay_switch", "_epoch", "_fc_learning", "_last_gyro_fc", "_last_gyro_grid",
                 "_newest", "_piece_fc", "_piece_g0", "_piece_hi", "_piece_lo", "_piece_slope", "array",
                 "array_interval_us", "fc", "timebase")

    def _on_gyro(self, t_fc_us: int, local_us: float) -> Verdict | None:
        raise NotImplementedError  # ClockModel's

    def _gyro_grid_us(self, t_fc_us: int) -> int | None:
        raise NotImplementedError  # ClockModel's

    def _on_array_batch(self, stamp_us: int, count: int, local_us: float) -> int | None:
        raise NotImplementedError  # ClockModel's

    def on_gyro(self, t_fc_us: int, local_us: float) -> Verdict | None:
        """The FC's verdict on one gyro sample (None while its interval is being learnt)."""
        return self._on_gyro(t_fc_us, local_us)

    def gyro_grid_us(self, t_fc_us: int) -> int | None:
        """Grid time of one gyro sample, with the maps as they are on its arrival (so a replay of
        the same messages puts it at the same grid time); None before both clocks are mapped."""
        return self._gyro_grid_us(t_fc_us)

    def on_array_batch(self, stamp_us: int, count: int, local_us: float) -> int | None:
        """Grid time of the batch's first sample, or None when the batch is to be dropped."""
        return self._on_array_batch(stamp_us, count, local_us)


if TYPE_CHECKING or _clockfast is None:  # noqa: SIM108  (an alias mypy can take as a base class)
    _ModelCore = _PyModel
else:
    _ModelCore = _clockfast.ModelCore


class _Model:
    """Per-source counters and clock maps, and the conversions between grid and FC time; the
    per-message entries are its core's (``_PyModel`` or the compiled one)."""

    fc: AnySourceClock
    array: AnySourceClock
    timebase: TimeBase
    array_interval_us: int
    _fc_learning: list[tuple[int, float]] | None
    _epoch: int | None
    _base_us: int | None
    _piece_g0: IntArray
    _piece_fc: Array
    _piece_slope: Array
    _piece_lo: int
    _piece_hi: int
    _newest: tuple[int, float] | None
    _delay_switch: tuple[float, float] | None
    _last_gyro_grid: int | None
    _last_gyro_fc: int

    if TYPE_CHECKING:
        def on_gyro(self, t_fc_us: int, local_us: float) -> Verdict | None: ...
        def gyro_grid_us(self, t_fc_us: int) -> int | None: ...
        def on_array_batch(self, stamp_us: int, count: int, local_us: float) -> int | None: ...

    _compiled = True  # the sources on the compiled cores (PyClockModel: on the Python ones)

    def __init__(self, array_interval_us: int, array_delay_s: float) -> None:
        self.array_interval_us = int(array_interval_us)
        # The flight controller's clock; its sample grid is the gyro's own rate, learnt from the
        # first stamps (autopilots stream HIGHRES_IMU at whatever rate they were asked).
        self.fc = _source_clock(1000.0, compiled=self._compiled)
        self._fc_learning: list[tuple[int, float]] | None = []
        self.array = _source_clock(float(array_interval_us), compiled=self._compiled)
        self.timebase = TimeBase(self.fc, self.array, array_delay_us=array_delay_s * 1e6)
        self._counters = ClockCounters()
        self._epoch: int | None = None
        self._base_us: int | None = None  # grid time of sample 0 of the current epoch
        # Grid → FC map per received batch (grid time of its first sample, its FC time, FC µs per
        # grid µs), the newest few seconds; the newest sample's pair places a reboot's new epoch.
        self._piece_g0 = np.zeros(_PIECE_BUFFER, dtype=np.int64)  # grid µs of the batch's first sample
        self._piece_fc = np.zeros(_PIECE_BUFFER)  # its FC µs
        self._piece_slope = np.zeros(_PIECE_BUFFER)  # FC µs per grid µs
        self._piece_lo = 0  # the pieces kept: [lo, hi) of the buffers
        self._piece_hi = 0
        self._newest: tuple[int, float] | None = None
        self._conv_fc_us: float | None = None  # FC time of the newest converted grid sample
        self._delay_switch: tuple[float, float] | None = None  # (from FC µs, added delay µs)
        self._last_gyro_grid: int | None = None
        self._last_gyro_fc = 0

    # -----------------------------------------------------------------------------------------
    # Per message

    @property
    def counters(self) -> ClockCounters:
        """The counts, those the sources keep (reboots, refusals, missing) read at this moment."""
        c = self._counters
        c.array_missing = self.array.counter.missing
        c.array_reboots = self.array.reboots
        c.array_implausible = self.array.implausible
        c.fc_reboots = self.fc.reboots
        c.fc_implausible = self.fc.implausible
        return c

    def _on_gyro(self, t_fc_us: int, local_us: float) -> Verdict | None:
        """``on_gyro`` in Python (every sample where the compiled core was not built, the unusual
        ones where it was)."""
        if self._fc_learning is not None:
            self._fc_learning.append((t_fc_us, local_us))
            self.fc.clock.add_arrival(float(t_fc_us), local_us)  # mapped from the first stamp
            if len(self._fc_learning) < _LEARN_GYRO_SAMPLES:
                return None
            self.fc = _learnt_clock([t for t, _ in self._fc_learning], self.fc.clock, compiled=self._compiled)
            self.timebase.fc = self.fc
            learnt, self._fc_learning = self._fc_learning, None
            v: Verdict | None = None
            for t, local in learnt:
                v = self.fc.on_batch(t, 1, local)
            return v
        return self.fc.on_batch(t_fc_us, 1, local_us)

    @property
    def gyro_missing(self) -> int:
        """Gyro samples the flight controller's counter found missing."""
        return 0 if self._fc_learning is not None else int(self.fc.counter.missing)

    def on_round_trip(self, rt: RoundTrip) -> None:
        self.fc.on_round_trip(rt)

    def _on_array_batch(self, stamp_us: int, count: int, local_us: float) -> int | None:
        """``on_array_batch`` in Python."""
        return self._array_verdict(self.array.on_batch(stamp_us, count, local_us), count)

    def _array_verdict(self, v: Verdict, count: int) -> int | None:
        """What the array's verdict on a batch makes of it: its grid time, or None (dropped)."""
        c = self._counters
        if v.kind is Kind.DUPLICATE:
            c.array_batches_duplicate += 1
            return None
        if v.kind is Kind.IMPLAUSIBLE:
            return None  # refused by the array's clock model (counted there)
        if v.kind is Kind.LATE:
            c.array_batches_late += 1
        if v.epoch != self._epoch:
            base = self._new_epoch_base()
            if base is None:
                c.unmapped_samples += count
                return None
            self._epoch, self._base_us = v.epoch, base
        assert self._base_us is not None
        g0 = self._base_us + v.index * self.array_interval_us
        self._add_piece(g0, v.index, count)
        return g0

    def _add_piece(self, g0: int, index: int, count: int) -> None:
        """The grid → FC map over this batch, from the clock maps as they are on its arrival: the
        same messages give the same stamps whenever they are converted."""
        span = self.timebase.array_span_to_fc_us(float(index), float(index + count))
        if span is None:
            return
        start, end = span
        slope = (end - start) / (count * self.array_interval_us)
        hi = self._piece_hi
        if hi == _PIECE_BUFFER:
            keep = _PIECES - 1
            for buf in (self._piece_g0, self._piece_fc, self._piece_slope):
                buf[:keep] = buf[hi - keep:hi]
            self._piece_lo, hi = 0, keep
        self._piece_g0[hi] = g0
        self._piece_fc[hi] = start
        self._piece_slope[hi] = slope
        self._piece_hi = hi = hi + 1
        if hi - self._piece_lo > _PIECES:
            self._piece_lo = hi - _PIECES
        self._newest = (g0 + (count - 1) * self.array_interval_us, start + (count - 1) *
                        self.array_interval_us * slope)

    def _new_epoch_base(self) -> int | None:
        """Grid time of sample 0 of the board's new epoch: its FC time, snapped to the old grid."""
        t0 = self.timebase.array_to_fc_us(0.0)
        if t0 is None:
            return None
        t0_fc = float(t0)
        if self._newest is None:
            return round(t0_fc)
        g_last, t_last = self._newest
        missed = round((t0_fc - t_last) / self.array_interval_us)
        return g_last + max(1, missed) * self.array_interval_us

    # -----------------------------------------------------------------------------------------
    # Per advance (vectorised, one fit of each map)

    def _gyro_grid_us(self, t_fc_us: int) -> int | None:
        """``gyro_grid_us`` in Python."""
        if self._base_us is None:
            return None
        switch = self._delay_switch
        if switch is not None and t_fc_us >= switch[0]:
            self.timebase.array_delay_us += switch[1]
            self._delay_switch = None
        k = self.timebase.fc_us_to_array_index(float(t_fc_us))
        if k is None:
            return None
        g = round(self._base_us + k * self.array_interval_us)
        # Never behind the previous gyro sample (a refit of the maps may move the grid by µs):
        # the resampler has then interpolated every grid sample it emitted from gyro samples no
        # later arrival can come before, so the same messages give the same grid samples however
        # often they are taken (the live loop and a replay of its recording).
        if self._last_gyro_grid is not None and g <= self._last_gyro_grid and t_fc_us > self._last_gyro_fc:
            g = self._last_gyro_grid + 1
        self._last_gyro_grid, self._last_gyro_fc = g, t_fc_us
        return g

    def schedule_delay(self, from_fc_us: float, delta_s: float) -> None:
        """Move the array's residual delay by `delta_s` for the gyro samples from FC time
        `from_fc_us` on (a time in the data, not the moment of the decision: deterministic)."""
        self._delay_switch = (from_fc_us, delta_s * 1e6)

    def grid_to_fc_us(self, t_grid_us: IntArray) -> IntArray:
        """FC time of grid samples: each by the map of the batch it came in (bridged samples by the
        batch before them); the identity before any map."""
        lo, hi = self._piece_lo, self._piece_hi
        if hi == lo or t_grid_us.size == 0:
            return t_grid_us
        fast = grid_module._fast  # the same map compiled (_gridfast.map_pieces), where built
        if fast is not None and t_grid_us.dtype == np.int64 and t_grid_us.flags.c_contiguous:
            out = np.empty(t_grid_us.shape[0], dtype=np.int64)
            last = fast.map_pieces(t_grid_us, self._piece_g0[lo:hi], self._piece_fc[lo:hi],
                                   self._piece_slope[lo:hi], out)
            if last is not None:
                self._conv_fc_us = last
                return out
        g0 = self._piece_g0[lo:hi]  # oldest first
        i = g0.searchsorted(t_grid_us, side="right") - 1
        np.maximum(i, 0, out=i)
        t0 = self._piece_fc[lo:hi][i]
        slope = self._piece_slope[lo:hi][i]
        g0_i = g0[i]
        self._conv_fc_us = float(t0[-1] + (t_grid_us[-1] - g0_i[-1]) * slope[-1])
        return np.rint(t0 + (t_grid_us - g0_i) * slope).astype(np.int64)  # np.round(·) without its wrapper

    # -----------------------------------------------------------------------------------------

    def summary(self) -> dict[str, Any]:
        rel = self.timebase.relation()
        at = self._conv_fc_us
        out: dict[str, Any] = {
            "array_offset_ms": None if rel is None else round(rel.offset_us * 1e-3, 4),
            # Array clock minus FC clock at the newest converted sample (FC µs `at_fc_us`).
            "at_fc_us": at,
            "array_offset_at_ms": None if rel is None or at is None else round(rel.offset_at_fc_us(at) * 1e-3, 4),
            "array_drift_ppm": None if rel is None else round(rel.drift_ppm, 3),
            "array_map_std_us": None if rel is None else round(rel.std_us, 2),
            "fc": self.fc.summary(), "array": self.array.summary(),
        }
        counters = self.counters
        out.update({k: getattr(counters, k) for k in counters.__dataclass_fields__})
        return out

    def status_line(self) -> str:
        f = self.fc.fit()
        return status_text("array", self.timebase.relation(), None if f is None else f.source.value)


class PyClockModel(_Model, _PyModel):
    """``ClockModel`` on the Python cores, its sources' too (the reference the compiled one is
    tested against)."""

    _compiled = False


class ClockModel(_Model, _ModelCore):
    """Per-source counters and clock maps (see ``_Model``), on the compiled core where it was built."""


# The residual delay is compensated once it is known this well (s), if it is at least this large.
# On a layout that needs ω̇ a 0.1 ms timing error is already a rate error of ω̇·δt ≈ 5e-4 rad/s
# in an aggressive manoeuvre (5 rad/s²), more than the bias accuracy; in gentle motion the
# estimate's own error is 0.1-0.2 ms (estimator/delay.py), so smaller steps would chase it.
_DELAY_APPLY_STD_S = 2.0e-4
_DELAY_APPLY_MIN_S = 1.0e-4
# ... and only when it stands this many σ clear of zero (noise is not chased: it is evaluated
# every 2 s, and at 2.5 σ one noisy estimate in a minute of gentle motion was moved in).
_DELAY_APPLY_SIGMAS = 3.5
# A large delay is moved in early, while its estimate is still coarse (σ up to this), when it
# stands this many σ clear of zero: the filter converges in the first seconds, and a 3 ms
# timing error left there until the estimate is fine costs a fifth more final attitude error;
# the fine estimate then takes out the rest.
_DELAY_COARSE_STD_S = 1.0e-3
_DELAY_COARSE_SIGMAS = 8.0
# How much data an estimate uses before it may be applied, and how often it is evaluated (s).
_DELAY_MIN_SPAN_S = 4.0
_DELAY_EVERY_S = 2.0
# A decided compensation applies to the gyro from this long after the sample it was decided at:
# later than any gyro sample already routed, which leads the decision by up to what one advance
# took in (a tick's drain live, 100 messages in a replay; a stall of the loop makes it longer:
# at 0.5 s a 0.7 s stall made the live grid differ from its replay's; every second of it is a second
# more of an uncompensated delay).
_DELAY_SWITCH_AFTER_S = 1.0


class DelayCompensation:
    """Estimates the array's residual delay against the gyro on the grid samples and, once it is
    known, moves the time base by it (docs/design.md §7.5): a constant transport or filter delay
    inside either device becomes a rate error ≈ ω̇·δt otherwise."""

    def __init__(self, model: ArrayModel, dt_s: float) -> None:
        self.tracker = DelayTracker(model, dt_s, memory_s=60.0)
        self.dt_s = dt_s
        self.last: DelayEstimate | None = None
        self.applied_s = 0.0  # total moved into the time base
        self._since_eval = 0
        self._span = 0
        self._every = max(1, round(_DELAY_EVERY_S / dt_s))  # samples between evaluations
        # The tracker is pushed in pieces of fixed sample counts (an eighth of the evaluation
        # interval): its per-push cost is mostly fixed, and fixed pieces make the live loop and a
        # replay of its recording push (and so round) alike.
        self._piece = max(1, self._every // 8)
        self._held_w: list[Array] = []
        self._held_a: list[Array] = []

    def update(self, blocks: list[GridBlock], clock: ClockModel) -> float | None:
        """Push the new grid samples; returns the delay decided on (s), if any.

        The estimate is evaluated at fixed sample counts and a decision applies to the gyro from
        a fixed time after the sample it was made at, so the live loop and a replay of its
        recording (which push in other pieces) decide the same thing at the same sample."""
        decided: float | None = None
        for b in blocks:
            if b.restart:
                self._drop_held()
                self.tracker.reset()
                self._span = 0
            n = b.t_us.shape[0]
            i = 0
            while i < n:
                # Up to the next piece boundary (every evaluation point is one).
                take = min(n - i, self._piece - self._since_eval % self._piece)
                self._held_w.append(b.gyro_rad_s[i:i + take])
                self._held_a.append(b.accel_m_s2[i:i + take])
                self._since_eval += take
                self._span += take
                i += take
                if self._since_eval % self._piece == 0:
                    self._push_held()
                if self._since_eval == self._every:
                    self._since_eval = 0
                    d = self._evaluate(clock, float(b.t_us[i - 1]))
                    decided = d if d is not None else decided
        return decided

    def _push_held(self) -> None:
        if self._held_w:
            self.tracker.push(np.concatenate(self._held_w), np.concatenate(self._held_a))
        self._drop_held()

    def _drop_held(self) -> None:
        self._held_w.clear()
        self._held_a.clear()

    def _evaluate(self, clock: ClockModel, t_fc_us: float) -> float | None:
        est = self.tracker.estimate()
        if est is None:
            return None
        self.last = est
        d, sd = abs(est.delay_s), est.std_s
        fine = sd < _DELAY_APPLY_STD_S and d >= max(_DELAY_APPLY_MIN_S, _DELAY_APPLY_SIGMAS * sd)
        coarse = sd < _DELAY_COARSE_STD_S and d >= _DELAY_COARSE_SIGMAS * sd
        if self._span * self.dt_s >= _DELAY_MIN_SPAN_S and not est.at_limit and (fine or coarse):
            clock.schedule_delay(t_fc_us + _DELAY_SWITCH_AFTER_S * 1e6, est.delay_s)
            self.applied_s += est.delay_s
            self.tracker.reset()
            self._span = 0
            return est.delay_s
        return None

    def summary(self) -> dict[str, Any]:
        e = self.last
        return {"delay_estimate_ms": None if e is None else round(e.delay_s * 1e3, 4),
                "delay_estimate_std_ms": None if e is None else round(e.std_s * 1e3, 4),
                "delay_compensated_ms": round(self.applied_s * 1e3, 4)}
