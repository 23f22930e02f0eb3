"""Sensor error models for the simulator: the flight controller's gyro and accelerometer and the
single-axis accelerometer array (docs/design.md §3.1 and §5), driven by a truth trajectory.

Every error source draws from its own child generator (``Generator.spawn``), so switching one
source off or on leaves the realisation of the others unchanged for the same seed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.signal import lfilter

from companion.config import AccelModel, GyroModel
from companion.sim.truth import Truth

FloatArray = NDArray[np.float64]

_CHUNK = 1 << 15  # samples per vectorised chunk of the array equation (keeps temporaries small)


@dataclass(frozen=True, slots=True)
class SensorTruth:
    """The error realisations behind a Measurements set (what an estimator should recover)."""

    gyro_bias_const_rad_s: FloatArray  # (3,) random-constant gyro bias ε_c
    gyro_bias_rad_s: FloatArray  # (n, 3) total gyro bias ε_c + ε_r at each sample
    accel_bias_m_s2: FloatArray  # (n, m) total bias per channel, constant + Gauss–Markov
    accel_bias_const_m_s2: FloatArray  # (m,) random-constant accelerometer bias
    axes_true_b: FloatArray  # (m, 3) true unit sensing axes after misalignment
    scale_factor: FloatArray  # (m,) true scale-factor errors s_i (reading ∝ 1 + s_i)


@dataclass(frozen=True, slots=True)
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


def simulate_gyro(truth: Truth, model: GyroModel, rng: np.random.Generator
                  ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(gyro (n,3) rad/s, bias_const (3,), bias_total (n,3)) for ω_g = ω + ε_c + ε_r + white.

    The reading is then quantised (rounded to multiples of ``quantisation_rad_s`` when > 0) and
    saturated (clipped at ±``saturation_rad_s``), in that order.
    """
    n = truth.t_s.shape[0]
    fs = truth.sample_rate_hz
    rng_const, rng_markov, rng_white = rng.spawn(3)
    bias_const = model.bias_sigma_rad_s * rng_const.standard_normal(3)
    bias_total = gauss_markov(n, 3, model.markov_sigma_rad_s, model.markov_tau_s, fs, rng_markov)
    bias_total += bias_const
    gyro = _white((n, 3), model.noise_density_rad_s_rthz, fs, rng_white)
    gyro += truth.omega_b_rad_s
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
                    rng: np.random.Generator
                    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """Single-axis accelerometers at ``positions_b_m`` (m, 3) sensing along ``axes_b`` (m, 3).

    a_i = (1 + s_i)·n_iᵀ(f + ω×(ω×r_i) + ω̇×r_i) + b_c,i + b_r,i + white, with n_i the TRUE axis
    (configured axis after misalignment).  Returns (accel (n,m) m/s², bias_const (m,),
    bias_total (n,m), axes_true (m,3), scale_factor (m,)).
    """
    axes_cfg = _check_array(positions_b_m, axes_b)
    r = np.asarray(positions_b_m, dtype=np.float64)
    n: int = truth.t_s.shape[0]
    m: int = r.shape[0]
    fs = truth.sample_rate_hz
    rng_axes, rng_scale, rng_const, rng_markov, rng_white = rng.spawn(5)
    axes = misaligned_axes(axes_cfg, model.misalignment_sigma_rad, rng_axes)
    scale = model.scale_factor_sigma * rng_scale.standard_normal(m)
    bias_const = model.bias_sigma_m_s2 * rng_const.standard_normal(m)
    bias_total = gauss_markov(n, m, model.markov_sigma_m_s2, model.markov_tau_s, fs, rng_markov)
    bias_total += bias_const

    # n·(ω×(ω×r)) = (n·ω)(r·ω) − (n·r)|ω|²  and  n·(ω̇×r) = ω̇·(r×n)   (docs/design.md §3.1)
    gain_t = (axes * (1.0 + scale)[:, None]).T  # (3, m): scale factor folded into the axes
    r_t = r.T
    n_dot_r = np.einsum("ij,ij->i", axes, r)
    r_cross_n_t = (np.cross(r, axes) * (1.0 + scale)[:, None]).T
    accel = _white((n, m), model.noise_density_m_s2_rthz, fs, rng_white)
    for k0 in range(0, n, _CHUNK):
        sl = slice(k0, min(k0 + _CHUNK, n))
        w = truth.omega_b_rad_s[sl]
        centripetal = (w @ gain_t) * (w @ r_t) - np.einsum("ij,ij->i", w, w)[:, None] * (
            n_dot_r * (1.0 + scale))
        accel[sl] += truth.f_b_m_s2[sl] @ gain_t + centripetal + truth.omega_dot_b_rad_s2[sl] @ r_cross_n_t
    accel += bias_total
    return accel, bias_const, bias_total, axes, scale


def simulate_fc_accel(truth: Truth, model: AccelModel, rng: np.random.Generator) -> FloatArray:
    """(n, 3) flight-controller accelerometer: f_b at O plus white noise of the array's density.

    No bias or scale factor: it serves only the roll/pitch alignment at rest, and the filter
    does not model it, so an error here would only show up as an unexplained initial tilt.
    """
    n = truth.t_s.shape[0]
    fc = _white((n, 3), model.noise_density_m_s2_rthz, truth.sample_rate_hz, rng)
    fc += truth.f_b_m_s2
    return fc


def simulate(truth: Truth, positions_b_m: FloatArray, axes_b: FloatArray, gyro_model: GyroModel,
             accel_model: AccelModel, rng: np.random.Generator) -> Measurements:
    """All sensors for one truth trajectory (independent child generators per sensor)."""
    rng_gyro, rng_accel, rng_fc = rng.spawn(3)
    gyro, gyro_bias_const, gyro_bias = simulate_gyro(truth, gyro_model, rng_gyro)
    accel, accel_bias_const, accel_bias, axes_true, scale = simulate_accels(
        truth, positions_b_m, axes_b, accel_model, rng_accel)
    fc = simulate_fc_accel(truth, accel_model, rng_fc)
    sensor_truth = SensorTruth(gyro_bias_const, gyro_bias, accel_bias, accel_bias_const, axes_true, scale)
    return Measurements(truth.t_s, gyro, accel, fc, sensor_truth)
