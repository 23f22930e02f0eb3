"""When and how the estimated gyro scale and cross-axis errors are said (STATUSTEXT).

The filter's gyro error states (companion.estimator.ekf, docs/design.md §4.13) are reported in
two lines of at most 50 characters once every scale factor is known to `LEARNED_SIGMA`, and again
every `REPEAT_WINDOWS` filter windows after that (counted in windows, so a replay of a recording
says the same at the same place as the live run did).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from companion.estimator.base import GyroErrors

# A scale factor is "learned" once its 1σ is below 0.05 % (a fifth of a MEMS gyro's 0.25 %
# temperature drift over a flight, well inside the 1 % turn-on spread).
LEARNED_SIGMA = 5e-4
REPEAT_WINDOWS = 1200  # 60 s at 20 windows/s
# Until learned, the errors are looked at once every this many windows (1 s at 20 windows/s):
# reading them costs ~40 µs (an inverse and the covariance's diagonal, ~25 µs, after the state's
# bias view, which the filter step would otherwise compute on every window instead of the outputs).
CHECK_WINDOWS = 20


def texts(errors: GyroErrors) -> list[str]:
    """The two STATUSTEXT lines (without the "CMP: " prefix the service adds)."""
    K, std = errors
    scale = " ".join(f"{100.0 * v:+.2f}" for v in np.diag(K))
    off = ~np.eye(3, dtype=bool)
    worst = int(np.argmax(np.abs(K[off])))
    return [f"gyro scale {scale} % ±{100.0 * float(np.max(np.diag(std))):.2f}",
            f"gyro cross-axis max {1e3 * float(np.abs(K[off])[worst]):.1f} mrad "
            f"±{1e3 * float(np.max(std[off])):.1f}"]


class GyroErrorReporter:
    """Says the gyro errors when first learned (looked at every CHECK_WINDOWS windows), then every
    REPEAT_WINDOWS windows."""

    def __init__(self) -> None:
        self._next_window: int | None = None  # None: not yet learned
        self._next_check = 0  # until learned: the window count at which to look next

    def update(self, errors: Callable[[], GyroErrors | None], windows_total: int) -> list[str]:
        """`errors` is called only when the errors are to be looked at (None: not estimated)."""
        if self._next_window is None:
            if windows_total < self._next_check:
                return []
            self._next_check = windows_total + CHECK_WINDOWS
            found = errors()
            if found is None or float(np.max(np.diag(found.std))) >= LEARNED_SIGMA:
                return []
        elif windows_total < self._next_window:
            return []
        else:
            found = errors()
            if found is None:
                return []
        self._next_window = windows_total + REPEAT_WINDOWS
        return texts(found)
