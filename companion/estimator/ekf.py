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

from dataclasses import dataclass
from typing import ClassVar, NamedTuple

import numpy as np
from numpy.typing import NDArray

from companion.estimator import attitude as att
from companion.estimator import leak_check
from companion.estimator import quaternion as quat
from companion.estimator.base import FilterSettings, IntArray, Windows, concat_windows
from companion.estimator.chi2 import chi2_quantile
from companion.estimator.derivative import slope_variance_factor
from companion.estimator.earth import earth_rate_n
from companion.estimator.earth import nav_turn as earth_turn
from companion.estimator.geometry import ArrayModel
from companion.estimator.kalman import correct_information
from companion.estimator.leak_check import LeakCheck, SpecificForce
from companion.estimator.methods import Method
from companion.estimator.models import StateLayout, ekf_discrete

Array = NDArray[np.float64]

# The reduced state z = T x = [ε_c + ε_r, ∇_c + ∇_r] the array sees (StateLayout.reduction), and
# the matching columns [ω̂, r] of the per-sample moment rows in `accumulate`.
Z_GYRO = slice(0, 3)
Z_ACCEL = slice(3, None)


@dataclass(frozen=True, slots=True)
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
    T: Array  # reduction z = T x
    S_flat: Array  # (k, 9): S[j, a, b] at column 3a + b
    SS_flat: Array  # (9, k·k): Σ_a S[j, a, b] S[l, a, c] at row 3b + c, column k·j + l
    R_const: Array  # (k, k): σ_a² I + σ_ω̇² c cᵀ (when ω̇ is used)

    @property
    def window_s(self) -> float:
        return self.dt_s * self.samples_per_window


def make_params(model: ArrayModel, *, sample_rate_hz: float, samples_per_window: int,
                gyro_density: float, gyro_markov_sigma: float, gyro_tau_s: float,
                accel_density: float, accel_markov_sigma: float, accel_tau_s: float,
                omega_dot_var_factor: float, nis_gate_probability: float,
                use_omega_dot: bool) -> EkfParams:
    layout = StateLayout(model.rows)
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
        T=layout.reduction(), S_flat=S_flat, SS_flat=SS_flat, R_const=R_const)


@dataclass(frozen=True, slots=True)
class EkfState:
    x: Array  # (n,) see StateLayout
    P: Array  # (n, n)
    q_nb: Array  # (4,) nominal attitude at the end of the last processed window


def initial_state(params: EkfParams, q0_nb: Array, *, gyro_bias_sigma: float, gyro_markov_sigma: float,
                  accel_bias_sigma: float, accel_markov_sigma: float,
                  attitude_sigma_rad: float = 1e-4) -> EkfState:
    L = params.layout
    var = np.zeros(L.size)
    var[L.ATT] = attitude_sigma_rad**2
    var[L.GYRO_BIAS_CONST] = gyro_bias_sigma**2
    var[L.GYRO_BIAS_MARKOV] = gyro_markov_sigma**2
    # P has orthonormal rows, so independent channel biases of variance σ² stay σ² I per row.
    var[L.ACCEL_BIAS_CONST] = accel_bias_sigma**2
    var[L.ACCEL_BIAS_MARKOV] = accel_markov_sigma**2
    return EkfState(np.zeros(L.size), np.diag(var), quat.normalise(np.asarray(q0_nb, dtype=float)))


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
    return EkfState(x, P, state.q_nb)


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


