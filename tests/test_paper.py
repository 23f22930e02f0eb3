from __future__ import annotations

import numpy as np

from companion.config import Config
from companion.estimator import paper
from companion.estimator.geometry import radial_pairs
from companion.ingest.build import filter_settings


def make(cfg: Config, accel_errors: bool = True) -> paper.PaperParams:
    s = filter_settings(cfg)
    scale = 1.0 if accel_errors else 1e-6
    pairs = radial_pairs(cfg.array.positions_b_m, cfg.array.axes_b)
    return paper.make_params(pairs, cfg.array.axes_b, sample_rate_hz=s.sample_rate_hz, samples_per_window=10,
                             gyro_density=s.gyro.density_rad_s_rthz, gyro_markov_sigma=s.gyro.markov_sigma_rad_s,
                             gyro_tau_s=s.gyro.markov_tau_s, accel_density=s.accel.density_m_s2_rthz,
                             accel_bias_sigma=scale * s.accel.bias_sigma_m_s2,
                             accel_markov_sigma=scale * s.accel.markov_sigma_m_s2,
                             accel_tau_s=s.accel.markov_tau_s, nominal_rate_rad_s=0.3)


def test_rates_from_pairs_hand_case(default_cfg: Config) -> None:
    p = make(default_cfg)
    w = np.array([0.3, -0.2, 0.5])
    r, n = default_cfg.array.positions_b_m, default_cfg.array.axes_b
    a = np.array([n[i] @ np.cross(w, np.cross(w, r[i])) for i in range(6)]) + 3.0  # + common force
    sol = paper.rates_from_pairs(p, a[None, :])
    np.testing.assert_allclose(sol.omega_abs_rad_s[0], np.abs(w), atol=1e-12)
    assert sol.clamped == 0


def test_negative_radicand_is_clamped_and_counted(default_cfg: Config) -> None:
    p = make(default_cfg)
    # At rest, noise alone: about half the radicands go negative.
    a = np.random.default_rng(0).normal(scale=0.05, size=(1000, 6))
    sol = paper.rates_from_pairs(p, a)
    assert 0.3 * 3000 < sol.clamped < 0.7 * 3000
    assert np.all(sol.omega_abs_rad_s >= 0)


def test_paper_filter_learns_a_constant_bias(default_cfg: Config) -> None:
    # With error-free accelerometers the rate-error state stays at 0 and z = ω_g − |ω|·sign is the
    # bias plus noise.  (With the seed's own accelerometer model, ε and ∇_r separate only through
    # their dynamics over minutes: the method's weakness, measured in the README.)
    p = make(default_cfg, accel_errors=False)
    rng = np.random.default_rng(1)
    n = 20_000
    t = np.arange(n) / default_cfg.filter.sample_rate_hz
    w = np.stack((0.5 * np.sin(0.7 * t) + 0.6, 0.4 * np.cos(0.5 * t) + 0.5, 0.5 * np.sin(0.3 * t + 1) + 0.7), 1)
    bias = np.array([0.01, -0.005, 0.008])
    gyro = w + bias + rng.normal(scale=1e-3, size=w.shape)
    from companion.estimator import attitude as att

    inc = att.window_increments(gyro, 1 / default_cfg.filter.sample_rate_hz, 10)
    x = np.zeros(9)
    P = paper.initial_covariance(gyro_bias_sigma=0.0087, gyro_markov_sigma=8.7e-4, params=p)
    # accelerometer readings of these rates on the seed layout (no specific force needed: it cancels)
    r, n = default_cfg.array.positions_b_m, default_cfg.array.axes_b
    accel = np.einsum("ia,nia->ni", n, np.cross(w[:, None, :], np.cross(w[:, None, :], r[None, :, :])))
    meas = paper.window_measurements(p, gyro, accel)
    assert meas.clamped == 0
    x, P, _, out = paper.run_windows(p, x, P, np.array([1.0, 0, 0, 0]), meas.z_rad_s, inc)
    np.testing.assert_allclose(out.gyro_bias_rad_s[-1], bias, atol=1e-3)
