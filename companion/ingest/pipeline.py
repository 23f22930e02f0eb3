"""The one ingest path, shared by the live loop and the tlog replay: router → grid → engine.

Decoded messages go in (``route``); ``advance`` turns everything routed since the last call into
grid samples and moves the estimator over them.  The live service calls ``advance`` on its ticks,
the tlog replay every few records, so both filter the very same samples the same way.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from companion.config import Config
from companion.ingest.build import layout_model
from companion.ingest.clocks import ClockModel, DelayCompensation
from companion.ingest.engine import Engine
from companion.ingest.grid import GridBlock, GridResampler, resampler_for
from companion.ingest.inputs import InputRouter, TickInputs
from companion.ingest.state_file import SavedState
from companion.mavlink.messages import AccelArrayFlat, Decoded
from companion.timing.timesync import RoundTrip

# A step back of the FC time base larger than this (µs) is a reboot of the flight controller.
_TIME_BASE_JUMP_US = 100_000
# FC gyro stamps remembered to tell a duplicate from a reordered sample (more than the counter
# keeps, _RECENT batches: a reorder farther back is a reset).
_TAKEN_FC_KEPT = 1024


def _increasing(t: NDArray[np.int64], floor: int | None) -> NDArray[np.int64]:
    """t with every element at least 1 more than the one before (and the first at least `floor`)."""
    idx = np.arange(t.shape[0], dtype=np.int64)
    u = t - idx
    if floor is not None:
        u = np.maximum(u, floor)
    return np.asarray(np.maximum.accumulate(u) + idx, dtype=np.int64)


class IngestPipeline:
    def __init__(self, cfg: Config, *, resume: SavedState | None = None, record: bool = False) -> None:
        interval_us = round(1e6 / cfg.filter.sample_rate_hz)
        self.cfg = cfg
        self.clock: ClockModel | None = None
        if cfg.inputs.accel.message == "ACCEL_ARRAY":
            self.clock = ClockModel(interval_us, cfg.inputs.accel.delay_s)
        self.router = InputRouter(cfg, self.clock)
        self.grid: GridResampler = resampler_for(cfg)
        if self.clock is not None:
            # Gyro gaps are the FC counter's (its stamps); the gyro's grid times move a little with
            # every refit of the clock maps, which is not a lost sample.
            self.grid.count_gyro_gaps = False
        self.engine = Engine(cfg, resume=resume, record=record)
        self.delay = DelayCompensation(layout_model(cfg), 1.0 / cfg.filter.sample_rate_hz) if (
            self.clock is not None and cfg.inputs.accel.estimate_delay) else None
        self.notices: list[str] = []  # worth a STATUSTEXT (the service drains it)
        self.unmapped_gyro = 0  # gyro samples before the clocks were mapped (start-up)
        self._unmapped_seen = 0
        self._last_fc_us: int | None = None  # FC time of the newest sample handed to the engine
        self._restart_pending = False  # a restart whose samples were all before FC time 0 (_after_fc_zero)
        self._implausible_said: set[str] = set()  # sources whose refused stamps were announced
        # Two clocks: gyro samples behind the grid's newest (reordered across ticks: the grid has
        # moved past them), not duplicates of a stamp already taken, and the FC stamps taken lately.
        self.gyro_behind = 0
        self._taken_fc_us = np.empty(0, dtype=np.int64)

    @property
    def implausible_stamps(self) -> int:
        """Messages refused by their source's clock model (a stamp from the future, or a jump
        nothing confirmed): dropped, not believed."""
        c = self.clock
        if c is None:
            return self.router.counters.implausible
        return c.counters.fc_implausible + c.counters.array_implausible

    def _announce_implausible(self) -> None:
        """Say once per source that its stamps are being refused (STATUSTEXT via notices).  On
        every take: the sources' own counts, read directly (not the summaries' counters)."""
        clock = self.clock
        if clock is None:
            counts: tuple[tuple[str, int], ...] = (("FC", self.router.counters.implausible),)
        else:
            counts = (("FC", clock.fc.implausible), ("array", clock.array.implausible))
        for source, n in counts:
            if n and source not in self._implausible_said:
                self._implausible_said.add(source)
                self.notices.append(f"{source} time implausible: stamp refused")

    def route(self, item: Decoded | AccelArrayFlat, now_s: float, arrival_us: int | None = None) -> None:
        """One decoded input message: `now_s` the service's clock (staleness), `arrival_us` when
        the link received it (its clock maps; default `now_s`)."""
        self.router.route(item, now_s, round(now_s * 1e6) if arrival_us is None else arrival_us)

    def _count_behind(self, grid_t: NDArray[np.int64], fc_t: NDArray[np.int64]) -> None:
        """Count the gyro samples the grid will drop as behind its newest (their grid times are
        in FC stamp order: a later stamp never gets an earlier grid time), less duplicates of a
        stamp already taken (no loss: the counter did not count them missing)."""
        newest = self.grid.newest_gyro_t_us
        if grid_t.size and newest is not None and int(grid_t.min()) <= newest:
            behind = fc_t[grid_t <= newest]
            self.gyro_behind += int(np.count_nonzero(~np.isin(behind, self._taken_fc_us)))
        if fc_t.size:
            self._taken_fc_us = np.concatenate((self._taken_fc_us, fc_t))[-_TAKEN_FC_KEPT:]

    def _in_fc_time(self, blocks: list[GridBlock]) -> list[GridBlock]:
        """The blocks as the engine needs them: FC time increasing within a block, and across blocks
        unless a block restarts.  The FC's time base jumps back when it reboots (its clock map then
        restarts): the samples from there on start a new block with `restart` (re-align, keeping
        the estimate).  A refit of the clock maps moves the time base by µs; such a step back is
        taken out (each sample at least 1 µs after the one before)."""
        out: list[GridBlock] = []
        for b in blocks:
            t = b.t_us
            steps = t[1:] - t[:-1]
            last = self._last_fc_us
            if (not b.restart and last is not None and int(t[0]) > last
                    and (steps.shape[0] == 0 or int(steps.min()) >= 1)):
                # The usual block: after the previous one, increasing: nothing to take out.
                out.append(b)
                self._last_fc_us = int(t[-1])
                continue
            back = np.flatnonzero(steps < -_TIME_BASE_JUMP_US) + 1
            first_jump = self._last_fc_us is not None and int(t[0]) < self._last_fc_us - _TIME_BASE_JUMP_US
            edges = [0, *back.tolist(), t.shape[0]]
            for k in range(len(edges) - 1):
                lo, hi = edges[k], edges[k + 1]
                restart = True if (k > 0 or first_jump) else b.restart
                floor = None if restart or self._last_fc_us is None else self._last_fc_us + 1
                seg = _increasing(t[lo:hi], floor)
                out.append(GridBlock(seg, b.gyro_rad_s[lo:hi], b.accel_m_s2[lo:hi], b.filled[lo:hi], restart))
                self._last_fc_us = int(seg[-1])
        return out

    def _after_fc_zero(self, blocks: list[GridBlock]) -> list[GridBlock]:
        """The blocks (as ``_in_fc_time`` made them: restarts found on the full times) without
        samples mapped before the FC's time 0, counted as skipped: no output stamp (uint64) can
        carry them.  Only a degenerate time base gets there (a flight controller whose clock went
        back and stuck at 0, found by the fuzzer).  A block's restart passes to the next sample
        kept, in this call or a later one, and samples dropped before a kept one make it a restart
        too (the gap is not continuous)."""
        if not self._restart_pending and all(int(b.t_us.min()) >= 0 for b in blocks):
            return blocks
        out: list[GridBlock] = []
        restart = self._restart_pending
        for b in blocks:
            keep = b.t_us >= 0
            lost = int(np.count_nonzero(~keep))
            restart = restart or b.restart or lost > 0
            self.grid.counters.skipped += lost
            if lost == keep.shape[0]:
                continue
            out.append(GridBlock(b.t_us[keep], b.gyro_rad_s[keep], b.accel_m_s2[keep], b.filled[keep], restart)
                       if lost else b._replace(restart=restart))
            restart = False
        self._restart_pending = restart
        return out

    def on_round_trip(self, system_id: int, component_id: int, rt: RoundTrip) -> None:
        """A TIMESYNC round trip answered by `system_id`/`component_id`, into that device's clock
        map: the flight controller's (the gyro's source) or the accelerometer board's."""
        if self.clock is None:
            return
        g, a = self.cfg.inputs.gyro, self.cfg.inputs.accel
        if (system_id, component_id) == (g.system_id, g.component_id):
            self.clock.on_round_trip(rt)
        elif system_id == a.system_id and a.component_id in (None, component_id):
            self.clock.array.on_round_trip(rt)

    def window_due(self, ahead_s: float = 0.0) -> bool:
        """Would an advance now (or `ahead_s` later, with that many more samples at the filter's
        rate) complete a filter window (or the alignment)?  A forecast from the sample counts (the
        samples the grid still holds back make it a little late at worst), for the loop's early
        advance: it decides when the work is done, never what it computes."""
        expected = max(0, math.ceil(ahead_s * self.cfg.filter.sample_rate_hz))
        return self.engine.window_due(self.grid.pending_accel + self.router.accel_samples_routed + expected)

    def advance(self) -> list[GridBlock]:
        """Put everything routed so far on the grid and feed it to the engine; returns the blocks
        (their times in the flight controller's time base)."""
        blocks, inp = self.take()
        if self.router.latitude_deg is not None:
            self.engine.set_fix_latitude(self.router.latitude_deg)  # Earth rate where the GPS says
        self.engine.feed(blocks, *inp.fc_accel(), inp.attitudes)  # fc_accel(): measured rows only
        return blocks

    def take(self) -> tuple[list[GridBlock], TickInputs]:
        """Put everything routed so far on the grid without moving the estimator: the blocks (in
        the flight controller's time base) and the inputs they came from (the flight controller's
        accelerometer, attitudes).  `advance` is this and the engine's feed."""
        inp = self.router.collect()
        gyro_t = inp.gyro_grid_t_us
        gyro_w = inp.gyro_rad_s
        self._announce_implausible()
        if self.clock is not None:
            mapped = gyro_t >= 0
            fc_t = inp.gyro_t_us
            if not mapped.all():
                lost = int(np.count_nonzero(~mapped))
                self.unmapped_gyro += lost  # received before the clocks had a map: skipped
                self.grid.counters.gyro_samples_in += lost
                self.grid.counters.skipped += lost
                gyro_t, gyro_w, fc_t = gyro_t[mapped], gyro_w[mapped], fc_t[mapped]
            unmapped = self.clock.counters.unmapped_samples
            if unmapped > self._unmapped_seen:  # received, before the clocks had a map: skipped
                self.grid.counters.accel_samples_in += unmapped - self._unmapped_seen
                self.grid.counters.skipped += unmapped - self._unmapped_seen
                self._unmapped_seen = unmapped
            self._count_behind(gyro_t, fc_t)
        self.grid.add_gyro(gyro_t, gyro_w)
        self.grid.add_accel(inp.accel_t_us, inp.accel_m_s2)
        if self.clock is not None:
            # The FC counter's missing samples are net of late ones (a late sample fills the gap its
            # successor opened); one that came after the grid had moved past it is lost after all.
            self.grid.counters.gyro_dropped = self.clock.gyro_missing + self.gyro_behind
        blocks = self.grid.take()
        if self.clock is not None:
            to_fc = self.clock.grid_to_fc_us
            blocks = self._after_fc_zero(self._in_fc_time(
                [GridBlock(to_fc(b.t_us), b.gyro_rad_s, b.accel_m_s2, b.filled, b.restart) for b in blocks]))
            if self.delay is not None:
                decided = self.delay.update(blocks, self.clock)
                if decided is not None:
                    self.notices.append(f"array delay {decided * 1e3:+.2f} ms compensated")
        return blocks, inp