def accumulate(params: EkfParams, z0: Array, gyro_rad_s: Array, accel_rows_m_s2: Array,
               omega_dot_rad_s2: Array | None) -> WindowInformation:
    """Information of every window in a chunk of W·M samples, linearised at z0 = [b, ∇].

    gyro_rad_s (W·M, 3); accel_rows_m_s2 (W·M, k) = accelerations already projected by P;
    omega_dot_rad_s2 (W·M, 3) or None when the layout has no ω̇ leak.

    Only moments of the samples are formed (batched matmuls); Λ, η and ρ follow exactly from
    them because J = 2 S ω̃ is linear in ω̃, ω̃ (the window's line through ω̂, see the module
    docstring) is linear in the samples, and R is constant within the window.
    """
    model = params.model
    M, k = params.samples_per_window, model.rows
    d = 3 + k
    w = np.asarray(gyro_rad_s, dtype=float) - z0[Z_GYRO]  # ω̂ (N, 3)
    n = w.shape[0]
    nw = n // M
    # r = y − h(ω̂) with h = ω̂ᵀ S_j ω̂ − tr(S_j R_g) + c_j·ω̇ + ∇
    ww = (w[:, :, None] * w[:, None, :]).reshape(n, 9)
    F = np.empty((n, d))
    F[:, Z_GYRO] = w
    F[:, Z_ACCEL] = accel_rows_m_s2 - ww @ params.S_flat.T + (params.noise_square_mean - z0[Z_ACCEL])
    if omega_dot_rad_s2 is not None:
        F[:, Z_ACCEL] -= omega_dot_rad_s2 @ model.c.T
    Fw = F.reshape(nw, M, d)
    Rw = Fw[:, :, Z_ACCEL]
    rr = np.matmul(Rw.transpose(0, 2, 1), Rw)  # Σ r rᵀ (W, k, k)
    tot = Fw.sum(axis=1)  # Σ [ω̂; r] (W, d)
    m1 = tot[:, Z_GYRO]  # Σ ω̃ = Σ ω̂
    rs = tot[:, Z_ACCEL]
    # ω̃_i = ω̄ + s t_i with t_i the offset from the window's middle and s = Σ t ω̂ / Σ t²:
    # Σ ω̃ ω̃ᵀ = M ω̄ ω̄ᵀ + Σt² s sᵀ and Σ ω̃ rᵀ = ω̄ Σ rᵀ + s Σ t rᵀ (Σ t = 0).
    m2 = m1[:, :, None] * (m1[:, None, :] / M)  # Σ ω̃ ω̃ᵀ (W, 3, 3)
    cr = m1[:, :, None] * (rs[:, None, :] / M)  # Σ ω̃ rᵀ (W, 3, k)
    if M > 1:
        t = np.arange(M, dtype=float) - 0.5 * (M - 1)
        tt = M * (M * M - 1) / 12.0  # Σ t²
        tF = np.einsum("i,wid->wd", t, Fw)  # Σ t [ω̂; r] (W, d)
        ts = tF[:, Z_GYRO]
        m2 += ts[:, :, None] * (ts[:, None, :] / tt)
        cr += ts[:, :, None] * (tF[:, None, Z_ACCEL] / tt)

    # R = σ_a² I + σ_g² mean(J Jᵀ) + σ_ω̇² c cᵀ, mean(J Jᵀ) = (4/M) Σ_bc m2_bc S_b S_cᵀ
    R = (4.0 * params.gyro_var / M) * (m2.reshape(nw, 9) @ params.SS_flat).reshape(nw, k, k)
    R += params.R_const
    Wm = np.linalg.inv(R)  # (W, k, k)

    # SW[w, a, b, l] = Σ_j S[j, a, b] W[j, l]  (so that Jᵀ W = 2 Σ_b ω̂_b SW[:, :, b, :])
    SW = (params.S_flat.T @ Wm).reshape(nw, 3, 3, k)
    # Y[w, a, b, d, c] = Σ_l SW[w, a, b, l] S[l, d, c]
    Y = (SW.reshape(nw, 9, k) @ params.S_flat).reshape(nw, 3, 3, 3, 3)
    Lam = np.empty((nw, d, d))
    Lam[:, Z_GYRO, Z_GYRO] = 4.0 * np.einsum("wbc,wabdc->wad", m2, Y)
    JtW = 2.0 * np.einsum("wb,wabl->wal", m1, SW)  # Σ Jᵀ W (W, 3, k)
    Lam[:, Z_GYRO, Z_ACCEL] = -JtW
    Lam[:, Z_ACCEL, Z_GYRO] = -JtW.transpose(0, 2, 1)
    Lam[:, Z_ACCEL, Z_ACCEL] = M * Wm
    eta = np.empty((nw, d))
    eta[:, Z_GYRO] = -2.0 * np.einsum("wabl,wbl->wa", SW, cr)  # −Σ Jᵀ W r
    eta[:, Z_ACCEL] = np.einsum("wjl,wl->wj", Wm, rs)
    rho = np.einsum("wjl,wjl->w", Wm, rr)
    return WindowInformation(Lam, eta, rho, np.asarray(z0, dtype=float).copy(), r_sum=rs, w_sum=m1, ww_sum=m2, R=R)


