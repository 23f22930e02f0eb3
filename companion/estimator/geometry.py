"""Geometry of the accelerometer array (docs/design.md §3).

An accelerometer at body position ``r`` (from the reference point O, m) with unit sensing axis ``n``
reads ``nᵀ(f + ω×(ω×r) + ω̇×r)``.  With the identities

    n·(ω×(ω×r)) = ωᵀ S ω,   S = ½(n rᵀ + r nᵀ) − (n·r) I
    n·(ω̇×r)    = ω̇·(r×n)

and any rows ``P`` with ``P N = 0`` (N stacks the sensing axes), ``y = P a`` is free of the specific
force ``f`` whatever the reference point, and

    y_j = ωᵀ S_j ω + c_j·ω̇ + (P b)_j,   S_j = Σ_i P_ji S_i,   c_j = Σ_i P_ji (r_i × n_i).

The rows of P are an orthonormal basis of the left null space of N, so white accelerometer noise of
variance σ² per channel stays σ² I in y.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from companion.errors import LayoutError
from companion.records import record

Array = NDArray[np.float64]

# Singular values below this fraction of the largest count as zero in the rank tests.
_RANK_TOL = 1e-9
# A pair for the `paper` method must sense along its baseline within this angle (rad).
PAIR_ALIGNMENT_TOL_RAD = np.deg2rad(5.0)


def quadratic_form(position_b_m: Array, axis_b: Array) -> Array:
    """S (…, 3, 3) with n·(ω×(ω×r)) = ωᵀ S ω."""
    r = np.asarray(position_b_m, dtype=float)
    n = np.asarray(axis_b, dtype=float)
    outer = 0.5 * (n[..., :, None] * r[..., None, :] + r[..., :, None] * n[..., None, :])
    dot = np.sum(n * r, axis=-1)[..., None, None]
    return np.asarray(outer - dot * np.eye(3), dtype=float)


def angular_acceleration_gain(position_b_m: Array, axis_b: Array) -> Array:
    """c (…, 3) with n·(ω̇×r) = c·ω̇, c = r × n."""
    return np.cross(np.asarray(position_b_m, dtype=float), np.asarray(axis_b, dtype=float))


def specific_force_free_rows(axes_b: Array) -> Array:
    """Orthonormal rows P (m−3, m) with P N = 0: combinations of channels free of specific force."""
    N = np.asarray(axes_b, dtype=float)
    u, s, _ = np.linalg.svd(N, full_matrices=True)
    rank = int(np.sum(s > _RANK_TOL * s[0]))
    P = u[:, rank:].T
    # Make the basis deterministic: sign so that each row's largest entry is positive.
    idx = np.argmax(np.abs(P), axis=1)
    signs = np.sign(P[np.arange(P.shape[0]), idx])
    return np.asarray(P * signs[:, None], dtype=float)


@record
class ArrayModel:
    """Everything the estimators need from the layout, computed once."""

    positions_b_m: Array  # (m, 3)
    axes_b: Array  # (m, 3) unit
    P: Array  # (k, m) rows free of specific force
    S: Array  # (k, 3, 3) quadratic forms of y = P a
    c: Array  # (k, 3) angular-acceleration gains of y
    omega_dot_leak: float  # max |c_j|: how strongly ω̇ enters y (m)

    @property
    def rows(self) -> int:
        return int(self.P.shape[0])

    def predict(self, omega_b_rad_s: Array, omega_dot_b_rad_s2: Array | None = None) -> Array:
        """Noise-free y = P a (…, k) for given rates (and angular accelerations)."""
        w = np.asarray(omega_b_rad_s, dtype=float)
        y = np.einsum("...a,jab,...b->...j", w, self.S, w)
        if omega_dot_b_rad_s2 is not None:
            y = y + np.asarray(omega_dot_b_rad_s2) @ self.c.T
        return np.asarray(y, dtype=float)

    def jacobian(self, omega_b_rad_s: Array) -> Array:
        """J (…, k, 3) = ∂y/∂ω = 2 S_j ω."""
        w = np.asarray(omega_b_rad_s, dtype=float)
        return np.asarray(2.0 * np.einsum("jab,...b->...ja", self.S, w), dtype=float)


def array_model(positions_b_m: Array, axes_b: Array) -> ArrayModel:
    r = np.asarray(positions_b_m, dtype=float)
    n = np.asarray(axes_b, dtype=float)
    n = n / np.linalg.norm(n, axis=1, keepdims=True)
    P = specific_force_free_rows(n)
    S_i = quadratic_form(r, n)
    c_i = angular_acceleration_gain(r, n)
    S = np.einsum("ji,iab->jab", P, S_i)
    c = P @ c_i
    leak = float(np.max(np.linalg.norm(c, axis=1))) if c.size else 0.0
    return ArrayModel(r, n, P, S, c, leak)


@record
class LayoutReport:
    channels: int
    axes_rank: int
    rows: int
    rate_rank: int  # rank of ∂y/∂ω at a generic rate (3 = all rates observable)
    omega_dot_leak_m: float


def check_layout(positions_b_m: Array, axes_b: Array, *, method: str = "ekf") -> LayoutReport:
    """Refuse a layout that cannot cancel specific force or observe all three rates.

    Raises LayoutError with a message that says what is wrong and how to fix it.
    """
    r = np.asarray(positions_b_m, dtype=float)
    n = np.asarray(axes_b, dtype=float)
    m = r.shape[0]
    s = np.linalg.svd(n, compute_uv=False)
    axes_rank = int(np.sum(s > _RANK_TOL * s[0]))
    if axes_rank < 3:
        raise LayoutError(
            f"array: the {m} sensing axes span only {axes_rank} dimension(s); three independent "
            "axes are needed to cancel the specific force")
    if m - axes_rank < 3:
        raise LayoutError(
            f"array: {m} channels leave {m - axes_rank} force-free combination(s); at least 6 "
            "channels (3 combinations) are needed to observe three body rates")
    model = array_model(r, n)
    # Rank of the Jacobian at a few generic rates: the quadratic map must be locally invertible.
    probes = np.array([[0.31, -0.47, 0.23], [-0.2, 0.15, 0.6], [0.5, 0.4, -0.3]])
    rate_rank = max(int(np.linalg.matrix_rank(model.jacobian(w), tol=1e-9)) for w in probes)
    if rate_rank < 3:
        raise LayoutError(
            f"array: the force-free combinations observe only {rate_rank} of the 3 body rates at "
            "generic rates (pairs must be separated along three different directions)")
    if method == "paper":
        radial_pairs(r, n)
    return LayoutReport(m, axes_rank, model.rows, rate_rank, model.omega_dot_leak)


@record
class RadialPair:
    """An opposite pair sensing along its baseline: the seed's building block."""

    plus: int  # channel index at the positive end along `axis`
    minus: int
    axis: int  # body axis k of the baseline (0 = x, 1 = y, 2 = z)
    half_baseline_m: float  # L_k


