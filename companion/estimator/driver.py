"""The windowing driver: samples in, complete windows through any Estimator, window outputs out.

Pure arithmetic on arrays (no clocks, no I/O): the replay and the live service push samples in
chunks of any length and get back the windows that became complete.  When the estimator needs ω̇
the driver runs K samples behind the newest one so that ω̇ is a centred (zero-phase) slope
(docs/design.md §4); the published attitude is carried forward from the estimator's window end
over the pending samples with the current bias.  The driver never asks which method it runs.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from companion.estimator import attitude as att
from companion.estimator import kernels
from companion.estimator import quaternion as quat
from companion.estimator.base import Estimator, Windows, empty_windows
from companion.estimator.calibration import correct_array
from companion.estimator.derivative import centred_slope

Array = NDArray[np.float64]


class WindowDriver:
    """Buffers samples on the filter grid and feeds complete windows to one estimator."""

    def __init__(self, estimator: Estimator, *, samples_per_window: int, derivative_half_samples: int,
                 dt_s: float, gyro_density_rad_s_rthz: float = 0.0,
                 accel_scale: Array | None = None, accel_bias_m_s2: Array | None = None) -> None:
        self.estimator = estimator
        # Ground calibration of each channel (config `scale`, `bias_m_s2`): readings are made
        # unit-gain and offset-free before the estimator sees them (None: as they are).
        calibrated = accel_scale is not None and accel_bias_m_s2 is not None and (
            np.any(np.asarray(accel_scale) != 1.0) or np.any(np.asarray(accel_bias_m_s2) != 0.0))
        self._accel_cal = (np.asarray(accel_scale, dtype=float), np.asarray(accel_bias_m_s2, dtype=float)) \
            if calibrated else None
        self.gyro_density_rad_s_rthz = gyro_density_rad_s_rthz  # grows the attitude σ over the lag
        self.dt_s = dt_s
        self.samples_per_window = samples_per_window
        # 1σ (3,) NED of the attitude the filter started from (startup.Alignment), once started.
        self.start_attitude_sigma_rad: Array | None = None
        # Half width of the centred ω̇ slope; the driver lags the newest sample by this many samples.
        self.lag_samples = derivative_half_samples if estimator.needs_omega_dot else 0
        self._gyro = np.empty((0, 3))
        self._accel = np.empty((0, 0))
        self._buf_start = 0  # absolute index of the first buffered sample
        self._next_window_start = 0  # absolute index of the first sample not yet filtered
        self._history_padded = False
        self.windows_total = 0

    @property
    def samples_seen(self) -> int:
        return self._buf_start + self._gyro.shape[0]

    @property
    def samples_filtered(self) -> int:
        return self._next_window_start

    def push(self, gyro_rad_s: Array, accel_m_s2: Array) -> Windows:
        """Add samples (n, 3), (n, m) on the filter's grid; filter every window now complete."""
        M, K = self.samples_per_window, self.lag_samples
        gyro = np.asarray(gyro_rad_s, dtype=float).reshape(-1, 3)
        accel = np.asarray(accel_m_s2, dtype=float).reshape(gyro.shape[0], -1)
        if self._accel_cal is not None:
            accel = correct_array(accel, *self._accel_cal)
        if not self._history_padded and gyro.shape[0] and K:
            # Before the first sample there is no history: repeat it, so ω̇ starts at 0.
            self._gyro = np.repeat(gyro[:1], K, axis=0)
            self._accel = np.repeat(accel[:1], K, axis=0)
            self._buf_start = -K
            self._history_padded = True
        self._gyro = np.concatenate((self._gyro, gyro)) if self._gyro.size else gyro.copy()
        self._accel = np.concatenate((self._accel, accel)) if self._accel.size else accel.copy()
        ready = max(0, (self.samples_seen - K - self._next_window_start) // M)
        if ready == 0:
            return empty_windows(self.estimator.rows)
        start = self._next_window_start
        lo = start - K - self._buf_start
        hi = start + ready * M - self._buf_start
        g = self._gyro[lo + K:hi]
        a = self._accel[lo + K:hi]
        wdot = centred_slope(self._gyro[lo:hi + K], K, self.dt_s) if K else None
        ends = start + M * np.arange(1, ready + 1, dtype=np.int64)
        result = self.estimator.filter_windows(g, a, wdot, ends)
        self._next_window_start = start + ready * M
        # Keep the K samples of history before the next window, and everything after it.
        keep_from = self._next_window_start - K - self._buf_start
        self._gyro = self._gyro[keep_from:]
        self._accel = self._accel[keep_from:]
        self._buf_start += keep_from
        self.windows_total += ready
        return result

    def pending_gyro(self) -> Array:
        """Samples received but not yet filtered (newest last)."""
        return self._gyro[self._next_window_start - self._buf_start:]

    def head_attitude_cov(self) -> Array | None:
        """(3, 3) rad²: error of ``head_attitude`` as a small rotation in NED; None if not estimated.

        The estimator's attitude covariance at its window end, grown over the pending samples by
        the gyro noise and the bias uncertainty (their cross-covariance neglected: the lag is a
        few tens of ms).
        """
        cov = self.estimator.attitude_cov
        if cov is None:
            return None
        lag_s = self.pending_gyro().shape[0] * self.dt_s
        C = quat.to_dcm(self.estimator.q_nb)
        grow = (self.gyro_density_rad_s_rthz**2 * lag_s) * np.eye(3) + lag_s**2 * (
            C @ self.estimator.gyro_bias_cov @ C.T)
        return np.asarray(cov + grow, dtype=float)

    def head_attitude(self, *, compiled: bool | None = None) -> Array:
        """Attitude at the newest sample: the estimator's q carried over the pending samples (as
        one window, with the current bias and rate matrix).  Compiled (``_kernels.head_attitude``,
        the same arithmetic in one call: it runs at the output rate) where the kernels are built."""
        q = self.estimator.q_nb
        pending = self.pending_gyro()
        if pending.shape[0] == 0:
            return q
        est = self.estimator
        k_mod = kernels.choose(compiled)
        if k_mod is not None:
            out = np.empty(4)
            k_mod.head_attitude(self.dt_s, np.ascontiguousarray(q, dtype=float),
                                np.ascontiguousarray(pending, dtype=float), est.gyro_bias_rad_s,
                                np.ascontiguousarray(est.gyro_rate_matrix, dtype=float), out)
            return out
        inc = att.window_increments(pending, self.dt_s, pending.shape[0], compiled=False)
        return att.propagate(q, est.gyro_rate_matrix @ att.window_rotation(inc, 0, est.gyro_bias_rad_s, self.dt_s))
