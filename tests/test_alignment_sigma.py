"""How well a start knows its attitude: the filter's attitude covariance and ODOMETRY start there.

Gravity gives roll and pitch to the accelerometer bias over g and no heading at all (yaw 0 is a
convention); the flight controller's attitude comes with the config's σ; a recording's q0 is
given.  A heading from gravity must never reach the autopilot as a trusted one."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from companion import STANDARD_GRAVITY_M_S2
from companion.config import Config, ConfigError, parse_navigation
from companion.estimator import quaternion as quat
from companion.estimator import startup
from companion.ingest.build import align_at_rest_cfg, start_driver
from companion.service.health import Health
from companion.service.odometry import OdometryTracker, quality_from_yaw_sigma

VISO_QUAL_MIN_GUIDE = 20  # the integration guide's ArduPilot setting (README)


def still_samples(cfg: Config, rng: np.random.Generator, n: int = 2000) -> tuple[np.ndarray, np.ndarray]:
    fs = cfg.filter.sample_rate_hz
    gyro = 0.003 + cfg.sensors.gyro.noise_density_rad_s_rthz * math.sqrt(fs) * rng.standard_normal((n, 3))
    f = np.array([0.4, -0.3, -9.79]) + 0.01 * rng.standard_normal((n, 3))
    return gyro, f


def test_gravity_alone_knows_the_tilt_to_the_accelerometer_bias_and_not_the_heading(default_cfg: Config) -> None:
    gyro, f = still_samples(default_cfg, np.random.default_rng(1))
    alignment = align_at_rest_cfg(default_cfg, gyro, f)
    assert alignment.attitude_sigma_rad is not None
    tilt = default_cfg.sensors.accel.bias_sigma_m_s2 / STANDARD_GRAVITY_M_S2  # 5 mg: 5 mrad
    np.testing.assert_allclose(alignment.attitude_sigma_rad, [tilt, tilt, math.pi / math.sqrt(3.0)])
    est = start_driver(default_cfg, alignment).estimator
    cov = est.attitude_cov
    assert cov is not None
    np.testing.assert_allclose(cov, np.diag(alignment.attitude_sigma_rad ** 2))
    # No cross-covariance with the other states at the start.
    a = est.params.layout.ATT  # type: ignore[attr-defined]
    P = est.state.P  # type: ignore[attr-defined]
    assert np.all(P[a, 3:] == 0.0)


def test_the_flight_controller_attitude_comes_with_the_configured_sigma(default_cfg: Config) -> None:
    gyro, f = still_samples(default_cfg, np.random.default_rng(2))
    nav = dataclasses.replace(default_cfg.navigation, reference_tilt_sigma_deg=0.2, reference_yaw_sigma_deg=4.0)
    cfg = dataclasses.replace(default_cfg, navigation=nav)
    q_fc = quat.from_euler(0.03, -0.02, 1.2)
    alignment = align_at_rest_cfg(cfg, gyro, f, q_fc)
    np.testing.assert_allclose(alignment.attitude_sigma_rad, np.radians([0.2, 0.2, 4.0]))
    # A replay's recorded start is given, whatever the config says of the autopilot.
    given = align_at_rest_cfg(cfg, gyro, f, q_fc, reference_sigma_rad=startup.given_attitude_sigma())
    np.testing.assert_allclose(given.attitude_sigma_rad, startup.GIVEN_ATTITUDE_SIGMA_RAD)
    assert startup.in_flight(q_fc).attitude_sigma_rad is not None


def test_odometry_from_a_gravity_start_is_below_the_autopilots_quality_floor(default_cfg: Config) -> None:
    """The heading from gravity is yaw 0 by convention: ODOMETRY carries its σ (π/√3, 104 deg),
    so its quality is 1, below the VISO_QUAL_MIN the integration guide sets (ArduPilot does not
    fuse it); aligned to the autopilot's attitude (3 deg) it is 33, above."""
    gyro, f = still_samples(default_cfg, np.random.default_rng(3))
    for q_ref, expect in ((None, 1), (quat.from_euler(0.0, 0.0, 0.5), quality_from_yaw_sigma(math.radians(3.0)))):
        drv = start_driver(default_cfg, align_at_rest_cfg(default_cfg, gyro, f, q_ref))
        cov = drv.estimator.attitude_cov
        c = OdometryTracker().content(default_cfg, Health.RUNNING, 0, drv.estimator.q_nb, np.zeros(3), cov, 1, 0.0)
        assert c.quality == expect
        assert (c.quality < VISO_QUAL_MIN_GUIDE) == (q_ref is None)
    # Methods without an attitude state: the bound starts at the start's variance.
    start_var = startup.gravity_attitude_sigma(0.05) ** 2
    c = OdometryTracker().content(default_cfg, Health.RUNNING, 0, quat.from_euler(0.0, 0.0, 0.0), np.zeros(3), None,
                                  1, 0.0, start_var)
    assert c.attitude_var_rpy_rad2[2] == pytest.approx(math.pi ** 2 / 3.0) and c.quality == 0


@pytest.mark.parametrize("value", [0.0, -1.0, 200.0, "x"])
def test_reference_sigmas_are_checked(value: object) -> None:
    with pytest.raises(ConfigError, match="reference_yaw_sigma_deg"):
        parse_navigation({"reference_yaw_sigma_deg": value})
