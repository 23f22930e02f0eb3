"""The companion service: one link, a fixed-rate loop, the estimator, health, params, outputs.

Each tick (``service.tick_hz``, deadlines on the monotonic clock: ``next += period``; a tick that
ends after the next deadline is an overrun, and missed deadlines are skipped, never slept
through; with ``service.skip_idle_ticks`` the deadlines at which nothing is due are slept
through, so the loop wakes about 60 times a second at the default rates, and an overrun is a tick
that ends after the next deadline with work) the service

1. drains the link (``Link.recv_all``), decodes every message and routes the configured inputs
   into batches;
2. when an output is due (or a filter window of input has piled up), aligns the batches onto
   the filter's grid and pushes every complete sample to the estimator as one batch;
3. updates the health state machine (``companion.service.health``) and acts on its transitions
   (re-align on FAILED, STATUSTEXT on every change);
4. answers PARAM requests addressed to it (our system id or 0, component 191 or 0);
5. publishes what is due (``companion.service.publisher``), HEARTBEAT and SYS_STATUS at 1 Hz,
   and saves the estimate every ``service.state_save_interval_s`` (``state_file``).

Waiting for the next deadline: with ``service.drain_on_arrival`` the loop blocks in
``Link.wait_readable`` for the time left and drains each datagram as it arrives; by default it
sleeps until the deadline and drains once per tick.  Outputs are only produced on ticks, from
everything received up to that tick, so the two give nearly the same output latency (measured at
1 kHz gyro + 5 kHz array on a 2-core VM: p50 1.9 / p99 3.3 ms by tick, 1.5 / 3.3 ms on arrival),
while draining on arrival costs a wake-up per datagram: 18.6 % of a core instead of 13.3 %.
Advancing the estimator only on the ticks that publish (and at least once a filter window)
rather than on every tick likewise changes no output and saves about 5 % of a core there, where
each wake-up of the process costs far more than the arithmetic it does (an idle tick: 12 µs of
Python when the caches are warm, about 150 µs of CPU after a 5 ms sleep); skipping the idle ticks
saves a further 1-2 %.

SYS_STATUS carries: load = process CPU fraction over the last second; drop_rate_comm = samples
dropped / samples expected over the last second; errors_count1 = samples dropped in total (grid
positions without an accelerometer sample plus missing gyro samples), errors_count2 = late or
duplicate samples, errors_count3 = tick overruns, errors_count4 = windows rejected by the NIS
gate; errors_comm = corrupt packets (or bad signatures).

SIGTERM and SIGINT stop the loop within one tick; the estimate is saved, the final statistics
are printed to stderr as one JSON line (and written to ``stats_path``), and the exit status is 0.
"""

from __future__ import annotations

import json
import math
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any

import numpy as np

from companion.config import Config, load_config, signing_key
from companion.errors import CompanionError, InputDataError
from companion.mavlink import messages as mm
from companion.mavlink.dialect import companion as dialect
from companion.mavlink.link import Link, open_link
from companion.service.aligner import aligner_for
from companion.service.engine import Engine
from companion.service.health import Health, HealthInputs, HealthMonitor, Transition
from companion.service.inputs import InputRouter
from companion.service.params import Effect, ParamTable
from companion.service.publisher import Publisher, RateTimer
from companion.service.state_file import SavedState, check_writable, load_state, save_state

# Messages taken from the link per drain (a bound, so one drain cannot starve the tick).
_MAX_MESSAGES = 20_000
_STATUS_HZ = 1.0
_HEARTBEAT_HZ = 1.0
# Longest single sleep (s): how soon SIGTERM is acted on when skipping idle ticks.
_MAX_SLEEP_S = 0.05


@dataclass(slots=True)
class LoopStats:
    ticks: int = 0
    overruns: int = 0  # ticks that ended after the next deadline
    skipped_ticks: int = 0  # deadlines missed entirely (after a long overrun)
    idle_ticks: int = 0  # deadlines slept through because nothing was due (service.skip_idle_ticks)
    max_tick_ms: float = 0.0
    drains: int = 0
    messages_in: int = 0
    malformed: int = 0  # messages of a known type with impossible content
    param_requests: int = 0


