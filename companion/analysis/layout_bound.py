"""What accuracy a layout can reach along a rate history: the `ekf`'s own covariance, no data.

The `ekf` (companion/estimator/ekf.py) is linearised along the rates; its covariance does not
depend on the measurements, only on the rates, the layout and the noise figures.  Running that
covariance recursion alone — the window transition Φ, Q_d of ``ekf.make_params`` (rotated with
the attitude, ``models.rotate_model``), each window's information Λ = Σ Hᵀ R⁻¹ H from
``ekf.accumulate`` at the true rates, the update ``kalman.correct_information`` — gives the
covariance a filter that knows the true rates would end with: a Cramér–Rao-style bound with the
Gauss–Markov process noise in it (a posterior Cramér–Rao bound for the linearised model).

Λ is independent of the sample rate (per-sample noise variance density²·fs, fs·window samples),
so the recursion runs on the rates at ``ANALYSIS_RATE_HZ`` whatever the filter's rate; the ω̇ term
keeps the variance factor of the filter's own rate (see `bound_params`).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from companion.estimator import ekf
from companion.estimator import quaternion as quat
from companion.estimator.derivative import slope_variance_factor
from companion.estimator.ekf import OMEGA_DOT_LEAK_THRESHOLD_M
from companion.estimator.geometry import ArrayModel
from companion.estimator.kalman import correct_information
from companion.estimator.models import rotate_model
from companion.progress import Progress
from companion.records import record

Array = NDArray[np.float64]

# Rates are resampled to this for the recursion: 25 samples per 50 ms window resolve manoeuvres
# of a few hertz, and the bound then costs ~1 s for 600 s of flight.
ANALYSIS_RATE_HZ = 500.0
# Above this ω̇ gain (m) the filter estimates ω̇: the ekf's own threshold.
_LEAK_THRESHOLD_M = OMEGA_DOT_LEAK_THRESHOLD_M
_CHUNK_WINDOWS = 512


@record
class NoiseFigures:
    """The sensor figures the filter is configured with (SI)."""

    gyro_density: float
    gyro_bias_sigma: float
    gyro_markov_sigma: float
    gyro_tau_s: float
    accel_density: float
    accel_bias_sigma: float
    accel_markov_sigma: float
    accel_tau_s: float


@record
class FilterTiming:
    sample_rate_hz: float  # the filter's own rate
    window_s: float
    derivative_half_window_s: float


def bound_params(model: ArrayModel, noise: NoiseFigures, timing: FilterTiming,
                 rate_hz: float = ANALYSIS_RATE_HZ) -> ekf.EkfParams:
    """`ekf.make_params` at `rate_hz` with the filter's window, and the ω̇ variance of its own rate.

    The centred slope's variance factor at the filter's rate keeps σ_ω̇² · (samples per window)
    / fs unchanged: per-sample white terms sum to the same window information at any rate.
    """
    M = max(1, round(timing.window_s * rate_hz))
    K_full = max(1, round(timing.derivative_half_window_s * timing.sample_rate_hz))
    factor = slope_variance_factor(K_full, 1.0 / timing.sample_rate_hz)
    return ekf.make_params(
        model, sample_rate_hz=rate_hz, samples_per_window=M, gyro_density=noise.gyro_density,
        gyro_markov_sigma=noise.gyro_markov_sigma, gyro_tau_s=noise.gyro_tau_s, accel_density=noise.accel_density,
        accel_markov_sigma=noise.accel_markov_sigma, accel_tau_s=noise.accel_tau_s, omega_dot_var_factor=factor,
        nis_gate_probability=0.5,  # no gate: the recursion has no measurements to reject
        use_omega_dot=model.omega_dot_leak > _LEAK_THRESHOLD_M)


@record
class Bound:
    """Predicted 1σ along the history, one row per filter window."""

    t_s: Array  # (W,) window ends
    attitude_sigma_rad: Array  # (W, 3) NED axes
    bias_sigma_rad_s: Array  # (W, 3) ε_c + ε_r, body axes
    bias_information: Array  # (3,) Σ over windows of diag Λ of the bias, (rad/s)⁻²
    duration_s: float

    @property
    def final_attitude_angle_rad(self) -> float:
        """√(trace P_att): the rms of the final attitude error angle."""
        return float(np.sqrt(np.sum(self.attitude_sigma_rad[-1] ** 2)))

    @property
    def equivalent_rate_noise(self) -> Array:
        """Per body axis, the density (rad/s/√Hz) of a rate sensor giving the array's information."""
        with np.errstate(divide="ignore"):
            return np.asarray(np.sqrt(self.duration_s / self.bias_information), dtype=float)


