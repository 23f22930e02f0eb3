"""The median of a 1-D array, exactly as ``np.median`` gives it, by one ``np.partition``.

``np.median`` imports ``numpy.ma`` on its first call (for its NaN check: 10-20 ms of the
service's start-up) and costs ~15 µs of wrapper per call; the clock maps take a few medians at
every fit.  For finite values this is the same number (the middle one, or the mean of the two
middle ones computed as numpy's mean computes it: their float64 sum from 0.0, halved); anything with a NaN
goes to ``np.median`` itself.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike


def median(values: ArrayLike) -> float:
    a: np.ndarray[Any, Any] = np.asarray(values)
    if a.ndim != 1:
        raise ValueError(f"median of a 1-D array, got shape {a.shape}")
    n = a.shape[0]
    if n == 0:
        return math.nan
    if a.dtype.kind == "f" and not bool(np.isfinite(a).all()):
        return float(np.median(a))
    # numpy's mean of the middle element(s): a sum that starts from 0.0 (so -0.0 comes out 0.0).
    k = n // 2
    if n % 2:
        return 0.0 + float(np.partition(a, k)[k])
    p = np.partition(a, (k - 1, k))
    return (0.0 + float(p[k - 1]) + float(p[k])) / 2.0
