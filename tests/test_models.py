from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm

from companion.estimator.models import (
    StateLayout,
    ekf_continuous,
    ekf_discrete,
    markov_density,
    paper_continuous,
    rotate_model,
    seed_noise_gain,
    seed_transition,
)
from companion.estimator.quaternion import from_euler, to_dcm

NOISE = dict(gyro_density=8.7e-5, gyro_markov_sigma=8.7e-4, gyro_tau_s=100.0, accel_markov_sigma=9.8e-3,
             accel_tau_s=300.0)


def test_seed_series_agree_with_exact_discretisation() -> None:
    F, G, q = paper_continuous(gyro_markov_sigma=8.7e-4, gyro_tau_s=100.0, rate_error_sigma=0.04,
                               accel_tau_s=300.0)
    T = 0.02
    np.testing.assert_allclose(seed_transition(F, T), expm(F * T), rtol=0, atol=1e-15)
    # The seed's Γ with discrete white noise of covariance Qc/T gives Q_d to first order in T.
    from companion.estimator.kalman import discretise

    Phi, Qd = discretise(F, G, q, T)
    Gamma = seed_noise_gain(F, G, T)
    Qd_seed = Gamma @ np.diag(q / T) @ Gamma.T
    np.testing.assert_allclose(Qd_seed, Qd, rtol=2 * T / 100.0, atol=1e-30)
    np.testing.assert_allclose(Phi, expm(F * T), atol=1e-15)


def test_gauss_markov_discretisation_hand_computed() -> None:
    # One GM state: Φ = e^{−T/τ}, Q_d = σ²(1 − e^{−2T/τ}).
    layout = StateLayout(3)
    T = 0.5
    Phi, Qd = ekf_discrete(layout, T, **NOISE)
    s = layout.GYRO_BIAS_MARKOV
    assert Phi[s, s][0, 0] == pytest.approx(np.exp(-T / 100.0), rel=1e-12)
    assert Qd[s, s][0, 0] == pytest.approx(8.7e-4**2 * (1 - np.exp(-2 * T / 100.0)), rel=1e-9)
    assert markov_density(2.0, 4.0) == 2.0
    # The attitude error grows with the bias error: Φ[δθ, ε_c] = −T I for C = I.
    np.testing.assert_allclose(Phi[layout.ATT, layout.GYRO_BIAS_CONST], -T * np.eye(3), atol=1e-15)


def test_rotated_model_is_exact() -> None:
    layout = StateLayout(3)
    T = 0.02
    Phi0, Qd0 = ekf_discrete(layout, T, **NOISE)
    C = to_dcm(from_euler(0.3, -0.4, 2.0))
    Phi, Qd = rotate_model(layout, Phi0, Qd0, C)
    F, G, q = ekf_continuous(layout, **NOISE)
    F[layout.ATT, layout.GYRO_BIAS_CONST] = -C
    F[layout.ATT, layout.GYRO_BIAS_MARKOV] = -C
    from companion.estimator.kalman import discretise

    Phi_x, Qd_x = discretise(F, G, q, T)
    np.testing.assert_allclose(Phi, Phi_x, atol=1e-14)
    np.testing.assert_allclose(Qd, Qd_x, atol=1e-20)


def test_van_loan_matches_filterpy() -> None:
    from filterpy.common import van_loan_discretization

    from companion.estimator.kalman import discretise

    layout = StateLayout(3)
    F, G, q = ekf_continuous(layout, **NOISE)
    Phi, Qd = discretise(F, G, q, 0.05)
    Phi_f, Qd_f = van_loan_discretization(F, G * np.sqrt(q)[None, :], 0.05)
    np.testing.assert_allclose(Phi, Phi_f, atol=1e-15)
    np.testing.assert_allclose(Qd, 0.5 * (Qd_f + Qd_f.T), atol=1e-22)
