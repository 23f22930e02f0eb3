"""The `ekf` method: quadratic measurement model, batched per window (docs/design.md §4.2–4.6).

No square roots.  The force-free combinations y = P a are predicted from the gyro:

    ω̂ = ω_g − (ε_c + ε_r)
    h = ω̂ᵀ S_j ω̂ − tr(S_j R_g) + c_j·ω̇ + ∇_c,j + ∇_r,j
    H = [0, −J, −J, I, I],  J = 2 S ω̂

The −tr(S_j R_g) term removes the mean of the gyro noise's own square (E[wᵀ S w] = tr(S R_g)),
and R = σ_a² I + J R_g Jᵀ + σ_ω̇² c cᵀ carries the gyro noise that enters through ω̂ and ω̇.

Jacobian point: J is evaluated at ω̃, the window's least-squares straight line through ω̂, not
at each noisy sample.  ω̂ carries the gyro's white noise w, and so does the residual (through
−2 ωᵀ S w): with J = 2 S ω̂ the gain would correlate with the residual's noise (errors in
variables), biasing the bias estimate by about σ_g² ω / (ω² + σ_g²) per axis and counting σ_g²
as information — at 5 kHz (σ_g = 6 mrad/s per sample) and the low rates of level flight that
is of the order of the bias's own σ (docs/design.md §4.6).  The line shares only 2 of M degrees
of freedom with any one sample, so the correlation falls by M/2; the prediction h still uses
each sample's ω̂ (its −tr(S R_g) keeps h unbiased).

Batching: within a window of M samples the filter linearises once.  All per-sample work reduces to
moment sums of ω̂ and of the residual r, plain and weighted by the sample's offset from the
window's middle (vectorised over every window of a chunk); from them the information
Λ = Σ Hᵀ R⁻¹ H, η = Σ Hᵀ R⁻¹ r and ρ = Σ rᵀ R⁻¹ r follow exactly, with R evaluated once per window
from the window's mean of J Jᵀ (R changes with ω only through the ~1 % gyro term).  A chunk is
linearised at its start ẑ₀; within it the residuals move with the state as
r(ẑ) = r(ẑ₀) − H (ẑ − ẑ₀), which the sequential window loop applies exactly.
"""

from __future__ import annotations

from dataclasses import field
from types import ModuleType
from typing import ClassVar, NamedTuple

import numpy as np
from numpy.typing import NDArray

from companion.estimator import attitude as att
from companion.estimator import kernels, leak_check
from companion.estimator import quaternion as quat
from companion.estimator.base import (
    ArrayErrors,
    FilterSettings,
    GyroErrors,
    IntArray,
    Windows,
    concat_windows,
    identity_matrices,
)
from companion.estimator.chi2 import chi2_quantile
from companion.estimator.derivative import slope_variance_factor
from companion.estimator.earth import earth_rate_n
from companion.estimator.earth import nav_turn as earth_turn
from companion.estimator.geometry import ArrayModel, angular_acceleration_gain, quadratic_form
from companion.estimator.kalman import correct_information, symmetrise
from companion.estimator.leak_check import LeakCheck, SpecificForce
from companion.estimator.methods import Method
from companion.estimator.models import StateLayout, ekf_discrete, rotate_model
from companion.records import record

Array = NDArray[np.float64]

# The reduced state z = T x = [ε_c + ε_r, ∇_c + ∇_r, E] the array sees (StateLayout.reduction);
# its first 3 + k entries match the columns [ω̂, r] of the per-sample moment rows in `accumulate`.
Z_GYRO = slice(0, 3)
# −I (3, 3) as (1, 3, 3, 1): each window's attitude-rows block −(I ⊗ ∫ω_g) of Φ is this times ∫ω_g.
_MINUS_EYE_4D = -np.eye(3)[None, :, :, None]
_MINUS_EYE_4D.flags.writeable = False
_EYE3 = np.eye(3)
_EYE3.flags.writeable = False


@record
class EkfParams:
    model: ArrayModel
    layout: StateLayout
    dt_s: float
    samples_per_window: int
    Phi0: Array  # window transition for C_nb = I
    Qd0: Array
    accel_var: float  # per-sample variance of each y row, (m/s²)²
    gyro_var: float  # per-sample gyro variance per axis, (rad/s)²
    omega_dot_var: float  # variance of the centred-slope ω̇ per axis, (rad/s²)²
    noise_square_mean: Array  # (k,) tr(S_j R_g), m/s²
    nis_gate: float  # reject a window whose NIS exceeds this (dof = M·k)
    # ... or whose compressed innovation (the window's estimate of z against the prior, dof =
    # rank Λ ≤ d) exceeds compressed_gate[dof]: a coherent error the M·k-dof NIS dilutes.
    compressed_gate: Array
    T: Array  # reduction z = T x
    S_flat: Array  # (k, 9): S[j, a, b] at column 3a + b
    SS_flat: Array  # (9, k·k): Σ_a S[j, a, b] S[l, a, c] at row 3b + c, column k·j + l
    R_const: Array  # (k, k): σ_a² I + σ_ω̇² c cᵀ (when ω̇ is used)
    # Self-calibration (§4.14): per-channel rotation terms and the array's own specific force.
    channel_quad_t: Array  # (9, m): channel i's ωᵀ S_i ω as m2-row @ this
    channel_c_t: Array  # (3, m): channel i's c_i·ω̇
    force_pinv_t: Array  # (m, 3): f = A⁺ (a − rotation terms), A⁺ of the configured axes
    # Φ0 has the block form the compiled loop relies on (attitude block I, zero below it,
    # diagonal elsewhere: the error-state model's); see _phi_block_form.
    phi_block_form: bool = False
    # Derived once here, not on every chunk (the live loop filters one window a chunk):
    # Φ0's diagonal (the Gauss–Markov decays) and S on the six distinct products ω̂_a ω̂_b (k, 6).
    phi_decay: Array = field(default_factory=lambda: np.empty(0))
    S6: Array = field(default_factory=lambda: np.empty((0, 6)))

    @property
    def window_s(self) -> float:
        return self.dt_s * self.samples_per_window

    @property
    def z_accel(self) -> slice:
        """∇ (k rows) in z."""
        return slice(3, 3 + self.model.rows)

    @property
    def z_params(self) -> slice:
        """The constant parameters (E, row-major) in z; empty without them."""
        return slice(3 + self.model.rows, 3 + self.model.rows + self.layout.params)

    @property
    def gyro_errors(self) -> bool:
        return self.layout.gyro_errors

    def _z(self, state_slice: slice) -> slice:
        off = 3 + self.model.rows - self.layout.PARAMS.start
        return slice(state_slice.start + off, state_slice.stop + off)

    @property
    def z_gyro_error(self) -> slice:
        return self._z(self.layout.GYRO_ERROR)

    @property
    def z_array_error(self) -> slice:
        return self._z(self.layout.ARRAY_ERROR)


def make_params(model: ArrayModel, *, sample_rate_hz: float, samples_per_window: int,
                gyro_density: float, gyro_markov_sigma: float, gyro_tau_s: float,
                accel_density: float, accel_markov_sigma: float, accel_tau_s: float,
                omega_dot_var_factor: float, nis_gate_probability: float,
                use_omega_dot: bool, gyro_errors: bool = False, self_calibration: bool = False) -> EkfParams:
    m = model.axes_b.shape[0]
    layout = StateLayout(model.rows, gyro_errors, m if self_calibration else 0)
    dt = 1.0 / sample_rate_hz
    Phi0, Qd0 = ekf_discrete(layout, dt * samples_per_window, gyro_density=gyro_density,
                             gyro_markov_sigma=gyro_markov_sigma, gyro_tau_s=gyro_tau_s,
                             accel_markov_sigma=accel_markov_sigma, accel_tau_s=accel_tau_s)
    gyro_var = gyro_density**2 * sample_rate_hz
    trace_S = np.trace(model.S, axis1=1, axis2=2)
    k = model.rows
    S_flat = model.S.reshape(k, 9)
    SS_flat = np.einsum("jab,lac->bcjl", model.S, model.S).reshape(9, k * k)
    omega_dot_var = gyro_var * omega_dot_var_factor
    R_const = accel_density**2 * sample_rate_hz * np.eye(k)
    if use_omega_dot:
        R_const = R_const + omega_dot_var * (model.c @ model.c.T)
    return EkfParams(
        model=model, layout=layout, dt_s=dt, samples_per_window=samples_per_window, Phi0=Phi0,
        Qd0=Qd0, accel_var=accel_density**2 * sample_rate_hz, gyro_var=gyro_var,
        omega_dot_var=omega_dot_var,
        noise_square_mean=np.asarray(trace_S * gyro_var, dtype=float),
        nis_gate=chi2_quantile(nis_gate_probability, samples_per_window * model.rows),
        compressed_gate=np.array([np.inf] + [chi2_quantile(nis_gate_probability, dof)
                                             for dof in range(1, 3 + model.rows + layout.params + 1)]),
        T=layout.reduction(), S_flat=S_flat, SS_flat=SS_flat, R_const=R_const,
        channel_quad_t=np.ascontiguousarray(quadratic_form(model.positions_b_m, model.axes_b).reshape(m, 9).T),
        channel_c_t=np.ascontiguousarray(angular_acceleration_gain(model.positions_b_m, model.axes_b).T),
        force_pinv_t=np.ascontiguousarray(np.linalg.pinv(model.axes_b).T),
        phi_block_form=_phi_block_form(Phi0, layout), phi_decay=np.diag(Phi0).copy(), S6=_six_products(S_flat))


