# The compiled per-window loop (_kernels.c); see ekf.run_windows for its arguments' meaning.
from typing import Any

def run_windows(n: int, d: int, nw: int, eb: int, er: int, ge: int, phi_per_window: int, has_earth: int,
                *buffers: Any) -> None: ...
