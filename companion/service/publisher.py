"""Everything the service sends: outputs at their rates, heartbeat, status, text, parameters.

Outputs are published on the loop's ticks when their rate timer is due, and only when a newer
sample has arrived since the last one of their kind (a stalled input produces no repeated,
stale outputs).  Every output is stamped with the sensor time of the newest grid sample it
includes, in the inputs' time base (``time_usec``, or ``time_boot_ms`` = that / 1000).

What each health state publishes (fail safe: consumers see outputs stop rather than see wrong
ones):

* WAITING: HEARTBEAT and SYS_STATUS only;
* ALIGNING: plus GYRO_DRIFT_ESTIMATE (health 1) with the bias the filter will start from (the
  resumed one, or zero with the prior's σ); no attitude, no rates;
* RUNNING / DEGRADED: plus HIGHRES_IMU (gyro − bias at the newest grid sample, under its own
  ``outputs.highres_imu_id``; its accelerometer fields pass the flight controller's newest
  accelerometer through), ATTITUDE_QUATERNION and ATTITUDE (attitude carried to the newest
  sample, rates = gyro − bias), as configured, and ODOMETRY for the autopilot (own rate
  ``outputs.odometry_rate_hz``, stamps at least 21 ms apart; content from
  ``service.odometry``) unless ``outputs.autopilot`` is ``none``;
* FAILED: GYRO_DRIFT_ESTIMATE with health 3 while samples arrive; never a new attitude (the
  filter is discarded when its estimate is not finite, and re-aligns); ODOMETRY repeats the last
  attitude with quality -1, which both autopilots drop (VISO_QUAL_MIN / EKF2_EV_QMIN ≥ 0 / 1).

The stamps are grid times: the aligner emits a grid sample only once flight-controller gyro
samples bracket it, and the accelerometer board shares the flight controller's time base (the
aligner pairs the two streams by time), so every stamp is in the flight controller's
``time_usec`` base, the clock ArduPilot's jitter correction and PX4's timesync map from.
"""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
from numpy.typing import NDArray

from companion.config import OutputsConfig
from companion.ingest.engine import Engine
from companion.mavlink import messages as mm
from companion.mavlink.link import Link
from companion.service.health import Health
from companion.service.odometry import OdometryContent, OdometryTracker

# A pending ODOMETRY (its stamp too close to the previous one) is tried again when the newest
# sample will be far enough from the previous stamp (sensor time runs with ours), at least this
# much later (s).
_ODOMETRY_RETRY_MIN_S = 0.001

Array = NDArray[np.float64]


class RateTimer:
    """Due at `rate_hz` on the monotonic clock: next += period; after a stall of more than a
    period the periods missed are skipped, not made up (no burst), and the phase is kept."""

    def __init__(self, rate_hz: float, now_s: float) -> None:
        self.period_s = 1.0 / rate_hz
        self.next_s = now_s

    def due(self, now_s: float) -> bool:
        if now_s < self.next_s:
            return False
        self.next_s += self.period_s
        behind = now_s - self.next_s
        if behind > self.period_s:
            # Onto the first instant of its own grid after now: timers started together stay in
            # phase (the ODOMETRY's every other output tick), where `now + period` parted them.
            self.next_s += (math.floor(behind / self.period_s) + 1) * self.period_s
        return True


