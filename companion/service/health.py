"""The service's health: explicit states and the rules for moving between them.

States (``Health``) and their GYRO_DRIFT_ESTIMATE.health code / HEARTBEAT.system_status:

    WAITING   1 aligning / CALIBRATING  no input yet (or a stream went silent while aligning)
    ALIGNING  1 aligning / CALIBRATING  both streams flowing; collecting filter.align_s of samples
    RUNNING   0 ok       / ACTIVE       estimating; corrected outputs published
    DEGRADED  2 degraded / CRITICAL     estimating, but an input is stale, the NIS gate rejected
                                        many windows in a row, or many samples were dropped
    FAILED    3 failed   / EMERGENCY    the estimate is not finite, or an input has been silent
                                        for 10x the stale timeout (the attitude is lost)

Transition rules, evaluated every tick in this order (T = service.stale_timeout_s; "a stream"
is the gyro, the accelerometers, or the aligned grid itself, which stops while both inputs flow
when their time bases disagree or a sensor rebooted):

1. any state -> FAILED when the estimate is not finite;
2. WAITING -> ALIGNING when both streams are fresh (newest sample younger than T) and the
   estimator has started collecting alignment samples;
3. ALIGNING -> WAITING when a stream is older than T (the alignment starts over);
   ALIGNING -> RUNNING when the estimator has finished the alignment;
4. RUNNING -> FAILED when a stream is older than 10 T;
   RUNNING -> DEGRADED when a stream is older than T, the NIS gate rejected
   service.max_rejections windows in a row, more than service.max_drop_fraction of the last
   second's samples were dropped, or the filter's calibration
   check finds residuals that follow the specific force ("array calibration suspect");
5. DEGRADED -> FAILED as RUNNING; DEGRADED -> RUNNING after service.recover_s without any of
   the DEGRADED conditions;
6. RUNNING/DEGRADED -> ALIGNING when the estimator restarted its alignment (input time jumped);
7. FAILED -> ALIGNING when both streams are fresh again and the estimator is re-aligning (the
   service restarts the estimator on entering FAILED, keeping the bias when it is finite).

Escalation (``Escalation``, like an autopilot's EKF failsafe), checked in RUNNING and DEGRADED
before rule 4's DEGRADED conditions:

* the NIS gate rejected at least ``max_reject_fraction`` of the last ``window_count`` filter
  windows (a sliding window over windows, so alternating rejections count, not only a run);
* the gyro bias 1-sigma grew beyond ``max_bias_std_rad_s`` (the filter has lost the bias);

-> FAILED with ``Transition.reacquire`` set: the outputs are the raw gyro's (no corrected
attitude), and the service restarts the estimator keeping its state with the covariance
inflated by ``inflate_factor`` (``inflate_state``), so a real bias step can be re-acquired
instead of being rejected for ever.

``HealthInputs.method`` "off" (raw gyro published, e.g. after ``CMP_METHOD 2``) keeps the
service DEGRADED ("method off: raw gyro"): a consumer must not take it for a corrected gyro.

What is published in each state is the service's decision (see ``companion.service.loop``).
"""

from __future__ import annotations

import enum
import math
from collections import deque
from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np

from companion.estimator.methods import Method
from companion.ingest.phase import FAIL_FACTOR, Phase
from companion.mavlink.dialect import companion as dialect
from companion.mavlink.messages import HEALTH_CODES
from companion.records import record

if TYPE_CHECKING:
    from companion.config import Config
    from companion.ingest.state_file import SavedState

__all__ = ["DROP_SPAN_S", "FAIL_FACTOR", "Escalation", "Health", "HealthInputs", "HealthMonitor", "Phase",
           "RejectionWindow", "Transition", "inflate_covariance", "inflate_state"]

# Dropped samples are judged over this span (s) against service.max_drop_fraction.
DROP_SPAN_S = 1.0


class Health(enum.Enum):
    WAITING = "waiting"
    ALIGNING = "aligning"
    RUNNING = "running"
    DEGRADED = "degraded"
    FAILED = "failed"

    @property
    def code(self) -> int:
        """COMPANION_HEALTH value (GYRO_DRIFT_ESTIMATE.health, HEARTBEAT via messages)."""
        return _CODES[self]

    @property
    def severity(self) -> int:
        """MAV_SEVERITY of the STATUSTEXT announcing this state."""
        return _SEVERITY[self]


_CODES: dict[Health, int] = {Health.WAITING: HEALTH_CODES["aligning"], Health.ALIGNING: HEALTH_CODES["aligning"],
          Health.RUNNING: HEALTH_CODES["ok"], Health.DEGRADED: HEALTH_CODES["degraded"],
          Health.FAILED: HEALTH_CODES["failed"]}