class WindowOutputs(NamedTuple):
    q_nb: Array  # (W, 4) attitude at each window end
    gyro_bias_rad_s: Array  # (W, 3) ε_c + ε_r after the window's update
    gyro_bias_std_rad_s: Array  # (W, 3)
    accel_bias_m_s2: Array  # (W, k) ∇_c + ∇_r
    nis: Array  # (W,) NIS / dof of the window (1 on average when consistent)
    accepted: Array  # (W,) bool: passed the NIS gate
    bias_cov: Array  # (W, 3, 3) covariance of ε_c + ε_r
    prior_dz: Array  # (W, d) predicted ẑ⁻ − z0 of each window (for window_innovations)
    prior_cov_z: Array  # (W, d, d) predicted covariance of z


def run_windows(params: EkfParams, state: EkfState, info: WindowInformation,
                inc: att.WindowIncrements, earth_rate_n_rad_s: Array | None = None
                ) -> tuple[EkfState, WindowOutputs]:
    """Sequential part: per window propagate attitude and covariance, update, reset δθ.

    This loop is the filter's only per-window Python; it works on 15×15 matrices and uses the
    structure of Φ and Q_d (only the attitude rows change with C_nb, see models.rotate_model).
    With `earth_rate_n_rad_s` (Ω_ie^n) the NED frame turns back by −Ω_ie^n T each window
    (companion.estimator.earth: exact for a constant Ω_ie^n, one quaternion product per window).
    """
    L = params.layout
    k = params.model.rows
    nw = info.eta.shape[0]
    dof = params.samples_per_window * k
    out_q = np.empty((nw, 4))
    out_b = np.empty((nw, 3))
    out_a = np.empty((nw, k))
    out_nis = np.empty(nw)
    out_ok = np.empty(nw, dtype=bool)
    out_cov = np.empty((nw, 3, 3))
    out_dz = np.empty((nw, 3 + k))
    out_pzz = np.empty((nw, 3 + k, 3 + k))
    x, P = state.x.copy(), state.P
    q_nb: quat.Quat = (float(state.q_nb[0]), float(state.q_nb[1]), float(state.q_nb[2]),
                       float(state.q_nb[3]))
    decay = np.diag(params.Phi0).copy()
    Phi = params.Phi0.copy()
    Qd = params.Qd0.copy()
    att_rows, rest = L.ATT, slice(L.ATT.stop, None)
    phi_ab = params.Phi0[att_rows, rest]  # attitude rows of Φ for C = I (the attitude block is I)
    q_ab = params.Qd0[att_rows, rest]
    eb, er = L.GYRO_BIAS_CONST, L.GYRO_BIAS_MARKOV
    ac, ar = L.ACCEL_BIAS_CONST, L.ACCEL_BIAS_MARKOV
    dt = params.dt_s
    z0 = info.z0
    earth = None if earth_rate_n_rad_s is None else earth_turn(earth_rate_n_rad_s, params.window_s)
    for i in range(nw):
        bias = x[eb] + x[er]
        phi = att.window_rotation(inc, i, bias, dt)
        # Covariance over the window at the mid-window attitude.
        q_mid = quat.propagate_tuple(q_nb, 0.5 * phi[0], 0.5 * phi[1], 0.5 * phi[2])
        q_nb = quat.propagate_tuple(q_nb, phi[0], phi[1], phi[2])
        if earth is not None:
            q_nb = quat.correct_tuple(q_nb, *earth)
        C = quat.dcm_tuple(q_mid)
        Phi[att_rows, rest] = C @ phi_ab
        cq = C @ q_ab
        Qd[att_rows, rest] = cq
        Qd[rest, att_rows] = cq.T
        x *= decay  # mean of δθ stays 0; Gauss–Markov states decay
        P = Phi @ P @ Phi.T + Qd
        # z = T x and P Tᵀ by slicing (T sums the constant and Markov parts).
        dz = np.concatenate((x[eb] + x[er], x[ac] + x[ar])) - z0
        PT = np.concatenate((P[:, eb] + P[:, er], P[:, ac] + P[:, ar]), axis=1)
        Pzz = np.concatenate((PT[eb] + PT[er], PT[ac] + PT[ar]), axis=0)
        out_dz[i] = dz
        out_pzz[i] = Pzz
        Lam = info.Lam[i]
        Ldz = Lam @ dz
        eta = info.eta[i] - Ldz
        rho = float(info.rho[i] - 2.0 * (info.eta[i] @ dz) + dz @ Ldz)
        upd = correct_information(x, P, PT, Pzz, Lam, eta, rho)
        nis = upd.nis
        accepted = nis <= params.nis_gate
        if accepted:
            x, P = upd.x, upd.P
            # Reset: fold the attitude error into the nominal attitude (q_true = exp(δθ_n) ⊗ q̂).
            dth = x[att_rows]
            q_nb = quat.correct_tuple(q_nb, dth[0], dth[1], dth[2])
            x[att_rows] = 0.0
        Pb = P[eb, eb] + P[eb, er] + P[er, eb] + P[er, er]
        out_q[i] = q_nb
        out_b[i] = x[eb] + x[er]
        out_a[i] = x[ac] + x[ar]
        out_nis[i] = nis / dof
        out_ok[i] = accepted
        out_cov[i] = Pb
    out_bs = np.sqrt(np.diagonal(out_cov, axis1=1, axis2=2))
    return (EkfState(x, P, np.asarray(q_nb, dtype=float)),
            WindowOutputs(out_q, out_b, out_bs, out_a, out_nis, out_ok, out_cov, out_dz, out_pzz))


