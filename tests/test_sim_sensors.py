"""Sensor models: the array equation by hand, pair differences, Gauss–Markov statistics,
Allan deviation of the simulated noise, quantisation and saturation, determinism."""

from __future__ import annotations

import math

import allantools
import numpy as np
import pytest

from companion.config import AccelModel, GyroModel
from companion.sim.sensors import (
    Measurements,
    gauss_markov,
    misaligned_axes,
    simulate,
    simulate_accels,
    simulate_gyro,
)
from companion.sim.truth import Truth, make_truth

# The default layout (config/default.yaml): three radial pairs A/B (y), C/D (x), E/F (z).
POSITIONS_B_M = np.array([[0, 1, 0], [0, -1, 0], [0.5, 0, 0], [-0.5, 0, 0], [0, 0, 0.15], [0, 0, -0.15]],
                         dtype=float)
AXES_B = np.array([[0, 1, 0], [0, 1, 0], [1, 0, 0], [1, 0, 0], [0, 0, 1], [0, 0, 1]], dtype=float)

GYRO_DENSITY = 8.7266e-5  # rad/s/√Hz, MPU-6000 class
ACCEL_DENSITY = 9.80665e-4  # m/s²/√Hz, ICM-20602 class
GYRO = GyroModel(GYRO_DENSITY, 8.7266e-3, 8.7266e-4, 100.0)
ACCEL = AccelModel(ACCEL_DENSITY, 0.0490333, 0.00980665, 300.0, scale_factor_sigma=1e-3,
                   misalignment_sigma_rad=0.01)
NO_ACCEL_ERRORS = AccelModel(0.0, 0.0, 0.0, 1.0)
NO_GYRO_ERRORS = GyroModel(0.0, 0.0, 0.0, 1.0)


def constant_truth(n: int, omega: tuple[float, float, float], omega_dot: tuple[float, float, float],
                   f: tuple[float, float, float], fs: float = 100.0) -> Truth:
    """A hand-made truth with constant rate, angular acceleration and specific force."""
    q = np.zeros((n, 4))
    q[:, 0] = 1.0
    return Truth(np.arange(n) / fs, np.tile(omega, (n, 1)).astype(float),
                 np.tile(omega_dot, (n, 1)).astype(float), q, np.tile(f, (n, 1)).astype(float), fs)


def random_truth(n: int, rng: np.random.Generator, fs: float = 100.0) -> Truth:
    q = np.zeros((n, 4))
    q[:, 0] = 1.0
    return Truth(np.arange(n) / fs, rng.normal(0, 1.0, (n, 3)), rng.normal(0, 2.0, (n, 3)), q,
                 rng.normal(0, 10.0, (n, 3)), fs)


def rng(seed: int) -> np.random.Generator:
    return np.random.default_rng(seed)


# --------------------------------------------------------------------------------------------
# The array equation


def test_centripetal_by_hand() -> None:
    # ω = (0, 0, 1) rad/s, r = (1, 0, 0) m, n = (1, 0, 0): ω×(ω×r) = (−1, 0, 0) m/s², so the
    # reading is n·f − 1.
    tr = constant_truth(8, (0, 0, 1), (0, 0, 0), (0.3, -0.2, -9.8))
    accel, *_ = simulate_accels(tr, np.array([[1.0, 0, 0]]), np.array([[1.0, 0, 0]]), NO_ACCEL_ERRORS,
                                rng(0))
    np.testing.assert_allclose(accel, -0.7, rtol=0, atol=1e-15)


def test_angular_acceleration_by_hand() -> None:
    # ω̇ = (0, 0, 2) rad/s², r = (1, 0, 0), n = (0, 1, 0): ω̇×r = (0, 2, 0), reading n·f + 2.
    tr = constant_truth(8, (0, 0, 0), (0, 0, 2), (0.3, -0.2, -9.8))
    accel, *_ = simulate_accels(tr, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]), NO_ACCEL_ERRORS,
                                rng(0))
    np.testing.assert_allclose(accel, 1.8, rtol=0, atol=1e-15)