@record
class EkfState:
    x: Array  # (n,) see StateLayout
    P: Array  # (n, n)
    q_nb: Array  # (4,) nominal attitude at the end of the last processed window


def initial_state(params: EkfParams, q0_nb: Array, *, gyro_bias_sigma: float, gyro_markov_sigma: float,
                  accel_bias_sigma: float, accel_markov_sigma: float,
                  attitude_sigma_rad: float = 1e-4, gyro_scale_sigma: float = 0.0,
                  gyro_misalignment_sigma_rad: float = 0.0, accel_scale_sigma: float = 0.0,
                  accel_misalignment_sigma_rad: float = 0.0) -> EkfState:
    L = params.layout
    var = np.zeros(L.size)
    if L.gyro_errors:
        # E row-major: scale errors on the diagonal (entries 0, 4, 8), cross-axis terms elsewhere.
        e = np.full((3, 3), gyro_misalignment_sigma_rad**2)
        np.fill_diagonal(e, gyro_scale_sigma**2)
        var[L.GYRO_ERROR] = e.ravel()
    var[L.ATT] = attitude_sigma_rad**2
    var[L.GYRO_BIAS_CONST] = gyro_bias_sigma**2
    var[L.GYRO_BIAS_MARKOV] = gyro_markov_sigma**2
    # P has orthonormal rows, so independent channel biases of variance σ² stay σ² I per row.
    var[L.ACCEL_BIAS_CONST] = accel_bias_sigma**2
    var[L.ACCEL_BIAS_MARKOV] = accel_markov_sigma**2
    P0 = np.diag(var)
    if L.self_calibration:
        sl = L.ARRAY_ERROR
        P0[sl, sl] = self_calibration_prior(params.model.axes_b, accel_scale_sigma, accel_misalignment_sigma_rad)
    return EkfState(np.zeros(L.size), P0, quat.normalise(np.asarray(q0_nb, dtype=float)))


def self_calibration_prior(axes_b: Array, scale_sigma: float, misalignment_sigma_rad: float) -> Array:
    """Prior covariance (3m, 3m) of D, each channel's error row D_i = δs_i n_i + δn_i (δn_i ⊥ n_i):
    Cov D_i = σ_n² (I − n nᵀ) + σ_s² n nᵀ, channels independent."""
    m = axes_b.shape[0]
    cov = np.zeros((3 * m, 3 * m))
    for i in range(m):
        n = np.asarray(axes_b[i], dtype=float)
        nn = np.outer(n, n)
        cov[3 * i:3 * i + 3, 3 * i:3 * i + 3] = misalignment_sigma_rad**2 * (np.eye(3) - nn) + scale_sigma**2 * nn
    return cov


def seed_gyro_bias(state: EkfState, params: EkfParams, mean_gyro_rad_s: Array, mean_var: float) -> EkfState:
    """Alignment at rest: the mean gyro is ε_c + ε_r (+ noise of variance `mean_var`)."""
    L = params.layout
    x = state.x.copy()
    P = state.P.copy()
    s_r = P[L.GYRO_BIAS_MARKOV, L.GYRO_BIAS_MARKOV].copy()
    x[L.GYRO_BIAS_CONST] = mean_gyro_rad_s
    x[L.GYRO_BIAS_MARKOV] = 0.0
    for blk in (L.GYRO_BIAS_CONST, L.GYRO_BIAS_MARKOV):
        P[blk, :] = 0.0
        P[:, blk] = 0.0
    # ε_c = m − ε_r: the sum is known to `mean_var`, the split is not.
    P[L.GYRO_BIAS_CONST, L.GYRO_BIAS_CONST] = s_r + mean_var * np.eye(3)
    P[L.GYRO_BIAS_MARKOV, L.GYRO_BIAS_MARKOV] = s_r
    P[L.GYRO_BIAS_CONST, L.GYRO_BIAS_MARKOV] = -s_r
    P[L.GYRO_BIAS_MARKOV, L.GYRO_BIAS_CONST] = -s_r
    if L.gyro_errors:
        # At rest ω = 0 = (I − E) m − ε, so ε = (I − Ê) m − δE m: the bias in the corrected frame
        # carries the gyro error's uncertainty times the mean rate (δε = −B δE, B = ∂(E m)/∂E).
        ge = L.GYRO_ERROR
        E = x[ge].reshape(3, 3)
        x[L.GYRO_BIAS_CONST] = (np.eye(3) - E) @ mean_gyro_rad_s
        B = error_jacobian(np.asarray(mean_gyro_rad_s, dtype=float))
        Pee = P[ge, ge]
        P[L.GYRO_BIAS_CONST, L.GYRO_BIAS_CONST] += B @ Pee @ B.T
        P[L.GYRO_BIAS_CONST, ge] = -B @ Pee
        P[ge, L.GYRO_BIAS_CONST] = -(B @ Pee).T
    return EkfState(x, P, state.q_nb)


def seed_accel_bias(state: EkfState, params: EkfParams, mean_rows_m_s2: Array, mean_var: float,
                    force_b_m_s2: Array) -> EkfState:
    """Alignment at rest: ω = 0 and P cancels f, so y = ∇ (+ P D f with self-calibration): the
    mean rows are ∇_c + ∇_r (+ the leak), known to `mean_var`; the split is not known."""
    L = params.layout
    x = state.x.copy()
    P = state.P.copy()
    c, r = L.ACCEL_BIAS_CONST, L.ACCEL_BIAS_MARKOV
    s_r = P[r, r].copy()
    x[c] = mean_rows_m_s2
    x[r] = 0.0
    for blk in (c, r):
        P[blk, :] = 0.0
        P[:, blk] = 0.0
    k = params.model.rows
    P[c, c] = s_r + mean_var * np.eye(k)
    P[r, r] = s_r
    P[c, r] = -s_r
    P[r, c] = -s_r
    if L.self_calibration:
        # ∇_c = m − ∇_r − P D f: D's uncertainty is in ∇_c's, and the two are correlated.
        d = L.ARRAY_ERROR
        f = np.asarray(force_b_m_s2, dtype=float)
        x[c] -= np.einsum("ji,ic,c->j", params.model.P, x[d].reshape(-1, 3), f)
        Gf = (params.model.P[:, :, None] * f[None, None, :]).reshape(k, -1)  # ∂(P D f)/∂vec D
        Pdd = P[d, d]
        P[c, c] += Gf @ Pdd @ Gf.T
        P[c, d] = -Gf @ Pdd
        P[d, c] = -(Gf @ Pdd).T
    return EkfState(x, P, state.q_nb)


def error_jacobian(v: Array) -> Array:
    """(3, 9) B with B vec(δE) = δE v for row-major vec (B[a, 3a + b] = v_b)."""
    B = np.zeros((3, 9))
    for a in range(3):
        B[a, 3 * a:3 * a + 3] = v
    return B


def jacobian_rates(omega_b_rad_s: Array, samples_per_window: int) -> Array:
    """(W·M, 3) ω̃: each window's least-squares straight line through the rates, at its samples.

    Where the filter evaluates J (module docstring); `accumulate` forms the same sums from
    moments without building it.
    """
    M = samples_per_window
    w = np.asarray(omega_b_rad_s, dtype=float).reshape(-1, M, 3)
    t = np.arange(M, dtype=float) - 0.5 * (M - 1)
    mean = w.mean(axis=1, keepdims=True)
    line = np.broadcast_to(mean, w.shape).copy()
    if M > 1:
        slope = np.einsum("i,wia->wa", t, w) / (M * (M * M - 1) / 12.0)
        line += t[None, :, None] * slope[:, None, :]
    return np.asarray(line.reshape(-1, 3), dtype=float)


class WindowInformation(NamedTuple):
    """Per-window information at the chunk's linearisation point z0, (W, …) each."""

    Lam: Array  # (W, d, d) Σ Hᵀ R⁻¹ H
    eta: Array  # (W, d) Σ Hᵀ R⁻¹ r
    rho: Array  # (W,) Σ rᵀ R⁻¹ r (the residuals' weighted square sum)
    z0: Array  # (d,)
    # For the window-mean innovation (calibration check, companion.estimator.leak_check):
    r_sum: Array  # (W, k) Σ r at z0
    w_sum: Array  # (W, 3) Σ ω̂ at z0
    ww_sum: Array  # (W, 3, 3) Σ ω̂ ω̂ᵀ at z0
    R: Array  # (W, k, k) per-sample measurement noise of the window
    G_mean: Array  # (W, k, p) the window's mean of ∂h/∂(parameters) (p = 0 without them)
    # Σ t ω̂ and Σ t r, t the offset from the window's middle (information_factor); None: not kept.
    wt_sum: Array | None = None  # (W, 3)
    rt_sum: Array | None = None  # (W, k)