def window_innovations(params: EkfParams, r_sum: Array, w_sum: Array, R: Array, dz: Array, Pzz: Array
                       ) -> tuple[Array, Array]:
    """Mean innovation of each window at its predicted state, and its covariance (vectorised over
    windows of any chunks: each window's dz and r_sum are at its own chunk's z0).

    r(ẑ⁻) = r(z0) − H (ẑ⁻ − z0) with H = [−J, I] is linear in ω̂ through J = 2 S ω̂, so its window
    mean uses H̄ = [−J̄, I], J̄ = 2 S ω̄:  ē = r̄(z0) + J̄ δb − δ∇,  Cov ē = R/M + H̄ P⁻_zz H̄ᵀ.
    The window's stacked innovation is white from window to window in a consistent filter, so
    the means are too.
    """
    M = params.samples_per_window
    k = params.model.rows
    nw = dz.shape[0]
    J = (2.0 / M) * np.einsum("jab,wb->wja", params.model.S, w_sum)  # (W, k, 3)
    e = r_sum / M + np.einsum("wja,wa->wj", J, dz[:, Z_GYRO]) - dz[:, Z_ACCEL]
    H = np.empty((nw, k, 3 + k))
    H[:, :, Z_GYRO] = -J
    H[:, :, Z_ACCEL] = np.eye(k)
    cov = R / M + H @ Pzz @ H.transpose(0, 2, 1)
    return np.asarray(e, dtype=float), np.asarray(cov, dtype=float)


# --------------------------------------------------------------------------------------------
# The estimator the driver runs.

