"""Writing an estimate to .npz (kept apart from the simulator so replays import only what they use)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from companion.errors import InputDataError
from companion.estimator.base import Windows

Array = NDArray[np.float64]


def write_estimate(path: str | Path, t_s: Array, win: Windows) -> None:
    """Write the estimate at each filter update: t_s, q_nb, rate_rad_s (corrected), bias_rad_s,
    bias_std_rad_s, nis, accel_bias_m_s2, gyro_error_matrix (K with ω_g = (I + K) ω + bias: the
    scale errors on its diagonal; 0 without the gyro error states)."""
    K = np.linalg.inv(win.rate_matrix) - np.eye(3) if win.rate_matrix.shape[0] else np.empty((0, 3, 3))
    try:
        np.savez(path, t_s=t_s, q_nb=win.q_nb, rate_rad_s=win.rate_end_rad_s,
                 bias_rad_s=win.gyro_bias_rad_s, bias_std_rad_s=win.gyro_bias_std_rad_s, nis=win.nis,
                 accel_bias_m_s2=win.accel_bias_m_s2, gyro_error_matrix=K)
    except OSError as exc:
        raise InputDataError(f"{path}: cannot write ({exc.strerror})") from None
