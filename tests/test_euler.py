"""Euler-angle covariance from the filter's NED small-rotation covariance."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.estimator import quaternion as quat
from companion.estimator.euler import euler_covariance, euler_covariance_one, euler_from_rotation_jacobian, wrap_pi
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


def test_the_scalar_form_matches() -> None:
    rng = np.random.default_rng(4)
    for _ in range(20):
        q = quat.from_euler(*rng.uniform([-1.5, -1.5, -3], [1.5, 1.5, 3]))
        L = rng.normal(size=(3, 3)) * 0.01
        P = L @ L.T
        w, x, y, z = (float(c) for c in q)
        np.testing.assert_allclose(euler_covariance_one((w, x, y, z), P), euler_covariance(q, P), rtol=1e-10,
                                   atol=1e-16)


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


def test_tracker_counts_realignments_and_jumps() -> None:
    from companion.config import load_config
    from companion.service.health import Health
    from companion.service.odometry import OdometryTracker
    from tests.conftest import ROOT

    cfg = load_config(ROOT / "config" / "default.yaml")
    tr = OdometryTracker()
    P = np.eye(3) * 1e-6
    rate = np.array([0.0, 0.0, 1.0])  # 1 rad/s of yaw
    q0 = quat.from_euler(0.0, 0.0, 0.0)
    c = tr.content(cfg, Health.RUNNING, 0, q0, rate, P, 1, 1.0)
    assert c.reset_counter == 0 and c.quality == 100
    # 25 ms at 1 rad/s turns 1.4 deg: explained by the rate, no jump.
    c = tr.content(cfg, Health.RUNNING, 25_000, quat.from_euler(0.0, 0.0, 0.025), rate, P, 1, 1.0)
    assert c.reset_counter == 0
    # 10 deg in 25 ms is not: a jump.
    c = tr.content(cfg, Health.RUNNING, 50_000, quat.from_euler(0.0, 0.0, 0.2), rate, P, 1, 1.0)
    assert c.reset_counter == 1
    # A re-alignment.
    c = tr.content(cfg, Health.DEGRADED, 75_000, quat.from_euler(0.0, 0.0, 0.225), rate, P, 2, 1.0)
    assert c.reset_counter == 2 and c.quality == 50  # degraded: at most 50
    # No attitude covariance (paper / off): unknown quality, the prior's growth.
    c = tr.content(cfg, Health.RUNNING, 100_000, quat.from_euler(0.0, 0.0, 0.25), rate, None, 2, 10.0)
    g = cfg.sensors.gyro
    assert c.quality == 0
    assert c.attitude_var_rpy_rad2[2] == pytest.approx(
        (g.bias_sigma_rad_s ** 2 + g.markov_sigma_rad_s ** 2) * 100 + g.noise_density_rad_s_rthz ** 2 * 10)
    f = tr.failed(125_000)
    assert f is not None and f.quality == -1 and f.q_nb == c.q_nb
