"""Zero-phase angular acceleration: slope of a centred least-squares line through the gyro.

A causal low-passed derivative lags the true ω̇ and that lag leaks into the measurement wherever
sensing axes are not exactly along their baselines (docs/design.md §4.8).  The centred slope over ±K samples
has no lag; the filter therefore runs K samples behind the newest sample.  A gyro bias is constant
over the window, so it does not change ω̇.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from companion.estimator import kernels

Array = NDArray[np.float64]


def slope_kernel(half_width: int, dt_s: float) -> Array:
    """Weights w_j (j = −K..K) with slope = Σ w_j x_{k+j}: w_j = j / (dt Σ j²)."""
    j = np.arange(-half_width, half_width + 1, dtype=float)
    return np.asarray(j / (dt_s * np.sum(j * j)), dtype=float)


def slope_variance_factor(half_width: int, dt_s: float) -> float:
    """Var(slope) / Var(sample) for white noise: 1 / (dt² Σ j²)."""
    j = np.arange(-half_width, half_width + 1, dtype=float)
    return float(1.0 / (dt_s * dt_s * np.sum(j * j)))


# Output samples per block of the prefix sums, in half widths.  The sums grow with the block's
# length squared while the slope's own sum grows with K², so blocks a few K long, each referred to
# its own end-to-end line, keep the float64 rounding near 1e-13 of the slope's scale at any K.
_BLOCK_HALF_WIDTHS = 8
_MIN_BLOCK = 64


def centred_slope(x: Array, half_width: int, dt_s: float, *, compiled: bool | None = None) -> Array:
    """Slope at samples K … n−K−1 of x (n, d): returns (n − 2K, d).

    O(n) with prefix sums: Σ_j j·x_{k+j} = S1(k) − k·S0(k), S0 and S1 the windowed sums of x and
    of i·x.  The outputs are taken in blocks of a few K (all blocks at once, vectorised); each
    block's samples are referred to the straight line through its first and last sample, whose
    slope is exact and added back, so the cancellation S1 − k·S0 works only on what is left (the
    signal's curvature and noise) with block-local indices.
    """
    K = int(half_width)
    xa = np.asarray(x, dtype=float)
    if xa.ndim == 1:
        return centred_slope(xa[:, None], K, dt_s, compiled=compiled)[:, 0]
    n, d = xa.shape
    m = n - 2 * K
    if m <= 0:
        return np.empty((0, d))
    k_mod = kernels.choose(compiled)
    if k_mod is not None and K >= 1:
        # The same slope by a running sum restarted exactly every 64 outputs (_kernels.c).
        out = np.empty((m, d))
        k_mod.centred_slope(K, float(dt_s), d, np.ascontiguousarray(xa), out)
        return out
    j = np.arange(-K, K + 1, dtype=float)
    denom = dt_s * float(np.sum(j * j))
    B = min(max(_BLOCK_HALF_WIDTHS * K, _MIN_BLOCK), m)
    nb = -(-m // B)
    L = B + 2 * K  # samples each block needs
    if nb * B + 2 * K > n:  # pad the last block by repeating the final sample (its outputs are cut)
        xa = np.concatenate((xa, np.repeat(xa[-1:], nb * B + 2 * K - n, axis=0)))
    # Block b covers samples b·B … b·B + L − 1: a strided view, copied once when detrended.
    seg = np.lib.stride_tricks.sliding_window_view(xa, L, axis=0)[::B].transpose(0, 2, 1)  # (nb, L, d)
    i = np.arange(L, dtype=float)[:, None]
    first = seg[:, :1].copy()
    rise = seg[:, -1:] - first
    r = seg - first
    r -= rise * (i / (L - 1))
    c0 = np.cumsum(r, axis=1)
    r *= i
    c1 = np.cumsum(r, axis=1, out=r)
    w = 2 * K + 1
    # Sums over [k, k + 2K] for the block's outputs k = 0 … B−1: c[k + 2K] − c[k − 1].
    s0 = c0[:, w - 1:].copy()
    s0[:, 1:] -= c0[:, :L - w]
    s1 = c1[:, w - 1:].copy()
    s1[:, 1:] -= c1[:, :L - w]
    s0 *= i[:B] + K
    s1 -= s0
    s1 /= denom
    s1 += rise / ((L - 1) * dt_s)
    return np.asarray(s1.reshape(nb * B, d)[:m], dtype=float)
