"""Does a recording of the live service replay to the estimate the service published?

The tlog of a live run holds the inputs the service received and, interleaved, its own outputs
(from ``link.system_id`` / ``link.component_id``).  The replay runs the same ingest path on the
same inputs; because the start-up and the estimator do not depend on how the samples were
chunked, the replay's estimate after the same samples must equal the published one:

* GYRO_DRIFT_ESTIMATE stamped t (the newest grid sample at publication; health ok or degraded,
  i.e. the filter running) carries the bias after
  every window the service had completed by then: the windows whose last sample is at or before
  t − lag, to within half a sample (the filter runs ``lag`` samples behind the newest sample when
  ω̇ is used; the stamps are grid times rounded to µs of the flight controller's clock);
* ATTITUDE_QUATERNION (paired with the HIGHRES_IMU of the same tick, which carries its µs stamp)
  is the head attitude at t: the attitude at that window's end carried over the grid samples up
  to t with the bias.

The check reports the largest differences, the bias in units of its σ and the attitude in deg.
"""

from __future__ import annotations

from dataclasses import field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.estimator import attitude as att
from companion.estimator import quaternion as quat
from companion.estimator.base import Windows
from companion.mavlink import messages as mm
from companion.records import mutable_record

Array = NDArray[np.float64]

# GYRO_DRIFT_ESTIMATE.health codes under which the published bias is the running filter's.
_FILTER_RUNNING = (mm.HEALTH_CODES["ok"], mm.HEALTH_CODES["degraded"])


@mutable_record
class LiveOutputs:
    """The service's own outputs found in a recording."""

    drift_t_us: list[int] = field(default_factory=list)
    drift_bias_rad_s: list[tuple[float, float, float]] = field(default_factory=list)
    att_t_us: list[int] = field(default_factory=list)
    att_q_nb: list[tuple[float, float, float, float]] = field(default_factory=list)
    _imu_t_us: int | None = None

    def add(self, item: mm.Decoded | mm.AccelArrayFlat) -> None:
        if isinstance(item, mm.DriftEstimate):
            if item.health not in _FILTER_RUNNING:
                return  # aligning / failed: the prior is published, the filter is not running yet
            self.drift_t_us.append(item.t_us)
            self.drift_bias_rad_s.append(item.gyro_bias_rad_s)
        elif isinstance(item, mm.ImuSample):
            self._imu_t_us = item.t_us  # the µs stamp of this tick's attitude messages
        elif isinstance(item, mm.AttitudeSample) and self._imu_t_us is not None:
            if abs(item.t_us - self._imu_t_us) < 1000:  # ATTITUDE_QUATERNION has ms stamps
                self.att_t_us.append(self._imu_t_us)
                self.att_q_nb.append(item.q_nb)
            self._imu_t_us = None


@mutable_record
class GridRecord:
    """The grid samples the replay filtered (gyro only), for the head attitude at output times."""

    t_us: list[NDArray[np.int64]] = field(default_factory=list)
    gyro_rad_s: list[Array] = field(default_factory=list)


def compare(outputs: LiveOutputs, window_end_t_us: NDArray[np.int64], win: Windows, lag_us: float,
            grid: GridRecord | None, dt_s: float) -> dict[str, Any]:
    """Largest published-vs-replayed differences over the outputs the replay can reproduce."""
    result: dict[str, Any] = {"drift_estimates": 0, "max_bias_diff_sigma": None, "attitudes": 0,
                              "max_attitude_diff_deg": None}
    if not outputs.drift_t_us or win.end_sample.size == 0:
        return result
    # A window is complete once `lag` samples follow its last one.  In µs that is t − lag only to
    # within the rounding of the stamps (grid times mapped to the flight controller's clock and
    # rounded: one pair measured K·dt − 1 µs apart), so the boundary is taken half a sample later.
    complete_us = lag_us - 0.5 * dt_s * 1e6
    t_pub = np.asarray(outputs.drift_t_us, dtype=np.int64)
    # Index of the last window complete at each publication (−1: none yet).
    idx = np.searchsorted(window_end_t_us, t_pub - complete_us, side="right") - 1
    ok = idx >= 0
    if np.any(ok):
        pub = np.asarray(outputs.drift_bias_rad_s, dtype=float)[ok]
        rep = win.gyro_bias_rad_s[idx[ok]]
        sigma = np.maximum(win.gyro_bias_std_rad_s[idx[ok]], 1e-12)
        # The published bias is float32 on the wire: allow its rounding.
        diff = np.maximum(np.abs(pub - rep) - np.abs(rep) * 2.0**-23, 0.0) / sigma
        result["drift_estimates"] = int(np.count_nonzero(ok))
        result["max_bias_diff_sigma"] = float(np.max(diff))
    if grid is None or not outputs.att_t_us or not grid.t_us:
        return result
    g_t = np.concatenate(grid.t_us)
    g_w = np.concatenate(grid.gyro_rad_s)
    t_att = np.asarray(outputs.att_t_us, dtype=np.int64)
    a_idx = np.searchsorted(window_end_t_us, t_att - complete_us, side="right") - 1
    worst = 0.0
    n = 0
    for k in np.flatnonzero(a_idx >= 0):
        w = int(a_idx[k])
        lo = int(np.searchsorted(g_t, window_end_t_us[w], side="right"))
        hi = int(np.searchsorted(g_t, t_att[k], side="right"))
        q = win.q_nb[w]
        if hi > lo:
            pending = g_w[lo:hi]
            inc = att.window_increments(pending, dt_s, pending.shape[0])
            q = att.propagate(q, win.rate_matrix[w] @ att.window_rotation(inc, 0, win.gyro_bias_rad_s[w], dt_s))
        angle = float(np.degrees(quat.error_angle_rad(np.asarray(outputs.att_q_nb[k], dtype=float), q)))
        worst = max(worst, angle)
        n += 1
    result["attitudes"] = n
    result["max_attitude_diff_deg"] = worst if n else None
    return result
