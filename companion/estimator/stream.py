"""Streaming driver of the estimators: samples in, one batched update per window out.

Pure arithmetic on arrays (no clocks, no I/O): the replay and the live service push samples in
chunks of any length and get back the windows that became complete.  The filter runs K samples
behind the newest one so that ω̇ is a centred (zero-phase) slope; the published attitude is carried
forward from the filter's window end over the pending samples with the current bias.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from companion.estimator import attitude as att
from companion.estimator import ekf, paper
from companion.estimator.derivative import centred_slope, slope_variance_factor
from companion.estimator.geometry import ArrayModel, RadialPair
from companion.estimator.models import PaperLayout
from companion.estimator.quaternion import to_dcm

Array = NDArray[np.float64]

METHOD_CODES = {"ekf": 0, "paper": 1, "off": 2}
# Above this ω̇ gain (m) the layout lets angular acceleration into y and ω̇ is estimated.
_LEAK_THRESHOLD_M = 1e-9
# Chunks of windows share one linearisation; the chunk grows while the bias moves less than this
# (rad/s) within it, so the linearisation error stays far below the bias's own uncertainty.
_RELINEARISE_RAD_S = 1e-4
_MAX_CHUNK_WINDOWS = 256


@dataclass(frozen=True, slots=True)
class FilterSettings:
    """Numbers the estimators need, already in SI (built from the config by companion.pipeline)."""

    method: str
    sample_rate_hz: float
    samples_per_window: int
    derivative_half_samples: int
    gyro_density: float
    gyro_bias_sigma: float
    gyro_markov_sigma: float
    gyro_tau_s: float
    accel_density: float
    accel_bias_sigma: float
    accel_markov_sigma: float
    accel_tau_s: float
    nis_gate_probability: float
    paper_nominal_rate_rad_s: float


class Windows(NamedTuple):
    """Outputs of the windows completed by one push, (W, …) each."""

    end_sample: Array  # (W,) int: index (from the first sample) one past the window's last sample
    q_nb: Array  # (W, 4)
    gyro_bias_rad_s: Array  # (W, 3)
    gyro_bias_std_rad_s: Array  # (W, 3)
    accel_bias: Array  # (W, k) m/s² (ekf) or rad/s rate error (paper)
    nis: Array  # (W,) NIS per degree of freedom
    accepted: Array  # (W,) bool
    bias_cov: Array  # (W, 3, 3)
    gyro_end_rad_s: Array  # (W, 3) raw gyro of the window's last sample (rate output = this − bias)
    clamped: int  # paper: negative radicands clamped to 0 in these windows


def _empty_windows(k: int) -> Windows:
    return Windows(np.empty(0, dtype=np.int64), np.empty((0, 4)), np.empty((0, 3)), np.empty((0, 3)),
                   np.empty((0, k)), np.empty(0), np.empty(0, dtype=bool), np.empty((0, 3, 3)),
                   np.empty((0, 3)), 0)


def concat_windows(parts: list[Windows], k: int) -> Windows:
    """One Windows from consecutive pushes (k: accelerometer rows, for the empty case)."""
    if not parts:
        return _empty_windows(k)
    if len(parts) == 1:
        return parts[0]
    arrays = [np.concatenate([getattr(p, f) for p in parts]) for f in Windows._fields[:-1]]
    return Windows._make([*arrays, sum(p.clamped for p in parts)])


class DriftFilter:
    """One estimator instance (`ekf`, `paper` or `off`) over a stream of samples."""

    def __init__(self, settings: FilterSettings, model: ArrayModel,
                 pairs: tuple[RadialPair, RadialPair, RadialPair] | None, q0_nb: Array) -> None:
        self.settings = settings
        self.model = model
        self.method = settings.method
        self.dt_s = 1.0 / settings.sample_rate_hz
        self.M = settings.samples_per_window
        self._needs_omega_dot = self.method == "ekf" and model.omega_dot_leak > _LEAK_THRESHOLD_M
        self.K = settings.derivative_half_samples if self._needs_omega_dot else 0
        self._gyro = np.empty((0, 3))
        self._accel = np.empty((0, model.positions_b_m.shape[0]))
        self._buf_start = 0  # absolute index of the first buffered sample
        self._next_window_start = 0  # absolute index of the first sample not yet filtered
        self._history_padded = False
        self._chunk = 1
        self.clamped_total = 0
        self.rejected_total = 0
        self.windows_total = 0
        self.last_nis = float("nan")
        self.q_nb = np.asarray(q0_nb, dtype=float)
        s = settings
        if self.method == "ekf":
            self.ekf_params = ekf.make_params(
                model, sample_rate_hz=s.sample_rate_hz, samples_per_window=self.M,
                gyro_density=s.gyro_density, gyro_markov_sigma=s.gyro_markov_sigma, gyro_tau_s=s.gyro_tau_s,
                accel_density=s.accel_density, accel_markov_sigma=s.accel_markov_sigma,
                accel_tau_s=s.accel_tau_s,
                omega_dot_var_factor=slope_variance_factor(s.derivative_half_samples, self.dt_s),
                nis_gate_probability=s.nis_gate_probability, use_omega_dot=self._needs_omega_dot)
            self.ekf_state = ekf.initial_state(
                self.ekf_params, q0_nb, gyro_bias_sigma=s.gyro_bias_sigma,
                gyro_markov_sigma=s.gyro_markov_sigma, accel_bias_sigma=s.accel_bias_sigma,
                accel_markov_sigma=s.accel_markov_sigma)
        elif self.method == "paper":
            if pairs is None:
                raise ValueError("the paper method needs the layout's radial pairs")
            self.paper_params = paper.make_params(
                pairs, model.axes_b, sample_rate_hz=s.sample_rate_hz, samples_per_window=self.M,
                gyro_density=s.gyro_density, gyro_markov_sigma=s.gyro_markov_sigma, gyro_tau_s=s.gyro_tau_s,
                accel_density=s.accel_density, accel_bias_sigma=s.accel_bias_sigma,
                accel_markov_sigma=s.accel_markov_sigma, accel_tau_s=s.accel_tau_s,
                nominal_rate_rad_s=s.paper_nominal_rate_rad_s)
            self.paper_x = np.zeros(PaperLayout.size)
            self.paper_P = paper.initial_covariance(gyro_bias_sigma=s.gyro_bias_sigma,
                                                    gyro_markov_sigma=s.gyro_markov_sigma,
                                                    params=self.paper_params)
        elif self.method != "off":
            raise ValueError(f"unknown method {self.method!r}")

    # ---------------------------------------------------------------------------------------
    # State

    @property
    def rows(self) -> int:
        return self.model.rows if self.method != "paper" else 3

    @property
    def gyro_bias_rad_s(self) -> Array:
        if self.method == "ekf":
            return np.asarray(self.ekf_params.T[:3] @ self.ekf_state.x, dtype=float)
        if self.method == "paper":
            L = PaperLayout
            return np.asarray(self.paper_x[L.GYRO_BIAS_CONST] + self.paper_x[L.GYRO_BIAS_MARKOV], dtype=float)
        return np.zeros(3)

    @property
    def gyro_bias_cov(self) -> Array:
        if self.method == "ekf":
            Tb = self.ekf_params.T[:3]
            return np.asarray(Tb @ self.ekf_state.P @ Tb.T, dtype=float)
        if self.method == "paper":
            Tb = np.hstack((np.eye(3), np.eye(3), np.zeros((3, 3))))
            return np.asarray(Tb @ self.paper_P @ Tb.T, dtype=float)
        return np.zeros((3, 3))

    @property
    def accel_bias(self) -> Array:
        if self.method == "ekf":
            L = self.ekf_params.layout
            x = self.ekf_state.x
            return np.asarray(x[L.ACCEL_BIAS_CONST] + x[L.ACCEL_BIAS_MARKOV], dtype=float)
        if self.method == "paper":
            return np.asarray(self.paper_x[PaperLayout.RATE_ERROR_MARKOV], dtype=float)
        return np.zeros(self.rows)

    @property
    def attitude_cov(self) -> Array | None:
        """(3, 3) rad²: error of ``head_attitude`` as a small rotation in NED; None if not estimated.

        The filter's δθ_n covariance at its window end, grown over the pending samples by the gyro
        noise and the bias uncertainty (``ekf`` only: ``paper`` and ``off`` have no attitude state).
        """
        if self.method != "ekf":
            return None
        L = self.ekf_params.layout
        lag_s = self.pending_gyro().shape[0] * self.dt_s
        C = to_dcm(self.q_nb)
        grow = (self.settings.gyro_density ** 2 * lag_s) * np.eye(3) + lag_s ** 2 * (C @ self.gyro_bias_cov @ C.T)
        return np.asarray(self.ekf_state.P[L.ATT, L.ATT] + grow, dtype=float)

    def seed_gyro_bias(self, mean_gyro_rad_s: Array, mean_var: float) -> None:
        """Alignment at rest: start the bias at the mean gyro (variance `mean_var` per axis)."""
        if self.method == "ekf":
            self.ekf_state = ekf.seed_gyro_bias(self.ekf_state, self.ekf_params, mean_gyro_rad_s, mean_var)
        elif self.method == "paper":
            L = PaperLayout
            self.paper_x[L.GYRO_BIAS_CONST] = mean_gyro_rad_s
            self.paper_x[L.GYRO_BIAS_MARKOV] = 0.0
            self.paper_P[L.GYRO_BIAS_CONST, L.GYRO_BIAS_CONST] = np.eye(3) * mean_var

    def export_state(self) -> dict[str, Array]:
        """Arrays that resume the drift estimate after a restart."""
        if self.method == "ekf":
            return {"x": self.ekf_state.x.copy(), "P": self.ekf_state.P.copy()}
        if self.method == "paper":
            return {"x": self.paper_x.copy(), "P": self.paper_P.copy()}
        return {}

    def import_state(self, x: Array, P: Array) -> None:
        """Resume a saved estimate (shapes must match the method's state)."""
        if self.method == "ekf":
            n = self.ekf_params.layout.size
            if x.shape != (n,) or P.shape != (n, n):
                raise ValueError(f"saved state has shape {x.shape}, this layout needs ({n},)")
            self.ekf_state = ekf.EkfState(x.astype(float), P.astype(float), self.ekf_state.q_nb)
        elif self.method == "paper":
            if x.shape != (9,) or P.shape != (9, 9):
                raise ValueError(f"saved state has shape {x.shape}, the paper method needs (9,)")
            self.paper_x, self.paper_P = x.astype(float), P.astype(float)

    # ---------------------------------------------------------------------------------------
    # Samples

    @property
    def samples_seen(self) -> int:
        return self._buf_start + self._gyro.shape[0]

    @property
    def samples_filtered(self) -> int:
        return self._next_window_start

    def push(self, gyro_rad_s: Array, accel_m_s2: Array) -> Windows:
        """Add samples (n, 3), (n, m) on the filter's grid; filter every window now complete."""
        gyro = np.asarray(gyro_rad_s, dtype=float).reshape(-1, 3)
        accel = np.asarray(accel_m_s2, dtype=float).reshape(gyro.shape[0], -1)
        if not self._history_padded and gyro.shape[0] and self.K:
            # Before the first sample there is no history: repeat it, so ω̇ starts at 0.
            self._gyro = np.repeat(gyro[:1], self.K, axis=0)
            self._accel = np.repeat(accel[:1], self.K, axis=0)
            self._buf_start = -self.K
            self._history_padded = True
        self._gyro = np.concatenate((self._gyro, gyro)) if self._gyro.size else gyro.copy()
        self._accel = np.concatenate((self._accel, accel)) if self._accel.size else accel.copy()
        end = self.samples_seen
        ready = max(0, (end - self.K - self._next_window_start) // self.M)
        if ready == 0:
            return _empty_windows(self.rows)
        start = self._next_window_start
        lo = start - self.K - self._buf_start
        hi = start + ready * self.M - self._buf_start
        g = self._gyro[lo + self.K:hi]
        a = self._accel[lo + self.K:hi]
        wdot = centred_slope(self._gyro[lo:hi + self.K], self.K, self.dt_s) if self._needs_omega_dot else None
        result = self._filter(g, a, wdot, start)
        self._next_window_start = start + ready * self.M
        # Keep the K samples of history before the next window, and everything after it.
        keep_from = self._next_window_start - self.K - self._buf_start
        self._gyro = self._gyro[keep_from:]
        self._accel = self._accel[keep_from:]
        self._buf_start += keep_from
        self.windows_total += ready
        return result

    def pending_gyro(self) -> Array:
        """Samples received but not yet filtered (newest last)."""
        return self._gyro[self._next_window_start - self._buf_start:]

    def head_attitude(self) -> Array:
        """Attitude at the newest sample: the filter's q carried over the pending samples."""
        pending = self.pending_gyro()
        if pending.shape[0] == 0:
            return self.q_nb
        inc = att.window_increments(pending, self.dt_s, pending.shape[0])
        return att.propagate(self.q_nb, att.window_rotation(inc, 0, self.gyro_bias_rad_s, self.dt_s))

    # ---------------------------------------------------------------------------------------

    def _filter(self, g: Array, a: Array, wdot: Array | None, start: int) -> Windows:
        M = self.M
        nw = g.shape[0] // M
        ends = start + M * np.arange(1, nw + 1, dtype=np.int64)
        if self.method == "ekf":
            return self._filter_ekf(g, a, wdot, ends)
        inc = att.window_increments(g, self.dt_s, M)
        if self.method == "paper":
            meas = paper.window_measurements(self.paper_params, g, a)
            self.clamped_total += meas.clamped
            self.paper_x, self.paper_P, self.q_nb, po = paper.run_windows(
                self.paper_params, self.paper_x, self.paper_P, self.q_nb, meas.z_rad_s, inc)
            self.last_nis = float(po.nis[-1])
            return Windows(ends, po.q_nb, po.gyro_bias_rad_s, po.gyro_bias_std_rad_s, po.rate_error_rad_s,
                           po.nis, np.ones(nw, dtype=bool), po.bias_cov, g[M - 1::M].copy(), meas.clamped)
        # off: raw gyro, no compensation.
        q_out = att.chain(self.q_nb, att.all_window_rotations(inc, np.zeros((nw, 3)), self.dt_s))
        self.q_nb = q_out[-1]
        zeros3 = np.zeros((nw, 3))
        return Windows(ends, q_out, zeros3, zeros3.copy(), np.zeros((nw, self.rows)), np.full(nw, np.nan),
                       np.ones(nw, dtype=bool), np.zeros((nw, 3, 3)), g[M - 1::M].copy(), 0)

    def _filter_ekf(self, g: Array, a: Array, wdot: Array | None, ends: Array) -> Windows:
        M = self.M
        params = self.ekf_params
        y = a @ self.model.P.T
        nw = g.shape[0] // M
        parts: list[Windows] = []
        i = 0
        while i < nw:
            c = min(self._chunk, nw - i)
            sl = slice(i * M, (i + c) * M)
            z0 = params.T @ self.ekf_state.x
            info = ekf.accumulate(params, z0, g[sl], y[sl], None if wdot is None else wdot[sl])
            inc = att.window_increments(g[sl], self.dt_s, M)
            self.ekf_state, out = ekf.run_windows(params, self.ekf_state, info, inc)
            moved = float(np.max(np.abs(out.gyro_bias_rad_s - z0[:3])))
            if moved < _RELINEARISE_RAD_S:
                self._chunk = min(2 * self._chunk, _MAX_CHUNK_WINDOWS)
            else:
                self._chunk = max(1, self._chunk // 2)
            rejected = int(out.accepted.size - np.count_nonzero(out.accepted))
            self.rejected_total += rejected
            parts.append(Windows(ends[i:i + c], out.q_nb, out.gyro_bias_rad_s, out.gyro_bias_std_rad_s,
                                 out.accel_bias_m_s2, out.nis, out.accepted, out.bias_cov,
                                 g[sl][M - 1::M].copy(), 0))
            i += c
        self.q_nb = self.ekf_state.q_nb
        result = concat_windows(parts, self.rows)
        self.last_nis = float(result.nis[-1])
        return result