def accumulate(params: EkfParams, z0: Array, gyro_rad_s: Array, accel_rows_m_s2: Array,
               omega_dot_rad_s2: Array | None, accel_m_s2: Array | None = None, *,
               compiled: bool | None = None) -> WindowInformation:
    """Information of every window in a chunk of W·M samples, linearised at z0 = [b, ∇, E].

    gyro_rad_s (W·M, 3) raw; accel_rows_m_s2 (W·M, k) = accelerations already projected by P;
    omega_dot_rad_s2 (W·M, 3) or None when the layout has no ω̇ leak; accel_m_s2 (W·M, m) the
    channels themselves, needed with the self-calibration states (their regressors, §4.14).

    Only moments of the samples are formed (batched matmuls); Λ, η and ρ follow exactly from
    them because J = 2 S ω̃ is linear in ω̃, ω̃ (the window's line through ω̂, see the module
    docstring) is linear in the samples, and R is constant within the window.  The gyro error
    states E enter through ∂h/∂E_ab = −J_a ω_g,b, taken at its window mean Ḡ (formed exactly from
    the same moments): H = [−J, I, Ḡ] within a window (design §4.13).
    """
    model = params.model
    M, k = params.samples_per_window, model.rows
    d = 3 + k
    za = params.z_accel
    g = np.asarray(gyro_rad_s, dtype=float)
    n = g.shape[0]
    nw = n // M
    corr = np.eye(3) - z0[params.z_gyro_error].reshape(3, 3) if params.gyro_errors else np.eye(3)
    k_mod = kernels.choose(compiled)
    moments = _sample_moments_numpy if k_mod is None else _sample_moments_compiled
    rr, m1, ts, rs, tr, wdot_sum = moments(params, z0, corr, g, accel_rows_m_s2, omega_dot_rad_s2)
    if k_mod is not None and not params.layout.self_calibration:
        info = _information_compiled(k_mod, params, z0, corr, rr, m1, ts, rs, tr, wdot_sum)
        if info is not None:
            return info
    # ω̃_i = ω̄ + s t_i with s = Σ t ω̂ / Σ t²:
    # Σ ω̃ ω̃ᵀ = M ω̄ ω̄ᵀ + Σt² s sᵀ and Σ ω̃ rᵀ = ω̄ Σ rᵀ + s Σ t rᵀ (Σ t = 0).
    m2 = m1[:, :, None] * (m1[:, None, :] / M)  # Σ ω̃ ω̃ᵀ (W, 3, 3)
    cr = m1[:, :, None] * (rs[:, None, :] / M)  # Σ ω̃ rᵀ (W, 3, k)
    if M > 1:
        tt = M * (M * M - 1) / 12.0  # Σ t²
        m2 += ts[:, :, None] * (ts[:, None, :] / tt)
        cr += ts[:, :, None] * (tr[:, None, :] / tt)
    # ω̇ = (I − E) ω̇_g, so its window mean is (I − E) times that of the raw slope.
    wdot_mean = None if wdot_sum is None else (wdot_sum / M) @ corr.T
    G_self = None
    if params.layout.self_calibration:
        if accel_m_s2 is None:
            raise ValueError("the self-calibration states need the channels' readings (accel_m_s2)")
        G_self = self_calibration_regressor(params, accel_m_s2, m2, wdot_mean)
        # Within a window the parameters add Ḡ θ to h (the model H = [−J, I, Ḡ] uses), so the
        # residual at z0 is r − u with u = Ḡ θ0: its sums follow from those of r.
        u = np.einsum("wjp,p->wj", G_self, z0[params.z_array_error])
        rr = rr - rs[:, :, None] * u[:, None, :] - u[:, :, None] * rs[:, None, :] + M * (u[:, :, None] * u[:, None, :])
        cr = cr - m1[:, :, None] * u[:, None, :]
        rs = rs - M * u

    # R = σ_a² I + σ_g² mean(J Jᵀ) + σ_ω̇² c cᵀ, mean(J Jᵀ) = (4/M) Σ_bc m2_bc S_b S_cᵀ
    R = (4.0 * params.gyro_var / M) * (m2.reshape(nw, 9) @ params.SS_flat).reshape(nw, k, k)
    R += params.R_const
    Wm = np.linalg.inv(R)  # (W, k, k)

    # SW[w, a, b, l] = Σ_j S[j, a, b] W[j, l]  (so that Jᵀ W = 2 Σ_b ω̂_b SW[:, :, b, :])
    SW = (params.S_flat.T @ Wm).reshape(nw, 3, 3, k)
    # Y[w, a, b, d, c] = Σ_l SW[w, a, b, l] S[l, d, c]
    Y = (SW.reshape(nw, 9, k) @ params.S_flat).reshape(nw, 3, 3, 3, 3)
    p = params.layout.params
    D = d + p
    Lam = np.empty((nw, D, D))
    Lam[:, Z_GYRO, Z_GYRO] = 4.0 * np.einsum("wbc,wabdc->wad", m2, Y)
    JtW = 2.0 * np.einsum("wb,wabl->wal", m1, SW)  # Σ Jᵀ W (W, 3, k)
    Lam[:, Z_GYRO, za] = -JtW
    Lam[:, za, Z_GYRO] = -JtW.transpose(0, 2, 1)
    Lam[:, za, za] = M * Wm
    eta = np.empty((nw, D))
    eta[:, Z_GYRO] = -2.0 * np.einsum("wabl,wbl->wa", SW, cr)  # −Σ Jᵀ W r
    Wr = np.einsum("wjl,wl->wj", Wm, rs)
    eta[:, za] = Wr
    rho = np.einsum("wjl,wjl->w", Wm, rr)
    if p:
        parts = []
        if params.gyro_errors:
            # Σ_i ∂h_j/∂E_ab = −2 Σ_c S_j,ac Σ_i ω̃_c ω_g,b with ω_g = A ω̂ + A ε (A = (I − E)⁻¹):
            # Σ ω̃ ω_gᵀ = m2 Aᵀ + m1 (A ε)ᵀ on the window's line.
            A = np.linalg.inv(corr)
            Q = m2 @ A.T + m1[:, :, None] * (A @ z0[Z_GYRO])[None, None, :]
            Gs4 = -2.0 * np.einsum("jac,wcb->wjab", model.S, Q)
            if wdot_sum is not None:
                # and through c_j·(I − E) ω̇_g: ∂/∂E_ab = −c_j,a ω̇_g,b
                Gs4 -= model.c[None, :, :, None] * wdot_sum[:, None, None, :]
            parts.append(Gs4.reshape(nw, k, 9))
        if G_self is not None:
            parts.append(M * G_self)
        Gs = parts[0] if len(parts) == 1 else np.concatenate(parts, axis=2)  # Σ G = M Ḡ
        zp = params.z_params
        WG = Wm @ Gs  # M W Ḡ
        Lam[:, Z_GYRO, zp] = -JtW @ Gs / M
        Lam[:, zp, Z_GYRO] = Lam[:, Z_GYRO, zp].transpose(0, 2, 1)
        Lam[:, za, zp] = WG
        Lam[:, zp, za] = WG.transpose(0, 2, 1)
        Lam[:, zp, zp] = Gs.transpose(0, 2, 1) @ WG / M
        eta[:, zp] = np.einsum("wjp,wj->wp", Gs, Wr) / M
        G_mean = Gs / M
    else:
        G_mean = np.empty((nw, k, 0))
    return WindowInformation(Lam, eta, rho, np.asarray(z0, dtype=float).copy(), r_sum=rs, w_sum=m1, ww_sum=m2,
                             R=R, G_mean=G_mean, wt_sum=ts, rt_sum=tr)


def _information_compiled(k_mod: ModuleType, params: EkfParams, z0: Array, corr: Array, rr: Array, m1: Array, ts: Array,
                          rs: Array, tr: Array, wdot_sum: Array | None) -> WindowInformation | None:
    """accumulate's information from the moments in one compiled pass (``_kernels.window_information``:
    the same sums window by window, without the ~40 numpy calls per chunk); None when a window's R
    is not positive definite (the numpy form then says so)."""
    M, k = params.samples_per_window, params.model.rows
    nw = m1.shape[0]
    p = params.layout.params
    D = 3 + k + p
    m2, R = np.empty((nw, 3, 3)), np.empty((nw, k, k))
    Lam, eta, rho, G = np.empty((nw, D, D)), np.empty((nw, D)), np.empty(nw), np.empty((nw, k, p))
    c = np.ascontiguousarray(params.model.c, dtype=float)
    ok = k_mod.window_information(
        nw, k, M, p, int(wdot_sum is not None and p > 0), float(params.gyro_var),
        *(np.ascontiguousarray(a, dtype=float) for a in (m1, ts, rs, tr, rr)),
        np.empty(0) if wdot_sum is None or p == 0 else np.ascontiguousarray(wdot_sum, dtype=float),
        np.ascontiguousarray(params.S_flat, dtype=float), np.ascontiguousarray(params.SS_flat, dtype=float),
        np.ascontiguousarray(params.R_const, dtype=float), np.ascontiguousarray(corr, dtype=float),
        np.ascontiguousarray(z0[Z_GYRO], dtype=float), c, m2, R, Lam, eta, rho, G)
    if not ok:
        return None
    return WindowInformation(Lam, eta, rho, np.asarray(z0, dtype=float).copy(), r_sum=rs, w_sum=m1, ww_sum=m2,
                             R=R, G_mean=G, wt_sum=ts, rt_sum=tr)