class Service:
    """The loop over one Link.  Not thread safe; ``request_stop`` may be called from a signal."""

    def __init__(self, cfg: Config, link: Link, *, resume: SavedState | None = None,
                 clock: Callable[[], float] = time.monotonic, log: Callable[[str], None] | None = None) -> None:
        self.cfg = cfg
        self.link = link
        self.clock = clock
        self.log = log or (lambda text: print(f"companion: {text}", file=sys.stderr))
        now = clock()
        self.params = ParamTable(cfg)
        self.router = InputRouter(cfg)
        self.aligner = aligner_for(cfg)
        self.engine = Engine(cfg, resume=resume)
        self.monitor = HealthMonitor(cfg.service.stale_timeout_s, cfg.service.max_rejections,
                                     cfg.service.recover_s)
        self.publisher = Publisher(link, cfg.outputs, now)
        self.stats = LoopStats()
        self._stop = False
        self._requests: list[mm.Control] = []
        self._heartbeat = RateTimer(_HEARTBEAT_HZ, now)
        self._status = RateTimer(_STATUS_HZ, now + 0.5 / _STATUS_HZ)
        self._save = RateTimer(1.0 / cfg.service.state_save_interval_s, now + cfg.service.state_save_interval_s)
        self._dropped_seen = 0
        self._next_process_s = now
        self._last_process_s = now
        self._last_grid_s: float | None = None  # monotonic time the aligner last produced samples
        self._status_prev = (0, 0, 0, 0)  # dropped, grid, gyro in, gyro dropped at the last SYS_STATUS
        self._cpu_prev = (time.process_time(), now)
        self._load = 0.0
        self._save_error: str | None = None
        self._started_s = now
        self._cpu_start = time.process_time()
        self._wall_s = 0.0
        if resume is not None:
            self._pending_text = [(dialect.MAV_SEVERITY_INFO, "CMP: resumed saved bias")]
        else:
            self._pending_text = []

    # -----------------------------------------------------------------------------------------

    def request_stop(self) -> None:
        self._stop = True

    @property
    def health(self) -> Health:
        return self.monitor.state

    def run(self, duration_s: float | None = None) -> dict[str, Any]:
        """Loop until stopped (or for `duration_s`); returns the final statistics."""
        clock, link = self.clock, self.link
        period = 1.0 / self.cfg.service.tick_hz
        start = clock()
        end = math.inf if duration_s is None else start + duration_s
        deadline = start + period
        on_arrival = self.cfg.service.drain_on_arrival
        skip_idle = self.cfg.service.skip_idle_ticks and not on_arrival
        self.publisher.heartbeat(self.health)
        while not self._stop:
            while not self._stop:
                remaining = deadline - clock()
                if remaining <= 0:
                    break
                if not on_arrival:
                    # Bounded, so a stop request (from a signal handler) is seen soon.
                    time.sleep(min(remaining, _MAX_SLEEP_S))
                elif link.wait_readable(remaining):
                    self._drain(clock())
            if self._stop:
                break
            t_tick = clock()
            self._drain(t_tick)
            self._tick(t_tick)
            self.stats.ticks += 1
            done = clock()
            self.stats.max_tick_ms = max(self.stats.max_tick_ms, (done - t_tick) * 1e3)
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
        self._final_save()
        return self.final_stats()

    # -----------------------------------------------------------------------------------------

    def _drain(self, now: float) -> None:
        msgs = self.link.recv_all(_MAX_MESSAGES)
        if not msgs:
            return
        self.stats.drains += 1
        self.stats.messages_in += len(msgs)
        route = self.router.route
        for msg in msgs:
            try:
                item = mm.decode_stream(msg)
                if item is not None:
                    route(item, now)
                    continue
                ctl = mm.decode_control(msg)
            except mm.MessageError:
                self.stats.malformed += 1
                continue
            if isinstance(ctl, mm.ParamRequestList | mm.ParamRequestRead | mm.ParamSet):
                self._requests.append(ctl)

    def _process(self, now: float) -> None:
        """Align everything received so far and advance the estimator over it."""
        inp = self.router.collect()
        self.aligner.add_gyro(inp.gyro_t_us, inp.gyro_rad_s)
        self.aligner.add_accel(inp.accel_t_us, inp.accel_m_s2)
        blocks = self.aligner.take()
        self.engine.feed(blocks, *inp.fc_accel(), inp.attitudes)  # fc_accel(): measured rows only
        self._last_process_s = now
        if blocks:
            self._last_grid_s = now

    def _tick(self, now: float) -> None:
        if now >= self._next_process_s or self._requests:
            self._process(now)
        c = self.aligner.counters
        dropped_total = c.accel_dropped + c.gyro_dropped
        dropped_now = dropped_total - self._dropped_seen
        self._dropped_seen = dropped_total
        transition = self.monitor.update(HealthInputs(
            now_s=now, gyro_age_s=self._age(self.router.last_gyro_s, now),
            accel_age_s=self._age(self.router.last_accel_s, now),
            grid_age_s=self._age(self._last_grid_s, now), phase=self.engine.phase,
            finite=self.engine.finite, rejections_in_a_row=self.engine.rejections_in_a_row,
            dropped=dropped_now))
        if transition is not None:
            self._on_transition(transition)
        if self._requests:
            self._answer_params(now)
        for text in self.engine.notices:
            self._pending_text.append((dialect.MAV_SEVERITY_WARNING, f"CMP: {text}"))
        self.engine.notices.clear()
        for severity, text in self._pending_text:
            self.publisher.statustext(severity, text)
        self._pending_text.clear()
        self.publisher.publish(now, self.health, self.engine)
        # Next time the estimator must be current: the next output, and at least once a window
        # (so the filter keeps pace when every output is off).
        self._next_process_s = min(self.publisher.next_due_s(), self._last_process_s + self.cfg.filter.window_s)
        if self._heartbeat.due(now):
            self.publisher.heartbeat(self.health)
        if self._status.due(now):
            self._send_status(now)
        if self.cfg.service.state_file is not None and self._save.due(now):
            self._save_state()

    def _next_work_s(self) -> float:
        """The earliest time a tick has something to do (monotonic s)."""
        due = min(self._next_process_s, self._heartbeat.next_s, self._status.next_s)
        if self.cfg.service.state_file is not None:
            due = min(due, self._save.next_s)
        return due

    @staticmethod
    def _age(last_s: float | None, now: float) -> float:
        return math.inf if last_s is None else now - last_s

    def _on_transition(self, tr: Transition) -> None:
        if tr.new is Health.FAILED:
            # The attitude cannot be trusted any more: re-align; keep a finite bias.
            self.engine.reset(keep_state=self.engine.finite)
        elif tr.new is Health.WAITING and tr.old is Health.ALIGNING:
            self.engine.reset(keep_state=True)
        text = f"CMP: {tr.new.name}"
        if tr.new is Health.RUNNING and tr.old is Health.ALIGNING and self.engine.last_start is not None:
            text += f" ({self.engine.last_start.text()})"
        elif tr.reason:
            text += f" ({tr.reason})"
        self.publisher.statustext(tr.new.severity, text)

    # -----------------------------------------------------------------------------------------
    # PARAM protocol

    def _for_us(self, target_system: int, target_component: int) -> bool:
        return (target_system in (0, self.cfg.link.system_id)
                and target_component in (0, self.cfg.link.component_id))

    def _send_param(self, index: int) -> None:
        t = self.params
        self.publisher.param_value(t.name(index), t.value(index), index, t.count)

    def _answer_params(self, now: float) -> None:
        requests, self._requests = self._requests, []
        for req in requests:
            if not isinstance(req, mm.ParamRequestList | mm.ParamRequestRead | mm.ParamSet):
                continue
            if not self._for_us(req.target_system, req.target_component):
                continue
            self.stats.param_requests += 1
            if isinstance(req, mm.ParamRequestList):
                for i in range(self.params.count if self.params.admit_list(now) else 0):  # rate limited
                    self._send_param(i)
            elif isinstance(req, mm.ParamRequestRead):
                index = req.index if req.index >= 0 else self.params.index_of(req.name)
                if index is not None and 0 <= index < self.params.count:
                    self._send_param(index)
            else:
                result = self.params.request(req, now)  # write policy, rate limit, change announced
                if result is None:
                    continue  # unknown name: the protocol says stay silent
                if result.message is not None:
                    self.publisher.statustext(dialect.MAV_SEVERITY_WARNING, f"CMP: {result.message}")
                if result.effect is not None:
                    self._apply(result.effect, now)
                self._send_param(result.index)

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
    # Status, state file, statistics

    def _errors_count(self) -> tuple[int, int, int, int]:
        c = self.aligner.counters
        return (c.accel_dropped + c.gyro_dropped, c.late + c.duplicates, self.stats.overruns,
                self.engine.counters.rejected_windows)

    def _send_status(self, now: float) -> None:
        cpu = time.process_time()
        cpu0, wall0 = self._cpu_prev
        self._load = (cpu - cpu0) / max(now - wall0, 1e-9)
        self._cpu_prev = (cpu, now)
        c = self.aligner.counters
        cur = (c.accel_dropped + c.gyro_dropped, c.grid_samples, c.gyro_samples_in, c.gyro_dropped)
        d = [a - b for a, b in zip(cur, self._status_prev, strict=True)]
        self._status_prev = cur
        expected = d[1] + d[2] + d[3]
        drop_rate = d[0] / expected if expected > 0 else 0.0
        if d[0] > 0:
            self.publisher.statustext(dialect.MAV_SEVERITY_WARNING,
                                      f"CMP: {d[0]} samples dropped (total {cur[0]})")
        T = self.cfg.service.stale_timeout_s
        self.publisher.sys_status(
            gyro_ok=self._age(self.router.last_gyro_s, now) <= T,
            accel_ok=self._age(self.router.last_accel_s, now) <= T,
            estimate_ok=self.health is Health.RUNNING, load_fraction=self._load,
            drop_rate_fraction=drop_rate, errors_count=self._errors_count())

    def _save_state(self) -> None:
        path = self.cfg.service.state_file
        saved = self.engine.export()
        if path is None or saved is None:
            return
        try:
            save_state(path, saved, health=self.health, cfg=self.cfg)  # not while DEGRADED/FAILED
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
        cpu = time.process_time() - self._cpu_start
        s, c = self.stats, self.aligner.counters
        est = self.engine.estimate()
        return {
            "event": "stats", "wall_s": round(wall, 3), "cpu_s": round(cpu, 3),
            "cpu_fraction": round(cpu / wall, 4) if wall > 0 else None,
            "ticks": s.ticks, "overruns": s.overruns, "skipped_ticks": s.skipped_ticks, "idle_ticks": s.idle_ticks,
            "overrun_fraction": round(s.overruns / s.ticks, 6) if s.ticks else 0.0,
            "max_tick_ms": round(s.max_tick_ms, 3), "drains": s.drains,
            "packets_in": self.link.packets_received, "packets_out": self.link.packets_sent,
            "bad_packets": self.link.bad_packets, "malformed": s.malformed,
            "gyro_samples": c.gyro_samples_in, "accel_samples": c.accel_samples_in,
            "grid_samples": c.grid_samples, "samples_dropped": c.accel_dropped + c.gyro_dropped,
            "accel_dropped": c.accel_dropped, "gyro_dropped": c.gyro_dropped, "late": c.late,
            "duplicates": c.duplicates, "skipped": c.skipped, "discontinuities": c.discontinuities,
            "non_finite": c.non_finite,
            "rejected_batches": self.router.counters.rejected_batches,
            **self.engine.counters.as_dict(),
            "param_requests": s.param_requests, "health": self.health.value,
            "health_changes": self.monitor.transitions,
            "gyro_bias_rad_s": [float(v) for v in est.gyro_bias_rad_s],
            "outputs": dict(sorted(self.publisher.sent.items())),
        }


