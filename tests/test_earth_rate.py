"""Earth rate removed from the inertial rates: strapdown, per-sample reference, alignment, config,
parameter, the GPS messages and the engine."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion import EARTH_RATE_RAD_S, STANDARD_GRAVITY_M_S2
from companion.config import Config, parse_navigation
from companion.errors import ConfigError
from companion.estimator import attitude as att
from companion.estimator import ekf, reference, startup
from companion.estimator import quaternion as quat
from companion.estimator.base import GyroNoise
from companion.estimator.earth import earth_rate_b, earth_rate_n
from companion.ingest.build import filter_settings, layout_model
from companion.ingest.engine import Engine
from companion.ingest.grid import GridBlock
from companion.mavlink import messages as mm
from companion.mavlink.dialect import companion as dialect
from companion.service.params import LATITUDE_NOT_GIVEN, ParamTable

LAT = 47.4


def test_earth_rate_in_ned_by_hand() -> None:
    assert earth_rate_n(None) is None
    np.testing.assert_allclose(earth_rate_n(0.0), [EARTH_RATE_RAD_S, 0.0, 0.0], atol=1e-20)
    np.testing.assert_allclose(earth_rate_n(90.0), [0.0, 0.0, -EARTH_RATE_RAD_S], atol=1e-20)
    np.testing.assert_allclose(earth_rate_n(-30.0), EARTH_RATE_RAD_S * np.array([math.sqrt(3) / 2, 0.0, 0.5]))
    with pytest.raises(ValueError, match="latitude"):
        earth_rate_n(90.5)
    # A still vehicle pointing east, level: the north component is along -y (left wing).
    q_east = quat.from_euler(0.0, 0.0, math.pi / 2)
    omega_n = earth_rate_n(LAT)
    assert omega_n is not None
    np.testing.assert_allclose(earth_rate_b(q_east, omega_n), [0.0, -omega_n[0], omega_n[2]], atol=1e-18)


def _no_information(params: ekf.EkfParams, nw: int) -> ekf.WindowInformation:
    """Windows without any array information: run_windows is then the strapdown alone."""
    k, p = params.model.rows, params.layout.params
    d = 3 + k + p
    return ekf.WindowInformation(np.zeros((nw, d, d)), np.zeros((nw, d)), np.zeros(nw), np.zeros(d),
                                 np.zeros((nw, k)), np.zeros((nw, 3)), np.zeros((nw, 3, 3)),
                                 np.broadcast_to(np.eye(k), (nw, k, k)).copy(), np.zeros((nw, k, p)))


@settings(max_examples=10, deadline=None)
@given(st.floats(-90, 90), st.lists(st.floats(-0.5, 0.5), min_size=3, max_size=3),
       st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3))
def test_strapdown_turn_per_window_equals_subtracting_earth_rate_at_every_sample(
        latitude: float, rate: list[float], euler: list[float]) -> None:
    """The window's NED turn −Ω T is exact: it matches integrating ω_ib − C_bn Ω sample by sample."""
    from companion.config import load_config
    from tests.conftest import ROOT

    cfg = load_config(ROOT / "config" / "default.yaml")
    cfg = replace(cfg, filter=replace(cfg.filter, sample_rate_hz=200.0))
    params = ekf.params_from_settings(layout_model(cfg), filter_settings(cfg))
    M, dt, nw = params.samples_per_window, params.dt_s, 40
    omega_n = earth_rate_n(latitude)
    assert omega_n is not None
    w_nb = np.array(rate)
    q0 = quat.from_euler(*euler)
    # Truth: constant body rate relative to NED; the gyro reads it plus the Earth rate in body axes.
    t = (np.arange(nw * M) + 0.5) * dt
    q_true = quat.multiply(q0, quat.from_rotation_vector(np.outer(t, w_nb)))
    gyro = w_nb + np.einsum("nji,j->ni", quat.to_dcm(q_true), omega_n)
    state = ekf.initial_state(params, q0, gyro_bias_sigma=1e-3, gyro_markov_sigma=1e-4, accel_bias_sigma=1e-2,
                              accel_markov_sigma=1e-3)
    inc = att.window_increments(gyro, dt, M)
    _, out = ekf.run_windows(params, state, _no_information(params, nw), inc, omega_n)
    q_end_true = quat.multiply(q0, quat.from_rotation_vector(w_nb * nw * M * dt))
    assert float(quat.error_angle_rad(q_end_true, out.q_nb[-1])) < 1e-8
    # Without the Earth rate the same data drift by about Ω T.
    _, plain = ekf.run_windows(params, state, _no_information(params, nw), inc)
    drift = float(quat.error_angle_rad(q_end_true, plain.q_nb[-1]))
    assert drift == pytest.approx(EARTH_RATE_RAD_S * nw * M * dt, rel=0.05)