def information_factor(params: EkfParams, info: WindowInformation) -> tuple[Array, Array]:
    """Each window's information as a factor: U (W, q, d) and v (W, q) with Λ = UᵀU, η = Uᵀv.

    Within a window H_i = H₀ + t_i H₁ (compressed_information): H₀ = [−J̄, I, Ḡ] at the window's
    mean rate, H₁ = [−2 S ṡ, 0, 0] its slope along the window's line, R constant.  So

        Λ = M H₀ᵀ W H₀ + Σt² H₁ᵀ W H₁,   η = H₀ᵀ W Σr + H₁ᵀ W Σ t r,   W = R⁻¹ = C⁻ᵀ C⁻¹

    (C the Cholesky factor of R), and U = [√M C⁻¹H₀; √Σt² C⁻¹H₁], v = [C⁻¹Σr / √M; C⁻¹Σtr / √Σt²]:
    q = 2k rows (k when M = 1), whatever the number of states d.  The window is then a q-dimensional
    measurement of z with unit noise, and the update needs a q × q solve, not a d × d one (the
    compiled loop's form; a test checks UᵀU and Uᵀv against Λ and η).
    """
    if info.wt_sum is None or info.rt_sum is None:
        raise ValueError("information_factor needs the window's Σ t ω̂ and Σ t r (accumulate keeps them)")
    M = params.samples_per_window
    k = params.model.rows
    S = params.model.S
    nw = info.r_sum.shape[0]
    p = params.layout.params
    d = 3 + k + p
    Cr = np.linalg.cholesky(info.R)  # (W, k, k) lower
    H0 = np.empty((nw, k, d))
    H0[:, :, Z_GYRO] = (-2.0 / M) * np.einsum("jab,wb->wja", S, info.w_sum)
    H0[:, :, params.z_accel] = np.eye(k)
    H0[:, :, params.z_params] = info.G_mean
    blocks = [np.sqrt(M) * np.linalg.solve(Cr, H0)]
    rhs = [np.linalg.solve(Cr, info.r_sum[:, :, None])[:, :, 0] / np.sqrt(M)]
    if M > 1:
        tt = M * (M * M - 1) / 12.0  # Σ t²
        H1 = np.zeros((nw, k, d))
        H1[:, :, Z_GYRO] = (-2.0 / tt) * np.einsum("jab,wb->wja", S, info.wt_sum)  # −2 S ṡ, ṡ = Σ t ω̂ / Σ t²
        blocks.append(np.sqrt(tt) * np.linalg.solve(Cr, H1))
        rhs.append(np.linalg.solve(Cr, info.rt_sum[:, :, None])[:, :, 0] / np.sqrt(tt))
    return (np.ascontiguousarray(np.concatenate(blocks, axis=1)), np.ascontiguousarray(np.concatenate(rhs, axis=1)))


Moments = tuple[Array, Array, Array, Array, Array, Array | None]


def _six_products(Sf: Array) -> Array:
    """S (k, 9) on the six distinct products ω̂_a ω̂_b: (k, 6), S symmetric."""
    S6 = np.stack((Sf[:, 0], Sf[:, 4], Sf[:, 8], Sf[:, 1] + Sf[:, 3], Sf[:, 2] + Sf[:, 6], Sf[:, 5] + Sf[:, 7]), axis=1)
    return np.ascontiguousarray(S6)


def _moment_inputs(params: EkfParams, z0: Array) -> tuple[Array, Array]:
    """S on the six distinct products ω̂_a ω̂_b (k, 6), and the residual's constant (k,)."""
    return params.S6, np.asarray(params.noise_square_mean - z0[params.z_accel], dtype=float)


def _sample_moments_numpy(params: EkfParams, z0: Array, corr: Array, gyro_rad_s: Array, accel_rows_m_s2: Array,
                          omega_dot_rad_s2: Array | None) -> Moments:
    """The per-sample pass of `accumulate`: per window Σ r rᵀ, Σ ω̂, Σ t ω̂, Σ r, Σ t r and Σ ω̇_g
    (raw; None without ω̇), with ω̂ = corr ω_g − ε and r = y − h(ω̂) at z0, t the offset from the
    window's middle.  The compiled form (_kernels.window_moments) does the same in one pass."""
    model = params.model
    M, k = params.samples_per_window, model.rows
    g = np.asarray(gyro_rad_s, dtype=float)
    n = g.shape[0]
    nw = n // M
    # The per-sample work runs on component-major (3, n) and (k, n) arrays: elementwise products
    # of whole rows vectorise, those of (n, 3) columns do not (~7× slower).
    wT = corr @ g.T  # ω̂ = (I − E) ω_g − ε  (3, n)
    wT -= z0[Z_GYRO][:, None]
    # r = y − h(ω̂) with h = ω̂ᵀ S_j ω̂ − tr(S_j R_g) + c_j·ω̇ + ∇, the quadratic form on the six
    # distinct products ω̂_a ω̂_b (S symmetric)
    ww6 = np.empty((6, n))
    np.multiply(wT, wT, out=ww6[:3])
    np.multiply(wT[0], wT[1], out=ww6[3])
    np.multiply(wT[0], wT[2], out=ww6[4])
    np.multiply(wT[1], wT[2], out=ww6[5])
    S6, offset = _moment_inputs(params, z0)
    rT = np.ascontiguousarray(np.asarray(accel_rows_m_s2, dtype=float).T)
    rT -= S6 @ ww6
    rT += offset[:, None]
    wdot_sum = None
    if omega_dot_rad_s2 is not None:
        # ω̇ = (I − E) ω̇_g: the centred slope is of the raw gyro (the bias drops out of it).
        wdot = np.asarray(omega_dot_rad_s2, dtype=float)
        rT -= model.c @ (corr @ wdot.T)
        wdot_sum = np.ones(M) @ wdot.reshape(nw, M, 3)
    Rw = rT.reshape(k, nw, M).transpose(1, 0, 2)  # (W, k, M)
    rr = np.matmul(Rw, Rw.transpose(0, 2, 1))  # Σ r rᵀ (W, k, k)
    # Σ and Σ t of ω̂ and r over each window: products with the basis [1, t] (BLAS; a reduction
    # over the middle axis of (W, M, 3) is ~20× slower).
    t = np.arange(M, dtype=float) - 0.5 * (M - 1)
    basis = np.stack((np.ones(M), t), axis=1)  # (M, 2)
    mw = wT.reshape(3, nw, M) @ basis  # (3, W, 2)
    mr = rT.reshape(k, nw, M) @ basis  # (k, W, 2)
    return (rr, np.ascontiguousarray(mw[:, :, 0].T), np.ascontiguousarray(mw[:, :, 1].T),
            np.ascontiguousarray(mr[:, :, 0].T), np.ascontiguousarray(mr[:, :, 1].T), wdot_sum)


def _sample_moments_compiled(params: EkfParams, z0: Array, corr: Array, gyro_rad_s: Array, accel_rows_m_s2: Array,
                             omega_dot_rad_s2: Array | None) -> Moments:
    """_sample_moments_numpy in one compiled pass over the samples (no (6, n) or (k, n) temporaries)."""
    k_mod = kernels.require()
    M, k = params.samples_per_window, params.model.rows
    g = np.ascontiguousarray(gyro_rad_s, dtype=float)
    nw = g.shape[0] // M
    g = g[:nw * M]
    y = np.ascontiguousarray(np.asarray(accel_rows_m_s2, dtype=float)[:nw * M])
    wdot = (np.empty(0) if omega_dot_rad_s2 is None
            else np.ascontiguousarray(np.asarray(omega_dot_rad_s2, dtype=float)[:nw * M]))
    S6, offset = _moment_inputs(params, z0)
    rr, m1, ts = np.empty((nw, k, k)), np.empty((nw, 3)), np.empty((nw, 3))
    rs, tr, wdot_sum = np.empty((nw, k)), np.empty((nw, k)), np.empty((nw, 3))
    k_mod.window_moments(M, k, int(omega_dot_rad_s2 is not None), g, y, wdot, np.ascontiguousarray(corr),
                            np.ascontiguousarray(z0[Z_GYRO], dtype=float), S6, offset,
                            np.ascontiguousarray(params.model.c, dtype=float), rr, m1, ts, rs, tr, wdot_sum)
    return rr, m1, ts, rs, tr, None if omega_dot_rad_s2 is None else wdot_sum


def self_calibration_regressor(params: EkfParams, accel_m_s2: Array, m2: Array, omega_dot_mean_rad_s2: Array | None
                               ) -> Array:
    """(W, k, 3m) window mean of ∂h/∂D (§4.14): ∂y_j/∂D_ic = P_ji ā_i,c.

    Channel i reads (n_i + D_i)·a_i with a_i = f + ω×(ω×r_i) + ω̇×r_i the acceleration at its
    position.  Window means: f̄ the array's own specific force, A⁺ (ā − rotation terms) from the
    configured axes, and ω×(ω×r) = (ω ωᵀ − |ω|² I) r from m2 (on the window's line through ω̂).
    """
    M = params.samples_per_window
    model = params.model
    k = model.rows
    a = np.asarray(accel_m_s2, dtype=float)
    m = a.shape[1]
    nw = m2.shape[0]
    ones = np.ones(M)
    ww = m2 / M  # (W, 3, 3) mean ω ωᵀ
    rot = ww.reshape(nw, 9) @ params.channel_quad_t  # (W, m) n_i·ω×(ω×r_i)
    r = model.positions_b_m  # (m, 3)
    acc = np.einsum("wab,ib->wia", ww, r) - np.trace(ww, axis1=1, axis2=2)[:, None, None] * r[None, :, :]
    if omega_dot_mean_rad_s2 is not None:
        wd = omega_dot_mean_rad_s2  # (W, 3) window means of ω̇
        rot += wd @ params.channel_c_t
        acc += _cross_rows(wd, r)
    f_mean = ((ones @ a[:nw * M].reshape(nw, M, m)) / M - rot) @ params.force_pinv_t  # (W, 3)
    acc += f_mean[:, None, :]  # (W, m, 3) mean acceleration at each channel
    return np.asarray(model.P[None, :, :, None] * acc[:, None, :, :], dtype=float).reshape(nw, k, 3 * m)


