"""The fixed-rate loop of the service over one link: drain, advance the estimator, publish.

Each tick (``service.tick_hz``, deadlines on the monotonic clock: ``next += period``; a tick that
ends after the next deadline is an overrun, and missed deadlines are skipped, never slept
through; with ``service.skip_idle_ticks`` the deadlines at which nothing is due are slept
through) the service

1. drains the link (``Link.dispatch``), decodes every message and routes the configured inputs
   (``companion.ingest.pipeline``);
2. when an output is due (or a filter window of input has piled up), puts the batches on the
   filter's grid and advances the estimator over every complete sample as one batch;
3. updates the health state machine (``health``) and acts on its transitions (re-align on
   FAILED, STATUSTEXT on every change);
4. answers PARAM requests addressed to it (``param_protocol``);
5. publishes what is due (``publisher``), HEARTBEAT and SYS_STATUS at 1 Hz (``status``), and
   saves the estimate every ``service.state_save_interval_s`` (``companion.ingest.state_file``).

Waiting for the next deadline: by default the loop sleeps to it.  When the tick's advance runs a
filter window it drains again after it and advances over what came in meanwhile
(``service.drain_before_outputs``), so the outputs carry the samples that arrived while the
window ran and their latency is not the window's.  With ``service.early_drain_s`` it also wakes
that long before the deadline, drains, runs a filter window the samples then complete, sleeps to
the deadline and drains what came in since (with ``service.early_drain_every_tick`` false only
before the deadlines at which a window will be complete, a forecast from the sample counts): the
same latency for a wake-up more per tick, which costs CPU.  With ``service.drain_on_arrival`` the
loop blocks in ``Link.wait_readable`` for the time left and drains each datagram as it arrives: a
wake-up per datagram.  Outputs are produced only on ticks, from everything received up to that
tick (the figures are in BENCHMARKS.md and docs/design.md §7.1).

Before the first sample is accepted the configured estimator is built and run over a few
synthetic windows (``ingest.build.warm_up``), so no import or first-use cost lands in a tick.
"""

from __future__ import annotations

import gc
import math
import sys
import time
from collections.abc import Callable
from typing import Any

from companion.config import Config
from companion.errors import CompanionError
from companion.ingest.build import warm_up
from companion.ingest.pipeline import IngestPipeline
from companion.ingest.state_file import SavedState, save_state
from companion.mavlink import messages as mm
from companion.mavlink.dialect import companion as dialect
from companion.mavlink.link import Link, link_time_us
from companion.process import process_age_s, resume_gc
from companion.service.health import Escalation, Health, HealthInputs, HealthMonitor, Transition, inflate_state
from companion.service.param_protocol import Address, ParamProtocol, ParamRequest
from companion.service.params import Effect, ParamTable
from companion.service.publisher import Publisher, RateTimer
from companion.service.status import LoopStats, StatusReporter, age_s, final_stats
from companion.service.status_file import StatusWriter
from companion.timing import timesync

# Messages taken from the link per drain (a bound, so one drain cannot starve the tick).
_MAX_MESSAGES = 20_000
_STATUS_HZ = 1.0
_HEARTBEAT_HZ = 1.0
# Ticks this soon after the first RUNNING still count as start-up in max_tick_running_ms (s).
_STARTUP_GRACE_S = 1.0
# Longest single sleep (s): how soon SIGTERM is acted on when skipping idle ticks.
_MAX_SLEEP_S = 0.05
# Added to the span up to the early wake-up over which its window is forecast (s): one array
# batch at the default rates (a batch's samples arrive together, up to this much after the first).
_EARLY_MARGIN_S = 0.002


