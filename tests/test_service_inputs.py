"""Input selection: configured sources only, units of every gyro message, stock-hardware channels."""

from __future__ import annotations

from typing import Any

import numpy as np
import yaml

from companion.config import Config, parse_config
from companion.ingest.inputs import InputRouter
from companion.mavlink import messages as mm
from companion.mavlink.dialect import companion as dialect
from tests.test_service_live import DEFAULT_CONFIG
from tests.test_service_params import wire


def _cfg(**inputs: Any) -> Config:
    doc = yaml.safe_load(DEFAULT_CONFIG.read_text())
    doc["inputs"] = inputs
    return parse_config(doc)


def _route(router: InputRouter, msg: Any, system: int = 1, component: int = 1) -> None:
    item = mm.decode_stream(wire(msg, system, component))
    assert item is not None
    router.route(item, 1.0)


MAV = dialect.MAVLink(None)


def test_only_the_configured_gyro_is_taken(default_cfg: Config) -> None:
    r = InputRouter(default_cfg)  # HIGHRES_IMU id 0 from 1/1
    _route(r, mm.encode_highres_imu(MAV, 1000, (0.1, 0.2, 0.3), (0, 0, -9.8), 0))
    _route(r, mm.encode_highres_imu(MAV, 2000, (9, 9, 9), (0, 0, -9.8), 9), component=191)  # our output
    _route(r, mm.encode_highres_imu(MAV, 3000, (9, 9, 9), (0, 0, -9.8), 1))  # another IMU
    _route(r, mm.encode_highres_imu(MAV, 4000, (9, 9, 9), (0, 0, -9.8), 0), system=2)  # another vehicle
    out = r.collect()
    np.testing.assert_array_equal(out.gyro_t_us, [1000])
    np.testing.assert_allclose(out.gyro_rad_s, [[0.1, 0.2, 0.3]], rtol=1e-6)
    np.testing.assert_allclose(out.fc_accel_m_s2, [[0, 0, -9.8]], rtol=1e-6)
    assert r.collect().gyro_t_us.size == 0  # collected once


def test_raw_imu_and_scaled_imu_are_converted_to_si() -> None:
    r = InputRouter(_cfg(gyro={"message": "RAW_IMU"}))
    _route(r, MAV.raw_imu_encode(5000, 0, 0, -1000, 100, -200, 300, 0, 0, 0, 0, 0))
    out = r.collect()
    np.testing.assert_allclose(out.gyro_rad_s, [[0.1, -0.2, 0.3]])  # mrad/s
    np.testing.assert_allclose(out.fc_accel_m_s2, [[0, 0, -9.80665]])  # mG
    r2 = InputRouter(_cfg(gyro={"message": "SCALED_IMU2", "imu_id": 1}))
    _route(r2, MAV.scaled_imu2_encode(7, 0, 0, 1000, 10, 20, 30, 0, 0, 0, 0))
    out = r2.collect()
    np.testing.assert_array_equal(out.gyro_t_us, [7000])  # time_boot_ms
    np.testing.assert_allclose(out.gyro_rad_s, [[0.01, 0.02, 0.03]])


def test_accel_array_from_any_component_and_batches_expand_to_sample_times(default_cfg: Config) -> None:
    r = InputRouter(default_cfg)
    a = np.arange(60, dtype=float).reshape(10, 6)
    _route(r, mm.encode_accel_array(MAV, 2000, 200, a[:5].tolist()), component=158)
    _route(r, mm.encode_accel_array(MAV, 3000, 200, a[5:].tolist()), component=42)
    _route(r, mm.encode_accel_array(MAV, 9000, 200, a.tolist()), system=3)  # another vehicle: ignored
    out = r.collect()
    np.testing.assert_array_equal(out.accel_t_us, 2000 + 200 * np.arange(10))
    np.testing.assert_allclose(out.accel_m_s2, a)
    # Not consecutive: the general path.
    _route(r, mm.encode_accel_array(MAV, 5000, 200, a[:2].tolist()))
    _route(r, mm.encode_accel_array(MAV, 1000, 200, a[2:4].tolist()))
    np.testing.assert_array_equal(r.collect().accel_t_us, [5000, 5200, 1000, 1200])


def test_batches_that_do_not_fit_the_config_are_rejected(default_cfg: Config) -> None:
    r = InputRouter(default_cfg)
    _route(r, mm.encode_accel_array(MAV, 0, 200, [[1.0] * 5] * 4))  # 5 channels, config has 6
    _route(r, mm.encode_accel_array(MAV, 0, 250, [[1.0] * 6] * 4))  # 4 kHz, filter runs at 5 kHz
    assert r.collect().accel_t_us.size == 0
    assert r.counters.rejected_batches == 2
    assert "5 channels" in r.counters.rejected_reasons[0] and "250 us" in r.counters.rejected_reasons[1]


def test_flight_controller_attitude_is_picked_up(default_cfg: Config) -> None:
    r = InputRouter(default_cfg)
    _route(r, mm.encode_attitude(MAV, 1_000_000, (1.0, 0.0, 0.0, 0.0), (0, 0, 0)))
    _route(r, mm.encode_attitude_quaternion(MAV, 2_000_000, (1.0, 0.0, 0.0, 0.0), (0, 0, 0)), component=191)
    atts = r.collect().attitudes
    assert [a.t_us for a in atts] == [1_000_000]


def test_stock_hardware_channels_are_assembled_per_time_stamp() -> None:
    channels = [{"message": "HIGHRES_IMU", "imu_id": i + 1, "field": f} for i, f in
                enumerate(["yacc", "yacc", "xacc", "xacc", "zacc", "zacc"])]
    r = InputRouter(_cfg(accel={"message": "HIGHRES_IMU", "system_id": 1, "channels": channels}))
    for t in (0, 200):
        for i in range(6):
            acc = [0.0, 0.0, 0.0]
            acc[{"xacc": 0, "yacc": 1, "zacc": 2}[str(channels[i]["field"])]] = 10 * i + t / 200
            _route(r, mm.encode_highres_imu(MAV, t, (0, 0, 0), acc, i + 1), component=42)
    # Time 400 has only 3 channels so far: not complete.
    for i in range(3):
        _route(r, mm.encode_highres_imu(MAV, 400, (0, 0, 0), (0, 10 * i, 0), i + 1), component=42)
    out = r.collect()
    np.testing.assert_array_equal(out.accel_t_us, [0, 200])
    np.testing.assert_allclose(out.accel_m_s2[1], [1, 11, 21, 31, 41, 51])
    assert r.last_accel_s == 1.0