def _cross_rows(w: Array, r: Array) -> Array:
    """(W, m, 3) w_t × r_i for w (W, 3) and r (m, 3)."""
    out = np.empty((w.shape[0], r.shape[0], 3))
    out[..., 0] = w[:, None, 1] * r[None, :, 2] - w[:, None, 2] * r[None, :, 1]
    out[..., 1] = w[:, None, 2] * r[None, :, 0] - w[:, None, 0] * r[None, :, 2]
    out[..., 2] = w[:, None, 0] * r[None, :, 1] - w[:, None, 1] * r[None, :, 0]
    return out


class WindowOutputs(NamedTuple):
    q_nb: Array  # (W, 4) attitude at each window end
    gyro_bias_rad_s: Array  # (W, 3) the bias in the gyro's frame, (I − E)⁻¹ ε (offset_and_cov)
    gyro_bias_std_rad_s: Array  # (W, 3)
    accel_bias_m_s2: Array  # (W, k) ∇_c + ∇_r
    nis: Array  # (W,) NIS / dof of the window (1 on average when consistent)
    accepted: Array  # (W,) bool: passed the NIS gate
    bias_cov: Array  # (W, 3, 3) covariance of the bias
    prior_dz: Array  # (W, d) predicted ẑ⁻ − z0 of each window (for window_innovations)
    prior_cov_z: Array  # (W, d, d) predicted covariance of z
    gyro_error: Array  # (W, 9) E row-major after each window's update ((W, 0) without it)
    bias_state: Array  # (W, 3) ε_c + ε_r (the corrected frame's bias, the state's z) after the update


def run_windows(params: EkfParams, state: EkfState, info: WindowInformation,
                inc: att.WindowIncrements, earth_rate_n_rad_s: Array | None = None, *,
                compiled: bool | None = None) -> tuple[EkfState, WindowOutputs]:
    """Sequential part: per window propagate attitude and covariance, update, reset δθ.

    This loop is the filter's only per-window work; it works on small matrices and uses the
    structure of Φ and Q_d (only the attitude rows change with C_nb, see models.rotate_model;
    with the gyro error states also their attitude block −C (· ⊗ ∫ω_g), which changes with the
    rate).  With `earth_rate_n_rad_s` (Ω_ie^n) the NED frame turns back by −Ω_ie^n T each window
    (companion.estimator.earth: exact for a constant Ω_ie^n, one quaternion product per window).
    Whatever does not depend on the sequential state is formed for the whole chunk before the
    loop (the rotation as an affine map of the bias, the compressed innovation's pieces), and the
    per-window outputs are taken from the stored covariances after it.

    The loop itself runs compiled (``_kernels.c``, the same arithmetic in plain loops, on the
    block structure of Φ) when the extension is built and Φ has that structure; `compiled`
    False forces the numpy loop, True requires the compiled one.  A test holds the two equal.
    """
    L = params.layout
    k = params.model.rows
    nw = info.eta.shape[0]
    dof = params.samples_per_window * k
    n = L.size
    out_q = np.empty((nw, 4))
    out_nis = np.empty(nw)
    out_ok = np.empty(nw, dtype=bool)
    out_x = np.empty((nw, n))
    out_P = np.empty((nw, n, n))
    out_dz = np.empty((nw, 3 + k + L.params))
    out_pzz = np.empty((nw, 3 + k + L.params, 3 + k + L.params))
    x, P = state.x.copy(), state.P
    q_nb: quat.Quat = (float(state.q_nb[0]), float(state.q_nb[1]), float(state.q_nb[2]),
                       float(state.q_nb[3]))
    decay = params.phi_decay
    att_rows, rest = L.ATT, slice(L.ATT.stop, None)
    phi_ab = params.Phi0[att_rows, rest]  # attitude rows of Φ for C = I (the attitude block is I)
    eb, er = L.GYRO_BIAS_CONST, L.GYRO_BIAS_MARKOV
    ge = L.GYRO_ERROR
    gyro_errors = L.gyro_errors
    dt = params.dt_s
    z0 = info.z0
    T = params.T
    earth = None if earth_rate_n_rad_s is None else earth_turn(earth_rate_n_rad_s, params.window_s)
    rot_a, rot_B = att.window_rotation_affine(inc)
    rot_B = rot_B * dt  # φ = a + B (b dt): B dt maps the bias (rad/s) itself
    s_comp, dof_comp = compressed_information(info.Lam, info.eta, info.R, params.samples_per_window,
                                              params.z_accel, compiled=compiled)
    # The compressed innovation's NIS at a window's prediction is s − 2 η·δz + δzᵀΛδz − prior_term
    # = s − ρ + (ρ(δz) − prior_term) = s − ρ + NIS: both gates are a bound on the window's NIS.
    nis_limit = np.minimum(params.compressed_gate[dof_comp] - s_comp + info.rho, params.nis_gate)
    if gyro_errors:
        # The attitude rows of Φ over the rest for every window at C = I: those of Φ0 with the E
        # block −(· ⊗ ∫ω_g) of the window (δθ̇ = −C δE ω_g: column 3a + b is −C[:, a] ∫ω_g,b);
        # each window's rows are then C times them.
        phi_rows = np.repeat(phi_ab[None], nw, axis=0)
        ge_cols = slice(ge.start - att_rows.stop, ge.stop - att_rows.stop)
        phi_rows[:, :, ge_cols] = (_MINUS_EYE_4D * inc.s[:, None, None, :]).reshape(nw, 3, 9)
    else:
        phi_rows = np.broadcast_to(phi_ab, (nw, *phi_ab.shape))
    k_mod = kernels.choose(compiled)
    usable = params.phi_block_form and info.wt_sum is not None
    if compiled and not usable:
        raise ValueError("the compiled loop needs Φ in block form and the windows' Σ t sums (accumulate's)")
    if not usable or nw == 0:
        k_mod = None  # the numpy loop (with no window there is nothing to loop over)
    if k_mod is not None:
        x = np.ascontiguousarray(x, dtype=float)
        P = np.array(P, dtype=float, order="C")  # written in place
        q_out = np.array(q_nb, dtype=float)
        k_mod.run_windows(
            n, out_dz.shape[1], nw, k, params.samples_per_window, eb.start, er.start, ge.start if gyro_errors else -1,
            int(phi_rows.strides[0] != 0), int(earth is not None), x, P, q_out, np.ascontiguousarray(decay),
            np.ascontiguousarray(phi_rows[0] if phi_rows.strides[0] == 0 else phi_rows),
            np.ascontiguousarray(params.Qd0), np.ascontiguousarray(T, dtype=float), np.ascontiguousarray(z0),
            np.ascontiguousarray(rot_a), np.ascontiguousarray(rot_B), np.asarray(earth or (0.0, 0.0, 0.0), dtype=float),
            *(np.ascontiguousarray(a, dtype=float) for a in (info.R, info.w_sum, info.wt_sum, info.G_mean, info.r_sum,
                                                             info.rt_sum, params.S_flat, info.rho)),
            np.ascontiguousarray(nis_limit, dtype=float), out_q, out_x, out_P, out_dz, out_pzz, out_nis,
            out_ok.view(np.uint8))  # numpy's bool is one byte, 0 or 1: what the loop writes
        out_nis /= dof
        q_nb = (float(q_out[0]), float(q_out[1]), float(q_out[2]), float(q_out[3]))
    else:
        Phi, Qd = params.Phi0.copy(), params.Qd0.copy()
        q_ab = params.Qd0[att_rows, rest]
        TT = np.ascontiguousarray(T.T)
        for i in range(nw):
            bias = x[eb] + x[er]
            if gyro_errors:
                # ω = (I − E)(ω_g − o) with o = (I − E)⁻¹ ε: the window's rotation is (I − E) times
                # that of the raw rates less o (to first order in E in the small coning terms).
                E = x[ge].reshape(3, 3)
                # o = (I − E)⁻¹ ε to second order in E (the third, E³ ε, is ~1e-8 rad/s at 1 % and a
                # 1 deg/s bias); the published offset (offset_and_cov) is exact.
                e1 = E @ bias
                phi = rot_a[i] + rot_B[i] @ (bias + e1 + E @ e1)
                phi = (phi - E @ phi).tolist()
            else:
                phi = (rot_a[i] + rot_B[i] @ bias).tolist()
            # Covariance over the window at the mid-window attitude.
            q_mid, q_nb = quat.propagate_half_tuple(q_nb, phi[0], phi[1], phi[2])
            if earth is not None:
                q_nb = quat.correct_tuple(q_nb, *earth)
            C = quat.dcm_tuple(q_mid)
            Phi[att_rows, rest] = C @ phi_rows[i]
            cq = C @ q_ab
            Qd[att_rows, rest] = cq
            Qd[rest, att_rows] = cq.T
            x *= decay  # mean of δθ stays 0; Gauss–Markov states decay
            P = Phi @ P @ Phi.T + Qd
            # z = T x, P Tᵀ and T P Tᵀ (T sums the constant and Markov parts).
            dz = T @ x - z0
            PT = P @ TT
            Pzz = T @ PT
            out_dz[i] = dz
            out_pzz[i] = Pzz
            Lam = info.Lam[i]
            Ldz = Lam @ dz
            eta_i = info.eta[i]
            eta = eta_i - Ldz
            rho = float(info.rho[i] - dz @ (eta_i + eta))  # ρ − 2 η·δz + δzᵀΛδz
            upd = correct_information(x, P, PT, Pzz, Lam, eta, rho)
            nis = upd.nis
            accepted = nis <= nis_limit[i]
            if accepted:
                x, P = upd.x, upd.P
                # Reset: fold the attitude error into the nominal attitude (q_true = exp(δθ_n) ⊗ q̂).
                dth = x[att_rows]
                q_nb = quat.correct_tuple(q_nb, float(dth[0]), float(dth[1]), float(dth[2]))
                x[att_rows] = 0.0
            out_q[i] = q_nb
            out_x[i] = x
            out_P[i] = P
            out_nis[i] = nis / dof
            out_ok[i] = accepted
    out_b = out_x[:, eb] + out_x[:, er]
    out_a = out_x[:, L.ACCEL_BIAS_CONST] + out_x[:, L.ACCEL_BIAS_MARKOV]
    out_e = out_x[:, ge]
    out_cov = out_P[:, eb, eb] + out_P[:, eb, er] + out_P[:, er, eb] + out_P[:, er, er]
    bias_state = out_b
    if gyro_errors:
        out_pbe = out_P[:, eb, ge] + out_P[:, er, ge]  # Cov(ε, E) after each update
        out_b, out_cov = offset_and_cov(out_b, out_e, out_cov, out_pbe, out_P[:, ge, ge])
    out_bs = np.sqrt(np.diagonal(out_cov, axis1=1, axis2=2))
    return (EkfState(x, symmetrise(P), np.asarray(q_nb, dtype=float)),
            WindowOutputs(out_q, out_b, out_bs, out_a, out_nis, out_ok, out_cov, out_dz, out_pzz, out_e,
                          bias_state))


