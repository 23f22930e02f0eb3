"""The `paper` method: the seed's filter (its eq. 9–16), made consistent.

Per sample the rates' squares are solved from the three radial pair differences,

    s_k = −Δa_k / (2 L_k) = |ω|² − ω_k²,      ω_k² = ½ (s_x + s_y + s_z) − s_k

(the seed's eq. (9) swaps ω_y and ω_z and drops signs; this is the form its physics gives: see
docs/design.md §3.3), a negative radicand is clamped to 0 and counted, the sign comes from the gyro, and
z = ω_g − ω_acc = ε_c + ε_r − ∇_r + noise with H = [I I −I] (seed eq. 14–15).  A linear Kalman
filter (filterpy, Joseph form) runs on it, one update per window of M samples on the window's
means (see `window_measurements` for why the square root is taken after averaging).
"""

from __future__ import annotations

from typing import ClassVar, NamedTuple

import numpy as np
from numpy.typing import NDArray

from companion.estimator import attitude as att
from companion.estimator import quaternion as quat
from companion.estimator.base import FilterSettings, IntArray, Windows, WithoutErrorStates, identity_matrices
from companion.estimator.earth import earth_rate_n, nav_turn
from companion.estimator.geometry import ArrayModel, RadialPair, radial_pairs
from companion.estimator.kalman import correct, discretise, predict
from companion.estimator.methods import Method
from companion.estimator.models import PaperLayout, paper_continuous
from companion.records import record

Array = NDArray[np.float64]

H_PAPER = np.hstack((np.eye(3), np.eye(3), -np.eye(3)))


@record
class PaperParams:
    pairs: tuple[RadialPair, RadialPair, RadialPair]  # along body x, y, z
    signs: Array  # (3,) sign of each pair's sensing axis along its baseline
    dt_s: float
    samples_per_window: int
    Phi: Array
    Qd: Array
    R: Array  # per-sample white measurement noise (3, 3), rad²/s²
    R_turn_on: Array  # (3, 3) rad²/s²: the turn-on bias's rate error, which no averaging removes


def rate_square_variance(pairs: tuple[RadialPair, RadialPair, RadialPair], accel_var: float) -> Array:
    """Var(ω_k²) per axis from white accelerometer noise: s_i has variance 2σ²/(2L_i)²."""
    var_s = np.array([2.0 * accel_var / (2.0 * p.half_baseline_m) ** 2 for p in pairs])
    # ω_k² = ½ Σ s − s_k: coefficient ½ on the other two, −½ on its own.
    return np.asarray(0.25 * np.full(3, var_s.sum()), dtype=float)


def make_params(pairs: tuple[RadialPair, RadialPair, RadialPair], axes_b: Array, *, sample_rate_hz: float,
                samples_per_window: int, gyro_density: float, gyro_markov_sigma: float,
                gyro_tau_s: float, accel_density: float, accel_bias_sigma: float,
                accel_markov_sigma: float, accel_tau_s: float, nominal_rate_rad_s: float) -> PaperParams:
    """Parameters of the seed's filter; its accelerometer state is a rate error in rad/s.

    The accelerometer errors reach ω_acc through ω_k = √(ω_k²): δω ≈ δ(ω²) / (2ω).  The seed gives no
    noise figures, so they are evaluated at `nominal_rate_rad_s`.  Its ∇_r is the accelerometers'
    first-order Markov drift (seed eq. 11) and nothing else: the turn-on bias is not in its model
    (the weakness docs/design.md §4.7 names); its rate error enters only R.
    """
    axes = np.asarray(axes_b, dtype=float)
    signs = np.array([np.sign(axes[p.plus, p.axis]) for p in pairs])
    accel_var = accel_density**2 * sample_rate_hz
    rate_var = rate_square_variance(pairs, accel_var) / (2.0 * nominal_rate_rad_s) ** 2
    R = np.diag(rate_var + gyro_density**2 * sample_rate_hz)
    # The seed has no state for the turn-on bias; left out of R too, its rate error (not white,
    # and not reduced by averaging) would make the filter trust z far too much: count it as noise.
    R_turn_on = np.diag(rate_square_variance(pairs, accel_bias_sigma**2) / (2.0 * nominal_rate_rad_s) ** 2)
    bias_var_sq = rate_square_variance(pairs, accel_markov_sigma**2)
    rate_error_sigma = float(np.sqrt(bias_var_sq[0]) / (2.0 * nominal_rate_rad_s))
    F, G, q = paper_continuous(gyro_markov_sigma=gyro_markov_sigma, gyro_tau_s=gyro_tau_s,
                               rate_error_sigma=rate_error_sigma, accel_tau_s=accel_tau_s)
    dt = 1.0 / sample_rate_hz
    Phi, Qd = discretise(F, G, q, dt * samples_per_window)
    return PaperParams(pairs, signs, dt, samples_per_window, Phi, Qd, R, R_turn_on)