def _still_array(cfg: Config, q_nb: np.ndarray, n: int) -> np.ndarray:
    f_b = quat.to_dcm(q_nb).T @ np.array([0.0, 0.0, -STANDARD_GRAVITY_M_S2])
    return np.tile(layout_model(cfg).axes_b @ f_b, (n, 1))


def test_per_sample_reference_keeps_a_still_attitude_with_the_latitude(default_cfg: Config) -> None:
    cfg = replace(default_cfg, filter=replace(default_cfg.filter, sample_rate_hz=100.0))
    model = layout_model(cfg)
    params = ekf.params_from_settings(model, filter_settings(cfg))
    q0 = quat.from_euler(0.1, -0.2, 2.0)
    omega_n = earth_rate_n(LAT)
    assert omega_n is not None
    n = 200  # 2 s
    gyro = np.tile(earth_rate_b(q0, omega_n), (n, 1))
    state = ekf.initial_state(params, q0, gyro_bias_sigma=1e-6, gyro_markov_sigma=1e-7, accel_bias_sigma=1e-2,
                              accel_markov_sigma=1e-3)
    g, a = cfg.sensors.gyro, cfg.sensors.accel
    kw = dict(sample_rate_hz=100.0, gyro_density=g.noise_density_rad_s_rthz, gyro_markov_sigma=1e-7,
              gyro_tau_s=g.markov_tau_s, accel_density=a.noise_density_m_s2_rthz,
              accel_markov_sigma=a.markov_sigma_m_s2, accel_tau_s=a.markov_tau_s)
    accel = _still_array(cfg, q0, n)
    with_lat = reference.run_per_sample(model, state, gyro, accel, None, earth_rate_n_rad_s=omega_n, **kw)
    without = reference.run_per_sample(model, state, gyro, accel, None, **kw)
    assert float(quat.error_angle_rad(q0, with_lat.q_nb[-1])) < 1e-7
    assert float(quat.error_angle_rad(q0, without.q_nb[-1])) == pytest.approx(EARTH_RATE_RAD_S * 2.0, rel=0.1)


def test_alignment_at_rest_takes_the_earth_rate_off_the_mean_gyro() -> None:
    noise = GyroNoise(8.7e-5, 8.7e-3, 8.7e-4, 100.0)
    q_ref = quat.from_euler(0.05, 0.02, 1.0)
    omega_n = earth_rate_n(LAT)
    assert omega_n is not None
    bias = np.array([1e-3, -2e-3, 5e-4])
    gyro = np.tile(bias + earth_rate_b(q_ref, omega_n), (400, 1))
    f_b = quat.to_dcm(q_ref).T @ np.array([0.0, 0.0, -STANDARD_GRAVITY_M_S2])
    with_lat = startup.align_at_rest(noise, 200.0, gyro, f_b, q_ref, omega_n)
    without = startup.align_at_rest(noise, 200.0, gyro, f_b, q_ref)
    assert with_lat.bias_seed is not None and without.bias_seed is not None
    np.testing.assert_allclose(with_lat.bias_seed, bias, atol=1e-15)
    assert float(np.linalg.norm(without.bias_seed - bias)) == pytest.approx(EARTH_RATE_RAD_S, rel=1e-9)


def test_navigation_latitude_in_the_config() -> None:
    assert parse_navigation(None).latitude_deg is None
    assert parse_navigation({"latitude_deg": -33.9}).latitude_deg == -33.9
    with pytest.raises(ConfigError, match=r"navigation\.latitude_deg: must be within"):
        parse_navigation({"latitude_deg": 95})
    with pytest.raises(ConfigError, match=r"navigation\.latitude_deg: must be a number"):
        parse_navigation({"latitude_deg": "north"})
    with pytest.raises(ConfigError, match=r"navigation\.longitude_deg: unknown key"):
        parse_navigation({"longitude_deg": 8.5})