def _phi_block_form(Phi: Array, layout: StateLayout) -> bool:
    """Attitude block I, zero below it, diagonal elsewhere (the error-state model's Φ)."""
    att = layout.ATT
    if (att.start, att.stop) != (0, 3):
        return False
    rest = Phi[3:, 3:]
    return bool(np.array_equal(Phi[:3, :3], np.eye(3)) and not np.any(Phi[3:, :3])
                and not np.any(rest - np.diag(np.diag(rest))))


def compressed_information(Lam: Array, eta: Array, R: Array, samples_per_window: int, z_accel: slice, *,
                           compiled: bool | None = None) -> tuple[Array, IntArray]:
    """ηᵀΛ⁺η and rank Λ of every window of a chunk at its z0, (W,) each (compressed_innovation_ok,
    batched).

    Within a window H = H₀ + t_i H₁: H₀ = [−J̄, I, Ḡ] at the window's mean and H₁ = [−2 S ṡ, 0, 0],
    the slope of J along the window's line through ω̂ (the parameter regressor Ḡ is the window's
    mean, R is constant), so Λ = M H₀ᵀWH₀ + Σt² H₁ᵀWH₁ with W = R⁻¹.  Its accelerometer block is
    M W, always invertible, and the Schur complement on the other states is Σt² H₁ᵀWH₁: nonzero on
    the gyro bias alone (one window cannot tell E or the array errors from ∇).  So

        ηᵀΛ⁺η = η_aᵀ (R/M) η_a + ĝᵀ S⁺ ĝ,   ĝ = η_b − Λ_ba (R/M) η_a,   rank Λ = k + rank S

    with S = Λ_bb − Λ_ba (R/M) Λ_ab the 3×3 bias block (Λ = Uᵀ diag(S, M W) U with U unit
    triangular, η = Λ v in Λ's range, so ηᵀΛ⁺η = vᵀΛv; the other states' part of ĝ is zero).  S⁺
    and rank S come from one batched 3×3 solve with S + δI, δ = 1e-12 of Λ's largest diagonal
    element: ĝᵀ(S + δI)⁻¹ĝ and tr S (S + δI)⁻¹, which count an eigenvalue λ by λ/(λ + δ), as an
    eigendecomposition of Λ thresholded at δ would (a test checks both on every window).  Within
    the chunk the loop moves η to η − Λ δz, for which the form is s − 2 η·δz + δzᵀΛδz (η and Λδz
    both lie in the range).

    Compiled (``_kernels.compressed_information``, window by window, the 3×3 solve by Gaussian
    elimination with partial pivoting) where the kernels are built: the live loop runs one window
    at a time, where these dozen batched numpy calls cost ~260 µs (a test holds the two equal).
    """
    k_mod = kernels.choose(compiled)
    if k_mod is not None:
        nw, D = eta.shape
        k = R.shape[1]
        out_s = np.empty(nw)
        out_rank = np.empty(nw, dtype=np.int64)
        k_mod.compressed_information(nw, D, k, z_accel.start, int(samples_per_window),
                                     np.ascontiguousarray(Lam, dtype=float), np.ascontiguousarray(eta, dtype=float),
                                     np.ascontiguousarray(R, dtype=float), out_s, out_rank)
        return out_s, out_rank.astype(np.intp)
    Ci = R / float(samples_per_window)
    B = Lam[:, Z_GYRO, z_accel]  # (W, 3, k)
    BC = B @ Ci
    S = Lam[:, Z_GYRO, Z_GYRO] - BC @ B.transpose(0, 2, 1)
    ea = eta[:, z_accel]
    g = eta[:, Z_GYRO] - np.einsum("wqk,wk->wq", BC, ea)
    s = np.einsum("wk,wk->w", np.einsum("wkl,wl->wk", Ci, ea), ea)
    scale = np.max(np.diagonal(Lam, axis1=1, axis2=2), axis=1)  # within a factor D of Λ's largest eigenvalue
    delta = np.where(scale > 0.0, 1e-12 * scale, 1.0)  # (a window without information: S = 0, rank 0)
    Sd = S.copy()
    Sd[:, np.arange(3), np.arange(3)] += delta[:, None]
    X = np.linalg.solve(Sd, np.concatenate((S, g[:, :, None]), axis=2))
    s = s + np.einsum("wq,wq->w", g, X[:, :, 3])
    # A non-finite window (its NIS is then NaN and fails the gate anyway) counts no rank.
    rank = np.clip(np.rint(np.nan_to_num(np.trace(X[:, :, :3], axis1=1, axis2=2), nan=0.0)), 0, 3)
    return np.asarray(s, dtype=float), (ea.shape[1] + rank).astype(np.intp)


def compressed_innovation_ok(Lam: Array, eta: Array, prior_term: float, gate: Array) -> bool:
    """Whether the window's compressed innovation passes its gate.

    The window says δz ≈ Λ⁺η with information Λ; against the prior (covariance Pzz) that is an
    innovation of rank Λ degrees of freedom with NIS ηᵀ(Λ + Λ Pzz Λ)⁺η = ηᵀΛ⁺η − ηᵀ Pzz A⁻¹ η
    (the second term is the update's, `prior_term`).  η lies in the range of Λ, so Λ⁺ is taken on
    the eigenvectors above 1e-12 of Λ's largest diagonal element.  The definition, one window at a
    time: the filter loop uses its batched form, `compressed_information`.
    """
    w, V = np.linalg.eigh(Lam)
    keep = w > 1e-12 * max(float(np.max(np.diag(Lam))), 0.0)
    dof = int(np.count_nonzero(keep))
    if dof == 0:
        return True
    e = V[:, keep].T @ eta
    nis_c = float(e @ (e / w[keep])) - prior_term
    return nis_c <= float(gate[dof])


def offset_and_cov(bias_rad_s: Array, E_flat: Array, P_bb: Array, P_be: Array, P_ee: Array, *,
                   compiled: bool | None = None) -> tuple[Array, Array]:
    """The offset o = (I − E)⁻¹ ε of each window (W, 3) and its covariance (W, 3, 3).

    δo = A (δε + δE o) with A = (I − E)⁻¹, so Cov o = A (P_εε + P_εE Bᵀ + B P_Eε + B P_EE Bᵀ) Aᵀ,
    B = ∂(E o)/∂E (error_jacobian), written out per window without building B.

    Compiled (``_kernels.offset_and_cov``, window by window) where the kernels are built: the
    live loop calls it at one window, twice per window (the chunk's outputs and the state's bias
    view), where these numpy calls cost ~37 µs, compiled ~3 µs (a test holds the two equal).
    """
    nw = bias_rad_s.shape[0]
    k_mod = kernels.choose(compiled)
    if k_mod is not None:
        out_o = np.empty((nw, 3))
        out_cov = np.empty((nw, 3, 3))
        k_mod.offset_and_cov(nw, np.ascontiguousarray(bias_rad_s, dtype=float),
                             np.ascontiguousarray(E_flat, dtype=float), np.ascontiguousarray(P_bb, dtype=float),
                             np.ascontiguousarray(P_be, dtype=float), np.ascontiguousarray(P_ee, dtype=float),
                             out_o, out_cov)
        return out_o, out_cov
    A = np.linalg.inv(np.eye(3) - E_flat.reshape(nw, 3, 3))
    o = np.einsum("wab,wb->wa", A, bias_rad_s)
    pbe = np.einsum("wacd,wd->wac", P_be.reshape(nw, 3, 3, 3), o)  # P_εE Bᵀ
    # B P_EE Bᵀ contracted one index at a time (a three-operand einsum is several times slower).
    ee_o = np.einsum("wabcd,wd->wabc", P_ee.reshape(nw, 3, 3, 3, 3), o)
    inner = P_bb + pbe + pbe.transpose(0, 2, 1) + np.einsum("wabc,wb->wac", ee_o, o)
    return o, np.asarray(A @ inner @ A.transpose(0, 2, 1), dtype=float)


