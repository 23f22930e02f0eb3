"""When and how the estimated gyro scale and cross-axis errors are said (STATUSTEXT).

The filter's gyro error states (companion.estimator.ekf, docs/design.md §4.13) are reported in
two lines of at most 50 characters once every scale factor is known to `LEARNED_SIGMA`, and again
every `REPEAT_WINDOWS` filter windows after that (counted in windows, so a replay of a recording
says the same at the same place as the live run did).
"""

from __future__ import annotations

import numpy as np

from companion.estimator.base import GyroErrors

# A scale factor is "learned" once its 1σ is below 0.05 % (a fifth of a MEMS gyro's 0.25 %
# temperature drift over a flight, well inside the 1 % turn-on spread).
LEARNED_SIGMA = 5e-4
REPEAT_WINDOWS = 1200  # 60 s at 20 windows/s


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
    """Says the gyro errors when first learned, then every REPEAT_WINDOWS windows."""

    def __init__(self) -> None:
        self._next_window: int | None = None  # None: not yet learned

    def update(self, errors: GyroErrors | None, windows_total: int) -> list[str]:
        if errors is None:
            return []
        if self._next_window is None:
            if float(np.max(np.diag(errors.std))) >= LEARNED_SIGMA:
                return []
        elif windows_total < self._next_window:
            return []
        self._next_window = windows_total + REPEAT_WINDOWS
        return texts(errors)
