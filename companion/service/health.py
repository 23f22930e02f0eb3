"""The service's health: explicit states and the rules for moving between them.

States (``Health``) and their GYRO_DRIFT_ESTIMATE.health code / HEARTBEAT.system_status:

    WAITING   1 aligning / CALIBRATING  no input yet (or a stream went silent while aligning)
    ALIGNING  1 aligning / CALIBRATING  both streams flowing; collecting filter.align_s of samples
    RUNNING   0 ok       / ACTIVE       estimating; corrected outputs published
    DEGRADED  2 degraded / CRITICAL     estimating, but an input is stale, the NIS gate rejected
                                        many windows in a row, or samples were dropped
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
   service.max_rejections windows in a row, or samples were dropped;
5. DEGRADED -> FAILED as RUNNING; DEGRADED -> RUNNING after service.recover_s without any of
   the DEGRADED conditions;
6. RUNNING/DEGRADED -> ALIGNING when the estimator restarted its alignment (input time jumped);
7. FAILED -> ALIGNING when both streams are fresh again and the estimator is re-aligning (the
   service restarts the estimator on entering FAILED, keeping the bias when it is finite).

What is published in each state is the service's decision (see ``companion.service.loop``).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from companion.ingest.phase import FAIL_FACTOR, Phase
from companion.mavlink.dialect import companion as dialect
from companion.mavlink.messages import HEALTH_CODES

__all__ = ["FAIL_FACTOR", "Health", "HealthInputs", "HealthMonitor", "Phase", "Transition"]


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


@dataclass(frozen=True, slots=True)
class HealthInputs:
    now_s: float  # monotonic
    gyro_age_s: float  # since the newest gyro sample arrived (inf: never)
    accel_age_s: float
    grid_age_s: float  # since the aligner last produced a grid sample (inf: never)
    phase: Phase
    finite: bool  # the estimate (bias, attitude) is finite
    rejections_in_a_row: int  # NIS-gate rejected windows since the last accepted one
    dropped: int  # samples dropped since the last update


@dataclass(frozen=True, slots=True)
class Transition:
    old: Health
    new: Health
    reason: str


class HealthMonitor:
    """Pure state machine: inputs in, a Transition out when the state changes."""

    def __init__(self, stale_timeout_s: float, max_rejections: int, recover_s: float) -> None:
        self.stale_timeout_s = stale_timeout_s
        self.max_rejections = max_rejections
        self.recover_s = recover_s
        self.state = Health.WAITING
        self._last_bad_s = -math.inf
        self.transitions = 0

    def _degraded_reason(self, inp: HealthInputs) -> str | None:
        if inp.gyro_age_s > self.stale_timeout_s:
            return f"gyro stale {inp.gyro_age_s:.1f} s"
        if inp.accel_age_s > self.stale_timeout_s:
            return f"accel stale {inp.accel_age_s:.1f} s"
        if inp.grid_age_s > self.stale_timeout_s:
            return f"no aligned sample {inp.grid_age_s:.1f} s"
        if inp.rejections_in_a_row >= self.max_rejections:
            return f"{inp.rejections_in_a_row} NIS rejections"
        if inp.dropped > 0:
            return f"{inp.dropped} samples dropped"
        return None

    def update(self, inp: HealthInputs) -> Transition | None:
        old = self.state
        new, reason = self._next(inp)
        if new is old:
            return None
        self.state = new
        self.transitions += 1
        return Transition(old, new, reason)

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
        reason = self._degraded_reason(inp)
        if reason is not None:
            self._last_bad_s = inp.now_s
            return Health.DEGRADED, reason
        if s is Health.DEGRADED and inp.now_s - self._last_bad_s >= self.recover_s:
            return Health.RUNNING, "recovered"
        return s, ""