_SEVERITY: dict[Health, int] = {Health.WAITING: dialect.MAV_SEVERITY_NOTICE, Health.ALIGNING: dialect.MAV_SEVERITY_INFO,
             Health.RUNNING: dialect.MAV_SEVERITY_INFO, Health.DEGRADED: dialect.MAV_SEVERITY_WARNING,
             Health.FAILED: dialect.MAV_SEVERITY_CRITICAL}


@record
class HealthInputs:
    now_s: float  # monotonic
    gyro_age_s: float  # since the newest gyro sample arrived (inf: never)
    accel_age_s: float
    grid_age_s: float  # since the aligner last produced a grid sample (inf: never)
    phase: Phase
    finite: bool  # the estimate (bias, attitude) is finite
    rejections_in_a_row: int  # NIS-gate rejected windows since the last accepted one
    dropped: int  # samples dropped since the last update
    # For escalation (cumulative counters of the estimator; 0 when not tracked):
    windows_total: int = 0  # filter windows processed
    rejected_total: int = 0  # of which the NIS gate rejected
    gyro_bias_std_rad_s: float = 0.0  # largest 1-sigma of the gyro bias estimate
    method: str = Method.EKF  # the estimator in use (Method.OFF publishes the raw gyro)
    calibration_suspect: bool = False  # the array is not as configured (estimator.leak_check)


@record
class Transition:
    old: Health
    new: Health
    reason: str
    # Escalation: restart the estimator keeping its state with inflate_state(saved, factor).
    reacquire: bool = False


@record
class Escalation:
    """When sustained trouble turns DEGRADED into FAILED (see the module docstring)."""

    window_count: int = 100  # filter windows in the sliding window (5 s at 50 ms windows)
    max_reject_fraction: float = 0.5
    max_bias_std_rad_s: float = math.inf
    inflate_factor: float = 100.0  # covariance multiplier on re-acquisition (10x the sigma)

    @staticmethod
    def for_config(cfg: Config) -> Escalation:
        """Defaults for a config: the bias sigma may not grow past twice its prior."""
        g = cfg.sensors.gyro
        return Escalation(max_bias_std_rad_s=2.0 * float(math.hypot(g.bias_sigma_rad_s, g.markov_sigma_rad_s)))


class RejectionWindow:
    """Fraction of NIS-rejected filter windows among the last ``size``, from cumulative counters.

    Fed once per tick with the totals; each tick's (windows, rejected) chunk is kept until the
    newer chunks cover ``size`` windows.  Memory: at most ``size`` chunks.
    """

    def __init__(self, size: int) -> None:
        if size < 1:
            raise ValueError(f"size must be >= 1, got {size}")
        self.size = size
        self._chunks: deque[tuple[int, int]] = deque()
        self._windows = 0
        self._rejected = 0
        self._last: tuple[int, int] | None = None

    def update(self, windows_total: int, rejected_total: int) -> None:
        last = self._last
        self._last = (windows_total, rejected_total)
        if last is None or windows_total < last[0] or rejected_total < last[1]:
            return  # first sample, or the counters were reset
        n, r = windows_total - last[0], rejected_total - last[1]
        if n <= 0:
            return
        if n >= self.size:  # one chunk covers the whole window: keep its proportion
            r = round(r * self.size / n)
            n = self.size
            self._chunks.clear()
            self._windows = self._rejected = 0
        self._chunks.append((n, r))
        self._windows += n
        self._rejected += r
        while self._chunks and self._windows - self._chunks[0][0] >= self.size:
            n0, r0 = self._chunks.popleft()
            self._windows -= n0
            self._rejected -= r0

    def clear(self) -> None:
        self._chunks.clear()
        self._windows = self._rejected = 0

    @property
    def windows(self) -> int:
        return self._windows

    @property
    def fraction(self) -> float:
        """Rejected share once the window is full (0 before: too few windows to judge)."""
        return self._rejected / self._windows if self._windows >= self.size else 0.0


def inflate_covariance(P: np.ndarray, factor: float) -> np.ndarray:
    """``factor`` × P, symmetrised (the state is kept; only its uncertainty is widened)."""
    if not factor >= 1.0:
        raise ValueError(f"factor must be >= 1, got {factor}")
    out: np.ndarray = 0.5 * (P + P.T) * factor
    return out


def inflate_state(saved: SavedState, factor: float) -> SavedState:
    """A saved estimate with its covariance (and bias sigma) inflated, to re-acquire after FAILED."""
    return replace(saved, P=inflate_covariance(saved.P, factor),
                   gyro_bias_std_rad_s=saved.gyro_bias_std_rad_s * math.sqrt(factor))