class Publisher:
    def __init__(self, link: Link, outputs: OutputsConfig, now_s: float) -> None:
        self.link = link
        self.outputs = outputs
        self.sent: Counter[str] = Counter()
        self._out = RateTimer(outputs.rate_hz, now_s)
        self._drift = RateTimer(outputs.drift_estimate_rate_hz, self._drift_phase(outputs, now_s))
        self._odom = RateTimer(outputs.odometry_rate_hz, now_s)
        self._odom_pending = False  # due, waiting for a stamp 21 ms after the previous one
        self._odom_retry_s = now_s
        self.odometry = OdometryTracker()
        self._last_out_t: int | None = None
        self._last_drift_t: int | None = None
        self._last_drift_health: Health | None = None
        self._head_now: tuple[Array | None, Array] | None = None  # _head's, during one publish

    def reconfigure(self, outputs: OutputsConfig, now_s: float) -> None:
        if outputs.rate_hz != self.outputs.rate_hz:
            self._out = RateTimer(outputs.rate_hz, now_s)
        if outputs.drift_estimate_rate_hz != self.outputs.drift_estimate_rate_hz:
            self._drift = RateTimer(outputs.drift_estimate_rate_hz, self._drift_phase(outputs, now_s))
        if outputs.odometry_rate_hz != self.outputs.odometry_rate_hz:
            self._odom = RateTimer(outputs.odometry_rate_hz, now_s)
        self.outputs = outputs

    @staticmethod
    def _drift_phase(outputs: OutputsConfig, now_s: float) -> float:
        # In phase with the attitude outputs: it then rides on their ticks (one wake-up and one
        # estimator advance fewer each time; it costs a few tens of µs on that tick).
        return now_s

    def next_due_s(self) -> float:
        """When the next output of the enabled kinds is due (inf when none is enabled)."""
        o = self.outputs
        due = float("inf")
        if o.highres_imu or o.attitude_quaternion or o.attitude:
            due = self._out.next_s
        if self._odometry_on():
            # A pending ODOMETRY is retried on the next tick (its stamp was too close).
            due = min(due, self._odom.next_s, self._odom_retry_s if self._odom_pending else math.inf)
        if o.drift_estimate:
            due = min(due, self._drift.next_s)
        return due

    def _odometry_on(self) -> bool:
        return self.outputs.odometry and self.outputs.autopilot != "none"

    def _send(self, name: str, msg: object) -> None:
        if isinstance(msg, mm.Fields):
            self.link.send_fields(msg)  # the per-tick outputs: packed straight into their frames
        else:
            self.link.send(msg)
        self.sent[name] += 1

    def _head(self, engine: Engine) -> tuple[Array | None, Array]:
        """The head attitude and the corrected rate, computed once per publish: the ODOMETRY and
        the attitude outputs of one tick are of the same estimator state."""
        if self._head_now is None:
            self._head_now = (engine.head_attitude(), engine.corrected_rate())
        return self._head_now

    def publish(self, now_s: float, health: Health, engine: Engine) -> None:
        self._head_now = None
        try:
            self._publish(now_s, health, engine)
        finally:
            self._head_now = None

    def _publish(self, now_s: float, health: Health, engine: Engine) -> None:
        # The timers run whatever the state, so the output phase (and next_due_s) stays regular.
        out_due = self._out.due(now_s)
        drift_due = self._drift.due(now_s)
        self._odom_pending = self._odom.due(now_s) or self._odom_pending
        t = engine.newest_t_us
        if t is None:
            self._odom_pending = False
            return
        o = self.outputs
        if health in (Health.RUNNING, Health.DEGRADED) and out_due and t != self._last_out_t:
            head, corrected = self._head(engine)
            if head is not None:
                rate = corrected.tolist()
                q = head.tolist()
                # HIGHRES_IMU first: it carries the µs stamp a listener can pair the attitude
                # messages (ms stamps) of the same tick with.
                if o.highres_imu:
                    self._send("HIGHRES_IMU", mm.highres_imu_fields(t, rate, engine.newest_fc_accel_m_s2.tolist(),
                                                                    o.highres_imu_id))
                if o.attitude_quaternion:
                    self._send("ATTITUDE_QUATERNION", mm.attitude_quaternion_fields(t, q, rate))
                if o.attitude:
                    self._send("ATTITUDE", mm.attitude_fields(t, q, rate))
                self._last_out_t = t
        # A new estimate, or the same one under a new health (inputs gone stale): a listener's
        # last GYRO_DRIFT_ESTIMATE always carries the current health.
        fresh = t != self._last_drift_t or health is not self._last_drift_health
        if o.drift_estimate and health is not Health.WAITING and drift_due and fresh:
            self.drift_estimate(health, engine)
        if not self._odometry_on() or health not in (Health.RUNNING, Health.DEGRADED, Health.FAILED):
            self._odom_pending = False  # nothing to send: no retries
        elif self._odom_pending or health is Health.FAILED:
            # The rates and the attitude above are on their consumers' latency path; ODOMETRY,
            # for the autopilot, is built after they have left (its age on arrival is what the
            # autopilot's VISO_DELAY_MS / EKF2_EV_DELAY is set to).  A failure is told at once
            # (it may last one tick: the service re-aligns right after).
            self.link.send_held()
            wait_us = self._publish_odometry(health, engine, t)
            self._odom_retry_s = now_s + max(_ODOMETRY_RETRY_MIN_S, wait_us * 1e-6)

    def drift_estimate(self, health: Health, engine: Engine) -> None:
        """Send GYRO_DRIFT_ESTIMATE now (also on stop, so the last one carries the final health)."""
        t = engine.newest_t_us
        if t is None or not self.outputs.drift_estimate:
            return
        est = engine.estimate()
        self._send("GYRO_DRIFT_ESTIMATE", mm.drift_estimate_fields(
            t, est.gyro_bias_rad_s.tolist(), est.gyro_bias_std_rad_s.tolist(),
            est.accel_bias.tolist(), est.nis, est.method_code, health.code))
        self._last_drift_t = t
        self._last_drift_health = health

    def _publish_odometry(self, health: Health, engine: Engine, t: int) -> int:
        """Send the due ODOMETRY; returns 0, or the µs of sensor time until a stamp would be
        spaced far enough from the previous one (it then stays pending)."""
        odo = self.odometry
        content: OdometryContent | None = None
        if health is Health.FAILED:
            # Told once, at the newest stamp even when the inputs stopped (no new sample).
            content = odo.failed(t)
        elif not odo.spaced(t):
            return odo.spacing_wait_us(t)  # stays pending
        else:
            q, corrected = self._head(engine)
            if q is None or engine.driver is None:
                self._odom_pending = False
                return 0
            start = engine.last_start
            elapsed_s = 0.0 if start is None else (t - start.t_us) * 1e-6
            content = odo.content(engine.cfg, health, t, q, corrected, engine.attitude_cov(),
                                  engine.counters.alignments, elapsed_s, engine.start_attitude_var())
        self._odom_pending = False
        if content is not None:
            self._send("ODOMETRY", mm.odometry_fields(
                content.t_us, content.q_nb, content.attitude_var_rpy_rad2, content.quality,
                content.reset_counter, self.outputs.autopilot))
        return 0

    def heartbeat(self, health: Health) -> None:
        self._send("HEARTBEAT", mm.encode_heartbeat(self.link.mav, health.code))

    def sys_status(self, *, gyro_ok: bool, accel_ok: bool, estimate_ok: bool, load_fraction: float,
                   drop_rate_fraction: float, errors_count: tuple[int, int, int, int]) -> None:
        self._send("SYS_STATUS", mm.encode_sys_status(
            self.link.mav, gyro_ok=gyro_ok, accel_ok=accel_ok, estimate_ok=estimate_ok,
            load_fraction=load_fraction, drop_rate_fraction=drop_rate_fraction,
            errors_comm=self.link.bad_packets, errors_count=errors_count))

    def timesync(self, tc1_ns: int, ts1_ns: int) -> None:
        self._send("TIMESYNC", mm.encode_timesync(self.link.mav, tc1_ns, ts1_ns))

    def statustext(self, severity: int, text: str) -> None:
        self._send("STATUSTEXT", mm.encode_statustext(self.link.mav, severity, text))

    def param_value(self, name: str, value: float, index: int, count: int) -> None:
        self._send("PARAM_VALUE", mm.encode_param_value(self.link.mav, name, value, index, count))