def predict(params: ekf.EkfParams, noise: NoiseFigures, omega_b_rad_s: Array, q0_nb: Array,
            progress: Progress | None = None) -> Bound:
    """Covariance recursion of the `ekf` along body rates (n, 3) sampled at params' rate, from q0.

    Starts from the filter's in-flight prior (``ekf.initial_state``); the attitude used to rotate
    Φ and Q_d is the rates integrated from q0 (window midpoints).
    """
    w = np.asarray(omega_b_rad_s, dtype=float)
    M = params.samples_per_window
    nw = w.shape[0] // M
    if nw < 1:
        raise ValueError("the rate history is shorter than one filter window")
    w = w[:nw * M]
    L, k = params.layout, params.model.rows
    state = ekf.initial_state(params, q0_nb, gyro_bias_sigma=noise.gyro_bias_sigma,
                              gyro_markov_sigma=noise.gyro_markov_sigma, accel_bias_sigma=noise.accel_bias_sigma,
                              accel_markov_sigma=noise.accel_markov_sigma)
    P = state.P
    x0 = np.zeros(L.size)
    Tsel = params.T
    Tb = Tsel[:3]
    zeros_rows = np.zeros((_CHUNK_WINDOWS * M, k))
    att_sig = np.empty((nw, 3))
    bias_sig = np.empty((nw, 3))
    info = np.zeros(3)
    q0 = quat.normalise(np.asarray(q0_nb, dtype=float))
    q: quat.Quat = (float(q0[0]), float(q0[1]), float(q0[2]), float(q0[3]))
    dt = params.dt_s
    for c0 in range(0, nw, _CHUNK_WINDOWS):
        c1 = min(nw, c0 + _CHUNK_WINDOWS)
        wc = w[c0 * M:c1 * M]
        lam = ekf.accumulate(params, np.zeros(3 + k), wc, zeros_rows[:wc.shape[0]], None).Lam
        info += np.einsum("wii->i", lam[:, :3, :3])
        rot = wc.reshape(-1, M, 3).sum(axis=1) * dt  # rotation vector of each window (first order)
        for i in range(c1 - c0):
            rx, ry, rz = (float(v) for v in rot[i])
            q_mid = quat.propagate_tuple(q, 0.5 * rx, 0.5 * ry, 0.5 * rz)
            q = quat.propagate_tuple(q, rx, ry, rz)
            Phi, Qd = rotate_model(L, params.Phi0, params.Qd0, quat.dcm_tuple(q_mid))
            P = Phi @ P @ Phi.T + Qd
            PT = P @ Tsel.T
            upd = correct_information(x0, P, PT, Tsel @ PT, lam[i], np.zeros(3 + k), 0.0)
            P = upd.P
            att_sig[c0 + i] = np.sqrt(np.diag(P[L.ATT, L.ATT]))
            bias_sig[c0 + i] = np.sqrt(np.diag(Tb @ P @ Tb.T))
        if progress is not None:
            progress(c1 / nw)
    t = np.arange(1, nw + 1) * (M * dt)
    return Bound(t, att_sig, bias_sig, info, nw * M * dt)


def channel_shares(model: ArrayModel, omega_b_rad_s: Array) -> Array:
    """(3, m): share of each channel in the rate sensitivity about each body axis.

    Channel i reads nᵢᵀ(ω×(ω×rᵢ)) = ωᵀ Sᵢ ω, so ∂aᵢ/∂ω_k = 2 (Sᵢ ω)_k; the mean of its square over
    the history, normalised per axis, says which accelerometers carry an axis's information
    (before the force-free projection, which removes the specific-force part only).
    """
    from companion.estimator.geometry import quadratic_form

    S_i = quadratic_form(model.positions_b_m, model.axes_b)  # (m, 3, 3)
    w = np.asarray(omega_b_rad_s, dtype=float)
    step = max(1, w.shape[0] // 20000)
    grad = 2.0 * np.einsum("iab,nb->nia", S_i, w[::step])  # (n, m, 3)
    power = np.mean(grad**2, axis=0).T  # (3, m)
    total = power.sum(axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.asarray(np.where(total > 0, power / total, 0.0), dtype=float)