# ---------------------------------------------------------------------------------------------


@contextmanager
def _stop_on_signals(service: Service) -> Iterator[None]:
    """SIGTERM/SIGINT ask the loop to stop (only the main thread may install handlers)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: FrameType | None) -> None:
        service.request_stop()

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def _resume(cfg: Config, log: Callable[[str], None]) -> SavedState | None:
    path = cfg.service.state_file
    if path is None:
        return None
    check_writable(path)
    try:
        saved = load_state(path, cfg=cfg, max_age_s=cfg.service.state_max_age_s)  # layout, age checked
    except InputDataError as exc:
        log(f"warning: {exc}; starting without it")  # a bad file must not ground the vehicle
        return None
    if saved is not None and not np.all(np.isfinite(saved.gyro_bias_rad_s)):
        return None
    return saved


def run_service(config_path: str, *, link_url: str | None = None, duration_s: float | None = None,
                stats_path: str | None = None) -> int:
    """`companion run`: load the config, open the link, loop until SIGTERM/SIGINT or the duration."""
    def log(text: str) -> None:
        print(f"companion: {text}", file=sys.stderr, flush=True)

    cfg = load_config(config_path)
    if duration_s is not None and not duration_s > 0:
        raise CompanionError(f"--duration: must be > 0, got {duration_s:g}")
    resume = _resume(cfg, log)
    url = link_url or cfg.link.url
    key = signing_key(cfg.link)  # hex, key file or passphrase (companion.mavlink.signing)
    link = open_link(url, baud=cfg.link.baud, system_id=cfg.link.system_id, component_id=cfg.link.component_id,
                     signing_key=key, tlog_path=cfg.link.tlog, signing_timestamp_file=cfg.link.signing_timestamp_file)
    try:
        service = Service(cfg, link, resume=resume, log=log)
        with _stop_on_signals(service):
            log(f"running on {url} as {cfg.link.system_id}/{cfg.link.component_id}"
                + (f", resumed bias {np.round(resume.gyro_bias_rad_s, 6).tolist()} rad/s" if resume else ""))
            stats = service.run(duration_s)
    finally:
        link.close()
    line = json.dumps(stats)
    print(line, file=sys.stderr, flush=True)
    if stats_path is not None:
        try:
            Path(stats_path).write_text(line + "\n", encoding="utf-8")
        except OSError as exc:
            raise CompanionError(f"{stats_path}: cannot write stats ({exc.strerror})") from None
    return 0