def initial_covariance(*, gyro_bias_sigma: float, gyro_markov_sigma: float, params: PaperParams) -> Array:
    L = PaperLayout
    var = np.zeros(9)
    var[L.GYRO_BIAS_CONST] = gyro_bias_sigma**2
    var[L.GYRO_BIAS_MARKOV] = gyro_markov_sigma**2
    # Stationary variance of the rate-error state: Qd ≈ (1 − e^{−2T/τ}) σ².
    decay = params.Phi[L.RATE_ERROR_MARKOV, L.RATE_ERROR_MARKOV].diagonal()
    var[L.RATE_ERROR_MARKOV] = params.Qd[L.RATE_ERROR_MARKOV, L.RATE_ERROR_MARKOV].diagonal() / (1 - decay**2)
    return np.diag(var)


class RateSolution(NamedTuple):
    omega_abs_rad_s: Array  # (n, 3) |ω_k| from the array
    clamped: int  # samples × axes whose radicand was negative


def rates_from_pairs(params: PaperParams, accel_m_s2: Array) -> RateSolution:
    """|ω_k| per sample from the three pair differences (seed eq. 9, corrected)."""
    a = np.asarray(accel_m_s2, dtype=float)
    s = np.empty((a.shape[0], 3))
    for k, pair in enumerate(params.pairs):
        s[:, k] = -params.signs[k] * (a[:, pair.plus] - a[:, pair.minus]) / (2.0 * pair.half_baseline_m)
    sq = 0.5 * s.sum(axis=1, keepdims=True) - s
    negative = sq < 0.0
    return RateSolution(np.sqrt(np.where(negative, 0.0, sq)), int(negative.sum()))


class PaperOutputs(NamedTuple):
    q_nb: Array  # (W, 4)
    gyro_bias_rad_s: Array  # (W, 3)
    gyro_bias_std_rad_s: Array  # (W, 3)
    rate_error_rad_s: Array  # (W, 3)
    nis: Array  # (W,) NIS / 3
    bias_cov: Array  # (W, 3, 3)


class WindowMeasurement(NamedTuple):
    z_rad_s: Array  # (W, 3) z = ω_g − ω_acc per window
    clamped: int


def window_measurements(params: PaperParams, gyro_rad_s: Array, accel_m_s2: Array) -> WindowMeasurement:
    """z per window: the seed's eq. (9) on the window means of the accelerometers.

    The pair differences are linear in the readings, so averaging the M samples first is exact for
    them; it is the square root that must not see single samples: at 5 kHz one sample's radicand
    has a noise of ~0.17 (rad/s)² (mostly through the 0.15 m pair), larger than ω² over much of a
    flight, and √ of that is biased upwards, a bias the gyro's sign then passes into z wherever the
    rate's sign is not balanced.  Averaged over the window the noise is √M smaller.
    """
    M = params.samples_per_window
    m = accel_m_s2.shape[1]
    a_w = accel_m_s2.reshape(-1, M, m).mean(axis=1)
    g_w = gyro_rad_s.reshape(-1, M, 3).mean(axis=1)
    sol = rates_from_pairs(params, a_w)
    z = g_w - np.where(g_w < 0.0, -sol.omega_abs_rad_s, sol.omega_abs_rad_s)
    return WindowMeasurement(np.asarray(z, dtype=float), sol.clamped)


