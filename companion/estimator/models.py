"""Continuous-time error models and their exact discretisation (docs/design.md §4.5).

Gyro:  ω = (I − E) ω_g − (ε_c + ε_r) − w_g,   ε̇_c = 0,   ε̇_r = −ε_r/τ_g + w_r,   Ė = 0
       (E: the gyro's scale and cross-axis error, optional states; E = 0 without them)
Accel: per force-free row j,  ∇_j = ∇_c,j + ∇_r,j,  ∇̇_c = 0,  ∇̇_r = −∇_r/τ_a + w_a

A first-order Gauss–Markov process with stationary σ and time constant τ has driving-noise
spectral density 2σ²/τ.  Φ = expm(F T) and Q_d come from Van Loan; the seed's truncated series for
Φ and Γ (its section 2.3) are kept to show, in a test, that they agree.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from companion.estimator.kalman import discretise
from companion.records import record

Array = NDArray[np.float64]


def markov_density(sigma: float, tau_s: float) -> float:
    """Spectral density (units²·s) of the white noise driving a Gauss–Markov process."""
    return 2.0 * sigma * sigma / tau_s


@record
class StateLayout:
    """Named slices of the `ekf` state vector (never magic indices)."""

    rows: int  # number of force-free accelerometer combinations k
    gyro_errors: bool = False  # carry E, the gyro's scale and cross-axis error (9 states)
    # In-flight self-calibration of the array (docs/design.md §4.14): each channel's error row
    # D_i = δs_i n_i + δn_i (scale error and axis tilt, 3 states per channel) on the acceleration
    # at the channel.
    self_calibration_channels: int = 0  # m when on, 0 when off

    ATT = slice(0, 3)  # δθ_n: attitude error, NED, rad (q_true = exp(δθ_n) ⊗ q̂)
    GYRO_BIAS_CONST = slice(3, 6)  # ε_c, rad/s, body FRD (in the corrected gyro's frame)
    GYRO_BIAS_MARKOV = slice(6, 9)  # ε_r, rad/s, body FRD

    @property
    def ACCEL_BIAS_CONST(self) -> slice:  # noqa: N802 - named like the other state slices  # ∇_c per row of P, m/s²
        return slice(9, 9 + self.rows)

    @property
    def ACCEL_BIAS_MARKOV(self) -> slice:  # noqa: N802  # ∇_r per row of P, m/s²
        return slice(9 + self.rows, 9 + 2 * self.rows)

    @property
    def GYRO_ERROR(self) -> slice:  # noqa: N802  # E row-major (E_ab at 3a + b), dimensionless; empty without
        start = 9 + 2 * self.rows
        return slice(start, start + (GYRO_ERROR_STATES if self.gyro_errors else 0))

    @property
    def ARRAY_ERROR(self) -> slice:  # noqa: N802  # D row-major (D_ic at 3i + c), dimensionless; empty without
        start = self.GYRO_ERROR.stop
        return slice(start, start + 3 * self.self_calibration_channels)

    @property
    def self_calibration(self) -> bool:
        return self.self_calibration_channels > 0

    @property
    def PARAMS(self) -> slice:  # noqa: N802  # the constant parameters the array sees directly: E, L, δs
        return slice(9 + 2 * self.rows, self.size)

    @property
    def params(self) -> int:
        return self.size - 9 - 2 * self.rows

    @property
    def size(self) -> int:
        return (9 + 2 * self.rows + (GYRO_ERROR_STATES if self.gyro_errors else 0)
                + 3 * self.self_calibration_channels)

    def reduction(self) -> Array:
        """T with z = T x = [ε_c + ε_r, ∇_c + ∇_r, E]: the part of the state the array sees."""
        k, p = self.rows, self.params
        T = np.zeros((3 + k + p, self.size))
        T[0:3, self.GYRO_BIAS_CONST] = np.eye(3)
        T[0:3, self.GYRO_BIAS_MARKOV] = np.eye(3)
        T[3:3 + k, self.ACCEL_BIAS_CONST] = np.eye(k)
        T[3:3 + k, self.ACCEL_BIAS_MARKOV] = np.eye(k)
        T[3 + k:, self.PARAMS] = np.eye(p)  # the parameters are their own z
        return T

    def gyro_bias_total(self) -> Array:
        """(3, n) selector of ε_c + ε_r."""
        return self.reduction()[0:3]


# E is a full 3×3 matrix: three scale errors and six cross-axis terms, observable where the
# array measures the whole of ω ωᵀ and the vehicle turns about more than one axis (design §4.13).
GYRO_ERROR_STATES = 9


def ekf_continuous(layout: StateLayout, *, gyro_density: float, gyro_markov_sigma: float,
                   gyro_tau_s: float, accel_markov_sigma: float, accel_tau_s: float,
                   ) -> tuple[Array, Array, Array]:
    """F, G, spectral densities of the `ekf` state with C_nb = I (rotate with `rotate_model`).

    δθ̇_n = −C_nb (δε_c + δε_r + δE ω_g + w_g): the attitude error grows with the bias error, which
    is how the cross-covariance carries every bias correction back into the attitude.  The δE ω_g
    column depends on the rate and is set per window by the filter (zero here).
    """
    n, k = layout.size, layout.rows
    F = np.zeros((n, n))
    F[layout.ATT, layout.GYRO_BIAS_CONST] = -np.eye(3)
    F[layout.ATT, layout.GYRO_BIAS_MARKOV] = -np.eye(3)
    F[layout.GYRO_BIAS_MARKOV, layout.GYRO_BIAS_MARKOV] = -np.eye(3) / gyro_tau_s
    F[layout.ACCEL_BIAS_MARKOV, layout.ACCEL_BIAS_MARKOV] = -np.eye(k) / accel_tau_s
    G = np.eye(n)
    q = np.zeros(n)
    q[layout.ATT] = gyro_density**2  # angle random walk (rad²/s)
    q[layout.GYRO_BIAS_MARKOV] = markov_density(gyro_markov_sigma, gyro_tau_s)
    q[layout.ACCEL_BIAS_MARKOV] = markov_density(accel_markov_sigma, accel_tau_s)
    return F, G, q


def ekf_discrete(layout: StateLayout, dt: float, **noise: float) -> tuple[Array, Array]:
    """Φ and Q_d over dt for C_nb = I (exact, Van Loan)."""
    F, G, q = ekf_continuous(layout, **noise)
    return discretise(F, G, q, dt)


def rotate_model(layout: StateLayout, Phi0: Array, Qd0: Array, C_nb: Array) -> tuple[Array, Array]:
    """Φ and Q_d for attitude C_nb from those for C_nb = I.

    With B = blkdiag(C_nb, I): F(C) = B F(I) Bᵀ, and the isotropic angle random walk is invariant,
    so expm(F(C) T) = B expm(F(I) T) Bᵀ and Q_d(C) = B Q_d(I) Bᵀ exactly (for C constant over T).
    Only the attitude rows and columns change.
    """
    a = layout.ATT
    Phi = Phi0.copy()
    Phi[a, :] = C_nb @ Phi0[a, :]
    Phi[:, a] = Phi[:, a] @ C_nb.T
    Qd = Qd0.copy()
    Qd[a, :] = C_nb @ Qd0[a, :]
    Qd[:, a] = Qd[:, a] @ C_nb.T
    return Phi, Qd


# --------------------------------------------------------------------------------------------
# The seed's 9-state model (paper method).


@record
class PaperLayout:
    """State of the seed's filter, eq. (12) (which lists 10 entries by a typo; there are 9)."""

    GYRO_BIAS_CONST = slice(0, 3)  # ε_c, rad/s
    GYRO_BIAS_MARKOV = slice(3, 6)  # ε_r, rad/s
    RATE_ERROR_MARKOV = slice(6, 9)  # ∇_r read as the accelerometer-derived rate error, rad/s
    size = 9


