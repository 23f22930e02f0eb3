"""Sensor error models for the simulator: the flight controller's gyro and accelerometer and the
single-axis accelerometer array (docs/design.md §3.1 and §5), driven by a truth trajectory.

Every error source draws from its own child generator (``Generator.spawn``), so switching one
source off or on leaves the realisation of the others unchanged for the same seed.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray
from scipy.signal import lfilter

from companion.config import AccelModel, GyroModel
from companion.records import record
from companion.sim.truth import Truth

FloatArray = NDArray[np.float64]

_CHUNK = 1 << 15  # samples per vectorised chunk of the array equation (keeps temporaries small)


@record
class SensorTruth:
    """The error realisations behind a Measurements set (what an estimator should recover)."""

    gyro_bias_const_rad_s: FloatArray  # (3,) random-constant gyro bias ε_c
    gyro_bias_rad_s: FloatArray  # (n, 3) total gyro bias ε_c + ε_r at each sample
    accel_bias_m_s2: FloatArray  # (n, m) total bias per channel, constant + Gauss–Markov
    accel_bias_const_m_s2: FloatArray  # (m,) random-constant accelerometer bias
    axes_true_b: FloatArray  # (m, 3) true unit sensing axes after misalignment
    scale_factor: FloatArray  # (m,) drawn scale-factor errors s_i (reading ∝ (1 + s_i)·scale)
    # (m,) each channel's whole gain (1 + s_i)·scale_i, scale_i from the truth array (default 1)
    accel_gain: FloatArray
    gyro_error_matrix: FloatArray  # (3, 3) K: scale errors on the diagonal, cross-axis off it
    gyro_g_sensitivity: FloatArray  # (3, 3) G, rad/s per m/s²


@record
class Measurements:
    t_s: FloatArray  # (n,) the truth's grid
    gyro_rad_s: FloatArray  # (n, 3) flight-controller gyro
    accel_m_s2: FloatArray  # (n, m) array channels, config channel order
    fc_accel_m_s2: FloatArray  # (n, 3) flight controller's 3-axis accelerometer (f at O + noise)
    sensor_truth: SensorTruth


def gauss_markov(n_samples: int, n_channels: int, sigma: float, tau_s: float, sample_rate_hz: float,
                 rng: np.random.Generator, previous: FloatArray | None = None) -> FloatArray:
    """(n, c) independent first-order Gauss–Markov processes, exactly discretised.

    x[k+1] = e^{−T/τ} x[k] + σ √(1 − e^{−2T/τ}) w[k] with x[0] ~ N(0, σ²), i.e. stationary
    from the first sample (stationary std σ, autocorrelation e^{−|Δt|/τ}).  With `previous` (c,),
    the sample before x[0], the process continues it instead (long recordings made in chunks).
    """
    if sigma < 0 or not math.isfinite(sigma):
        raise ValueError(f"sigma: must be finite and >= 0, got {sigma!r}")
    if not tau_s > 0:
        raise ValueError(f"tau_s: must be > 0, got {tau_s!r}")
    if sigma == 0:
        return np.zeros((n_samples, n_channels))
    ratio = 1.0 / (sample_rate_hz * tau_s)  # T/τ
    pole = math.exp(-ratio)
    drive = sigma * math.sqrt(-math.expm1(-2.0 * ratio))  # expm1: accurate when T ≪ τ
    u = rng.standard_normal((n_samples, n_channels))
    if previous is None:
        u[0] *= sigma  # the first sample is the stationary initial state
    else:
        u[0] *= drive
        u[0] += pole * np.asarray(previous, dtype=np.float64)
    u[1:] *= drive
    # x[k] = pole·x[k−1] + u[k], filtered in place chunk by chunk (the state carries over), so
    # the output needs no second full-size array.
    state = np.zeros((1, n_channels))
    for k0 in range(0, n_samples, _CHUNK):
        sl = slice(k0, min(k0 + _CHUNK, n_samples))
        u[sl], state = lfilter([1.0], [1.0, -pole], u[sl], axis=0, zi=state)
    return u


def _white(shape: tuple[int, int], density: float, sample_rate_hz: float,
           rng: np.random.Generator) -> FloatArray:
    """White noise of the given density (unit/√Hz): per-sample σ = density·√fs."""
    out = rng.standard_normal(shape)
    out *= density * math.sqrt(sample_rate_hz)
    return out


def gyro_errors(model: GyroModel, rng: np.random.Generator) -> tuple[FloatArray, FloatArray]:
    """(K, G) drawn for one gyro: K_ii ~ N(0, scale σ²), K_ij ~ N(0, misalignment σ²) for i ≠ j,
    G_ij ~ N(0, g-sensitivity σ²).  Zero σ gives exact zeros."""
    rng_scale, rng_cross, rng_g = rng.spawn(3)
    K = model.misalignment_sigma_rad * rng_cross.standard_normal((3, 3))
    np.fill_diagonal(K, model.scale_factor_sigma * rng_scale.standard_normal(3))
    G = model.g_sensitivity_sigma_rad_s_per_m_s2 * rng_g.standard_normal((3, 3))
    return K, G


def simulate_gyro(truth: Truth, model: GyroModel, rng: np.random.Generator, *,
                  error_matrix: FloatArray | None = None, g_sensitivity: FloatArray | None = None
                  ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(gyro (n,3) rad/s, bias_const (3,), bias_total (n,3)) for

        ω_g = (I + K) ω_ib + G f + ε_c + ε_r + white

    with ω_ib the inertial rate (ω_nb plus Earth rate when the truth has it), f the specific force
    at O and K = ``error_matrix``, G = ``g_sensitivity`` (default 0; `simulate` draws them with
    `gyro_errors`).  The reading is then quantised (rounded to multiples of ``quantisation_rad_s``
    when > 0) and saturated (clipped at ±``saturation_rad_s``), in that order.
    """
    n = truth.t_s.shape[0]
    fs = truth.sample_rate_hz
    rng_const, rng_markov, rng_white = rng.spawn(3)
    K = np.zeros((3, 3)) if error_matrix is None else np.asarray(error_matrix, dtype=np.float64)
    G = np.zeros((3, 3)) if g_sensitivity is None else np.asarray(g_sensitivity, dtype=np.float64)
    bias_const = model.bias_sigma_rad_s * rng_const.standard_normal(3)
    bias_total = gauss_markov(n, 3, model.markov_sigma_rad_s, model.markov_tau_s, fs, rng_markov)
    bias_total += bias_const
    gyro = _white((n, 3), model.noise_density_rad_s_rthz, fs, rng_white)
    omega = truth.inertial_rate()
    gyro += omega
    if K.any():
        gyro += omega @ K.T
    if G.any():
        gyro += truth.f_b_m_s2 @ G.T
    gyro += bias_total
    if model.quantisation_rad_s > 0:
        gyro /= model.quantisation_rad_s
        np.rint(gyro, out=gyro)
        gyro *= model.quantisation_rad_s
    if math.isfinite(model.saturation_rad_s):
        np.clip(gyro, -model.saturation_rad_s, model.saturation_rad_s, out=gyro)
    return gyro, bias_const, bias_total