def run_windows(params: PaperParams, x: Array, P: Array, q_nb: Array, zw: Array, inc: att.WindowIncrements,
                earth_rate_n_rad_s: Array | None = None) -> tuple[Array, Array, Array, PaperOutputs]:
    """Filter W windows: one Joseph-form update per window on its z, noise R / M (and the NED
    frame turned back by −Ω_ie^n T per window when the Earth rate is given: estimator.earth)."""
    L = PaperLayout
    M = params.samples_per_window
    R = params.R / M + params.R_turn_on
    nw = zw.shape[0]
    Tb = _GYRO_BIAS_TOTAL
    out = PaperOutputs(np.empty((nw, 4)), np.empty((nw, 3)), np.empty((nw, 3)), np.empty((nw, 3)),
                       np.empty(nw), np.empty((nw, 3, 3)))
    q = q_nb
    earth = None if earth_rate_n_rad_s is None else nav_turn(earth_rate_n_rad_s, params.dt_s * M)
    for i in range(nw):
        bias = x[L.GYRO_BIAS_CONST] + x[L.GYRO_BIAS_MARKOV]
        q = att.propagate(q, att.window_rotation(inc, i, bias, params.dt_s))
        if earth is not None:
            q = np.asarray(quat.correct_tuple((float(q[0]), float(q[1]), float(q[2]), float(q[3])), *earth))
        x, P = predict(x, P, params.Phi, params.Qd)
        upd = correct(x, P, zw[i], H_PAPER, R)
        x, P = upd.x, upd.P
        cov = Tb @ P @ Tb.T
        out.q_nb[i] = q
        out.gyro_bias_rad_s[i] = Tb @ x
        out.gyro_bias_std_rad_s[i] = np.sqrt(np.diag(cov))
        out.rate_error_rad_s[i] = x[L.RATE_ERROR_MARKOV]
        out.nis[i] = upd.nis / 3.0
        out.bias_cov[i] = cov
    return x, P, q, out


# --------------------------------------------------------------------------------------------
# The estimator the driver runs.


