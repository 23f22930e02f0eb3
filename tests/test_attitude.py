from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.estimator import attitude as att
from companion.estimator import kernels
from companion.estimator import quaternion as quat


def per_sample(q0: np.ndarray, w: np.ndarray, dt: float) -> np.ndarray:
    q = q0
    for wk in w:
        q = quat.normalise(quat.multiply(q, quat.from_rotation_vector(wk * dt)))
    return q


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 1000), st.integers(2, 40))
def test_window_rotation_matches_sample_by_sample_product(seed: int, M: int) -> None:
    rng = np.random.default_rng(seed)
    w = rng.normal(scale=1.0, size=(M, 3))
    bias = rng.normal(scale=0.1, size=3)
    dt = 1e-3
    inc = att.window_increments(w, dt, M)
    phi = att.window_rotation(inc, 0, bias, dt)
    expect = per_sample(np.array([1.0, 0, 0, 0]), w - bias, dt)
    got = quat.from_rotation_vector(phi)
    # The product of per-sample exponentials lacks only the intra-sample coning term (1/12) Σ
    # α_{k−1}×α_k; beyond it both agree to third order in the rotation swept.
    alpha = (w - bias) * dt
    coning = np.linalg.norm(np.cross(alpha[:-1], alpha[1:]).sum(axis=0)) / 12.0
    swept = float(np.abs(alpha).sum())
    assert quat.error_angle_rad(got, expect) < coning + 0.1 * swept**3
    b = bias * dt
    written_out = (inc.s[0] - M * b + 0.5 * (inc.X[0] + np.cross(inc.u[0], b))
                   + (inc.Y[0] + np.cross(inc.v[0], b)) / 12.0)
    np.testing.assert_allclose(phi, written_out, atol=1e-15)
    np.testing.assert_allclose(att.all_window_rotations(inc, bias[None, :], dt)[0], phi, atol=1e-15)


@pytest.mark.parametrize("compiled", [False, pytest.param(True, marks=pytest.mark.skipif(
    not kernels.built(), reason="the compiled kernels are not built"))])
@settings(max_examples=25, deadline=None)
@given(st.integers(0, 1000), st.integers(2, 40), st.integers(1, 4))
def test_window_increments_and_the_affine_rotation_match_their_written_out_sums(compiled: bool, seed: int, M: int,
                                                                                W: int) -> None:
    rng = np.random.default_rng(seed)
    w = rng.normal(scale=1.0, size=(W * M, 3))
    dt = 1e-3
    inc = att.window_increments(w, dt, M, compiled=compiled)
    a_all, B_all = att.window_rotation_affine(inc)
    for i in range(W):
        a = w[i * M:(i + 1) * M] * dt
        np.testing.assert_allclose(inc.s[i], a.sum(axis=0), atol=1e-14)
        X = sum(np.cross(a[:j].sum(axis=0), a[j]) for j in range(M))
        np.testing.assert_allclose(inc.X[i], X, atol=1e-14)
        np.testing.assert_allclose(inc.u[i], ((2.0 * np.arange(M) - M + 1.0)[:, None] * a).sum(axis=0), atol=1e-13)
        np.testing.assert_allclose(inc.Y[i], np.cross(a[:-1], a[1:]).sum(axis=0), atol=1e-14)
        np.testing.assert_allclose(inc.v[i], a[-1] - a[0], atol=1e-15)
        bias = rng.normal(scale=0.1, size=3)
        np.testing.assert_allclose(a_all[i] + B_all[i] @ (bias * dt), att.window_rotation(inc, i, bias, dt),
                                   atol=1e-15)


def test_coning_motion_is_integrated_to_third_order() -> None:
    # Classic coning: ω = Ω(−sin a ... ) — compare against the analytic attitude.
    a, Om = 0.1, 2 * np.pi * 2.0  # half-cone angle (rad), coning frequency (rad/s)
    fs, T = 1000.0, 5.0
    t = np.arange(int(T * fs)) / fs
    # q(t) = exp(a (cos Ωt, sin Ωt, 0)) · exp(−Ω t z) has body rate (derivation in Savage 1998):
    def q_of(t_s: np.ndarray) -> np.ndarray:
        axis = np.stack((np.cos(Om * t_s), np.sin(Om * t_s), 0 * t_s), -1) * a
        spin = np.stack((0 * t_s, 0 * t_s, -Om * t_s), -1)
        return quat.multiply(quat.from_rotation_vector(axis), quat.from_rotation_vector(spin))

    h = 1e-6
    q_mid = q_of(t + 0.5 / fs)
    qd = (q_of(t + 0.5 / fs + h) - q_of(t + 0.5 / fs - h)) / (2 * h)
    w = 2 * quat.multiply(quat.conjugate(q_mid), qd)[:, 1:]
    M = 20
    q0 = q_of(np.array([0.0]))[0]
    q = att.integrate_rates(q0, w, 1 / fs, M)
    truth = q_of(np.arange(1, len(q) + 1) * M / fs)
    err = np.max(quat.error_angle_rad(q, truth))
    # Without the cross-product terms (one rotation Σα per window) coning drifts far more.
    inc = att.window_increments(w, 1 / fs, M)
    naive = q0
    for s_w in inc.s:
        naive = att.propagate(naive, s_w)
    naive_err = float(quat.error_angle_rad(naive, truth[-1]))
    assert err < 1e-4  # 5 s of 2 Hz coning at a 0.1 rad half-angle, 12.6 rad/s spin
    assert naive_err > 100 * err


def test_gravity_alignment_hand_case() -> None:
    g = 9.80665
    roll, pitch = np.deg2rad(10.0), np.deg2rad(-5.0)
    q = quat.from_euler(roll, pitch, 1.0)
    f_b = -quat.to_dcm(q).T @ np.array([0, 0, g])
    np.testing.assert_allclose(quat.to_euler(att.gravity_alignment(f_b[None, :])), [roll, pitch, 0.0], atol=1e-12)


@given(st.integers(0, 10_000), st.floats(1e-12, 3.0))
@settings(max_examples=200, deadline=None)
def test_single_attitude_propagation_equals_the_vectorised_form(seed: int, angle: float) -> None:
    rng = np.random.default_rng(seed)
    q = quat.normalise(rng.normal(size=4))
    axis = rng.normal(size=3)
    phi = angle * axis / np.linalg.norm(axis)
    one = att.propagate(q, phi)
    stacked = att.propagate(q[None, :], phi[None, :])[0]  # the quaternion module's path
    np.testing.assert_allclose(one, stacked, rtol=0, atol=1e-15)
    assert abs(float(one @ one) - 1.0) < 1e-15 and one[0] >= 0.0
