"""One time base for the filter: each source's counter and clock map, and the array's samples
in the flight controller's time base.

Per source (``SourceClock``): every received batch goes through the ``SampleCounter`` (which
sample index it starts with, or a gap, a late batch, a reset) and its newest sample's fitted
stamp with the arrival time into the ``ClockMap``.  When the counter re-synchronises, the map
decides whether the source's clock really jumped (a reboot: the map restarts, keeping the
oscillator's rate) or the source only fell silent for long (the map stays).

``TimeBase`` composes the two maps through the local monotonic clock: array sample k of the
current epoch → array stamp (fitted) → local µs → flight-controller µs, minus the configured
residual delay of the array.  Outputs stamped with these times are in the flight controller's
time base.

Per received message (local = the service's monotonic clock, µs, at reception):

    v = fc.on_batch(imu.t_us, 1, local)                  # HIGHRES_IMU: v.index = FC sample index
    v = array.on_batch(batch.t_us, batch.count, local)   # ACCEL_ARRAY: v.index = first sample's
    fc.on_round_trip(rt)                                 # a TIMESYNC answer from the FC
    t_fc = timebase.array_to_fc_us(v.index + np.arange(batch.count))   # FC µs of each sample

(v.kind tells NEXT / GAP (v.missing) / LATE / DUPLICATE / RESET (v.epoch: a new grid) /
IMPLAUSIBLE (refused by the clock model: the batch is to be dropped).)
"""

from __future__ import annotations

from types import ModuleType
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from companion.records import mutable_record, record
from companion.timing.clockmap import ClockFit, ClockMap
from companion.timing.counter import AnySampleCounter, Kind, SampleCounter, Verdict
from companion.timing.timesync import RoundTrip

_clockfast: ModuleType | None
try:
    from companion.timing import _clockfast
except ImportError:  # built without a C compiler (setup.py: optional)
    _clockfast = None

Array = NDArray[np.float64]


# Plausibility of a stamp against the source's clock map (µs).  A sample cannot arrive before it
# was taken: a stamp the map puts this much after its own arrival is refused (the map's lower
# envelope already holds the minimum one-way delay, so a genuine arrival is never early by more
# than the map's µs-level error).
DEFAULT_MAX_AHEAD_US = 50_000
# A jump (a stamp beyond the counter's gap/back bounds that the map does not explain) is believed
# once this many batches of it are followed by one more that continues them; until then they are
# refused.
DEFAULT_CONFIRM_BATCHES = 2
# A confirming batch may be ahead of the candidate's continuation by the wall time since it plus
# this (µs): losses between them are allowed, a stamp racing ahead of time is not.
_CONFIRM_SLACK_US = 50_000
# Stamps ahead of their arrival that continue the counter's own grid, batch after batch with no
# accepted batch between them, for this long (µs of arrival time) mean the map is stale (the link's
# delay dropped after a spell of a larger one), not the stamps: the map is learned again from
# them.  Short enough that the samples refused meanwhile are bridged on the grid
# (service.max_gap_fill_s, 20 ms); an interleaved forger never gets there (any genuine batch
# accepted in between ends the run).
DEFAULT_RELEARN_SPAN_US = 10_000


# Verdict.accepted's kinds (a tuple: its membership test compares by identity first; an enum's
# hash is a Python call).
_ACCEPTED = tuple(k for k in Kind if Verdict(k, 0, 0, 0, 0.0).accepted)


@mutable_record
class _Candidate:
    """Batches held until later ones confirm them (a jump, or a stale map): the batches, and where
    their continuation is expected."""

    held: list[tuple[int, int, float]]  # (first stamp, count, arrival) of each batch held
    next_stamp_us: float  # stamp of the sample after its newest one (source µs)
    local_us: float  # arrival of its newest batch

    def add(self, stamp_us: int, count: int, local_arrival_us: float, interval_us: float) -> None:
        self.held.append((stamp_us, count, local_arrival_us))
        self.next_stamp_us = stamp_us + count * interval_us
        self.local_us = local_arrival_us

    def continued_by(self, stamp_us: int, local_arrival_us: float, interval_us: float) -> bool:
        """Does a batch stamped `stamp_us` continue the held ones?  Losses between them are
        allowed (as far ahead as the wall time since, plus _CONFIRM_SLACK_US), racing ahead is not."""
        ahead = stamp_us - self.next_stamp_us
        elapsed = max(0.0, local_arrival_us - self.local_us)
        return -0.5 * interval_us <= ahead <= elapsed + _CONFIRM_SLACK_US