def window_innovations(params: EkfParams, r_sum: Array, w_sum: Array, R: Array, dz: Array, Pzz: Array,
                       G_mean: Array | None = None) -> tuple[Array, Array]:
    """Mean innovation of each window at its predicted state, and its covariance (vectorised over
    windows of any chunks: each window's dz and r_sum are at its own chunk's z0).

    r(ẑ⁻) = r(z0) − H (ẑ⁻ − z0) with H = [−J, I] is linear in ω̂ through J = 2 S ω̂, so its window
    mean uses H̄ = [−J̄, I], J̄ = 2 S ω̄:  ē = r̄(z0) + J̄ δb − δ∇,  Cov ē = R/M + H̄ P⁻_zz H̄ᵀ.
    The window's stacked innovation is white from window to window in a consistent filter, so
    the means are too.  With parameter states (G_mean, (W, k, p)) H̄ gains their columns Ḡ.
    """
    M = params.samples_per_window
    k = params.model.rows
    nw = dz.shape[0]
    za, zp = params.z_accel, params.z_params
    J = (2.0 / M) * np.einsum("jab,wb->wja", params.model.S, w_sum)  # (W, k, 3)
    e = r_sum / M + np.einsum("wja,wa->wj", J, dz[:, Z_GYRO]) - dz[:, za]
    H = np.empty((nw, k, dz.shape[1]))
    H[:, :, Z_GYRO] = -J
    H[:, :, za] = np.eye(k)
    if G_mean is not None and G_mean.shape[2]:
        e -= np.einsum("wjp,wp->wj", G_mean, dz[:, zp])
        H[:, :, zp] = G_mean
    cov = R / M + H @ Pzz @ H.transpose(0, 2, 1)
    return np.asarray(e, dtype=float), np.asarray(cov, dtype=float)


# --------------------------------------------------------------------------------------------
# The estimator the driver runs.

# Chunks of windows share one linearisation; the chunk grows while the bias moves less than this
# (rad/s) within it.  h is exactly quadratic in ω̂, so what a linearisation δ away from the
# estimate leaves out is δᵀ S_j δ: at 1e-3 rad/s and |S| ~ 0.1 m that is 1e-7 m/s², below 1e-4
# of a window mean's noise (σ_a/√M ≈ 4e-3 m/s² at 100 µg/√Hz, 5 kHz, M = 250); J = 2 S ω̂ and R
# move by δ/|ω| relative.  Longer chunks pay the per-chunk work (moment sums, rotation
# increments) fewer times.
_RELINEARISE_RAD_S = 1e-3
_MAX_CHUNK_WINDOWS = 256
# Above this ω̇ gain (m) the layout lets angular acceleration into y and ω̇ is estimated.
OMEGA_DOT_LEAK_THRESHOLD_M = 1e-9


def params_from_settings(model: ArrayModel, settings: FilterSettings) -> EkfParams:
    """EkfParams for a layout and the filter settings (ω̇ used when the layout lets it in)."""
    g, a = settings.gyro, settings.accel
    return make_params(
        model, sample_rate_hz=settings.sample_rate_hz, samples_per_window=settings.samples_per_window,
        gyro_density=g.density_rad_s_rthz, gyro_markov_sigma=g.markov_sigma_rad_s, gyro_tau_s=g.markov_tau_s,
        accel_density=a.density_m_s2_rthz, accel_markov_sigma=a.markov_sigma_m_s2, accel_tau_s=a.markov_tau_s,
        omega_dot_var_factor=slope_variance_factor(settings.derivative_half_samples, settings.dt_s),
        nis_gate_probability=settings.nis_gate_probability,
        use_omega_dot=model.omega_dot_leak > OMEGA_DOT_LEAK_THRESHOLD_M,
        gyro_errors=g.scale_factor_sigma > 0.0 or g.misalignment_sigma_rad > 0.0,
        self_calibration=settings.self_calibration)


class _CheckInputs(NamedTuple):
    """The calibration check's inputs for a run of windows (window_innovations, LeakCheck.update)."""

    r_sum: Array
    w_sum: Array
    R: Array
    dz: Array  # prior state minus z0
    Pzz: Array  # prior covariance of z
    f_mean: Array  # the windows' mean specific force
    accepted: Array
    G_mean: Array


