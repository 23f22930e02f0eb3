from __future__ import annotations

import numpy as np

from companion.estimator import quaternion as quat
from companion.sim.scores import attitude_errors, nees


def test_alignment_removes_the_initial_offset_only() -> None:
    yaw_true = np.linspace(0.0, 1.0, 50)
    q_true = quat.from_euler(0.1, 0.2, yaw_true)
    # the estimate starts 30 deg off in heading and then drifts 5 deg more
    q_est = quat.from_euler(0.1, 0.2, yaw_true + np.deg2rad(30.0) + np.deg2rad(np.linspace(0, 5, 50)))
    err = attitude_errors(q_true, q_est, align_index=0)
    assert err.angle_deg[0] < 1e-9
    np.testing.assert_allclose(err.angle_deg[-1], 5.0, atol=1e-6)
    np.testing.assert_allclose(err.rpy_deg[-1], [0.0, 0.0, -5.0], atol=1e-6)


def test_heading_error_unwraps_past_180_deg() -> None:
    t = np.linspace(0, 1, 400)
    q_true = quat.from_euler(0 * t, 0 * t, 0 * t)
    q_est = quat.from_euler(0 * t, 0 * t, np.deg2rad(400.0) * t)  # drifts through 400 deg
    err = attitude_errors(q_true, q_est)
    np.testing.assert_allclose(err.rpy_deg[-1, 2], -400.0, atol=1e-6)
    assert err.angle_deg.max() <= 180.0 + 1e-9


def test_nees_hand_case() -> None:
    e = np.array([[1.0, 2.0]])
    P = np.array([[[1.0, 0.0], [0.0, 4.0]]])
    assert nees(e, P)[0] == 2.0