class _PySource:
    """The per-batch entry of a source clock: what ``_clockfast.SourceCore`` does compiled for
    the usual batch (synchronised, plausible, within the counter's bounds, nothing held), here
    the Python form for every batch."""

    __slots__ = ("_ahead_run", "_candidate", "clock", "counter", "max_ahead_us")

    def _on_batch(self, stamp_us: int, count: int, local_arrival_us: float) -> Verdict:
        raise NotImplementedError  # SourceClock's

    def on_batch(self, stamp_us: int, count: int, local_arrival_us: float) -> Verdict:
        """A received batch of `count` samples, first stamped `stamp_us`, arrived now."""
        return self._on_batch(stamp_us, count, local_arrival_us)


if TYPE_CHECKING or _clockfast is None:  # noqa: SIM108  (an alias mypy can take as a base class)
    _SourceCore = _PySource
else:
    _SourceCore = _clockfast.SourceCore


class _Source:
    """A source's sample counter and clock map, fed one batch at a time.

    Every batch is first checked against the source's clock model.  Refused (``IMPLAUSIBLE``;
    neither the counter nor the map sees it):

    * a stamp that the map puts more than ``max_ahead_us`` after the batch's own arrival (a
      sample from the future: a forged or corrupted stamp, never a late packet), counted in
      ``implausible``;
    * a jump beyond the counter's bounds that the map does not explain as a silence (a reboot,
      or a stamp far in the past), held until ``confirm_batches`` further batches continue it:
      then the counter re-synchronises on the first held batch (the held ones are not delivered:
      the grid bridges them as lost) and the map restarts (a reboot).  A batch that continues the old grid in
      the meantime drops the candidate, and its batches are counted in ``implausible``.

    Stamps ahead of their arrival that still continue the counter's grid, with nothing accepted in
    between, for ``relearn_span_us`` of arrivals, are the map's fault (the link's delay dropped
    after a spell of a larger one, which the map's lower envelope had followed): the map restarts
    from them (``relearned``), keeping its rate, and the counter carries on (the refused samples
    are a gap the grid bridges).

    A genuine reboot so loses its first ``confirm_batches`` batches (a few ms, bridged like any
    loss); a stray or forged stamp loses nothing of the real stream.
    """

    def __init__(self, interval_us: float, *, counter: AnySampleCounter | None = None,
                 clock: ClockMap | None = None, max_ahead_us: float = DEFAULT_MAX_AHEAD_US,
                 confirm_batches: int = DEFAULT_CONFIRM_BATCHES,
                 relearn_span_us: float = DEFAULT_RELEARN_SPAN_US) -> None:
        self.counter = counter if counter is not None else SampleCounter(interval_us)
        self.clock = clock if clock is not None else ClockMap()
        self.max_ahead_us = float(max_ahead_us)
        self.confirm_batches = int(confirm_batches)
        self.reboots = 0  # resets whose arrival disagreed with the map (the clock jumped)
        self.silences = 0  # resets after a long silence with the clock unchanged
        self.implausible = 0  # batches refused by the clock model and not confirmed (stray stamps)
        self.relearned = 0  # map restarts from stamps ahead of their arrival on the counter's grid
        self.relearn_span_us = float(relearn_span_us)
        self._candidate: _Candidate | None = None
        self._ahead_run: _Candidate | None = None  # batches ahead of arrival on the counter's grid

    @property
    def holding(self) -> int:
        """Batches held as a candidate jump right now (refused unless later ones confirm them)."""
        return 0 if self._candidate is None else len(self._candidate.held)

    def _refused(self, stamp_us: int) -> Verdict:
        c = self.counter
        return Verdict(Kind.IMPLAUSIBLE, c.epoch, c.next_index, 0, c.deviation_us(stamp_us))

    def _drop_candidate(self) -> None:
        if self._candidate is not None:
            self.implausible += len(self._candidate.held)
            self._candidate = None

    def _continues_candidate(self, stamp_us: int, local_arrival_us: float) -> bool:
        cand = self._candidate
        return cand is not None and cand.continued_by(stamp_us, local_arrival_us, self.counter.interval_us)

    def _hold(self, stamp_us: int, count: int, local_arrival_us: float) -> Verdict | None:
        """A batch of a jump: held (None: refused for now), or the jump confirmed (its verdict)."""
        interval = self.counter.interval_us
        if not self._continues_candidate(stamp_us, local_arrival_us):
            self._drop_candidate()  # a different jump: the one held was a stray stamp
            self._candidate = _Candidate([], 0.0, 0.0)
        cand = self._candidate
        assert cand is not None
        if len(cand.held) < self.confirm_batches:
            cand.add(stamp_us, count, local_arrival_us, interval)
            return None
        # Confirmed: the source's clock did jump (a reboot).  Restart on the first held batch;
        # the held batches are not delivered (a gap), the map learns from their arrivals.
        self._candidate = None
        self.reboots += 1
        self.clock.reset(keep_rate=True)
        first, first_count, first_local = cand.held[0]
        v = self.counter.resync(first, first_count)
        self.clock.add_arrival(self.counter.stamp_us(first_count - 1), first_local)
        for stamp, n, local in cand.held[1:]:
            h = self.counter.observe(stamp, n)
            self.clock.add_arrival(self.counter.stamp_us(h.index + n - 1), local)
        v = self.counter.observe(stamp_us, count)
        self.clock.add_arrival(self.counter.stamp_us(v.index + count - 1), local_arrival_us)
        return v

    def _map_is_stale(self, stamp_us: int, count: int, local_arrival_us: float) -> bool:
        """A batch ahead of its arrival: True once it completes a run that shows the map stale
        (then the map has restarted from the run); False: refused."""
        c = self.counter
        run = self._ahead_run
        if run is None or not run.continued_by(stamp_us, local_arrival_us, c.interval_us):
            deviation = float(int(stamp_us) - c.stamp_us(c.next_index))
            # Past the counter's next stamp by as much as the counter itself takes as a gap: the
            # batches between (sent before the delay dropped, arriving after the newer ones) may
            # have been accepted meanwhile, or refused as ahead too.
            if not -0.5 * c.interval_us <= deviation <= c.max_gap_us:
                self._ahead_run = None  # off the grid too: a stray or forged stamp
                return False
            run = self._ahead_run = _Candidate([], 0.0, 0.0)
        run.add(stamp_us, count, local_arrival_us, c.interval_us)
        if (len(run.held) <= self.confirm_batches
                or local_arrival_us - run.held[0][2] < self.relearn_span_us):
            return False
        # The stream went on on its grid while the map put it in the future: re-learn the map.
        self._ahead_run = None
        self.relearned += 1
        self.implausible -= len(run.held) - 1  # genuine after all (this batch was not counted)
        self.clock.reset(keep_rate=True)
        for stamp, n, local in run.held[:-1]:
            self.clock.add_arrival(stamp + (n - 1) * c.interval_us, local)
        return True

    counter: AnySampleCounter
    clock: ClockMap
    _candidate: _Candidate | None
    _ahead_run: _Candidate | None
    max_ahead_us: float

    if TYPE_CHECKING:
        def on_batch(self, stamp_us: int, count: int, local_arrival_us: float) -> Verdict: ...

    def _on_batch(self, stamp_us: int, count: int, local_arrival_us: float) -> Verdict:
        """``on_batch`` in Python (every batch where the compiled core was not built, the unusual
        ones where it was)."""
        # Called for every received message, so the checks are written out here rather than
        # called.  First: how far after its arrival the map puts the newest stamp (µs; ≤ 0 for any
        # genuine sample), by the map as last fitted: checking a stamp must not move the map (a
        # refit in the fast start would change which arrival wins its window).
        c = self.counter
        newest_raw = stamp_us + (count - 1) * c.interval_us
        if c.synced:
            f = self.clock.fitted()
            if (f is not None
                    and f.local_c_us + f.rate * (float(newest_raw) - f.source_c_us) - local_arrival_us
                    > self.max_ahead_us
                    and not self._map_is_stale(stamp_us, count, local_arrival_us)):
                self.implausible += 1
                return self._refused(stamp_us)
            # c.would_reset(stamp_us), its deviation kept for c.observe.
            deviation = float(int(stamp_us) - c.stamp_us(c.next_index))
            if ((deviation > c.max_gap_us or deviation < -c.max_back_us)
                    and not self.clock.consistent(newest_raw, local_arrival_us)):
                confirmed = self._hold(stamp_us, count, local_arrival_us)
                return self._refused(stamp_us) if confirmed is None else confirmed
            v = c.observe_deviation(stamp_us, count, deviation)
        else:
            v = c.observe(stamp_us, count)
        if v.kind is Kind.RESET:
            if self.clock.consistent(newest_raw, local_arrival_us):
                self.silences += 1
            else:
                self.reboots += 1
                self.clock.reset(keep_rate=True)
        if v.kind in _ACCEPTED:
            if self._candidate is not None:
                self._drop_candidate()  # the stream went on on its grid: the jump was a stray stamp
            self._ahead_run = None  # the map explains the stream: the batches ahead were stray
        # Late and duplicate batches are valid clock observations too (a larger delay never
        # moves the minimum-delay envelope).
        self.clock.add_arrival(c.stamp_us(v.index + count - 1), local_arrival_us)
        return v

    def on_round_trip(self, rt: RoundTrip) -> None:
        """A TIMESYNC round trip with this source (ns), e.g. from TimesyncRequester.on_response."""
        self.clock.add_round_trip(rt.local_send_ns * 1e-3, rt.peer_ns * 1e-3, rt.local_receive_ns * 1e-3)

    def fit(self) -> ClockFit | None:
        return self.clock.fit()

    def sample_stamp_us(self, index: float | NDArray[Any]) -> Array:
        """Fitted (de-jittered) stamp of sample index/indices of the current epoch, source µs."""
        idx = np.asarray(index, dtype=float)
        return np.asarray(self.counter.stamp_us(0.0) + idx * self.counter.interval_us, dtype=float)

    def sample_local_us(self, index: float | NDArray[Any]) -> Array | None:
        """Local monotonic µs of sample index/indices of the current epoch (None: no map yet)."""
        f = self.fit()
        return None if f is None else f.to_local_array(self.sample_stamp_us(index))

    def summary(self) -> dict[str, Any]:
        f = self.fit()
        st = self.counter.stats
        return {
            "epoch": self.counter.epoch, "sample_rate_ppm": round(self.counter.rate_ppm, 3),
            "clock_source": None if f is None else f.source.value,
            "clock_ppm": None if f is None else round(f.source_ppm, 3),
            "clock_windows": None if f is None else f.windows,
            "one_way_delay_us": _round(self.clock.one_way_delay_us()),
            "reboots": self.reboots, "silences": self.silences, "implausible": self.implausible,
            "relearned": self.relearned,
            "gaps": st.gaps, "missing": st.missing,
            "late": st.late, "duplicates": st.duplicates, "resets": st.resets,
            "max_abs_deviation_us": round(st.max_abs_deviation_us, 3),
        }


