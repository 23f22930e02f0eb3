"""What goes into ODOMETRY: attitude variances in the autopilot's axes, quality, reset counter.

The autopilots fuse our heading through ODOMETRY (docs/design.md, "Autopilot integration
(ODOMETRY)").  This module decides its content from the engine; ``messages.encode_odometry``
packs it.

* Variances: the filter's attitude-error covariance (``DriftFilter.attitude_cov``, a small
  rotation in NED) converted to ZYX roll / pitch / yaw variances with the Euler Jacobian at the
  current attitude (``estimator.euler``).  It is the error relative to the attitude the filter
  started from, whose own σ the filter starts with (``startup.Alignment.attitude_sigma_rad``:
  the flight controller's attitude to ``navigation.reference_*_sigma_deg``; from gravity alone
  the heading is unknown, σ = π/√3, so quality 1 and the autopilot does not take it).  Methods
  without an attitude state (``paper``, ``off``) get a conservative bound instead: the start's
  variance plus the gyro bias prior integrated since the alignment, σ² = σ_b² T² + N² T per axis
  (capped at π²), and quality 0 (unknown).
* Quality: -1 when the service has failed, 0 when the variance is not estimated, otherwise
  100 · (1 deg / σ_yaw) clipped to 1..100 (100 for σ_yaw ≤ 1 deg, 20 at 5 deg, 10 at 10 deg),
  at most 50 while degraded.  ArduPilot's VISO_QUAL_MIN and PX4's EKF2_EV_QMIN compare with it.
* Reset counter: +1 on every (re-)alignment and whenever the attitude jumps, i.e. moves between
  two outputs by more than the corrected rate explains (1.5 |ω| Δt + 1 deg); PX4 resets its yaw
  to ours when it changes, ArduPilot records the reset time.
* Spacing: consecutive stamps at least 21 ms apart (ArduPilot keeps one external-nav sample per
  20 ms and drops the others).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from companion.config import Config
from companion.estimator.euler import euler_covariance_one
from companion.records import record
from companion.service.health import Health

Array = NDArray[np.float64]

QUALITY_FAILED = -1
QUALITY_UNKNOWN = 0
# σ_yaw at which the quality is 100; below that the autopilots' own floors (5 deg in ArduPilot's
# EKF3) dominate anyway.
QUALITY_FULL_SIGMA_RAD = math.radians(1.0)
QUALITY_DEGRADED_MAX = 50
MIN_SPACING_US = 21_000
_JUMP_RATE_FACTOR = 1.5
_JUMP_MARGIN_RAD = math.radians(1.0)
_MAX_VARIANCE_RAD2 = math.pi ** 2


def quality_from_yaw_sigma(sigma_yaw_rad: float) -> int:
    """1..100 from the yaw σ: 100 · (1 deg / σ), clipped."""
    if not math.isfinite(sigma_yaw_rad):
        return 1
    if sigma_yaw_rad <= QUALITY_FULL_SIGMA_RAD:
        return 100
    return max(1, min(100, round(100.0 * QUALITY_FULL_SIGMA_RAD / sigma_yaw_rad)))


def prior_attitude_variance(cfg: Config, elapsed_s: float) -> float:
    """Per-axis attitude variance (rad²) of a gyro whose bias is known only from the prior."""
    g = cfg.sensors.gyro
    t = max(0.0, elapsed_s)
    var = (g.bias_sigma_rad_s ** 2 + g.markov_sigma_rad_s ** 2) * t * t + g.noise_density_rad_s_rthz ** 2 * t
    return float(min(var, _MAX_VARIANCE_RAD2))


def _angle_between_rad(q_a: Array, q_b: Array) -> float:
    """Angle of the rotation between two unit quaternions (either sign)."""
    aw, ax, ay, az = np.asarray(q_a, dtype=float).tolist()
    bw, bx, by, bz = np.asarray(q_b, dtype=float).tolist()
    dot = abs(aw * bw + ax * bx + ay * by + az * bz)
    return 2.0 * math.acos(min(1.0, dot / math.sqrt(float(q_a @ q_a) * float(q_b @ q_b))))


@record
class OdometryContent:
    t_us: int
    q_nb: tuple[float, float, float, float]
    attitude_var_rpy_rad2: tuple[float, float, float]
    quality: int
    reset_counter: int


class OdometryTracker:
    """Keeps the reset counter and the last output; builds each ODOMETRY's content."""

    def __init__(self) -> None:
        self.reset_counter = 0
        self._alignments: int | None = None
        self._last_t_us: int | None = None
        self._last_q: Array | None = None
        self._last_var: tuple[float, float, float] | None = None
        self._failed_told = False

    def spaced(self, t_us: int) -> bool:
        """Whether an output stamped t_us would be far enough from the previous one."""
        return self._last_t_us is None or t_us - self._last_t_us >= MIN_SPACING_US

    def spacing_wait_us(self, t_us: int) -> int:
        """Sensor µs until a stamp would be spaced from the previous one (0: it is now)."""
        return 0 if self._last_t_us is None else max(0, self._last_t_us + MIN_SPACING_US - t_us)

    def content(self, cfg: Config, health: Health, t_us: int, q_nb: Array, rate_rad_s: Array,
                attitude_cov_n: Array | None, alignments: int, elapsed_s: float,
                start_var_n_rad2: Array | None = None) -> OdometryContent:
        """The next ODOMETRY while running or degraded; records it as sent.  Without an attitude
        covariance the bound is the prior's growth plus the start attitude's variance
        (`start_var_n_rad2`, NED; north/east/down taken as roll/pitch/yaw: a bound, not a rotation)."""
        q = np.asarray(q_nb, dtype=float)
        w, x, y, z = q.tolist()
        self._failed_told = False
        if self._alignments is not None and alignments != self._alignments:
            self.reset_counter += 1
        elif self._last_q is not None and self._last_t_us is not None:
            dt_s = max(0.0, (t_us - self._last_t_us) * 1e-6)
            rate = np.asarray(rate_rad_s, dtype=float)
            # |ω| as np.linalg.norm takes it (the root of the dot product), without its wrapper.
            allowed = _JUMP_RATE_FACTOR * math.sqrt(float(rate.dot(rate))) * dt_s + _JUMP_MARGIN_RAD
            if _angle_between_rad(q, self._last_q) > allowed:
                self.reset_counter += 1
        self._alignments = alignments
        if attitude_cov_n is not None and bool(np.isfinite(attitude_cov_n).all()):
            cov = euler_covariance_one((w, x, y, z), attitude_cov_n)
            var = tuple(min(max(v, 0.0), _MAX_VARIANCE_RAD2) for v in cov.diagonal().tolist())
            quality = quality_from_yaw_sigma(math.sqrt(var[2]))
        else:
            v = prior_attitude_variance(cfg, elapsed_s)
            start = np.zeros(3) if start_var_n_rad2 is None else np.asarray(start_var_n_rad2, dtype=float)
            var = tuple(float(min(v + float(s0), _MAX_VARIANCE_RAD2)) for s0 in start)
            quality = QUALITY_UNKNOWN
        if health is Health.DEGRADED and quality > QUALITY_UNKNOWN:
            quality = min(quality, QUALITY_DEGRADED_MAX)
        variances = (var[0], var[1], var[2])
        self._last_t_us, self._last_q, self._last_var = t_us, q, variances
        return OdometryContent(t_us, (w, x, y, z), variances, quality, self.reset_counter)

    def failed(self, t_us: int) -> OdometryContent | None:
        """After a failure: the last attitude with quality -1 (so the autopilot drops it), once."""
        if self._last_q is None or self._last_var is None or self._failed_told:
            return None
        self._failed_told = True
        w, x, y, z = (float(c) for c in self._last_q)
        self._last_t_us = t_us
        return OdometryContent(t_us, (w, x, y, z), self._last_var, QUALITY_FAILED, self.reset_counter)
