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

(v.kind tells NEXT / GAP (v.missing) / LATE / DUPLICATE / RESET (v.epoch: a new grid).)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.timing.clockmap import ClockFit, ClockMap
from companion.timing.counter import Kind, SampleCounter, Verdict
from companion.timing.timesync import RoundTrip

Array = NDArray[np.float64]


class SourceClock:
    """A source's sample counter and clock map, fed one batch at a time."""

    def __init__(self, interval_us: float, *, counter: SampleCounter | None = None,
                 clock: ClockMap | None = None) -> None:
        self.counter = counter if counter is not None else SampleCounter(interval_us)
        self.clock = clock if clock is not None else ClockMap()
        self.reboots = 0  # resets whose arrival disagreed with the map (the clock jumped)
        self.silences = 0  # resets after a long silence with the clock unchanged

    def on_batch(self, stamp_us: int, count: int, local_arrival_us: float) -> Verdict:
        """A received batch of `count` samples, first stamped `stamp_us`, arrived now."""
        v = self.counter.observe(stamp_us, count)
        if v.kind is Kind.RESET:
            newest_raw = stamp_us + (count - 1) * self.counter.interval_us
            if self.clock.consistent(newest_raw, local_arrival_us):
                self.silences += 1
            else:
                self.reboots += 1
                self.clock.reset(keep_rate=True)
        # Late and duplicate batches are valid clock observations too (a larger delay never
        # moves the minimum-delay envelope).
        self.clock.add_arrival(self.counter.stamp_us(v.index + count - 1), local_arrival_us)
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
            "reboots": self.reboots, "silences": self.silences, "gaps": st.gaps, "missing": st.missing,
            "late": st.late, "duplicates": st.duplicates, "resets": st.resets,
            "max_abs_deviation_us": round(st.max_abs_deviation_us, 3),
        }


def _round(x: float | None) -> float | None:
    return None if x is None else round(x, 3)


@dataclass(frozen=True, slots=True)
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

    def __init__(self, fc: SourceClock, array: SourceClock, *, array_delay_us: float = 0.0) -> None:
        self.fc = fc
        self.array = array
        self.array_delay_us = float(array_delay_us)  # inputs.accel.delay_s: subtracted

    def ready(self) -> bool:
        return self.fc.fit() is not None and self.array.fit() is not None

    def _fits(self) -> tuple[ClockFit | None, ClockFit | None]:
        """(array map, FC map) of one kind: TIMESYNC for both when both answer it, else arrivals
        for both.  Two arrival maps cancel what the two streams' arrivals share (one link's
        one-way delay, the sender's scheduling); TIMESYNC for one source only would leave the other
        link's whole delay in the relation (what the residual-delay estimate then has to absorb)."""
        a_ts, f_ts = self.array.clock.timesync_fit(), self.fc.clock.timesync_fit()
        if a_ts is not None and f_ts is not None:
            return a_ts, f_ts
        return self.array.clock.arrival_fit(), self.fc.clock.arrival_fit()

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