def misaligned_axes(axes_b: FloatArray, sigma_rad: float, rng: np.random.Generator) -> FloatArray:
    """Each unit axis rotated by its own random rotation vector δ ~ N(0, σ² I₃) (Rodrigues).

    The component of δ along the axis does nothing, so the axis tilts by |δ⊥| (Rayleigh, mode σ).
    σ = 0 returns the axes exactly.
    """
    delta = sigma_rad * rng.standard_normal(axes_b.shape)
    angle = np.linalg.norm(delta, axis=1, keepdims=True)
    # n + (sinθ/θ) δ×n + ((1 − cosθ)/θ²) δ×(δ×n); both coefficients are finite at θ = 0.
    c1 = np.sinc(angle / math.pi)
    c2 = 0.5 * np.sinc(angle / (2.0 * math.pi)) ** 2
    d_cross_n = np.cross(delta, axes_b)
    rotated = axes_b + c1 * d_cross_n + c2 * np.cross(delta, d_cross_n)
    return np.asarray(rotated / np.linalg.norm(rotated, axis=1, keepdims=True), dtype=np.float64)


def _check_array(positions_b_m: FloatArray, axes_b: FloatArray) -> FloatArray:
    """Validate the layout; returns the axes normalised to unit length."""
    positions = np.asarray(positions_b_m, dtype=np.float64)
    axes = np.asarray(axes_b, dtype=np.float64)
    if positions.ndim != 2 or positions.shape[1] != 3 or axes.shape != positions.shape:
        raise ValueError(f"positions_b_m and axes_b must both be (m, 3), got {positions.shape} "
                         f"and {axes.shape}")
    norms = np.linalg.norm(axes, axis=1, keepdims=True)
    if np.any(norms < 1e-9):
        raise ValueError("axes_b: a sensing axis is the zero vector")
    return np.asarray(axes / norms, dtype=np.float64)


