"""Strapdown attitude from corrected rates, one rotation vector per window (docs/design.md §4.9).

For the M rate samples of a window, with increments α_k = (ω_k − b) dt (the sample taken as the
midpoint of its interval), the rotation vector of the whole window is, to third order,

    φ = Σ α_k + ½ Σ_{j<k} α_j × α_k + (1/12) Σ α_{k−1} × α_k

(inter-sample non-commutativity plus the two-sample coning term within each interval).  Both sums
are bilinear in α, so with α_k = a_k − β (β = b dt) they split into parts computed once per window,
vectorised over all windows, and a cheap part in β applied when the bias of the window is known:

    φ(β) = s − M β + ½ (X + u × β) + (1/12)(Y + v × β)

Then q ← q ⊗ exp(φ), renormalised.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from companion.estimator import kernels
from companion.estimator import quaternion as quat

Array = NDArray[np.float64]


class WindowIncrements(NamedTuple):
    """Bias-independent parts of each window's rotation vector, (W, 3) each."""

    s: Array  # Σ a_k
    X: Array  # Σ_{j<k} a_j × a_k
    u: Array  # Σ_k (2k − M + 1) a_k   (coefficient of β in the inter-sample sum)
    Y: Array  # Σ a_{k−1} × a_k
    v: Array  # Σ_{k≥1} a_k − Σ_{k≤M−2} a_k = a_{M−1} − a_0
    samples: int  # M


def _cross(p: Array, q: Array) -> Array:
    """p × q over the last axis (np.cross is several times slower on large stacks).  Each
    component is computed in place, p_i q_j − p_j q_i, into a C-ordered result (its layout
    decides the order of the sums over it)."""
    out = np.empty(p.shape if p.shape == q.shape else np.broadcast_shapes(p.shape, q.shape))
    p0, p1, p2 = p[..., 0], p[..., 1], p[..., 2]
    q0, q1, q2 = q[..., 0], q[..., 1], q[..., 2]
    o0, o1, o2 = out[..., 0], out[..., 1], out[..., 2]
    np.multiply(p1, q2, out=o0)
    o0 -= p2 * q1
    np.multiply(p2, q0, out=o1)
    o1 -= p0 * q2
    np.multiply(p0, q1, out=o2)
    o2 -= p1 * q0
    return out


@functools.lru_cache(maxsize=16)
def _sum_basis(samples_per_window: int) -> Array:
    """(2, M) rows 1 and 2k − M + 1 for k = 0 … M−1 (read only: shared between calls)."""
    M = samples_per_window
    w = np.stack((np.ones(M), 2.0 * np.arange(M, dtype=float) - M + 1.0))
    w.flags.writeable = False
    return w


def window_increments(omega_b_rad_s: Array, dt_s: float, samples_per_window: int, *,
                      compiled: bool | None = None) -> WindowIncrements:
    """Split (W·M, 3) raw rates into per-window sums (the rates are not yet bias-corrected).

    Compiled (_kernels.c), one pass with running sums.  The numpy form: the sums over a window's
    samples are batched products (BLAS), not reductions over the middle axis (numpy's strided sum
    is ~20× slower on (W, M, 3)); a cross-product sum Σ p_k × q_k is the antisymmetric part of
    Σ p_k q_kᵀ."""
    M = samples_per_window
    k_mod = kernels.choose(compiled)
    if k_mod is not None:
        om = np.ascontiguousarray(omega_b_rad_s, dtype=float).reshape(-1, 3)
        nw = om.shape[0] // M
        s, X, u, Y, v = (np.empty((nw, 3)) for _ in range(5))
        k_mod.window_increments(M, float(dt_s), om[:nw * M], s, X, u, Y, v)
        return WindowIncrements(s, X, u, Y, v, M)
    a = np.asarray(omega_b_rad_s, dtype=float).reshape(-1, M, 3) * dt_s
    # s = Σ a_k and, collected, −Σ_j (M−1−j) a_j × β − β × Σ_k k a_k = (Σ (2k−M+1) a_k) × β
    su = _sum_basis(M) @ a  # (W, 2, 3)
    before = np.cumsum(a, axis=1) - a  # Σ_{j<k} a_j for each k
    X = _cross_sum(np.matmul(before.transpose(0, 2, 1), a))
    Y = _cross_sum(np.matmul(a[:, :-1].transpose(0, 2, 1), a[:, 1:]))
    v = a[:, -1] - a[:, 0]
    return WindowIncrements(su[:, 0], X, su[:, 1], Y, v, M)


def _cross_sum(outer_sum: Array) -> Array:
    """Σ p_k × q_k (W, 3) from Σ p_k q_kᵀ (W, 3, 3)."""
    m = outer_sum
    return np.stack((m[:, 1, 2] - m[:, 2, 1], m[:, 2, 0] - m[:, 0, 2], m[:, 0, 1] - m[:, 1, 0]), axis=1)


def window_rotation(inc: WindowIncrements, index: int, bias_b_rad_s: Array, dt_s: float) -> Array:
    """Rotation vector (rad, body) of window `index` with rates corrected by the bias.

    The cross products are written out: it runs once per window in the filter loop and at the
    output rate in the service, where np.cross would cost ~17 µs a call.
    """
    bx, by, bz = (float(v) * dt_s for v in bias_b_rad_s)
    # Plain floats (the same operations as on numpy scalars, at a fraction of their cost).
    ux, uy, uz = inc.u[index].tolist()
    vx, vy, vz = inc.v[index].tolist()
    M = inc.samples
    cu = (uy * bz - uz * by, uz * bx - ux * bz, ux * by - uy * bx)  # u × β
    cv = (vy * bz - vz * by, vz * bx - vx * bz, vx * by - vy * bx)  # v × β
    s, X, Y = inc.s[index].tolist(), inc.X[index].tolist(), inc.Y[index].tolist()
    return np.array((s[0] - M * bx + 0.5 * (X[0] + cu[0]) + (Y[0] + cv[0]) / 12.0,
                     s[1] - M * by + 0.5 * (X[1] + cu[1]) + (Y[1] + cv[1]) / 12.0,
                     s[2] - M * bz + 0.5 * (X[2] + cu[2]) + (Y[2] + cv[2]) / 12.0))


