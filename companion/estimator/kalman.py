"""Thin wrapper over filterpy's Kalman primitives, plus the batched information update.

The rest of the estimator calls only these functions, so filterpy stays replaceable.  All are pure:
``(x, P, …) -> (x, P, …)`` on numpy arrays.  filterpy is imported on first use: it pulls in
scipy.stats, about 0.45 s of start-up that the batched `ekf` replay (which needs only `discretise`
and `correct_information`) does not pay.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

_solve_unchecked: Callable[..., Any]
try:
    # numpy.linalg.solve's own gufunc, without the wrapper's type checks and errstate context:
    # the update below calls it once per filter window, where the wrapper costs as much as the
    # 15×15 LAPACK solve itself.  Its matrix I + Λ Pzz has eigenvalues ≥ 1 (Λ, Pzz PSD), so the
    # singular-matrix error the wrapper raises cannot occur; a test checks it agrees.
    from numpy.linalg import _umath_linalg

    _solve_unchecked = _umath_linalg.solve
except ImportError:  # pragma: no cover - a numpy without the private module
    _solve_unchecked = np.linalg.solve


class Correction(NamedTuple):
    x: Array
    P: Array
    innovation: Array
    nis: float


def predict(x: Array, P: Array, Phi: Array, Q: Array) -> tuple[Array, Array]:
    """x ← Φx, P ← ΦPΦᵀ + Q (filterpy)."""
    from filterpy.kalman import predict as _fp_predict

    x_new, P_new = _fp_predict(x, P, F=Phi, Q=Q)
    return np.asarray(x_new, dtype=float), symmetrise(np.asarray(P_new, dtype=float))


def correct(x: Array, P: Array, z: Array, H: Array, R: Array) -> Correction:
    """Linear update in Joseph form (filterpy); returns the innovation and its NIS."""
    from filterpy.kalman import update as _fp_update

    x_new, P_new, innovation, _, S, _ = _fp_update(x, P, z, R, H, return_all=True)
    innovation = np.atleast_1d(np.asarray(innovation, dtype=float))
    nis = float(innovation @ np.linalg.solve(np.atleast_2d(S), innovation))
    return Correction(np.asarray(x_new, dtype=float), symmetrise(np.asarray(P_new, dtype=float)),
                      innovation, nis)


class InformationCorrection(NamedTuple):
    x: Array
    P: Array
    nis: float
    prior_term: float  # ηᵀ Pzz A⁻¹ η: what the prior explains of the window's information


def correct_information(x: Array, P: Array, PT: Array, Pzz: Array, Lam: Array, eta: Array,
                        weighted_sq_residual: float) -> InformationCorrection:
    """One update from accumulated information on the reduced state z = T x.

    The window's measurements r_k = y_k − h(x̂) ≈ H_k (z − ẑ) + v_k with H_k acting on z only
    contribute Λ = Σ H_kᵀ R_k⁻¹ H_k, η = Σ H_kᵀ R_k⁻¹ r_k and q = Σ r_kᵀ R_k⁻¹ r_k.  This is
    algebraically the stacked Kalman update (Woodbury), without inverting Λ (which is singular
    when the array carries no information, e.g. at rest).  With A = I + Λ Pzz:

        x⁺ = x + P Tᵀ A⁻¹ η,   P⁺ = P − P Tᵀ N T P,   N = A⁻¹ Λ = Λ (I + Pzz Λ)⁻¹ (symmetric)
        NIS = q − ηᵀ Pzz A⁻¹ η    (stacked innovation, dof = Σ dim r_k)

    The caller passes PT = P Tᵀ and Pzz = T P Tᵀ (for a selector T they are sums of slices).
    This runs once per filter window: one LAPACK solve of A against [Λ, η] (d + 1 columns).  P⁺
    is symmetric up to rounding (N is symmetrised); the caller symmetrises P now and then.
    """
    d = Lam.shape[0]
    A = Lam @ Pzz
    A.ravel()[:: d + 1] += 1.0  # + I (A is a fresh contiguous product: ravel is a view)
    rhs = np.empty((d, d + 1))
    rhs[:, :d] = Lam
    rhs[:, d] = eta
    X = _solve_unchecked(A, rhs)
    N = X[:, :d]
    u = X[:, d]
    K = PT @ (0.5 * (N + N.T))
    x_new = x + PT @ u
    P_new = P - K @ PT.T
    prior_term = float((Pzz @ eta) @ u)
    return InformationCorrection(x_new, P_new, float(weighted_sq_residual - prior_term), prior_term)


def symmetrise(P: Array) -> Array:
    return np.asarray(0.5 * (P + P.T), dtype=float)


def expm(A: Array) -> Array:
    """Matrix exponential by scaling and squaring of a Taylor series (the Van Loan blocks are small
    and well scaled; a test checks this against scipy.linalg.expm).  Kept here so the estimator
    does not import scipy.linalg, a large share of a short replay's start-up."""
    A = np.asarray(A, dtype=float)
    norm = float(np.max(np.sum(np.abs(A), axis=1))) if A.size else 0.0
    squarings = max(0, int(np.ceil(np.log2(norm / 0.25)))) if norm > 0.25 else 0
    X = A / (2.0**squarings)
    # ‖X‖ ≤ 1/4: 20 terms leave a remainder below 4⁻²⁰/20! ≈ 4e-31.
    term = np.eye(A.shape[0])
    E = term.copy()
    for k in range(1, 21):
        term = term @ X / k
        E = E + term
    for _ in range(squarings):
        E = E @ E
    return E


def discretise(F: Array, G: Array, spectral_density: Array, dt: float) -> tuple[Array, Array]:
    """Exact Φ = expm(F dt) and Q_d = ∫₀^dt Φ(s) G Qc Gᵀ Φ(s)ᵀ ds by Van Loan's method.

    ``spectral_density`` is the diagonal of Qc, one entry per column of G (units² · s).  The same
    construction as filterpy's ``van_loan_discretization`` (a test checks they agree), written
    here so the batched filter does not import filterpy at start-up.
    """
    n = F.shape[0]
    L = G * np.sqrt(np.asarray(spectral_density, dtype=float))[None, :]
    A = np.zeros((2 * n, 2 * n))
    A[:n, :n] = -F * dt
    A[:n, n:] = L @ L.T * dt
    A[n:, n:] = F.T * dt
    B = expm(A)
    Phi = B[n:, n:].T
    Qd = Phi @ B[:n, n:]
    return np.asarray(Phi, dtype=float), symmetrise(np.asarray(Qd, dtype=float))
