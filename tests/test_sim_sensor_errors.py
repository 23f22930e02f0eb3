"""The truth sensors' new errors: gyro scale, cross-axis and g-sensitivity, Earth rate in the
readings, given per-channel scale and offset; and that none of them moves the other realisations."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from companion.config import ArrayConfig, GyroModel, SensorsConfig, parse_array, parse_gyro_model
from companion.errors import ConfigError
from companion.sim.run import play
from companion.sim.scenario import Scenario
from companion.sim.sensors import gyro_errors, simulate, simulate_gyro
from companion.sim.truth import make_truth
from tests.test_sim_sensors import (
    ACCEL,
    AXES_B,
    GYRO,
    NO_ACCEL_ERRORS,
    NO_GYRO_ERRORS,
    POSITIONS_B_M,
    literal_equation,
    rng,
)

REAL_GYRO = dataclasses.replace(GYRO, scale_factor_sigma=0.01, misalignment_sigma_rad=0.002,
                                g_sensitivity_sigma_rad_s_per_m_s2=1.78e-4)


def test_gyro_reads_scaled_cross_coupled_g_sensitive_inertial_rate() -> None:
    tr = make_truth("aggressive", 5.0, 200.0, rng(1), latitude_deg=30.0)
    K = np.array([[0.01, 0.002, -0.001], [0.0005, -0.02, 0.003], [-0.002, 0.001, 0.015]])
    G = np.arange(9.0).reshape(3, 3) * 1e-5
    gyro, _, _ = simulate_gyro(tr, NO_GYRO_ERRORS, rng(0), error_matrix=K, g_sensitivity=G)
    expected = tr.inertial_rate() @ (np.eye(3) + K).T + tr.f_b_m_s2 @ G.T
    np.testing.assert_allclose(gyro, expected, rtol=0, atol=1e-14)
    # Earth rate is in the reading: at rest the gyro reads |Ω| = 7.29e-5 rad/s
    still = make_truth("static", 2.0, 100.0, rng(1), latitude_deg=30.0)
    at_rest, _, _ = simulate_gyro(still, NO_GYRO_ERRORS, rng(0))
    np.testing.assert_allclose(np.linalg.norm(at_rest, axis=1), 7.292115e-5, rtol=1e-12)


def test_gyro_errors_are_drawn_with_their_sigmas() -> None:
    draws = [gyro_errors(REAL_GYRO, rng(s)) for s in range(400)]
    K = np.array([k for k, _ in draws])
    G = np.array([g for _, g in draws])
    diag = K[:, [0, 1, 2], [0, 1, 2]]
    off = K[:, ~np.eye(3, dtype=bool)]
    # 1200, 2400 and 3600 draws: the sample σ is within 10 % of the model's
    assert abs(diag.std() / 0.01 - 1) < 0.1
    assert abs(off.std() / 0.002 - 1) < 0.1
    assert abs(G.std() / 1.78e-4 - 1) < 0.1
    zero_k, zero_g = gyro_errors(GYRO, rng(0))
    assert not zero_k.any() and not zero_g.any()


def test_new_gyro_errors_leave_every_other_realisation_unchanged() -> None:
    tr = make_truth("paper", 10.0, 100.0, rng(23))
    ideal = simulate(tr, POSITIONS_B_M, AXES_B, GYRO, ACCEL, rng(7))
    real = simulate(tr, POSITIONS_B_M, AXES_B, REAL_GYRO, ACCEL, rng(7))
    st = real.sensor_truth
    assert np.abs(np.diag(st.gyro_error_matrix)).max() > 1e-3 and st.gyro_g_sensitivity.any()
    np.testing.assert_array_equal(ideal.accel_m_s2, real.accel_m_s2)
    np.testing.assert_array_equal(ideal.fc_accel_m_s2, real.fc_accel_m_s2)
    np.testing.assert_array_equal(ideal.sensor_truth.gyro_bias_rad_s, st.gyro_bias_rad_s)
    added = tr.omega_b_rad_s @ st.gyro_error_matrix.T + tr.f_b_m_s2 @ st.gyro_g_sensitivity.T
    np.testing.assert_allclose(real.gyro_rad_s - ideal.gyro_rad_s, added, rtol=0, atol=1e-13)


def test_given_channel_scale_and_offset_enter_as_modelled() -> None:
    tr = make_truth("aggressive", 5.0, 200.0, rng(2))
    scale = np.array([1.01, 0.99, 1.0, 1.002, 0.998, 1.0])
    bias = np.array([0.01, -0.02, 0.0, 0.03, 0.0, -0.01])
    m = simulate(tr, POSITIONS_B_M, AXES_B, NO_GYRO_ERRORS, NO_ACCEL_ERRORS, rng(0), scale=scale, bias_m_s2=bias)
    np.testing.assert_allclose(m.accel_m_s2, scale * literal_equation(tr, POSITIONS_B_M, AXES_B) + bias,
                               rtol=0, atol=1e-12)
    np.testing.assert_array_equal(m.sensor_truth.accel_gain, scale)
    # scale 1 and offset 0 are exactly the same readings as giving nothing
    plain = simulate(tr, POSITIONS_B_M, AXES_B, GYRO, ACCEL, rng(3))
    given = simulate(tr, POSITIONS_B_M, AXES_B, GYRO, ACCEL, rng(3), scale=np.ones(6), bias_m_s2=np.zeros(6))
    np.testing.assert_array_equal(plain.accel_m_s2, given.accel_m_s2)
    # with drawn scale errors as well, the gain is their product
    drawn = simulate(tr, POSITIONS_B_M, AXES_B, GYRO, ACCEL, rng(3), scale=scale)
    np.testing.assert_allclose(drawn.sensor_truth.accel_gain, (1 + drawn.sensor_truth.scale_factor) * scale,
                               rtol=1e-15)


def test_the_array_senses_inertial_rate() -> None:
    tr = make_truth("aggressive", 3.0, 200.0, rng(5), latitude_deg=47.4)
    m = simulate(tr, POSITIONS_B_M, AXES_B, NO_GYRO_ERRORS, NO_ACCEL_ERRORS, rng(0))
    w, wd = tr.inertial_rate(), tr.inertial_rate_dot()
    r = POSITIONS_B_M
    point = (tr.f_b_m_s2[:, None, :] + np.cross(w[:, None, :], np.cross(w[:, None, :], r[None]))
             + np.cross(wd[:, None, :], r[None]))
    np.testing.assert_allclose(m.accel_m_s2, np.einsum("kmi,mi->km", point, AXES_B), rtol=0, atol=1e-12)


def test_the_same_seed_is_the_same_vehicle_in_every_scenario() -> None:
    # The sensors draw from children spawned off the seed's generator, which the trajectory's own
    # draws do not move: a pose recording and a flight with one seed share the truth array and gyro.
    array = parse_array({"accelerometers": [
        {"name": n, "position_b_m": list(p), "axis_b": list(a)} for n, p, a in zip("ABCDEF", POSITIONS_B_M, AXES_B,
                                                                                  strict=True)]})
    sensors = SensorsConfig(REAL_GYRO, ACCEL)
    runs = [play(Scenario("s", profile, 8.0, 100.0, "flight", 0.0, None, None, sensors), array, sensors, 11)
            for profile in ("calibration_poses", "fixed_wing")]
    a, b = (meas.sensor_truth for _, meas in runs)
    for name in ("axes_true_b", "accel_gain", "accel_bias_const_m_s2", "gyro_error_matrix", "gyro_g_sensitivity",
                 "gyro_bias_const_rad_s"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


def test_config_keys_for_scale_offset_and_gyro_errors() -> None:
    base = {"name": "A", "position_b_m": [0, 1, 0], "axis_b": [0, 2, 0]}
    acc = parse_array({"accelerometers": [dict(base, scale=1.002, bias_m_s2=-0.03)]})
    assert isinstance(acc, ArrayConfig) and acc.scales.tolist() == [1.002] and acc.biases_m_s2.tolist() == [-0.03]
    assert parse_array({"accelerometers": [base]}).accelerometers[0].scale == 1.0
    for bad, match in (({"scale": 0}, r"\.scale: must be > 0"), ({"scale": 3.0}, r"\.scale: must be within"),
                       ({"bias_m_s2": math.nan}, r"\.bias_m_s2: must be finite"), ({"scale": "x"}, "number")):
        with pytest.raises(ConfigError, match=match):
            parse_array({"accelerometers": [dict(base, **bad)]})
    raw = {"noise_density_rad_s_rthz": 1e-4, "bias_sigma_rad_s": 0.01, "markov_sigma_rad_s": 0.001,
           "markov_tau_s": 100.0}
    g = parse_gyro_model(dict(raw, scale_factor_sigma=0.01, g_sensitivity_sigma_rad_s_per_m_s2=2e-4), "gyro")
    assert isinstance(g, GyroModel) and g.scale_factor_sigma == 0.01 and g.misalignment_sigma_rad == 0.0
    with pytest.raises(ConfigError, match=r"gyro\.misalignment_sigma_rad: must be >= 0"):
        parse_gyro_model(dict(raw, misalignment_sigma_rad=-1.0), "gyro")
