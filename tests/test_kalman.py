from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.estimator.kalman import correct, correct_information, symmetrise


def random_problem(seed: int, n: int = 8, d: int = 4, m: int = 5, k: int = 2) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    P = A @ A.T + 0.1 * np.eye(n)
    x = rng.normal(size=n)
    T = np.zeros((d, n))
    T[np.arange(d), rng.choice(n, d, replace=False)] = 1.0
    T[0, -1] += 1.0  # a sum of two states, as z = ε_c + ε_r
    Hs = rng.normal(size=(m, k, d))
    Rs = np.stack([np.eye(k) * rng.uniform(0.5, 2) for _ in range(m)])
    rs = rng.normal(size=(m, k))
    return P, x, T, Hs, Rs, rs


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10_000))
def test_information_update_equals_stacked_joseph_update(seed: int) -> None:
    P, x, T, Hs, Rs, rs = random_problem(seed)
    m, k, _ = Hs.shape
    Lam = sum(H.T @ np.linalg.inv(R) @ H for H, R in zip(Hs, Rs, strict=True))
    eta = sum(H.T @ np.linalg.inv(R) @ r for H, R, r in zip(Hs, Rs, rs, strict=True))
    q = float(sum(r @ np.linalg.inv(R) @ r for R, r in zip(Rs, rs, strict=True)))
    PT = P @ T.T
    info = correct_information(x, P, PT, T @ PT, Lam, eta, q)
    # The same measurements stacked, through filterpy's Joseph-form update.
    H = np.vstack([Hi @ T for Hi in Hs])
    R = np.zeros((m * k, m * k))
    for i in range(m):
        R[i * k:(i + 1) * k, i * k:(i + 1) * k] = Rs[i]
    z = rs.reshape(-1) + H @ x
    ref = correct(x, P, z, H, R)
    np.testing.assert_allclose(info.x, ref.x, atol=1e-9)
    np.testing.assert_allclose(info.P, ref.P, atol=1e-9)
    assert abs(info.nis - ref.nis) < 1e-7 * max(1.0, ref.nis)
    # P stays symmetric (to rounding: the filter symmetrises it once per chunk) positive definite.
    np.testing.assert_allclose(info.P, info.P.T, rtol=0, atol=1e-13 * float(np.abs(info.P).max()))
    assert np.all(np.linalg.eigvalsh(info.P) > 0)


def test_zero_information_changes_nothing() -> None:
    P, x, T, *_ = random_problem(1)
    d = T.shape[0]
    PT = P @ T.T
    out = correct_information(x, P, PT, T @ PT, np.zeros((d, d)), np.zeros(d), 0.0)
    np.testing.assert_allclose(out.x, x)
    np.testing.assert_allclose(out.P, symmetrise(P))
    assert out.nis == 0.0


def test_own_expm_matches_scipy() -> None:
    from scipy.linalg import expm as scipy_expm

    from companion.estimator.kalman import expm

    rng = np.random.default_rng(4)
    for scale in (1e-6, 1e-2, 0.3, 1.0):
        A = rng.normal(0, scale, (30, 30))
        np.testing.assert_allclose(expm(A), scipy_expm(A), rtol=1e-11, atol=1e-13 * np.abs(scipy_expm(A)).max())
    np.testing.assert_array_equal(expm(np.zeros((3, 3))), np.eye(3))