def paper_continuous(*, gyro_markov_sigma: float, gyro_tau_s: float, rate_error_sigma: float,
                     accel_tau_s: float) -> tuple[Array, Array, Array]:
    L = PaperLayout
    F = np.zeros((9, 9))
    F[L.GYRO_BIAS_MARKOV, L.GYRO_BIAS_MARKOV] = -np.eye(3) / gyro_tau_s
    F[L.RATE_ERROR_MARKOV, L.RATE_ERROR_MARKOV] = -np.eye(3) / accel_tau_s
    G = np.eye(9)
    q = np.zeros(9)
    q[L.GYRO_BIAS_MARKOV] = markov_density(gyro_markov_sigma, gyro_tau_s)
    q[L.RATE_ERROR_MARKOV] = markov_density(rate_error_sigma, accel_tau_s)
    return F, G, q


def seed_transition(F: Array, T: float, terms: int = 8) -> Array:
    """Seed §2.3: Φ = Σ_{n≥0} (F T)ⁿ / n!, truncated."""
    out = np.eye(F.shape[0])
    term = np.eye(F.shape[0])
    for i in range(1, terms):
        term = term @ (F * T) / i
        out = out + term
    return out


def seed_noise_gain(F: Array, G: Array, T: float, terms: int = 8) -> Array:
    """Seed §2.3: Γ = {Σ_{n≥1} (F T)^{n−1} / n!} G T, truncated."""
    acc = np.zeros_like(F)
    power = np.eye(F.shape[0])
    for i in range(1, terms + 1):
        acc = acc + power / math.factorial(i)
        power = power @ (F * T)
    return np.asarray(acc @ G * T, dtype=float)