class HealthMonitor:
    """Pure state machine: inputs in, a Transition out when the state changes."""

    def __init__(self, stale_timeout_s: float, max_rejections: int, recover_s: float,
                 escalation: Escalation | None = None, max_dropped_per_s: float = 0.0) -> None:
        self.stale_timeout_s = stale_timeout_s
        self.max_rejections = max_rejections
        self.recover_s = recover_s
        # More samples than this dropped within the last DROP_SPAN_S degrade (0: any drop).
        self.max_dropped_per_s = max_dropped_per_s
        self._drops: deque[tuple[float, int]] = deque()
        self._dropped_recent = 0
        self.escalation = escalation or Escalation()
        self.state = Health.WAITING
        self._last_bad_s = -math.inf
        self.transitions = 0
        self._rejections = RejectionWindow(self.escalation.window_count)
        self._escalated = False

    def _escalation_reason(self, inp: HealthInputs) -> str | None:
        e = self.escalation
        fraction = self._rejections.fraction
        if fraction >= e.max_reject_fraction:
            return f"NIS rejected {fraction:.0%} of {self._rejections.windows} windows"
        if inp.gyro_bias_std_rad_s > e.max_bias_std_rad_s:
            return f"bias sigma {math.degrees(inp.gyro_bias_std_rad_s):.3f} deg/s: estimate lost"
        return None

    def _degraded_reason(self, inp: HealthInputs) -> str | None:
        if inp.gyro_age_s > self.stale_timeout_s:
            return f"gyro stale {inp.gyro_age_s:.1f} s"
        if inp.accel_age_s > self.stale_timeout_s:
            return f"accel stale {inp.accel_age_s:.1f} s"
        if inp.grid_age_s > self.stale_timeout_s:
            return f"no aligned sample {inp.grid_age_s:.1f} s"
        if inp.rejections_in_a_row >= self.max_rejections:
            return f"{inp.rejections_in_a_row} NIS rejections"
        if self._dropped_recent > self.max_dropped_per_s * DROP_SPAN_S:
            return f"{self._dropped_recent} samples dropped in {DROP_SPAN_S:g} s"
        if inp.calibration_suspect:
            return "array calibration suspect"
        if inp.method == Method.OFF:
            return "method off: raw gyro"
        return None

    def _count_drops(self, now_s: float, dropped: int) -> None:
        if dropped > 0:
            self._drops.append((now_s, dropped))
            self._dropped_recent += dropped
        while self._drops and self._drops[0][0] <= now_s - DROP_SPAN_S:
            self._dropped_recent -= self._drops.popleft()[1]

    def update(self, inp: HealthInputs) -> Transition | None:
        old = self.state
        self._count_drops(inp.now_s, inp.dropped)
        self._rejections.update(inp.windows_total, inp.rejected_total)
        self._escalated = False
        new, reason = self._next(inp)
        if new is old:
            return None
        self.state = new
        self.transitions += 1
        reacquire = new is Health.FAILED and self._escalated
        if new is Health.FAILED:
            self._rejections.clear()  # judge the re-acquired filter on its own windows
        return Transition(old, new, reason, reacquire)

    def _next(self, inp: HealthInputs) -> tuple[Health, str]:
        s, T = self.state, self.stale_timeout_s
        streams_fresh = max(inp.gyro_age_s, inp.accel_age_s) <= T
        oldest = max(inp.gyro_age_s, inp.accel_age_s, inp.grid_age_s)
        fresh = oldest <= T
        if not inp.finite:
            return Health.FAILED, "estimate not finite"
        if s is Health.WAITING:
            if streams_fresh and inp.phase is not Phase.IDLE:
                return Health.ALIGNING, "inputs flowing"
            return s, ""
        if s is Health.ALIGNING:
            if not fresh:
                return Health.WAITING, "input stale while aligning" if not streams_fresh else "no aligned sample"
            if inp.phase is Phase.RUNNING:
                return Health.RUNNING, "aligned"
            return s, ""
        if s is Health.FAILED:
            if streams_fresh and inp.phase is not Phase.IDLE:
                return Health.ALIGNING, "re-aligning"
            return s, ""
        # RUNNING or DEGRADED
        if oldest > FAIL_FACTOR * T:
            return Health.FAILED, f"input silent {oldest:.1f} s"
        if inp.phase is not Phase.RUNNING:
            return Health.ALIGNING, "input time jumped: re-aligning"
        escalate = self._escalation_reason(inp)
        if escalate is not None:
            self._escalated = True
            return Health.FAILED, escalate
        reason = self._degraded_reason(inp)
        if reason is not None:
            self._last_bad_s = inp.now_s
            return Health.DEGRADED, reason
        if s is Health.DEGRADED and inp.now_s - self._last_bad_s >= self.recover_s:
            return Health.RUNNING, "recovered"
        return s, ""