def simulate_accels(truth: Truth, positions_b_m: FloatArray, axes_b: FloatArray, model: AccelModel,
                    rng: np.random.Generator, *, scale: FloatArray | None = None,
                    bias_m_s2: FloatArray | None = None
                    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """Single-axis accelerometers at ``positions_b_m`` (m, 3) sensing along ``axes_b`` (m, 3).

    a_i = k_i·n_iᵀ(f + ω×(ω×r_i) + ω̇×r_i) + β_i + b_c,i + b_r,i + white, with n_i the TRUE axis
    (given axis after the drawn misalignment), k_i = (1 + s_i)·scale_i (s_i drawn, ``scale``
    given, default 1), β_i = ``bias_m_s2`` (default 0) and ω the inertial rate.  Returns
    (accel (n,m) m/s², bias_const (m,) = β + b_c, bias_total (n,m), axes_true (m,3),
    scale_factor (m,) = s).
    """
    axes_cfg = _check_array(positions_b_m, axes_b)
    scale_given = None if scale is None else np.asarray(scale, dtype=np.float64)
    r = np.asarray(positions_b_m, dtype=np.float64)
    n: int = truth.t_s.shape[0]
    m: int = r.shape[0]
    fs = truth.sample_rate_hz
    rng_axes, rng_scale, rng_const, rng_markov, rng_white = rng.spawn(5)
    axes = misaligned_axes(axes_cfg, model.misalignment_sigma_rad, rng_axes)
    scale = model.scale_factor_sigma * rng_scale.standard_normal(m)
    bias_const = model.bias_sigma_m_s2 * rng_const.standard_normal(m)
    if bias_m_s2 is not None:
        bias_const += np.asarray(bias_m_s2, dtype=np.float64)
    bias_total = gauss_markov(n, m, model.markov_sigma_m_s2, model.markov_tau_s, fs, rng_markov)
    bias_total += bias_const
    gain = 1.0 + scale
    if scale_given is not None:
        gain *= scale_given  # exact no-op for 1.0, so a truth array without `scale` changes nothing
    # n·(ω×(ω×r)) = (n·ω)(r·ω) − (n·r)|ω|²  and  n·(ω̇×r) = ω̇·(r×n)   (docs/design.md §3.1)
    gain_t = (axes * gain[:, None]).T  # (3, m): scale factor folded into the axes
    r_t = r.T
    n_dot_r = np.einsum("ij,ij->i", axes, r)
    r_cross_n_t = (np.cross(r, axes) * gain[:, None]).T
    accel = _white((n, m), model.noise_density_m_s2_rthz, fs, rng_white)
    for k0 in range(0, n, _CHUNK):
        sl = slice(k0, min(k0 + _CHUNK, n))
        w = truth.inertial_rate(sl)
        centripetal = (w @ gain_t) * (w @ r_t) - np.einsum("ij,ij->i", w, w)[:, None] * (n_dot_r * gain)
        accel[sl] += truth.f_b_m_s2[sl] @ gain_t + centripetal + truth.inertial_rate_dot(sl) @ r_cross_n_t
    accel += bias_total
    return accel, bias_const, bias_total, axes, scale


def channel_gain(scale_factor: FloatArray, scale: FloatArray | None) -> FloatArray:
    """(m,) whole gain (1 + s_i)·scale_i of each channel, as simulate_accels applies it."""
    gain = 1.0 + np.asarray(scale_factor, dtype=np.float64)
    if scale is not None:
        gain *= np.asarray(scale, dtype=np.float64)
    return gain


def simulate_fc_accel(truth: Truth, model: AccelModel, rng: np.random.Generator) -> FloatArray:
    """(n, 3) flight-controller accelerometer: f_b at O plus white noise of the array's density.

    No bias or scale factor: it serves the roll/pitch alignment at rest and is the reference of
    the ground calibration (its axes define the body frame the array's axes are fitted in).
    """
    n = truth.t_s.shape[0]
    fc = _white((n, 3), model.noise_density_m_s2_rthz, truth.sample_rate_hz, rng)
    fc += truth.f_b_m_s2
    return fc


def simulate(truth: Truth, positions_b_m: FloatArray, axes_b: FloatArray, gyro_model: GyroModel,
             accel_model: AccelModel, rng: np.random.Generator, *, scale: FloatArray | None = None,
             bias_m_s2: FloatArray | None = None) -> Measurements:
    """All sensors for one truth trajectory (independent child generators per sensor).

    ``scale`` and ``bias_m_s2`` (m,) are the array channels' given gains and offsets (the truth
    array's `scale` and `bias_m_s2`; default 1 and 0).
    """
    rng_gyro, rng_accel, rng_fc = rng.spawn(3)
    # A fourth child, spawned after the others: drawing K and G leaves their realisations as they were.
    K, G = gyro_errors(gyro_model, rng.spawn(1)[0])
    gyro, gyro_bias_const, gyro_bias = simulate_gyro(truth, gyro_model, rng_gyro, error_matrix=K,
                                                     g_sensitivity=G)
    accel, accel_bias_const, accel_bias, axes_true, sf = simulate_accels(
        truth, positions_b_m, axes_b, accel_model, rng_accel, scale=scale, bias_m_s2=bias_m_s2)
    fc = simulate_fc_accel(truth, accel_model, rng_fc)
    sensor_truth = SensorTruth(gyro_bias_const, gyro_bias, accel_bias, accel_bias_const, axes_true, sf,
                               channel_gain(sf, scale), K, G)
    return Measurements(truth.t_s, gyro, accel, fc, sensor_truth)