class Service:
    """The loop over one Link.  Not thread safe; ``request_stop`` may be called from a signal."""

    def __init__(self, cfg: Config, link: Link, *, resume: SavedState | None = None,
                 clock: Callable[[], float] = time.monotonic, log: Callable[[str], None] | None = None) -> None:
        t0 = time.perf_counter()
        self.cfg = cfg
        self.link = link
        self.clock = clock
        self.log = log or (lambda text: print(f"companion: {text}", file=sys.stderr))
        warm_up(cfg)
        # What start-up made (the dialect's classes, config, the warmed-up estimator: ~35,000 objects)
        # lives as long as the service: taken out of the collector's generations, so that its full
        # collections scan only what the loop made.  One full collection of them took 7–9 ms on the
        # benchmark machine, a tick's worth of output latency each time it ran.  (No collection
        # first: that would be those 7–9 ms of start-up, for a few start-up cycles kept.)
        gc.freeze()
        resume_gc()  # paused by `companion run` over its imports and this start-up
        now = clock()
        self.params = ParamTable(cfg)
        self.pipe = IngestPipeline(cfg, resume=resume)
        self.engine = self.pipe.engine
        self.monitor = HealthMonitor(cfg.service.stale_timeout_s, cfg.service.max_rejections,
                                     cfg.service.recover_s, Escalation.for_config(cfg),
                                     max_dropped_per_s=cfg.service.max_drop_fraction * cfg.filter.sample_rate_hz)
        self.malformed = mm.MalformedCounter()
        self.publisher = Publisher(link, cfg.outputs, now)
        self.param_protocol = ParamProtocol(self.params, self.publisher,
                                            Address(cfg.link.system_id, cfg.link.component_id))
        self.status = StatusReporter(self.pipe, self.publisher, cfg.service.stale_timeout_s, now, log=self.log)
        self.stats = LoopStats()
        self._stop = False
        self._requests: list[ParamRequest] = []
        # Asks the flight controller for its clock (TIMESYNC, 10 Hz); our tag is our component id.
        self._timesync_requester = timesync.TimesyncRequester(tag=cfg.link.component_id % 1000)
        self._heartbeat = RateTimer(_HEARTBEAT_HZ, now)
        self._status = RateTimer(_STATUS_HZ, now + 0.5 / _STATUS_HZ)
        self._save = RateTimer(1.0 / cfg.service.state_save_interval_s, now + cfg.service.state_save_interval_s)
        self.status_writer = StatusWriter(cfg.service.status_file, self.log)  # read by `companion health`
        self._dropped_seen = 0
        self._next_process_s = now
        self._last_process_s = now
        self._last_grid_s: float | None = None  # monotonic time the grid last produced samples
        self._save_error: str | None = None
        self._started_s = now
        self._running_since_s: float | None = None  # the first RUNNING (max_tick_running_ms)
        self._cpu_start = time.process_time()
        self._wall_s = 0.0
        age = process_age_s()
        # Start-up: from the process's start (imports, config, link) to ready for the first sample.
        self.startup_s = age if age is not None else time.perf_counter() - t0
        self._pending_text: list[tuple[int, str]] = (
            [(dialect.MAV_SEVERITY_INFO, "CMP: resumed saved bias")] if resume is not None else [])

    # -----------------------------------------------------------------------------------------

    def request_stop(self) -> None:
        self._stop = True

    @property
    def health(self) -> Health:
        return self.monitor.state

    def run(self, duration_s: float | None = None) -> dict[str, Any]:
        """Loop until stopped (or for `duration_s`); returns the final statistics."""
        try:
            self._loop(duration_s)
        finally:
            self._final_save()
            self._final_report()
        return self.final_stats()

    def _final_report(self) -> None:
        """On stop: the health the statistics report is the one the link heard last."""
        try:
            self.publisher.drift_estimate(self.health, self.engine)
            self.publisher.heartbeat(self.health)
        except (OSError, CompanionError) as exc:
            self.log(f"warning: final report not sent ({exc})")

    def _loop(self, duration_s: float | None) -> None:
        clock, link = self.clock, self.link
        period = 1.0 / self.cfg.service.tick_hz
        start = clock()
        end = math.inf if duration_s is None else start + duration_s
        deadline = start + period
        on_arrival = self.cfg.service.drain_on_arrival
        skip_idle = self.cfg.service.skip_idle_ticks and not on_arrival
        early_s = self.cfg.service.early_drain_s
        every_tick = self.cfg.service.early_drain_every_tick
        self.publisher.heartbeat(self.health)
        while not self._stop:
            # Without early_drain_every_tick, the early wake-up only when a filter window is
            # forecast to be complete by then (with a margin for the forecast: the samples come in
            # batches): on the other ticks the tick's own drain is 18 ms of traffic more, which
            # costs less CPU than a wake-up but is on the latency path, cold.
            drained_early = on_arrival or early_s <= 0.0 or not (every_tick or self.pipe.window_due(
                deadline - early_s - clock() + _EARLY_MARGIN_S))
            while not self._stop:
                now = clock()
                remaining = deadline - now
                if remaining <= 0:
                    break
                if on_arrival:
                    if link.wait_readable(remaining):
                        self._drain(clock())
                elif not drained_early and remaining <= early_s:
                    # What arrived until shortly before the deadline, off the tick's latency path;
                    # and the filter window it completes, if it does.
                    self._drain(now)
                    if self.pipe.window_due():
                        self._process(now)
                    drained_early = True
                else:
                    # Bounded, so a stop request (from a signal handler) is seen soon.
                    wake = remaining if drained_early else remaining - early_s
                    time.sleep(min(wake, _MAX_SLEEP_S))
            if self._stop:
                break
            t_tick = clock()
            self._drain(t_tick)
            self._tick(t_tick)
            self.stats.ticks += 1
            done = clock()
            tick_ms = (done - t_tick) * 1e3
            self.stats.max_tick_ms = max(self.stats.max_tick_ms, tick_ms)
            if (self._running_since_s is not None and t_tick - self._running_since_s >= _STARTUP_GRACE_S
                    and tick_ms > self.stats.max_tick_running_ms):
                self.stats.max_tick_running_ms = tick_ms
                self.stats.max_tick_running_at_s = t_tick - start
            deadline += period
            if skip_idle:
                # Sleep through the ticks at which nothing would be done (same deadline grid).
                idle = math.ceil((min(self._next_work_s(), end) - deadline) / period - 1e-9)
                if idle > 0:
                    deadline += idle * period
                    self.stats.idle_ticks += idle
            if done > deadline:
                # This tick ran into the next one that has work to do.
                self.stats.overruns += 1
                skipped = int((done - deadline) / period)
                deadline += skipped * period
                self.stats.skipped_ticks += skipped
            if done >= end:
                break
        self._wall_s = clock() - start

    # -----------------------------------------------------------------------------------------

    def _drain(self, now: float) -> None:
        cpu0 = time.thread_time()
        try:
            self._drain_link(now)
        finally:
            self.stats.cpu_receive_s += time.thread_time() - cpu0

    def _drain_link(self, now: float) -> None:
        # The samples of the two high-rate streams go straight to the router as the link takes
        # them (nearly all the traffic); every other message, in its place, to _on_message.
        now_us = round(now * 1e6)
        n = self.link.dispatch(_MAX_MESSAGES, lambda msg: self._on_message(msg, now, now_us),
                               self.pipe.router.route, now)
        if n:
            self.stats.drains += 1
            self.stats.messages_in += n

    def _on_message(self, msg: Any, now: float, now_us: int) -> None:
        """A received message other than a sample the link decoded from its frame (`now`, s, and
        `now_us`: the drain's time)."""
        try:
            item = mm.decode_stream(msg)
            if item is not None:
                # (IngestPipeline.route without its default for the arrival)
                self.pipe.router.route(item, now, mm.arrival_us(msg, now_us))
                return
            ctl = mm.decode_control(msg)
        except mm.MessageError as exc:
            self.stats.malformed += 1
            self.malformed.add(exc)
            return
        if isinstance(ctl, mm.ParamRequestList | mm.ParamRequestRead | mm.ParamSet):
            self._requests.append(ctl)
        elif isinstance(ctl, mm.Timesync):
            self._timesync(ctl, mm.arrival_us(msg, now_us) * 1000)

    def _timesync(self, ts: mm.Timesync, arrival_ns: int) -> None:
        """Answer TIMESYNC requests as a component does; take the FC's answers into its clock map.
        Both use the link's clock (``link_time_us``), the clock of the arrivals and the tlog."""
        if (ts.system_id, ts.component_id) == (self.cfg.link.system_id, self.cfg.link.component_id):
            return  # our own request, echoed by a router
        reply = timesync.answer(ts.tc1_ns, ts.ts1_ns, link_time_us() * 1000)
        if reply is not None:
            self.publisher.timesync(*reply)
            return
        rt = self._timesync_requester.on_response(ts.tc1_ns, ts.ts1_ns, arrival_ns)
        clock = self.pipe.clock
        if rt is None or clock is None:
            return
        g, a = self.cfg.inputs.gyro, self.cfg.inputs.accel
        if (ts.system_id, ts.component_id) == (g.system_id, g.component_id):
            clock.on_round_trip(rt)
        elif ts.system_id == a.system_id and a.component_id in (None, ts.component_id):
            clock.array.on_round_trip(rt)  # a board that answers TIMESYNC too

    def _process(self, now: float) -> None:
        """Put everything received so far on the grid and advance the estimator over it (its CPU
        counted as the estimator's, on the tick or before it)."""
        cpu0 = time.thread_time()
        try:
            blocks = self.pipe.advance()
        finally:
            self.stats.cpu_estimator_s += time.thread_time() - cpu0
        self._last_process_s = now
        if blocks:
            self._last_grid_s = now

    def _tick(self, now: float) -> None:
        if now >= self._next_process_s or self._requests:
            windows = self.engine.counters.windows
            self._process(now)
            if self.cfg.service.drain_before_outputs and self.engine.counters.windows != windows:
                # What came in while the window ran (~1 ms, cold): the outputs then carry it,
                # after this drain's short advance, instead of waiting out the window with the
                # samples drained before it.
                again = self.clock()
                self._drain(again)
                if self.pipe.router.accel_samples_routed:
                    self._process(again)
        cpu0 = time.thread_time()
        try:
            with self.link.together():  # the tick's outputs in one datagram
                self._tick_outputs(now)
        finally:
            self.stats.cpu_outputs_s += time.thread_time() - cpu0

    def _tick_outputs(self, now: float) -> None:
        c = self.pipe.grid.counters
        dropped_total = c.accel_dropped + c.gyro_dropped
        dropped_now = dropped_total - self._dropped_seen
        self._dropped_seen = dropped_total
        router = self.pipe.router
        transition = self.monitor.update(HealthInputs(
            now_s=now, gyro_age_s=age_s(router.last_gyro_s, now), accel_age_s=age_s(router.last_accel_s, now),
            grid_age_s=age_s(self._last_grid_s, now), phase=self.engine.phase,
            finite=self.engine.finite, rejections_in_a_row=self.engine.rejections_in_a_row,
            dropped=dropped_now, method=self.cfg.filter.method, windows_total=self.engine.counters.windows,
            rejected_total=self.engine.counters.rejected_windows,  # escalation inputs (health.py)
            gyro_bias_std_rad_s=self.engine.gyro_bias_std_max_rad_s(),
            calibration_suspect=self.engine.calibration_suspect))
        if transition is not None:
            self._on_transition(transition)
        if self._requests:
            requests, self._requests = self._requests, []
            self.param_protocol.answer(requests, lambda effect: self._apply(effect, now), now)
        for text in self.engine.notices:
            self._pending_text.append((dialect.MAV_SEVERITY_WARNING, f"CMP: {text}"))
        self.engine.notices.clear()
        for text in self.engine.info:
            self._pending_text.append((dialect.MAV_SEVERITY_INFO, f"CMP: {text}"))
        self.engine.info.clear()
        for severity, text in self._pending_text:
            self.publisher.statustext(severity, text)
        self._pending_text.clear()
        self.publisher.publish(now, self.health, self.engine)
        # Next time the estimator must be current: the next output, and at least once a window
        # (so the filter keeps pace when every output is off).
        self._next_process_s = min(self.publisher.next_due_s(), self._last_process_s + self.cfg.filter.window_s)
        if self.pipe.clock is not None:
            now_ns = link_time_us() * 1000
            if self._timesync_requester.due(now_ns):
                self.publisher.timesync(*self._timesync_requester.request(now_ns))
        for text in self.pipe.notices:
            self.publisher.statustext(dialect.MAV_SEVERITY_INFO, f"CMP: {text}")
        self.pipe.notices.clear()
        # Problems that do not stop the link (tlog write error, timestamp file) and refused
        # ACCEL_ARRAY batches (wrong channel count, interval): said once each.
        for text in [*self.link.notices, *self.pipe.router.take_new_reasons()]:
            self.publisher.statustext(dialect.MAV_SEVERITY_WARNING, f"CMP: {text}"[:50])
        self.link.notices.clear()
        if self._heartbeat.due(now):
            self.publisher.heartbeat(self.health)
            self.status_writer.write(self.health)  # service.status_file, with each HEARTBEAT
        if self._status.due(now):
            self.status.send(now, self.health, self.stats)
        if self.cfg.service.state_file is not None and self._save.due(now):
            self._save_state()

    def _next_work_s(self) -> float:
        """The earliest time a tick has something to do (monotonic s)."""
        due = min(self._next_process_s, self._heartbeat.next_s, self._status.next_s)
        if self.cfg.service.state_file is not None:
            due = min(due, self._save.next_s)
        return due

    def _on_transition(self, tr: Transition) -> None:
        if tr.new is Health.RUNNING and self._running_since_s is None:
            self._running_since_s = self.clock()
        if tr.new is Health.FAILED:
            # The attitude cannot be trusted any more: re-align; keep a finite bias, its covariance
            # widened when the estimate itself was lost (escalation), so it is re-acquired.
            self.engine.reset(keep_state=self.engine.finite)
            if tr.reacquire and self.engine.resume is not None:
                self.engine.resume = inflate_state(self.engine.resume, self.monitor.escalation.inflate_factor)
        elif tr.new is Health.WAITING and tr.old is Health.ALIGNING:
            self.engine.reset(keep_state=True)
        text = f"CMP: {tr.new.name}"
        if tr.new is Health.RUNNING and tr.old is Health.ALIGNING and self.engine.last_start is not None:
            text += f" ({self.engine.last_start.text()})"
        elif tr.reason:
            text += f" ({tr.reason})"
        self.publisher.statustext(tr.new.severity, text)

    def _apply(self, effect: Effect, now: float) -> None:
        cfg = self.params.cfg
        self.cfg = cfg
        if effect is Effect.OUTPUTS:
            self.publisher.reconfigure(cfg.outputs, now)
        elif effect is Effect.FILTER:
            self.engine.reconfigure(cfg)
        elif effect is Effect.ALIGNMENT:
            self.engine.cfg = cfg
        else:
            self.engine.cfg = cfg
            self.monitor.stale_timeout_s = cfg.service.stale_timeout_s
            self.monitor.max_rejections = cfg.service.max_rejections

    # -----------------------------------------------------------------------------------------
    # State file, statistics

    def _save_state(self) -> None:
        path = self.cfg.service.state_file
        saved = self.engine.export()
        if path is None or saved is None:
            return
        try:
            save_state(path, saved, health=self.health.value, cfg=self.cfg)  # not while DEGRADED/FAILED
            self._save_error = None
        except OSError as exc:
            text = f"cannot save state to {path} ({exc.strerror or exc})"
            if text != self._save_error:
                self._save_error = text
                self.log(f"warning: {text}")
                self.publisher.statustext(dialect.MAV_SEVERITY_WARNING, "CMP: cannot save state")

    def _final_save(self) -> None:
        if self.cfg.service.state_file is not None:
            self._save_state()

    def final_stats(self) -> dict[str, Any]:
        wall = self._wall_s or (self.clock() - self._started_s)
        return final_stats(wall_s=wall, cpu_s=time.process_time() - self._cpu_start, stats=self.stats,
                           link=self.link, pipe=self.pipe, monitor=self.monitor, publisher=self.publisher,
                           param_requests=self.param_protocol.requests_answered, startup_s=self.startup_s,
                           malformed_by_reason=dict(self.malformed.by_reason))
