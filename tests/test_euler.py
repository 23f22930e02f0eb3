"""Euler-angle covariance from the filter's NED small-rotation covariance."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.estimator import quaternion as quat
from companion.estimator.euler import euler_covariance, euler_from_rotation_jacobian, wrap_pi
from companion.service.odometry import quality_from_yaw_sigma


def test_jacobian_matches_finite_differences_of_a_ned_rotation() -> None:
    rng = np.random.default_rng(3)
    for _ in range(50):
        rpy = rng.uniform([-1.2, -1.2, -math.pi], [1.2, 1.2, math.pi])
        q = quat.from_euler(*rpy)
        J = euler_from_rotation_jacobian(q)
        h = 1e-6
        num = np.empty((3, 3))
        for k in range(3):
            d = np.zeros(3)
            d[k] = h
            plus = quat.to_euler(quat.multiply(quat.from_rotation_vector(d), q))
            minus = quat.to_euler(quat.multiply(quat.from_rotation_vector(-d), q))
            num[:, k] = wrap_pi(plus - minus) / (2 * h)
        np.testing.assert_allclose(J, num, atol=1e-6)


def test_level_attitude_keeps_the_axes_and_yaw_swaps_roll_and_pitch() -> None:
    P = np.diag([1e-4, 4e-4, 9e-4])
    np.testing.assert_allclose(euler_covariance(quat.from_euler(0.0, 0.0, 0.0), P), P, atol=1e-15)
    # Heading east: a north-axis rotation is a pitch error, an east-axis one a roll error.
    C = euler_covariance(quat.from_euler(0.0, 0.0, math.pi / 2), P)
    np.testing.assert_allclose(np.diag(C), [4e-4, 1e-4, 9e-4], atol=1e-15)
    # Pitched up 60 deg: yaw picks up tan θ of the horizontal errors.
    C = euler_covariance(quat.from_euler(0.0, math.radians(60), 0.0), P)
    assert C[2, 2] == pytest.approx(9e-4 + 3 * 1e-4)


def test_monte_carlo_yaw_variance_matches() -> None:
    rng = np.random.default_rng(5)
    q = quat.from_euler(0.4, -0.5, 2.0)
    L = np.array([[0.02, 0, 0], [0.005, 0.03, 0], [0.002, -0.004, 0.05]])
    P = L @ L.T
    d = rng.standard_normal((200_000, 3)) @ L.T
    err = wrap_pi(quat.to_euler(quat.multiply(quat.from_rotation_vector(d), q)) - quat.to_euler(q))
    np.testing.assert_allclose(np.cov(err.T), euler_covariance(q, P), rtol=0.03, atol=2e-6)


def test_quality_from_the_yaw_sigma() -> None:
    assert quality_from_yaw_sigma(math.radians(0.5)) == 100
    assert quality_from_yaw_sigma(math.radians(5.0)) == 20
    assert quality_from_yaw_sigma(math.radians(10.0)) == 10
    assert quality_from_yaw_sigma(math.radians(500.0)) == 1
    assert quality_from_yaw_sigma(math.inf) == 1