def test_cmp_lat_parameter(default_cfg: Config) -> None:
    table = ParamTable(default_cfg)
    index = table.index_of("CMP_LAT")
    assert index is not None and table.value(index) == LATITUDE_NOT_GIVEN
    r = table.set("CMP_LAT", LAT)
    assert r is not None and r.accepted and table.cfg.navigation.latitude_deg == pytest.approx(LAT)
    assert filter_settings(table.cfg).latitude_deg == pytest.approx(LAT)
    r = table.set("CMP_LAT", LATITUDE_NOT_GIVEN)
    assert r is not None and r.accepted and table.cfg.navigation.latitude_deg is None
    r = table.set("CMP_LAT", -95.0)
    assert r is not None and not r.accepted and "out of range" in (r.message or "")


def _mav() -> dialect.MAVLink:
    mav = dialect.MAVLink(None, srcSystem=1, srcComponent=1)
    mav.robust_parsing = True
    return mav


def _wire(mav: dialect.MAVLink, msg: dialect.MAVLink_message) -> dialect.MAVLink_message:
    out = _mav().parse_char(msg.pack(mav))
    assert out is not None
    return out


def test_position_messages_decode_to_a_latitude() -> None:
    mav = _mav()
    fix = mm.decode(_wire(mav, mav.global_position_int_encode(1000, 474_000_000, 85_000_000, 0, 0, 0, 0, 0, 0)))
    assert isinstance(fix, mm.PositionFix) and fix.valid and fix.latitude_deg == pytest.approx(LAT)
    assert (fix.system_id, fix.component_id, fix.message) == (1, 1, "GLOBAL_POSITION_INT")
    nofix = mm.decode(_wire(mav, mav.global_position_int_encode(1000, 0, 0, 0, 0, 0, 0, 0, 0)))
    assert isinstance(nofix, mm.PositionFix) and not nofix.valid
    for fix_type, valid in ((dialect.GPS_FIX_TYPE_NO_FIX, False), (dialect.GPS_FIX_TYPE_3D_FIX, True)):
        raw = mm.decode(_wire(mav, mav.gps_raw_int_encode(0, fix_type, -339_000_000, 0, 0, 0, 0, 0, 0, 0)))
        assert isinstance(raw, mm.PositionFix) and raw.valid is valid and raw.latitude_deg == pytest.approx(-33.9)
    with pytest.raises(mm.MessageError, match="latitude"):
        mm.decode(_wire(mav, mav.gps_raw_int_encode(0, 3, 950_000_000, 0, 0, 0, 0, 0, 0, 0)))


def _still_blocks(cfg: Config, seconds: float) -> tuple[GridBlock, np.ndarray]:
    fs = cfg.filter.sample_rate_hz
    n = round(seconds * fs)
    q0 = quat.from_euler(0.0, 0.0, 0.0)
    rng = np.random.default_rng(4)
    gyro = 1e-5 * rng.standard_normal((n, 3))
    accel = _still_array(cfg, q0, n) + 1e-3 * rng.standard_normal((n, 6))
    t = np.round(np.arange(n) * 1e6 / fs).astype(np.int64)
    return GridBlock(t, gyro, accel, np.zeros(n, dtype=bool), False), t