class EkfEstimator:
    """The `ekf` method over complete windows (see the module docstring for the model)."""

    method: ClassVar[Method] = Method.EKF
    estimates_bias: ClassVar[bool] = True

    def __init__(self, settings: FilterSettings, model: ArrayModel, q0_nb: Array) -> None:
        self.settings = settings
        self.model = model
        self.params = params_from_settings(model, settings)
        self._earth_rate_n = earth_rate_n(settings.latitude_deg)
        self._force = SpecificForce(model.positions_b_m, model.axes_b)
        self.calibration_check = LeakCheck(model.rows, leak_check.settings_for(self.params.window_s))
        # Its inputs per window (filter_windows' `checks`), until they complete a block.
        self._check_pending: list[_CheckInputs] = []
        self._check_pending_windows = 0
        g, a = settings.gyro, settings.accel
        self.state = initial_state(self.params, q0_nb, gyro_bias_sigma=g.bias_sigma_rad_s,
                                   gyro_markov_sigma=g.markov_sigma_rad_s, accel_bias_sigma=a.bias_sigma_m_s2,
                                   accel_markov_sigma=a.markov_sigma_m_s2, gyro_scale_sigma=g.scale_factor_sigma,
                                   gyro_misalignment_sigma_rad=g.misalignment_sigma_rad,
                                   accel_scale_sigma=a.scale_factor_sigma,
                                   accel_misalignment_sigma_rad=a.misalignment_sigma_rad)
        self._needs_omega_dot = model.omega_dot_leak > OMEGA_DOT_LEAK_THRESHOLD_M
        self._chunk = 1  # windows per linearisation chunk (adapted at each chunk's end)
        self._chunk_left = 0  # windows left in the current chunk
        self._chunk_moved = 0.0  # largest bias move (rad/s) from the chunk's linearisation point so far
        self._chunk_e_moved = 0.0  # largest move of an E entry so far
        self._chunk_rate = 0.0  # largest window-mean rate (rad/s) of the chunk so far
        self._z0 = np.zeros(3 + model.rows + self.params.layout.params)
        self._rejected = 0
        self._last_nis = float("nan")
        self._view_state: EkfState | None = None  # the state _view was computed for
        self._view: tuple[Array, Array, Array] = (np.zeros(3), np.zeros((3, 3)), np.eye(3))

    @property
    def rows(self) -> int:
        return self.model.rows

    @property
    def needs_omega_dot(self) -> bool:
        return self._needs_omega_dot

    @property
    def q_nb(self) -> Array:
        return self.state.q_nb

    def _bias_view(self) -> tuple[Array, Array, Array]:
        """(bias in the gyro's frame, its covariance, rate matrix) of the current state.

        The service reads these several times per tick at its output rates while the state
        changes once per window: computed once per state (EkfState objects are replaced, never
        changed), and handed out as copies."""
        state = self.state
        if self._view_state is not state:
            L = self.params.layout
            c, m, x, P = L.GYRO_BIAS_CONST, L.GYRO_BIAS_MARKOV, state.x, state.P
            bias = np.asarray(x[c] + x[m], dtype=float)
            # Cov(ε_c + ε_r) = T P Tᵀ with T = [0 I I 0]: four blocks of P.
            cov = np.asarray(P[c, c] + P[c, m] + P[m, c] + P[m, m], dtype=float)
            matrix = np.eye(3)
            if L.gyro_errors:
                ge = L.GYRO_ERROR
                o, oc = offset_and_cov(bias[None], x[ge][None], cov[None], (P[c, ge] + P[m, ge])[None],
                                       P[ge, ge][None])
                bias, cov = o[0], oc[0]
                matrix = np.eye(3) - x[ge].reshape(3, 3)
            self._view = (bias, cov, matrix)
            self._view_state = state
        return self._view

    @property
    def gyro_bias_rad_s(self) -> Array:
        """The bias in the gyro's frame: what it reads at rest (ε_c + ε_r without E states)."""
        return self._bias_view()[0].copy()

    @property
    def gyro_bias_cov(self) -> Array:
        return self._bias_view()[1].copy()

    @property
    def gyro_rate_matrix(self) -> Array:
        return self._bias_view()[2].copy()

    @property
    def gyro_errors(self) -> GyroErrors | None:
        """K̂ = (I − E)⁻¹ − I and the 1σ of E's entries (K's differ from them by O(E²)); None
        without gyro error states."""
        L = self.params.layout
        if not L.gyro_errors:
            return None
        K = np.linalg.inv(self.gyro_rate_matrix) - np.eye(3)
        ge = L.GYRO_ERROR
        std = np.sqrt(np.clip(np.diag(self.state.P[ge, ge]), 0.0, None)).reshape(3, 3)
        return GyroErrors(np.asarray(K, dtype=float), std)

    @property
    def array_errors(self) -> ArrayErrors | None:
        L = self.params.layout
        if not L.self_calibration:
            return None
        d = L.ARRAY_ERROR
        return ArrayErrors(self.state.x[d].reshape(-1, 3).copy(), self.state.P[d, d].copy())

    @property
    def accel_bias_m_s2(self) -> Array:
        L = self.params.layout
        x = self.state.x
        return np.asarray(x[L.ACCEL_BIAS_CONST] + x[L.ACCEL_BIAS_MARKOV], dtype=float)

    @property
    def attitude_cov(self) -> Array:
        a = self.params.layout.ATT
        return np.asarray(self.state.P[a, a], dtype=float).copy()

    @property
    def last_nis(self) -> float:
        return self._last_nis

    @property
    def rejected_total(self) -> int:
        return self._rejected

    @property
    def clamped_total(self) -> int:
        return 0

    @property
    def earth_rate_n_rad_s(self) -> Array | None:
        """Ω_ie^n the strapdown removes (None: the latitude is not known, NED taken as inertial)."""
        return self._earth_rate_n

    def set_latitude(self, latitude_deg: float | None) -> None:
        self._earth_rate_n = earth_rate_n(latitude_deg)

    def set_attitude_sigma(self, sigma_n_rad: Array) -> None:
        a = self.params.layout.ATT
        P = self.state.P.copy()
        P[a, :] = 0.0
        P[:, a] = 0.0
        P[a, a] = np.diag(np.asarray(sigma_n_rad, dtype=float) ** 2)
        self.state = EkfState(self.state.x, P, self.state.q_nb)

    def seed_gyro_bias(self, mean_gyro_rad_s: Array, mean_var: float) -> None:
        self.state = seed_gyro_bias(self.state, self.params, mean_gyro_rad_s, mean_var)

    def seed_accel_bias(self, mean_rows_m_s2: Array, mean_var: float, force_b_m_s2: Array) -> None:
        self.state = seed_accel_bias(self.state, self.params, mean_rows_m_s2, mean_var, force_b_m_s2)

    def coast(self, duration_s: float, q_nb: Array, gyro_integral_rad: Array) -> None:
        """The prediction step over a bridged gap (the attitude error grows with the gyro noise, the
        bias and, with E, the rotation turned; the Gauss–Markov means decay), C_nb taken constant."""
        if duration_s <= 0.0:
            return
        L = self.params.layout
        g, a = self.settings.gyro, self.settings.accel
        Phi, Qd = ekf_discrete(L, duration_s, gyro_density=g.density_rad_s_rthz, gyro_markov_sigma=g.markov_sigma_rad_s,
                               gyro_tau_s=g.markov_tau_s, accel_markov_sigma=a.markov_sigma_m_s2,
                               accel_tau_s=a.markov_tau_s)
        C = quat.to_dcm(np.asarray(q_nb, dtype=float))
        Phi, Qd = rotate_model(L, Phi, Qd, C)
        if L.gyro_errors:
            s = np.asarray(gyro_integral_rad, dtype=float)
            Phi[L.ATT, L.GYRO_ERROR] = (-C[:, :, None] * s[None, None, :]).reshape(3, 9)
        P = self.state.P
        self.state = EkfState(self.state.x * np.diag(Phi), symmetrise(Phi @ P @ Phi.T + Qd), self.state.q_nb)

    def _feed_calibration_check(self) -> None:
        """The calibration check's inputs, held until they complete one of its blocks, then up to
        the last block boundary in one update.  It tests only at block ends, so that is when it
        needs them; and its sums then cover whole blocks however the windows were pushed (the live
        loop pushes one window at a time, where the update's batched numpy cost ~150 µs a window)."""
        check = self.calibration_check
        B = check.settings.block_windows
        to_boundary = B - check.windows % B
        n = self._check_pending_windows
        if n < to_boundary:
            return
        take = to_boundary + (n - to_boundary) // B * B
        cols = _CheckInputs(*(np.concatenate(c) for c in zip(*self._check_pending, strict=True)))
        now = _CheckInputs(*(c[:take] for c in cols))
        e_mean, e_cov = window_innovations(self.params, now.r_sum, now.w_sum, now.R, now.dz, now.Pzz, now.G_mean)
        check.update(e_mean, e_cov, now.f_mean, now.accepted)
        self._check_pending = [_CheckInputs(*(c[take:] for c in cols))] if take < n else []
        self._check_pending_windows = n - take

    def export_state(self) -> dict[str, Array]:
        return {"x": self.state.x.copy(), "P": self.state.P.copy()}

    def import_state(self, state: dict[str, Array], fresh_attitude: bool = False) -> None:
        n = self.params.layout.size
        x, P = state.get("x"), state.get("P")
        if x is None or P is None or x.shape != (n,) or P.shape != (n, n):
            shape = None if x is None else x.shape
            raise ValueError(f"saved state has shape {shape}, this layout needs ({n},)")
        x_new, P_new = x.astype(float).copy(), P.astype(float).copy()
        if fresh_attitude:
            # The saved attitude error and its cross-covariance belong to the attitude of the
            # saved run, not to this start's: those rows and columns get this start's prior.
            a = self.params.layout.ATT
            x_new[a] = 0.0
            P_new[a, :] = 0.0
            P_new[:, a] = 0.0
            P_new[a, a] = self.state.P[a, a]
        self.state = EkfState(x_new, P_new, self.state.q_nb)

    def filter_windows(self, gyro_rad_s: Array, accel_m_s2: Array, omega_dot_rad_s2: Array | None,
                       ends: IntArray) -> Windows:
        """Filter the windows in chunks that share one linearisation point.

        A chunk spans a fixed run of windows counted from the first one, and its linearisation
        point is the state at its start, kept across calls: the estimate is the same however the
        samples were pushed (the live loop and the tlog replay push in different pieces).
        """
        M = self.params.samples_per_window
        params = self.params
        z_gyro_error = params.z_gyro_error
        y = accel_m_s2 @ self.model.P.T
        nw = gyro_rad_s.shape[0] // M
        parts: list[Windows] = []
        checks: list[_CheckInputs] = []  # the calibration check's inputs, per chunk
        i = 0
        while i < nw:
            if self._chunk_left == 0:
                self._z0 = params.T @ self.state.x
                self._chunk_left = self._chunk
                self._chunk_moved = 0.0
                self._chunk_e_moved = 0.0
                self._chunk_rate = 0.0
            c = min(self._chunk_left, nw - i)
            sl = slice(i * M, (i + c) * M)
            z0 = self._z0
            info = accumulate(params, z0, gyro_rad_s[sl], y[sl],
                              None if omega_dot_rad_s2 is None else omega_dot_rad_s2[sl],
                              accel_m_s2[sl] if params.layout.self_calibration else None)
            inc = att.window_increments(gyro_rad_s[sl], params.dt_s, M)
            self.state, out = run_windows(params, self.state, info, inc, self._earth_rate_n)
            f_mean = self._force.window_means(accel_m_s2[sl], info.ww_sum,
                                              None if omega_dot_rad_s2 is None else omega_dot_rad_s2[sl], M)
            checks.append(_CheckInputs(info.r_sum, info.w_sum, info.R, out.prior_dz, out.prior_cov_z, f_mean,
                                       out.accepted, info.G_mean))
            self._chunk_moved = max(self._chunk_moved, float(np.abs(out.bias_state - z0[Z_GYRO]).max()))
            if params.gyro_errors:
                # A move δE changes ω̂ by δE ω_g: counted at the chunk's largest window-mean rate.
                # Both maxima are kept over the whole chunk (however the pushes cut it), so the
                # decision is the same live and in a replay.
                self._chunk_rate = max(self._chunk_rate, float(np.abs(info.w_sum).max()) / M)
                self._chunk_e_moved = max(self._chunk_e_moved, float(np.abs(out.gyro_error - z0[z_gyro_error]).max()))
            self._chunk_left -= c
            if self._chunk_left == 0:
                if max(self._chunk_moved, self._chunk_e_moved * self._chunk_rate) < _RELINEARISE_RAD_S:
                    self._chunk = min(2 * self._chunk, _MAX_CHUNK_WINDOWS)
                else:
                    self._chunk = max(1, self._chunk // 2)
            self._rejected += int(out.accepted.size - np.count_nonzero(out.accepted))
            rate_end = gyro_rad_s[sl][M - 1::M] - out.gyro_bias_rad_s
            if params.gyro_errors:
                rate_matrix = _EYE3 - out.gyro_error.reshape(-1, 3, 3)
                rate_end = np.einsum("wab,wb->wa", rate_matrix, rate_end)
            else:
                rate_matrix = identity_matrices(c)
            parts.append(Windows(ends[i:i + c], out.q_nb, out.gyro_bias_rad_s, out.gyro_bias_std_rad_s,
                                 out.accel_bias_m_s2, out.nis, out.accepted, out.bias_cov, rate_end, rate_matrix, 0))
            i += c
        if checks:
            self._check_pending.extend(checks)
            self._check_pending_windows += sum(int(c.accepted.shape[0]) for c in checks)
            self._feed_calibration_check()
        result = concat_windows(parts, self.rows)
        if result.nis.size:
            self._last_nis = float(result.nis[-1])
        return result