# [w]× row-major: entries 1, 2, 3, 5, 6, 7 are −w_z, w_y, w_z, −w_x, −w_y, w_x.
_CROSS_AT = np.array([1, 2, 3, 5, 6, 7])
_CROSS_OF = np.array([2, 1, 2, 0, 1, 0])
_CROSS_SIGN = np.array([-1.0, 1.0, 1.0, -1.0, -1.0, 1.0])


def window_rotation_affine(inc: WindowIncrements) -> tuple[Array, Array]:
    """The rotation vector of every window as an affine function of its bias: φ_w = a_w + B_w β
    with β = b·dt (rad), a (W, 3), B (W, 3, 3) — window_rotation written as a map, so a loop over
    windows whose bias changes from one to the next pays one 3×3 product per window.

    From φ = s − Mβ + ½(X + u×β) + (Y + v×β)/12:  a = s + X/2 + Y/12,  B = −M I + [u/2 + v/12]×.
    """
    a = inc.s + 0.5 * inc.X + inc.Y / 12.0
    w = 0.5 * inc.u + inc.v / 12.0
    nw = w.shape[0]
    B = np.empty((nw, 9))
    # [w]× off the diagonal in three array operations (a sign is a product with ±1: exact).
    B[:, _CROSS_AT] = w[:, _CROSS_OF] * _CROSS_SIGN
    B[:, ::4] = -float(inc.samples)
    return np.asarray(a, dtype=float), B.reshape(nw, 3, 3)


def all_window_rotations(inc: WindowIncrements, bias_b_rad_s: Array, dt_s: float) -> Array:
    """Rotation vectors (W, 3) for per-window biases (W, 3): the vectorised form of the above."""
    beta = np.asarray(bias_b_rad_s, dtype=float) * dt_s
    return np.asarray(
        inc.s - inc.samples * beta + 0.5 * (inc.X + _cross(inc.u, beta))
        + (inc.Y + _cross(inc.v, beta)) / 12.0,
        dtype=float,
    )


def propagate(q_nb: Array, rotation_vector_b: Array) -> Array:
    """q ⊗ exp(φ), renormalised."""
    q = np.asarray(q_nb, dtype=float)
    phi = np.asarray(rotation_vector_b, dtype=float)
    if q.shape == (4,) and phi.shape == (3,):
        return _propagate_one(q, phi)
    return quat.normalise(quat.multiply(q, quat.from_rotation_vector(phi)))


def _propagate_one(q_nb: Array, rotation_vector_b: Array) -> Array:
    """``propagate`` of one attitude in plain floats (the same formulas as the quaternion module's
    exp map, product and normalisation; run at the output rate, where numpy's per-call cost on
    4-vectors is most of the time)."""
    w, x, y, z = q_nb.tolist()
    px, py, pz = rotation_vector_b.tolist()
    angle = math.sqrt(px * px + py * py + pz * pz)
    k = 0.5 - angle * angle / 48.0 if angle < quat.SMALL_ANGLE_RAD else math.sin(0.5 * angle) / angle
    ew, ex, ey, ez = math.cos(0.5 * angle), k * px, k * py, k * pz
    rw = w * ew - x * ex - y * ey - z * ez
    rx = w * ex + x * ew + y * ez - z * ey
    ry = w * ey - x * ez + y * ew + z * ex
    rz = w * ez + x * ey - y * ex + z * ew
    n = math.sqrt(rw * rw + rx * rx + ry * ry + rz * rz)
    if rw < 0.0:
        n = -n  # non-negative scalar part, as quaternion.normalise
    return np.array((rw / n, rx / n, ry / n, rz / n))


def chain(q0_nb: Array, rotation_vectors_b: Array) -> Array:
    """Attitudes (W, 4) after each of W successive body rotations from q0."""
    out = np.empty((rotation_vectors_b.shape[0], 4))
    q = np.asarray(q0_nb, dtype=float)
    for i in range(rotation_vectors_b.shape[0]):
        q = propagate(q, rotation_vectors_b[i])
        out[i] = q
    return out


def integrate_rates(q0_nb: Array, omega_b_rad_s: Array, dt_s: float, samples_per_window: int) -> Array:
    """Attitude at each window end from uncorrected rates (the raw-gyro reference)."""
    inc = window_increments(omega_b_rad_s, dt_s, samples_per_window)
    return chain(q0_nb, all_window_rotations(inc, np.zeros((inc.s.shape[0], 3)), dt_s))


def gravity_alignment(specific_force_b_m_s2: Array) -> Array:
    """q_nb from the mean specific force at rest: roll and pitch from gravity, yaw 0.

    At rest f_b = −C_bn g_n, so f_b = −g (−sin θ, sin φ cos θ, cos φ cos θ).
    """
    f = np.mean(np.atleast_2d(np.asarray(specific_force_b_m_s2, dtype=float)), axis=0)
    roll = np.arctan2(-f[1], -f[2])
    pitch = np.arctan2(f[0], np.hypot(f[1], f[2]))
    return np.asarray(quat.from_euler(roll, pitch, 0.0), dtype=float)
