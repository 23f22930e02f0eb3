"""Scores of an estimate against simulated truth: attitude error, bias error, NEES, NIS."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from companion.estimator import quaternion as quat

Array = NDArray[np.float64]


class AttitudeErrors(NamedTuple):
    angle_deg: Array  # (W,) angle of the rotation between estimate and truth
    rpy_deg: Array  # (W, 3) roll, pitch, yaw differences truth − estimate, unwrapped over time


def attitude_errors(q_true_nb: Array, q_est_nb: Array, align_index: int = 0) -> AttitudeErrors:
    """Errors after aligning the estimate to truth at `align_index` (end of initial alignment).

    The alignment rotation is applied in NED (q_c = q_true ⊗ q_est⁻¹ at the alignment instant), so
    an initial heading the estimator could not know does not count as error.  Per-axis errors are
    unwrapped in time so a drift through 180 deg keeps growing instead of folding back.
    """
    q_true = np.asarray(q_true_nb, dtype=float)
    q_est = np.asarray(q_est_nb, dtype=float)
    q_c = quat.multiply(q_true[align_index], quat.conjugate(q_est[align_index]))
    q_aligned = quat.multiply(q_c[None, :], q_est)
    angle = np.rad2deg(quat.error_angle_rad(q_true, q_aligned))
    d = quat.to_euler(q_true) - quat.to_euler(q_aligned)
    d = (d + np.pi) % (2 * np.pi) - np.pi
    rpy = np.rad2deg(np.unwrap(d, axis=0))
    return AttitudeErrors(np.asarray(angle, dtype=float), np.asarray(rpy, dtype=float))


def nees(error: Array, cov: Array) -> Array:
    """eᵀ P⁻¹ e per row: (W, d), (W, d, d) → (W,)."""
    e = np.asarray(error, dtype=float)
    sol = np.linalg.solve(np.asarray(cov, dtype=float), e[..., None])[..., 0]
    return np.asarray(np.sum(e * sol, axis=-1), dtype=float)