def radial_pairs(positions_b_m: Array, axes_b: Array) -> tuple[RadialPair, RadialPair, RadialPair]:
    """Find the seed's three radial opposite pairs, one per body axis, ordered x, y, z.

    Raises LayoutError when the layout is not six channels in three such pairs.
    """
    r = np.asarray(positions_b_m, dtype=float)
    n = np.asarray(axes_b, dtype=float)
    if r.shape[0] != 6:
        raise LayoutError(f"array: the paper method needs exactly 6 accelerometers, got {r.shape[0]}")
    found: dict[int, RadialPair] = {}
    used: set[int] = set()
    for i in range(6):
        for j in range(i + 1, 6):
            if i in used or j in used:
                continue
            d = r[i] - r[j]
            length = float(np.linalg.norm(d))
            if length < 1e-6:
                continue
            same_axis = float(np.dot(n[i], n[j])) > np.cos(PAIR_ALIGNMENT_TOL_RAD)
            radial = abs(float(np.dot(n[i], d))) / length > np.cos(PAIR_ALIGNMENT_TOL_RAD)
            if not (same_axis and radial):
                continue
            k = int(np.argmax(np.abs(d)))
            if abs(d[k]) / length < np.cos(PAIR_ALIGNMENT_TOL_RAD) or k in found:
                continue
            plus, minus = (i, j) if d[k] > 0 else (j, i)
            found[k] = RadialPair(plus, minus, k, 0.5 * abs(float(np.dot(n[i], d))))
            used.update((i, j))
    if len(found) != 3:
        raise LayoutError(
            "array: the paper method needs three opposite pairs, each sensing along its own "
            f"baseline, with baselines along body x, y and z (found {len(found)} such pair(s))")
    return found[0], found[1], found[2]