def test_engine_says_once_that_the_latitude_is_missing_and_takes_a_gps_fix(default_cfg: Config) -> None:
    cfg = replace(default_cfg, filter=replace(default_cfg.filter, sample_rate_hz=500.0, align_s=0.5))
    block, t = _still_blocks(cfg, 2.0)
    eng = Engine(cfg)
    f_fc = np.tile([0.0, 0.0, -STANDARD_GRAVITY_M_S2], (t.size, 1))
    eng.feed([block], t, f_fc, [])
    assert eng.notices.count("no latitude: Earth rate not removed") == 1
    drv = eng.driver
    assert drv is not None and eng.latitude_deg is None
    eng.reset(keep_state=True)
    eng.feed([block._replace(t_us=block.t_us + 3_000_000)], t + 3_000_000, f_fc, [])
    assert eng.notices.count("no latitude: Earth rate not removed") == 1  # said once
    eng.set_fix_latitude(LAT)
    assert eng.latitude_deg == LAT and "latitude 47.4 from GPS: Earth rate removed" in eng.notices
    est = eng.driver.estimator if eng.driver is not None else None
    assert isinstance(est, ekf.EkfEstimator)
    np.testing.assert_allclose(est.earth_rate_n_rad_s, earth_rate_n(LAT))  # type: ignore[arg-type]
    eng.set_fix_latitude(LAT + 0.05)  # within the step: the filter is not touched
    assert eng.latitude_deg == LAT
    # A configured latitude is used without a fix, and a rebuilt filter keeps the fix.
    cfg_lat = replace(cfg, navigation=replace(cfg.navigation, latitude_deg=10.0))
    eng2 = Engine(cfg_lat)
    eng2.feed([block], t, f_fc, [])
    assert "no latitude: Earth rate not removed" not in eng2.notices
    est2 = eng2.driver.estimator if eng2.driver is not None else None
    assert isinstance(est2, ekf.EkfEstimator)
    np.testing.assert_allclose(est2.earth_rate_n_rad_s, earth_rate_n(10.0))  # type: ignore[arg-type]
    eng2.set_fix_latitude(LAT)
    eng2.reconfigure(cfg_lat)
    est3 = eng2.driver.estimator if eng2.driver is not None else None
    assert isinstance(est3, ekf.EkfEstimator)
    np.testing.assert_allclose(est3.earth_rate_n_rad_s, earth_rate_n(LAT))  # type: ignore[arg-type]


def test_the_pipeline_takes_the_flight_controllers_gps_latitude(default_cfg: Config) -> None:
    from companion.ingest.pipeline import IngestPipeline

    pipe = IngestPipeline(default_cfg)
    pipe.route(mm.PositionFix(LAT, False, "GPS_RAW_INT", 1, 1), 0.0)  # no fix yet
    pipe.route(mm.PositionFix(-10.0, True, "GLOBAL_POSITION_INT", 2, 1), 0.0)  # another vehicle
    pipe.advance()
    assert pipe.engine.latitude_deg is None
    mav = _mav()
    fix = mm.decode(_wire(mav, mm.encode_global_position_int(mav, 5_000_000, LAT, 8.5)))
    assert fix is not None
    pipe.route(fix, 0.1)
    pipe.advance()
    assert pipe.engine.latitude_deg == pytest.approx(LAT)


def test_paper_strapdown_removes_the_earth_rate_too(default_cfg: Config) -> None:
    from companion.estimator import paper
    from companion.estimator.geometry import radial_pairs

    fs, M, nw = 200.0, 10, 100  # 5 s
    r, n = default_cfg.array.positions_b_m, default_cfg.array.axes_b
    p = paper.make_params(radial_pairs(r, n), n, sample_rate_hz=fs, samples_per_window=M, gyro_density=8.7e-5,
                          gyro_markov_sigma=8.7e-4, gyro_tau_s=100.0, accel_density=9.8e-4, accel_bias_sigma=0.049,
                          accel_markov_sigma=0.0098, accel_tau_s=300.0, nominal_rate_rad_s=0.3)
    q0 = quat.from_euler(0.3, -0.1, -2.0)
    omega_n = earth_rate_n(LAT)
    assert omega_n is not None
    gyro = np.tile(earth_rate_b(q0, omega_n), (nw * M, 1))  # a still vehicle: the gyro reads the Earth rate
    inc = att.window_increments(gyro, 1 / fs, M)
    P = paper.initial_covariance(gyro_bias_sigma=0.0087, gyro_markov_sigma=8.7e-4, params=p)
    zeros = np.zeros((nw, 3))  # no disagreement between gyro and array: the state stays 0
    *_, with_lat = paper.run_windows(p, np.zeros(9), P, q0, zeros, inc, omega_n)
    *_, without = paper.run_windows(p, np.zeros(9), P, q0, zeros, inc)
    assert float(quat.error_angle_rad(q0, with_lat.q_nb[-1])) < 1e-10
    assert float(quat.error_angle_rad(q0, without.q_nb[-1])) == pytest.approx(EARTH_RATE_RAD_S * 5.0, rel=1e-3)