# A source clock on either core.
AnySourceClock = _Source


class PySourceClock(_Source, _PySource):
    """``SourceClock`` on the Python core (the reference the compiled one is tested against)."""


class SourceClock(_Source, _SourceCore):
    """A source's sample counter and clock map (see ``_Source``), on the compiled core where it was
    built."""


def _round(x: float | None) -> float | None:
    return None if x is None else round(x, 3)


@record
class Relation:
    """Array clock against the flight controller's: t_fc = fc_c_us + rate · (t_array − array_c_us)."""

    array_c_us: float
    fc_c_us: float
    rate: float  # flight-controller µs per array µs
    std_us: float  # 1σ of t_fc at array_c_us (both maps' statistics)

    @property
    def offset_us(self) -> float:
        """Array clock minus flight-controller clock at the centre (µs): +2e6 = 2 s ahead."""
        return self.array_c_us - self.fc_c_us

    def offset_at_fc_us(self, t_fc_us: float) -> float:
        """Array clock minus flight-controller clock when the latter reads `t_fc_us`."""
        t_array = self.array_c_us + (t_fc_us - self.fc_c_us) / self.rate
        return t_array - t_fc_us

    @property
    def drift_ppm(self) -> float:
        """How fast the array's clock runs against the flight controller's (ppm)."""
        return (1.0 / self.rate - 1.0) * 1e6


