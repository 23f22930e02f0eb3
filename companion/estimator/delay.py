"""Residual delay of the accelerometer array against the gyro (DESIGN §3 model, a time shift).

On the filter grid, the force-free combinations y = P a of the array obey

    y_j(t) = ω(t − δ)ᵀ S_j ω(t − δ) + c_j·ω̇(t − δ) + β_j

where ω is the true rate, β_j = (P b)_j the (slowly varying) accelerometer bias and δ the
delay of the array: a sample stamped t was taken at t − δ (δ > 0: the array's stamps are late,
e.g. a transport delay that the clock maps did not see).  The gyro reads ω_g = ω + b_g, so

    y_j − ω_gᵀ S_j ω_g = −2 (S_j ω_g)·b_g + const_j      (at the right shift of ω_g)

is linear in the unknown gyro bias b_g (shared by every row) and one constant per row.  Both
streams are first box-averaged over ``average_s`` (10 ms: the motion is below a few Hz, the
white noise of both sensors reaches the Nyquist frequency, and averaging both alike adds no
relative delay).  For each candidate shift of whole grid samples within ±max_delay, that
least-squares problem is solved and its residual sum of squares kept; the minimum is refined
with a parabola fitted to the costs around it (the cost is quadratic in δ over milliseconds, the
motion's time scale being seconds), whose curvature gives the 1σ (optimistic by the part the
gyro noise adds).  ω̇ (only for layouts where it leaks, c ≠ 0) is the centred difference of the
box-averaged gyro, which has no lag.

Accuracy (``paper`` profile, 30 s at 5 kHz, seed and misaligned layouts, 3 ms and −2 ms
delays): within 0.3 ms, 1σ 0.06–0.23 ms depending on how hard the drawn profile manoeuvres.
Pure: arrays in, a ``DelayEstimate`` out; about 0.5 s per 30 s of 5 kHz data.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from companion.estimator.geometry import ArrayModel

Array = NDArray[np.float64]

DEFAULT_MAX_DELAY_S = 5e-3
# Box-mean length (s): the motion is below a few Hz, the sensors' white noise reaches the Nyquist
# frequency; averaging both streams alike (no relative delay) keeps the signal and drops the noise.
DEFAULT_AVERAGE_S = 10e-3
_LEAK_NEGLIGIBLE_M = 1e-9  # |c| below this: ω̇ does not enter y (radial pairs)


@dataclass(frozen=True, slots=True)
class DelayEstimate:
    delay_s: float  # the array's samples are stamped this much later than they were taken
    std_s: float  # 1σ from the cost's curvature and the residual scatter
    at_limit: bool  # the minimum is at ±max_delay: the true delay may be outside the range
    shifts_s: Array  # candidate delays
    cost: Array  # residual sum of squares per candidate
    samples: int  # grid samples used per candidate


def estimate_delay(gyro_rad_s: Array, accel_m_s2: Array, model: ArrayModel, dt_s: float, *,
                   max_delay_s: float = DEFAULT_MAX_DELAY_S, average_s: float = DEFAULT_AVERAGE_S
                   ) -> DelayEstimate:
    """The constant delay of `accel_m_s2` (n, m) against `gyro_rad_s` (n, 3), both on one grid."""
    w = np.asarray(gyro_rad_s, dtype=float)
    a = np.asarray(accel_m_s2, dtype=float)
    n = w.shape[0]
    if w.shape != (n, 3) or a.shape[0] != n or a.shape[1] != model.P.shape[1]:
        raise ValueError(f"gyro (n, 3) and accel (n, {model.P.shape[1]}) on one grid, got {w.shape} and {a.shape}")
    if not (dt_s > 0 and max_delay_s >= 0 and average_s >= 0):
        raise ValueError("dt_s must be > 0, max_delay_s and average_s >= 0")
    L = math.ceil(max_delay_s / dt_s - 1e-9)
    M = max(1, round(average_s / dt_s))
    leaks = model.omega_dot_leak > _LEAK_NEGLIGIBLE_M
    n_c = (n - 2 * L) // M
    p = 3 + model.rows
    if n_c < 10 * p:
        raise ValueError(f"need at least {2 * L + 10 * p * M} samples, got {n}")
    # Box means over M samples (cumulative sums: every shift is just another offset into them).
    cs_w = np.concatenate((np.zeros((1, 3)), np.cumsum(w, axis=0)))
    cs_y = np.concatenate((np.zeros((1, model.rows)), np.cumsum(a @ model.P.T, axis=0)))
    starts = L + M * np.arange(n_c)
    y = (cs_y[starts + M] - cs_y[starts]) / M
    shifts = np.arange(-L, L + 1)
    cost = np.empty(shifts.size)
    for i, sh in enumerate(shifts):
        st = starts - sh
        wb = (cs_w[st + M] - cs_w[st]) / M
        wdot = np.gradient(wb, M * dt_s, axis=0) if leaks else None
        cost[i] = _cost(y, wb, wdot, model)
    best = int(np.argmin(cost))
    # A parabola through the costs within ±M/2 shifts of the minimum (the box means make the
    # cost smooth over that scale; the motion makes it quadratic over milliseconds).
    half = max(1, M // 2)
    lo_i, hi_i = max(0, best - half), min(shifts.size, best + half + 1)
    if hi_i - lo_i < 3:
        lo_i, hi_i = max(0, min(best - 1, shifts.size - 3)), min(shifts.size, max(best + 2, 3))
    x = shifts[lo_i:hi_i].astype(float)
    c2, c1, _ = np.polyfit(x, cost[lo_i:hi_i], 2)
    if c2 > 0:
        vertex = float(np.clip(-c1 / (2.0 * c2), -L, L))
        sigma2 = float(cost[best]) / max(n_c * model.rows - p, 1)
        # SSR(δ) ≈ SSR_min + c2·(δ − δ̂)² in samples: var(δ̂) = σ² / c2.
        std = math.sqrt(sigma2 / c2) * dt_s
    else:
        vertex, std = float(shifts[best]), math.inf
    at_limit = best in (0, shifts.size - 1) or abs(vertex) >= L
    return DelayEstimate(vertex * dt_s, std, at_limit, shifts.astype(float) * dt_s, cost, n_c * M)


def _cost(y: Array, w: Array, wdot: Array | None, model: ArrayModel) -> float:
    """Residual sum of squares of y − ωᵀSω − c·ω̇ against −2 Sω·b + const_j, solved for b, const."""
    k = model.rows
    Sw = np.einsum("jab,nb->jna", model.S, w)  # (k, N, 3)
    r = y.T - np.einsum("na,jna->jn", w, Sw)  # (k, N)
    if wdot is not None:
        r = r - model.c @ wdot.T
    G = -2.0 * Sw
    N = y.shape[0]
    # Normal equations of θ = [b (3), const (k)], built blockwise (rows j stacked).
    A = np.zeros((3 + k, 3 + k))
    rhs = np.zeros(3 + k)
    A[:3, :3] = np.einsum("jna,jnb->ab", G, G)
    g_sum = G.sum(axis=1)  # (k, 3)
    A[:3, 3:] = g_sum.T
    A[3:, :3] = g_sum
    A[3:, 3:] = N * np.eye(k)
    rhs[:3] = np.einsum("jna,jn->a", G, r)
    rhs[3:] = r.sum(axis=1)
    theta = np.linalg.solve(A, rhs)
    res = r + np.einsum("jna,a->jn", G, -theta[:3]) - theta[3:, None]
    return float(np.einsum("jn,jn->", res, res))