class PaperEstimator(WithoutErrorStates):
    """The seed's filter over complete windows.  Its accelerometer state is a rate error (rad/s),
    not an accelerometer bias, so ``accel_bias_m_s2`` is NaN."""

    method: ClassVar[Method] = Method.PAPER
    estimates_bias: ClassVar[bool] = True

    def __init__(self, settings: FilterSettings, model: ArrayModel, q0_nb: Array) -> None:
        g, a = settings.gyro, settings.accel
        pairs = radial_pairs(model.positions_b_m, model.axes_b)
        self.params = make_params(
            pairs, model.axes_b, sample_rate_hz=settings.sample_rate_hz,
            samples_per_window=settings.samples_per_window, gyro_density=g.density_rad_s_rthz,
            gyro_markov_sigma=g.markov_sigma_rad_s, gyro_tau_s=g.markov_tau_s, accel_density=a.density_m_s2_rthz,
            accel_bias_sigma=a.bias_sigma_m_s2, accel_markov_sigma=a.markov_sigma_m_s2, accel_tau_s=a.markov_tau_s,
            nominal_rate_rad_s=settings.paper_nominal_rate_rad_s)
        self.x = np.zeros(PaperLayout.size)
        self.P = initial_covariance(gyro_bias_sigma=g.bias_sigma_rad_s, gyro_markov_sigma=g.markov_sigma_rad_s,
                                    params=self.params)
        self._q_nb = np.asarray(q0_nb, dtype=float)
        self._clamped = 0
        self._last_nis = float("nan")
        self._earth_rate_n = earth_rate_n(settings.latitude_deg)

    rows: ClassVar[int] = 3
    needs_omega_dot: ClassVar[bool] = False

    @property
    def q_nb(self) -> Array:
        return self._q_nb

    @property
    def gyro_bias_rad_s(self) -> Array:
        L = PaperLayout
        return np.asarray(self.x[L.GYRO_BIAS_CONST] + self.x[L.GYRO_BIAS_MARKOV], dtype=float)

    @property
    def gyro_bias_cov(self) -> Array:
        Tb = _GYRO_BIAS_TOTAL
        return np.asarray(Tb @ self.P @ Tb.T, dtype=float)

    @property
    def accel_bias_m_s2(self) -> Array:
        return np.full(3, np.nan)

    @property
    def rate_error_rad_s(self) -> Array:
        """The seed's ∇_r: the accelerometer-derived rate error (rad/s)."""
        return np.asarray(self.x[PaperLayout.RATE_ERROR_MARKOV], dtype=float)

    @property
    def last_nis(self) -> float:
        return self._last_nis

    @property
    def rejected_total(self) -> int:
        return 0  # the seed's filter has no gate

    @property
    def clamped_total(self) -> int:
        return self._clamped

    def set_latitude(self, latitude_deg: float | None) -> None:
        self._earth_rate_n = earth_rate_n(latitude_deg)

    def seed_gyro_bias(self, mean_gyro_rad_s: Array, mean_var: float) -> None:
        L = PaperLayout
        self.x[L.GYRO_BIAS_CONST] = mean_gyro_rad_s
        self.x[L.GYRO_BIAS_MARKOV] = 0.0
        self.P[L.GYRO_BIAS_CONST, L.GYRO_BIAS_CONST] = np.eye(3) * mean_var

    def seed_accel_bias(self, mean_rows_m_s2: Array, mean_var: float, force_b_m_s2: Array) -> None:
        """The seed's accelerometer state is a rate error, not these rows: nothing to seed."""

    def coast(self, duration_s: float, q_nb: Array, gyro_integral_rad: Array) -> None:
        """The seed's filter has no attitude states; its bias covariance is left as it was."""

    def export_state(self) -> dict[str, Array]:
        return {"x": self.x.copy(), "P": self.P.copy()}

    def import_state(self, state: dict[str, Array], fresh_attitude: bool = False) -> None:
        # The paper state has no attitude error states: nothing to start afresh.
        n = PaperLayout.size
        x, P = state.get("x"), state.get("P")
        if x is None or P is None or x.shape != (n,) or P.shape != (n, n):
            shape = None if x is None else x.shape
            raise ValueError(f"saved state has shape {shape}, the paper method needs ({n},)")
        self.x, self.P = x.astype(float), P.astype(float)

    def filter_windows(self, gyro_rad_s: Array, accel_m_s2: Array, omega_dot_rad_s2: Array | None,
                       ends: IntArray) -> Windows:
        M = self.params.samples_per_window
        nw = gyro_rad_s.shape[0] // M
        inc = att.window_increments(gyro_rad_s, self.params.dt_s, M)
        meas = window_measurements(self.params, gyro_rad_s, accel_m_s2)
        self._clamped += meas.clamped
        self.x, self.P, self._q_nb, po = run_windows(self.params, self.x, self.P, self._q_nb, meas.z_rad_s, inc,
                                                     self._earth_rate_n)
        self._last_nis = float(po.nis[-1])
        return Windows(ends, po.q_nb, po.gyro_bias_rad_s, po.gyro_bias_std_rad_s, np.full((nw, 3), np.nan),
                       po.nis, np.ones(nw, dtype=bool), po.bias_cov, gyro_rad_s[M - 1::M] - po.gyro_bias_rad_s,
                       identity_matrices(nw), meas.clamped)


_GYRO_BIAS_TOTAL = np.hstack((np.eye(3), np.eye(3), np.zeros((3, 3))))
