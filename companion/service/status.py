"""What the service reports about itself: SYS_STATUS every second and the final statistics.

SYS_STATUS carries: load = process CPU fraction over the last second; drop_rate_comm = samples
dropped / samples expected over the last second; errors_count1 = samples dropped in total (grid
positions without an accelerometer sample plus missing gyro samples), errors_count2 = late or
duplicate samples, errors_count3 = tick overruns, errors_count4 = windows rejected by the NIS
gate; errors_comm = corrupt packets (or bad signatures).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict
from typing import Any

from companion.ingest.pipeline import IngestPipeline
from companion.mavlink.dialect import companion as dialect
from companion.mavlink.link import Link
from companion.records import mutable_record
from companion.service.health import Health, HealthMonitor
from companion.service.publisher import Publisher


@mutable_record
class LoopStats:
    ticks: int = 0
    overruns: int = 0  # ticks that ended after the next deadline
    skipped_ticks: int = 0  # deadlines missed entirely (after a long overrun)
    idle_ticks: int = 0  # deadlines slept through because nothing was due (service.skip_idle_ticks)
    max_tick_ms: float = 0.0
    # The same after start-up (from 1 s after the first RUNNING: the alignment's tick excluded),
    # and when it happened (s since the loop started).
    max_tick_running_ms: float = 0.0
    max_tick_running_at_s: float | None = None
    drains: int = 0
    messages_in: int = 0
    malformed: int = 0  # messages of a known type with impossible content
    # CPU time (s, this thread's) by stage: receiving (the link's reads, decoding, routing, the
    # per-message clock models), the estimator (grid and filter, ``_process``), and the rest of
    # each tick (health, parameters, outputs, status).  Where the service's CPU goes.
    cpu_receive_s: float = 0.0
    cpu_estimator_s: float = 0.0
    cpu_outputs_s: float = 0.0


def age_s(last_s: float | None, now: float) -> float:
    """Seconds since `last_s` (monotonic), infinite when never."""
    return math.inf if last_s is None else now - last_s


# While nothing is accepted, bad packets are said in the log at most this often (s).
BAD_PACKETS_LOG_S = 10.0


class StatusReporter:
    """SYS_STATUS arithmetic (per-second differences of the counters) and the final statistics."""

    def __init__(self, pipe: IngestPipeline, publisher: Publisher, stale_timeout_s: float, now: float,
                 log: Callable[[str], None] | None = None) -> None:
        self.pipe = pipe
        self.publisher = publisher
        self.stale_timeout_s = stale_timeout_s
        self._prev = (0, 0, 0, 0)  # dropped, grid, gyro in, gyro dropped at the last SYS_STATUS
        self._bad_prev = 0  # the link's bad packets when last said (or last seen without new ones)
        self._bad_at_s = now
        self._bad_said_s = -math.inf
        self.log = log or (lambda text: None)
        self._cpu_prev = (time.process_time(), now)
        self.load = 0.0

    def errors_count(self, stats: LoopStats) -> tuple[int, int, int, int]:
        c = self.pipe.grid.counters
        return (c.accel_dropped + c.gyro_dropped, c.late + c.duplicates, stats.overruns,
                self.pipe.engine.counters.rejected_windows)

    def send(self, now: float, health: Health, stats: LoopStats) -> None:
        cpu = time.process_time()
        cpu0, wall0 = self._cpu_prev
        self.load = (cpu - cpu0) / max(now - wall0, 1e-9)
        self._cpu_prev = (cpu, now)
        c = self.pipe.grid.counters
        cur = (c.accel_dropped + c.gyro_dropped, c.grid_samples, c.gyro_samples_in, c.gyro_dropped)
        d = [a - b for a, b in zip(cur, self._prev, strict=True)]
        self._prev = cur
        expected = d[1] + d[2] + d[3]
        drop_rate = d[0] / expected if expected > 0 else 0.0
        if d[0] > 0:
            self.publisher.statustext(dialect.MAV_SEVERITY_WARNING, f"CMP: {d[0]} samples dropped (total {cur[0]})")
        bad = self.publisher.link.bad_packets
        if health is Health.WAITING and bad > self._bad_prev and now - self._bad_said_s >= BAD_PACKETS_LOG_S:
            # Nothing accepted, packets refused: a signed link hearing unsigned or MAVLink 1 frames,
            # a wrong key, or corrupt bytes.  Said in the operator's log, not on the link: a refused
            # sender gets nothing back.
            self.log(f"warning: {bad - self._bad_prev} bad packets in {now - self._bad_at_s:.0f} s and no input "
                     "accepted: unsigned or MAVLink 1 frames on a signed link, a wrong key, or corrupt bytes?")
            self._bad_prev, self._bad_at_s, self._bad_said_s = bad, now, now
        elif health is not Health.WAITING or bad == self._bad_prev:
            self._bad_prev, self._bad_at_s = bad, now
        router = self.pipe.router
        self.publisher.sys_status(
            gyro_ok=age_s(router.last_gyro_s, now) <= self.stale_timeout_s,
            accel_ok=age_s(router.last_accel_s, now) <= self.stale_timeout_s,
            estimate_ok=health is Health.RUNNING, load_fraction=self.load,
            drop_rate_fraction=drop_rate, errors_count=self.errors_count(stats))


def final_stats(*, wall_s: float, cpu_s: float, stats: LoopStats, link: Link, pipe: IngestPipeline,
                monitor: HealthMonitor, publisher: Publisher, param_requests: int,
                startup_s: float | None, malformed_by_reason: dict[str, int] | None = None) -> dict[str, Any]:
    """The statistics printed (and written to --stats) when the service stops."""
    c = pipe.grid.counters
    est = pipe.engine.estimate()
    loop = asdict(stats)
    return {
        "event": "stats", "wall_s": round(wall_s, 3), "cpu_s": round(cpu_s, 3),
        "cpu_fraction": round(cpu_s / wall_s, 4) if wall_s > 0 else None,
        "startup_s": None if startup_s is None else round(startup_s, 4),
        **{k: loop[k] for k in ("ticks", "overruns", "skipped_ticks", "idle_ticks")},
        "overrun_fraction": round(stats.overruns / stats.ticks, 6) if stats.ticks else 0.0,
        "max_tick_ms": round(stats.max_tick_ms, 3), "max_tick_running_ms": round(stats.max_tick_running_ms, 3),
        "max_tick_running_at_s": None if stats.max_tick_running_at_s is None else round(stats.max_tick_running_at_s, 3),
        "drains": stats.drains,
        "cpu_s_by_stage": {"receive": round(stats.cpu_receive_s, 3), "estimator": round(stats.cpu_estimator_s, 3),
                           "outputs": round(stats.cpu_outputs_s, 3),
                           "rest": round(cpu_s - stats.cpu_receive_s - stats.cpu_estimator_s - stats.cpu_outputs_s, 3)},
        "packets_in": link.packets_received, "packets_out": link.packets_sent,
        "bad_packets": link.bad_packets, "malformed": stats.malformed,
        "malformed_by_reason": malformed_by_reason or {},
        "gyro_samples": c.gyro_samples_in, "accel_samples": c.accel_samples_in,
        "grid_samples": c.grid_samples, "samples_dropped": c.accel_dropped + c.gyro_dropped,
        "accel_dropped": c.accel_dropped, "gyro_dropped": c.gyro_dropped, "late": c.late,
        "duplicates": c.duplicates, "skipped": c.skipped, "discontinuities": c.discontinuities,
        "non_finite": c.non_finite,
        "rejected_batches": pipe.router.counters.rejected_batches,
        **pipe.engine.counters.as_dict(),
        "param_requests": param_requests, "health": monitor.state.value,
        "health_changes": monitor.transitions,
        "gyro_bias_rad_s": [float(v) for v in est.gyro_bias_rad_s],
        "outputs": dict(sorted(publisher.sent.items())),
        "clocks": None if pipe.clock is None else pipe.clock.summary(),
        "delay": None if pipe.delay is None else pipe.delay.summary(),
        "unmapped_gyro": pipe.unmapped_gyro,
        "implausible_stamps": pipe.implausible_stamps,
    }