class TimeBase:
    """The array's sample times in the flight controller's time base."""

    def __init__(self, fc: AnySourceClock, array: AnySourceClock, *, array_delay_us: float = 0.0) -> None:
        self.fc = fc
        self.array = array
        self.array_delay_us = float(array_delay_us)  # inputs.accel.delay_s: subtracted

    def ready(self) -> bool:
        return self.fc.fit() is not None and self.array.fit() is not None

    def _fits(self) -> tuple[ClockFit | None, ClockFit | None]:
        """(array map, FC map): each source's best, TIMESYNC where it answers, else its arrivals.

        A TIMESYNC map carries no one-way delay; an arrival map carries its link's minimum
        one-way delay plus the sender's stamp-to-send latency (a flight controller sends its
        averaged gyro some hundreds of µs after the stamped centre of the average).  Whatever of
        that remains in the relation is a constant the residual-delay estimate measures."""
        return self.array.clock.fit(), self.fc.clock.fit()

    def array_to_fc_us(self, array_index: float | NDArray[Any]) -> Array | None:
        """FC-time µs of array sample index/indices of the current epoch (None: not mapped yet)."""
        fa, ff = self._fits()
        if fa is None or ff is None:
            return None
        local = fa.to_local_array(self.array.sample_stamp_us(array_index))
        return np.asarray(ff.source_c_us + (local - ff.local_c_us) / ff.rate - self.array_delay_us, dtype=float)

    def array_index_to_fc_us(self, array_index: float) -> float | None:
        """``array_to_fc_us`` of one index in plain float arithmetic (the per-message path: the
        same operations in the same order, so the same result to the bit, without numpy's
        per-call cost)."""
        fa, ff = self._fits()
        if fa is None or ff is None:
            return None
        c = self.array.counter
        stamp = c.stamp_us(0.0) + float(array_index) * c.interval_us
        local = fa.local_c_us + fa.rate * (stamp - fa.source_c_us)
        return ff.source_c_us + (local - ff.local_c_us) / ff.rate - self.array_delay_us

    def array_span_to_fc_us(self, first_index: float, end_index: float) -> tuple[float, float] | None:
        """``array_index_to_fc_us`` of two indices (a batch's first sample and the one after it)
        from one reading of the maps: each by the same operations, so the same result to the bit."""
        fa, ff = self._fits()
        if fa is None or ff is None:
            return None
        c = self.array.counter
        origin, interval, delay = c.stamp_us(0.0), c.interval_us, self.array_delay_us
        stamp = origin + float(first_index) * interval
        local = fa.local_c_us + fa.rate * (stamp - fa.source_c_us)
        first = ff.source_c_us + (local - ff.local_c_us) / ff.rate - delay
        stamp = origin + float(end_index) * interval
        local = fa.local_c_us + fa.rate * (stamp - fa.source_c_us)
        return first, ff.source_c_us + (local - ff.local_c_us) / ff.rate - delay

    def array_to_fc_std_us(self, array_index: float) -> float | None:
        """1σ (µs) of array_to_fc_us at one index: both maps' statistics (not the one-way delay)."""
        fa, ff = self._fits()
        if fa is None or ff is None:
            return None
        stamp = float(self.array.sample_stamp_us(array_index))
        t_fc = ff.to_source_us(fa.to_local_us(stamp))
        return float(np.sqrt(fa.std_us(stamp) ** 2 + ff.std_us(t_fc) ** 2))

    def fc_to_array_index(self, t_fc_us: float | NDArray[Any]) -> Array | None:
        """Array sample index (float, current epoch) at FC time(s) `t_fc_us`: the inverse of
        array_to_fc_us, to put the gyro on the array's sample grid."""
        fa, ff = self._fits()
        if fa is None or ff is None:
            return None
        local = ff.to_local_array(np.asarray(t_fc_us, dtype=float) + self.array_delay_us)
        stamp = fa.source_c_us + (local - fa.local_c_us) / fa.rate
        c = self.array.counter
        return np.asarray((stamp - c.stamp_us(0.0)) / c.interval_us, dtype=float)

    def fc_us_to_array_index(self, t_fc_us: float) -> float | None:
        """``fc_to_array_index`` of one time in plain float arithmetic (bit-identical, see
        ``array_index_to_fc_us``)."""
        fa, ff = self._fits()
        if fa is None or ff is None:
            return None
        local = ff.local_c_us + ff.rate * ((float(t_fc_us) + self.array_delay_us) - ff.source_c_us)
        stamp = fa.source_c_us + (local - fa.local_c_us) / fa.rate
        c = self.array.counter
        return (stamp - c.stamp_us(0.0)) / c.interval_us

    def relation(self) -> Relation | None:
        """The composed array → FC line with its uncertainty (what STATUSTEXT/stats report)."""
        fa, ff = self._fits()
        if fa is None or ff is None:
            return None
        fc_c = ff.to_source_us(fa.local_c_us) - self.array_delay_us
        std = float(np.sqrt(fa.std_us(fa.source_c_us) ** 2 + ff.std_us(ff.to_source_us(fa.local_c_us)) ** 2))
        return Relation(fa.source_c_us, fc_c, fa.rate / ff.rate, std)


def status_text(name: str, rel: Relation | None, source: str | None = None) -> str:
    """A STATUSTEXT-sized line (≤ 50 bytes) on a source's clock against the flight controller's."""
    if rel is None:
        return f"clock {name}: not mapped yet"
    via = f" {source}" if source else ""
    return f"clock {name} {rel.offset_us * 1e-3:+.3f}ms {rel.drift_ppm:+.1f}ppm{via}"[:50]