# Chunks of windows share one linearisation; the chunk grows while the bias moves less than this
# (rad/s) within it, so the linearisation error stays far below the bias's own uncertainty.
_RELINEARISE_RAD_S = 1e-4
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
        use_omega_dot=model.omega_dot_leak > OMEGA_DOT_LEAK_THRESHOLD_M)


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
        g, a = settings.gyro, settings.accel
        self.state = initial_state(self.params, q0_nb, gyro_bias_sigma=g.bias_sigma_rad_s,
                                   gyro_markov_sigma=g.markov_sigma_rad_s, accel_bias_sigma=a.bias_sigma_m_s2,
                                   accel_markov_sigma=a.markov_sigma_m_s2)
        self._needs_omega_dot = model.omega_dot_leak > OMEGA_DOT_LEAK_THRESHOLD_M
        self._chunk = 1  # windows per linearisation chunk (adapted at each chunk's end)
        self._chunk_left = 0  # windows left in the current chunk
        self._chunk_moved = 0.0  # largest bias move (rad/s) from the chunk's linearisation point so far
        self._z0 = np.zeros(3 + model.rows)
        self._rejected = 0
        self._last_nis = float("nan")

    @property
    def rows(self) -> int:
        return self.model.rows

    @property
    def needs_omega_dot(self) -> bool:
        return self._needs_omega_dot

    @property
    def q_nb(self) -> Array:
        return self.state.q_nb

    @property
    def gyro_bias_rad_s(self) -> Array:
        L = self.params.layout
        x = self.state.x
        return np.asarray(x[L.GYRO_BIAS_CONST] + x[L.GYRO_BIAS_MARKOV], dtype=float)

    @property
    def gyro_bias_cov(self) -> Array:
        # Cov(ε_c + ε_r) = T P Tᵀ with T = [0 I I 0]: four blocks of P (no selector matrices
        # built; the service reads it at its output rate).
        L = self.params.layout
        c, m, P = L.GYRO_BIAS_CONST, L.GYRO_BIAS_MARKOV, self.state.P
        return np.asarray(P[c, c] + P[c, m] + P[m, c] + P[m, m], dtype=float)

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

    def seed_gyro_bias(self, mean_gyro_rad_s: Array, mean_var: float) -> None:
        self.state = seed_gyro_bias(self.state, self.params, mean_gyro_rad_s, mean_var)

    def export_state(self) -> dict[str, Array]:
        return {"x": self.state.x.copy(), "P": self.state.P.copy()}

    def import_state(self, state: dict[str, Array]) -> None:
        n = self.params.layout.size
        x, P = state.get("x"), state.get("P")
        if x is None or P is None or x.shape != (n,) or P.shape != (n, n):
            shape = None if x is None else x.shape
            raise ValueError(f"saved state has shape {shape}, this layout needs ({n},)")
        self.state = EkfState(x.astype(float), P.astype(float), self.state.q_nb)

    def filter_windows(self, gyro_rad_s: Array, accel_m_s2: Array, omega_dot_rad_s2: Array | None,
                       ends: IntArray) -> Windows:
        """Filter the windows in chunks that share one linearisation point.

        A chunk spans a fixed run of windows counted from the first one, and its linearisation
        point is the state at its start, kept across calls: the estimate is the same however the
        samples were pushed (the live loop and the tlog replay push in different pieces).
        """
        M = self.params.samples_per_window
        params = self.params
        y = accel_m_s2 @ self.model.P.T
        nw = gyro_rad_s.shape[0] // M
        parts: list[Windows] = []
        checks: list[tuple[Array, ...]] = []  # the calibration check's inputs, per chunk
        i = 0
        while i < nw:
            if self._chunk_left == 0:
                self._z0 = params.T @ self.state.x
                self._chunk_left = self._chunk
                self._chunk_moved = 0.0
            c = min(self._chunk_left, nw - i)
            sl = slice(i * M, (i + c) * M)
            z0 = self._z0
            info = accumulate(params, z0, gyro_rad_s[sl], y[sl],
                              None if omega_dot_rad_s2 is None else omega_dot_rad_s2[sl])
            inc = att.window_increments(gyro_rad_s[sl], params.dt_s, M)
            self.state, out = run_windows(params, self.state, info, inc, self._earth_rate_n)
            f_mean = self._force.window_means(accel_m_s2[sl], info.ww_sum,
                                              None if omega_dot_rad_s2 is None else omega_dot_rad_s2[sl], M)
            checks.append((info.r_sum, info.w_sum, info.R, out.prior_dz, out.prior_cov_z, f_mean, out.accepted))
            self._chunk_moved = max(self._chunk_moved, float(np.max(np.abs(out.gyro_bias_rad_s - z0[Z_GYRO]))))
            self._chunk_left -= c
            if self._chunk_left == 0:
                if self._chunk_moved < _RELINEARISE_RAD_S:
                    self._chunk = min(2 * self._chunk, _MAX_CHUNK_WINDOWS)
                else:
                    self._chunk = max(1, self._chunk // 2)
            self._rejected += int(out.accepted.size - np.count_nonzero(out.accepted))
            parts.append(Windows(ends[i:i + c], out.q_nb, out.gyro_bias_rad_s, out.gyro_bias_std_rad_s,
                                 out.accel_bias_m_s2, out.nis, out.accepted, out.bias_cov,
                                 gyro_rad_s[sl][M - 1::M].copy(), 0))
            i += c
        if checks:
            # One update per push, not per chunk (chunks can be a single window).
            r_sum, w_sum, R, dz, Pzz, f_mean, accepted = (np.concatenate(c) for c in zip(*checks, strict=True))
            e_mean, e_cov = window_innovations(params, r_sum, w_sum, R, dz, Pzz)
            self.calibration_check.update(e_mean, e_cov, f_mean, accepted)
        result = concat_windows(parts, self.rows)
        if result.nis.size:
            self._last_nis = float(result.nis[-1])
        return result