def literal_equation(tr: Truth, r: np.ndarray, n: np.ndarray) -> np.ndarray:
    """(n, m) n_iᵀ(f + ω×(ω×r_i) + ω̇×r_i), written out with cross products."""
    w, wd, f = tr.omega_b_rad_s, tr.omega_dot_b_rad_s2, tr.f_b_m_s2
    cols = [(f + np.cross(w, np.cross(w, ri)) + np.cross(wd, ri)) @ ni for ri, ni in zip(r, n, strict=True)]
    return np.stack(cols, axis=1)


def test_general_layout_matches_the_literal_equation() -> None:
    g = rng(1)
    tr = random_truth(1000, g)
    r = g.normal(0, 0.5, (7, 3))
    n = g.normal(0, 1, (7, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    accel, *_ = simulate_accels(tr, r, 3.0 * n, NO_ACCEL_ERRORS, rng(0))  # axes are normalised
    np.testing.assert_allclose(accel, literal_equation(tr, r, n), rtol=0, atol=1e-12)


def test_pair_differences_cancel_specific_force() -> None:
    g = rng(2)
    tr = random_truth(2000, g)
    other = Truth(tr.t_s, tr.omega_b_rad_s, tr.omega_dot_b_rad_s2, tr.q_nb,
                  g.normal(0, 30.0, tr.f_b_m_s2.shape), tr.sample_rate_hz)
    a1, *_ = simulate_accels(tr, POSITIONS_B_M, AXES_B, NO_ACCEL_ERRORS, rng(0))
    a2, *_ = simulate_accels(other, POSITIONS_B_M, AXES_B, NO_ACCEL_ERRORS, rng(0))
    d1, d2 = a1[:, 0::2] - a1[:, 1::2], a2[:, 0::2] - a2[:, 1::2]
    np.testing.assert_allclose(d1, d2, rtol=0, atol=1e-11)
    # ... leaving docs/design.md §3.2: Δa = n·(ω×(ω×d)) + ω̇·(d×n) with d = r_A − r_B
    w, wd = tr.omega_b_rad_s, tr.omega_dot_b_rad_s2
    for k in range(3):
        d = POSITIONS_B_M[2 * k] - POSITIONS_B_M[2 * k + 1]
        nk = AXES_B[2 * k]
        expected = np.cross(w, np.cross(w, d)) @ nk + wd @ np.cross(d, nk)
        np.testing.assert_allclose(d1[:, k], expected, rtol=0, atol=1e-11)
    # radial pairs: −Δa/(2L) = |ω|² − ω_k² (k = y, x, z for pairs 1, 2, 3)
    s = -d1 / np.array([2.0, 1.0, 0.3])
    np.testing.assert_allclose(s, (w**2).sum(axis=1, keepdims=True) - w[:, [1, 0, 2]] ** 2, atol=1e-11)


def test_scale_factor_and_bias_enter_as_modelled() -> None:
    tr = random_truth(500, rng(3))
    model = AccelModel(0.0, 0.05, 0.0, 1.0, scale_factor_sigma=0.01)
    accel, bias_const, bias_total, axes, scale = simulate_accels(tr, POSITIONS_B_M, AXES_B, model, rng(4))
    np.testing.assert_array_equal(axes, AXES_B)  # no misalignment: exactly the configured axes
    assert np.all(scale != 0) and np.abs(scale).max() < 0.05
    np.testing.assert_array_equal(bias_total, np.broadcast_to(bias_const, bias_total.shape))
    expected = (1.0 + scale) * literal_equation(tr, POSITIONS_B_M, AXES_B) + bias_const
    np.testing.assert_allclose(accel, expected, rtol=0, atol=1e-12)


def test_misalignment_rotates_the_axes() -> None:
    tr = random_truth(300, rng(5))
    model = AccelModel(0.0, 0.0, 0.0, 1.0, misalignment_sigma_rad=0.02)
    accel, *_, axes, scale = simulate_accels(tr, POSITIONS_B_M, AXES_B, model, rng(6))
    np.testing.assert_array_equal(scale, 0.0)
    np.testing.assert_allclose(np.linalg.norm(axes, axis=1), 1.0, atol=1e-15)
    tilt = np.arccos(np.clip(np.einsum("ij,ij->i", axes, AXES_B), -1, 1))
    assert np.all(tilt > 0) and np.all(tilt < 0.1)
    np.testing.assert_allclose(accel, literal_equation(tr, POSITIONS_B_M, axes), rtol=0, atol=1e-12)


def test_misalignment_statistics() -> None:
    # Only δ ⟂ n tilts the axis: tilt² = |δ⊥|² ~ σ²·χ²₂, mean 2σ², sd of the mean 2σ²/√N.
    sigma, N = 0.01, 20_000
    axes = misaligned_axes(np.tile([0.0, 0.0, 1.0], (N, 1)), sigma, rng(7))
    tilt2 = np.arccos(np.clip(axes[:, 2], -1, 1)) ** 2
    assert abs(tilt2.mean() / (2 * sigma**2) - 1) < 5 / math.sqrt(N)


@pytest.mark.parametrize(("positions", "axes"), [
    (np.zeros((6, 2)), np.ones((6, 2))), (np.zeros((6, 3)), np.ones((5, 3))),
    (np.zeros((2, 3)), np.array([[1.0, 0, 0], [0, 0, 0]]))])
def test_bad_layout_raises(positions: np.ndarray, axes: np.ndarray) -> None:
    with pytest.raises(ValueError):
        simulate_accels(constant_truth(4, (0, 0, 0), (0, 0, 0), (0, 0, -9.8)), positions, axes,
                        NO_ACCEL_ERRORS, rng(0))


# --------------------------------------------------------------------------------------------
# Gauss–Markov process


def test_gauss_markov_is_stationary_with_exponential_autocorrelation() -> None:
    # 4000 independent channels of 2000 samples, τ = 10 samples: a = e^{−0.1}.
    sigma, fs, tau_s, n, c = 0.7, 100.0, 0.1, 2000, 4000
    a = math.exp(-1.0 / (fs * tau_s))
    x = gauss_markov(n, c, sigma, tau_s, fs, rng(8))
    # Started from the stationary law: the first and last samples across channels have variance
    # σ² (chi-square: relative sd √(2/c) = 2.2 %).
    for k in (0, n - 1):
        assert abs(np.mean(x[k] ** 2) / sigma**2 - 1) < 5 * math.sqrt(2 / c)
    # Pooled variance; an AR(1) estimate over N samples has relative sd √(2(1+a²)/((1−a²)N)).
    N = n * c
    assert abs(np.mean(x**2) / sigma**2 - 1) < 5 * math.sqrt(2 * (1 + a * a) / ((1 - a * a) * N))
    # Autocorrelation e^{−kT/τ} at lag 1 and at lag τ; Bartlett's variance for an AR(1):
    # (1/N)[(1+a²)(1−a^{2k})/(1−a²) − 2k a^{2k}].
    energy = np.sum(x**2)
    for lag in (1, 10):
        rho = np.sum(x[lag:] * x[:-lag]) / energy
        var = ((1 + a * a) * (1 - a ** (2 * lag)) / (1 - a * a) - 2 * lag * a ** (2 * lag)) / N
        assert abs(rho - a**lag) < 5 * math.sqrt(var), (lag, rho, a**lag)


def test_gauss_markov_driving_noise_when_tau_is_long() -> None:
    # T ≪ τ (5 kHz, 300 s): the innovation x[k+1] − a x[k] must have variance σ²(1 − a²),
    # which is 1.3e-6 σ² here (computed with expm1 to keep its digits).
    sigma, fs, tau_s = 1e-2, 5000.0, 300.0
    a = math.exp(-1.0 / (fs * tau_s))
    x = gauss_markov(20_000, 50, sigma, tau_s, fs, rng(9))
    innovation = x[1:] - a * x[:-1]
    N = innovation.size
    expected = sigma**2 * -math.expm1(-2.0 / (fs * tau_s))
    assert abs(np.mean(innovation**2) / expected - 1) < 5 * math.sqrt(2 / N)
    assert abs(np.mean(x[0] ** 2) / sigma**2 - 1) < 5 * math.sqrt(2 / 50)


def test_gauss_markov_zero_sigma_and_bad_arguments() -> None:
    np.testing.assert_array_equal(gauss_markov(10, 2, 0.0, 1.0, 100.0, rng(0)), np.zeros((10, 2)))
    with pytest.raises(ValueError):
        gauss_markov(10, 2, -1.0, 1.0, 100.0, rng(0))
    with pytest.raises(ValueError):
        gauss_markov(10, 2, 1.0, 0.0, 100.0, rng(0))


# --------------------------------------------------------------------------------------------
# Allan deviation of the simulated noise (static truth, 4000 s at 20 Hz)


FS_ADEV, DURATION_ADEV, TAU_C = 20.0, 4000.0, 5.0


def expected_adev(sample_sigma: float, gm_sigma: float, tau_c_s: float, fs: float, tau_s: float) -> float:
    """Exact ADEV of discrete white noise (per-sample σ) plus a discrete AR(1) Gauss–Markov.

    AVAR(m) = (Var S − Cov(S₁, S₂))/m² for sums S of m consecutive samples.
    """
    m = round(tau_s * fs)
    a = math.exp(-1.0 / (fs * tau_c_s))
    lags = np.arange(-(m - 1), m)
    var_s = gm_sigma**2 * np.sum((m - np.abs(lags)) * a ** np.abs(lags)) + m * sample_sigma**2
    lags = np.arange(1, 2 * m)
    cov = gm_sigma**2 * np.sum((m - np.abs(lags - m)) * a**lags)
    return math.sqrt((var_s - cov) / m**2)


def adev(x: np.ndarray, tau_s: float) -> float:
    _, dev, _, _ = allantools.oadev(x, rate=FS_ADEV, data_type="freq", taus=[tau_s])
    return float(dev[0])


# Relative spread of the overlapping ADEV: for white noise at τ = 1 s the equivalent degrees of
# freedom are ≈ 1.5·N/m = 6000, so sd = 1/√(2·edf) = 0.9 %; for the Gauss–Markov hump at τ = τ_c
# it was measured over 90 seeded runs of this length: 2.3 %.  The tests allow 5 sd.
WHITE_TOL = 5 / math.sqrt(2 * 1.5 * DURATION_ADEV)
HUMP_TOL = 5 * 0.023


@pytest.fixture(scope="module")
def static_truth() -> Truth:
    return make_truth("static", DURATION_ADEV, FS_ADEV, rng(10))


def test_gyro_white_noise_adev_equals_density(static_truth: Truth) -> None:
    model = GyroModel(GYRO_DENSITY, 8.7266e-3, 0.0, 100.0)
    gyro, bias_const, _ = simulate_gyro(static_truth, model, rng(11))
    assert np.all(bias_const != 0)  # a constant bias is present and does not move the ADEV
    for axis in range(3):
        # rad/s/√Hz ⇒ ADEV(1 s) = density in rad/s
        assert abs(adev(gyro[:, axis], 1.0) / GYRO_DENSITY - 1) < WHITE_TOL


def test_gyro_gauss_markov_hump(static_truth: Truth) -> None:
    gm_sigma = 10 * GYRO_DENSITY
    model = GyroModel(GYRO_DENSITY, 0.0, gm_sigma, TAU_C)
    gyro, _, _ = simulate_gyro(static_truth, model, rng(12))
    white_line = GYRO_DENSITY / math.sqrt(TAU_C)
    expected = expected_adev(GYRO_DENSITY * math.sqrt(FS_ADEV), gm_sigma, TAU_C, FS_ADEV, TAU_C)
    for axis in range(3):
        measured = adev(gyro[:, axis], TAU_C)
        assert measured > 5 * white_line
        assert abs(measured / expected - 1) < HUMP_TOL
        # and at 1 s, still white noise plus the rising GM part, as the exact formula says
        expected_1s = expected_adev(GYRO_DENSITY * math.sqrt(FS_ADEV), gm_sigma, TAU_C, FS_ADEV, 1.0)
        assert abs(adev(gyro[:, axis], 1.0) / expected_1s - 1) < HUMP_TOL


def test_accelerometer_adev(static_truth: Truth) -> None:
    white = AccelModel(ACCEL_DENSITY, 0.049, 0.0, 300.0)
    accel, *_ = simulate_accels(static_truth, POSITIONS_B_M, AXES_B, white, rng(13))
    for ch in (0, 3):
        assert abs(adev(accel[:, ch], 1.0) / ACCEL_DENSITY - 1) < WHITE_TOL
    gm_sigma = 10 * ACCEL_DENSITY
    hump = AccelModel(ACCEL_DENSITY, 0.049, gm_sigma, TAU_C)
    accel, *_ = simulate_accels(static_truth, POSITIONS_B_M, AXES_B, hump, rng(13))
    expected = expected_adev(ACCEL_DENSITY * math.sqrt(FS_ADEV), gm_sigma, TAU_C, FS_ADEV, TAU_C)
    for ch in (0, 3):
        measured = adev(accel[:, ch], TAU_C)
        assert measured > 5 * ACCEL_DENSITY / math.sqrt(TAU_C)
        assert abs(measured / expected - 1) < HUMP_TOL


# --------------------------------------------------------------------------------------------
# Gyro imperfections


def test_gyro_is_rate_plus_bias_plus_white_noise() -> None:
    tr = make_truth("paper", 100.0, 200.0, rng(14))
    gyro, bias_const, bias_total = simulate_gyro(tr, GYRO, rng(15))
    assert bias_const.shape == (3,) and bias_total.shape == (20_000, 3)
    noise = gyro - tr.omega_b_rad_s - bias_total
    sample_sigma = GYRO_DENSITY * math.sqrt(200.0)
    assert np.all(np.abs(noise.std(axis=0) / sample_sigma - 1) < 5 / math.sqrt(2 * 20_000))
    assert np.all(np.abs(noise.mean(axis=0)) < 5 * sample_sigma / math.sqrt(20_000))
    # the total bias is the constant plus a zero-mean Gauss–Markov of the configured size
    drift = bias_total - bias_const
    assert 0.2 * GYRO.markov_sigma_rad_s < drift.std() < 3 * GYRO.markov_sigma_rad_s


def test_quantisation_rounds_to_the_step() -> None:
    tr = make_truth("aggressive", 10.0, 500.0, rng(16))
    q = 1e-3
    raw, _, _ = simulate_gyro(tr, GYRO, rng(17))
    quantised, _, _ = simulate_gyro(tr, GyroModel(GYRO_DENSITY, 8.7266e-3, 8.7266e-4, 100.0,
                                                  quantisation_rad_s=q), rng(17))
    steps = quantised / q
    np.testing.assert_allclose(steps, np.rint(steps), rtol=0, atol=1e-9)
    assert np.abs(quantised - raw).max() <= q / 2 + 1e-12  # same seed: same signal before rounding


def test_saturation_clips_at_the_limit() -> None:
    tr = make_truth("aggressive", 20.0, 500.0, rng(18))
    limit = 1.0
    raw, _, _ = simulate_gyro(tr, GYRO, rng(19))
    clipped, _, _ = simulate_gyro(tr, GyroModel(GYRO_DENSITY, 8.7266e-3, 8.7266e-4, 100.0,
                                                saturation_rad_s=limit), rng(19))
    over = np.abs(raw) > limit
    assert over.any() and (~over).any()
    np.testing.assert_array_equal(clipped[over], np.sign(raw[over]) * limit)
    np.testing.assert_array_equal(clipped[~over], raw[~over])


# --------------------------------------------------------------------------------------------
# Everything together


def test_simulate_bundles_consistent_measurements() -> None:
    tr = make_truth("level", 60.0, 200.0, rng(20), rest_s=5.0)
    m = simulate(tr, POSITIONS_B_M, AXES_B, GYRO, ACCEL, rng(21))
    assert isinstance(m, Measurements)
    n = tr.t_s.shape[0]
    assert m.t_s is tr.t_s
    assert m.gyro_rad_s.shape == m.fc_accel_m_s2.shape == (n, 3)
    assert m.accel_m_s2.shape == m.sensor_truth.accel_bias_m_s2.shape == (n, 6)
    st = m.sensor_truth
    assert st.gyro_bias_const_rad_s.shape == (3,) and st.gyro_bias_rad_s.shape == (n, 3)
    assert st.accel_bias_const_m_s2.shape == st.scale_factor.shape == (6,)
    assert st.axes_true_b.shape == (6, 3)
    # Removing the modelled terms with the true parameters leaves white noise of the density.
    residual = m.accel_m_s2 - ((1 + st.scale_factor) * literal_equation(tr, POSITIONS_B_M, st.axes_true_b)
                               + st.accel_bias_m_s2)
    sample_sigma = ACCEL_DENSITY * math.sqrt(200.0)
    assert np.all(np.abs(residual.std(axis=0) / sample_sigma - 1) < 5 / math.sqrt(2 * n))
    fc_noise = m.fc_accel_m_s2 - tr.f_b_m_s2
    assert np.all(np.abs(fc_noise.std(axis=0) / sample_sigma - 1) < 5 / math.sqrt(2 * n))
    assert np.all(np.abs(fc_noise.mean(axis=0)) < 5 * sample_sigma / math.sqrt(n))  # no FC bias
    gyro_noise = m.gyro_rad_s - tr.omega_b_rad_s - st.gyro_bias_rad_s
    assert np.all(np.abs(gyro_noise.std(axis=0) / (GYRO_DENSITY * math.sqrt(200.0)) - 1)
                  < 5 / math.sqrt(2 * n))


def test_simulate_is_deterministic_per_seed() -> None:
    tr = make_truth("paper", 10.0, 100.0, rng(22))
    a, b, c = (simulate(tr, POSITIONS_B_M, AXES_B, GYRO, ACCEL, rng(s)) for s in (5, 5, 6))
    for name in ("gyro_rad_s", "accel_m_s2", "fc_accel_m_s2"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
        assert not np.array_equal(getattr(a, name), getattr(c, name))
    for name in ("gyro_bias_rad_s", "accel_bias_m_s2", "axes_true_b", "scale_factor"):
        np.testing.assert_array_equal(getattr(a.sensor_truth, name), getattr(b.sensor_truth, name))


def test_switching_one_error_source_leaves_the_others_unchanged() -> None:
    tr = make_truth("paper", 10.0, 100.0, rng(23))
    with_gm = simulate(tr, POSITIONS_B_M, AXES_B, GYRO, ACCEL, rng(7))
    without = simulate(tr, POSITIONS_B_M, AXES_B, GyroModel(GYRO_DENSITY, 8.7266e-3, 0.0, 100.0),
                       ACCEL, rng(7))
    np.testing.assert_array_equal(with_gm.sensor_truth.gyro_bias_const_rad_s,
                                  without.sensor_truth.gyro_bias_const_rad_s)
    np.testing.assert_allclose(with_gm.gyro_rad_s - with_gm.sensor_truth.gyro_bias_rad_s,
                               without.gyro_rad_s - without.sensor_truth.gyro_bias_rad_s, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(with_gm.accel_m_s2, without.accel_m_s2)


def test_no_errors_means_exact_readings() -> None:
    tr = make_truth("aggressive", 5.0, 100.0, rng(24))
    m = simulate(tr, POSITIONS_B_M, AXES_B, NO_GYRO_ERRORS, NO_ACCEL_ERRORS, rng(0))
    np.testing.assert_array_equal(m.gyro_rad_s, tr.omega_b_rad_s)
    np.testing.assert_array_equal(m.fc_accel_m_s2, tr.f_b_m_s2)
    np.testing.assert_allclose(m.accel_m_s2, literal_equation(tr, POSITIONS_B_M, AXES_B), rtol=0, atol=1e-12)
