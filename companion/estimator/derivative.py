"""Zero-phase angular acceleration: slope of a centred least-squares line through the gyro.

A causal low-passed derivative lags the true ω̇ and that lag leaks into the measurement wherever
sensing axes are not exactly along their baselines (docs/design.md §4.8).  The centred slope over ±K samples
has no lag; the filter therefore runs K samples behind the newest sample.  A gyro bias is constant
over the window, so it does not change ω̇.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


def slope_kernel(half_width: int, dt_s: float) -> Array:
    """Weights w_j (j = −K..K) with slope = Σ w_j x_{k+j}: w_j = j / (dt Σ j²)."""
    j = np.arange(-half_width, half_width + 1, dtype=float)
    return np.asarray(j / (dt_s * np.sum(j * j)), dtype=float)


def slope_variance_factor(half_width: int, dt_s: float) -> float:
    """Var(slope) / Var(sample) for white noise: 1 / (dt² Σ j²)."""
    j = np.arange(-half_width, half_width + 1, dtype=float)
    return float(1.0 / (dt_s * dt_s * np.sum(j * j)))


def centred_slope(x: Array, half_width: int, dt_s: float) -> Array:
    """Slope at samples K … n−K−1 of x (n, d): returns (n − 2K, d)."""
    from scipy.signal import oaconvolve  # only layouts with an ω̇ leak need it

    kernel = slope_kernel(half_width, dt_s)
    # Convolution flips the kernel; correlate by flipping it back.
    return np.asarray(oaconvolve(np.asarray(x, dtype=float), kernel[::-1, None], mode="valid", axes=0),
                      dtype=float)
