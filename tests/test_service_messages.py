"""The additions to companion.mavlink.messages the service and the simulator rely on."""

from __future__ import annotations

import numpy as np
import pytest

from companion.mavlink import messages as mm
from companion.mavlink.dialect import companion as dialect
from tests.test_service_params import wire

MAV = dialect.MAVLink(None, srcSystem=1, srcComponent=191)


def test_decode_stream_gives_the_accel_array_flat() -> None:
    samples = np.arange(42, dtype=float).reshape(7, 6).tolist()
    msg = wire(mm.encode_accel_array(MAV, 123, 200, samples), 1, 158)
    flat = mm.decode_stream(msg)
    batch = mm.decode(msg)
    assert isinstance(flat, mm.AccelArrayFlat) and isinstance(batch, mm.AccelArrayBatch)
    assert (flat.t_us, flat.sample_interval_us, flat.channels, flat.count) == (123, 200, 6, 7)
    assert (flat.system_id, flat.component_id) == (1, 158)
    assert flat.values_m_s2 == [v for row in batch.samples_m_s2 for v in row]
    imu = wire(mm.encode_highres_imu(MAV, 5, (1, 2, 3), (4, 5, 6), 0))
    assert mm.decode_stream(imu) == mm.decode(imu)


def test_decode_stream_validates_like_decode() -> None:
    msg = wire(MAV.accel_array_encode(0, 200, 13, 1, [0.0] * 60))
    with pytest.raises(mm.MessageError, match="channels"):
        mm.decode_stream(msg)


def test_control_messages_roundtrip() -> None:
    hb = mm.decode_control(wire(mm.encode_heartbeat(MAV, 2), 1, 191))
    assert hb == mm.Heartbeat(1, 191, dialect.MAV_TYPE_ONBOARD_CONTROLLER, dialect.MAV_AUTOPILOT_INVALID,
                              dialect.MAV_STATE_CRITICAL)
    st = mm.decode_control(wire(mm.encode_sys_status(MAV, gyro_ok=True, accel_ok=True, estimate_ok=False,
                                                     load_fraction=0.25, drop_rate_fraction=0.001,
                                                     errors_count=(7, 70000, 3, 0))))
    assert isinstance(st, mm.SysStatus)
    assert st.errors_count == (7, 65535, 3, 0)  # saturates at uint16
    assert st.load_fraction == 0.25 and st.drop_rate_fraction == pytest.approx(0.001)
    txt = mm.decode_control(wire(mm.encode_statustext(MAV, 4, "CMP: RUNNING")))
    assert isinstance(txt, mm.StatusText) and (txt.severity, txt.text) == (4, "CMP: RUNNING")
    pv = mm.decode_control(wire(mm.encode_param_value(MAV, "CMP_OUT_HZ", 25.0, 2, 23)))
    assert pv == mm.ParamValue(255, 190, "CMP_OUT_HZ", 25.0, 2, 23)
    req = mm.decode_control(wire(mm.encode_param_request_read(MAV, 1, 191, "CMP_ODOM")))
    assert req == mm.ParamRequestRead(255, 190, 1, 191, "CMP_ODOM", -1)
    ps = mm.decode_control(wire(mm.encode_param_set(MAV, 1, 191, "CMP_ODOM", 1.0)))
    assert ps == mm.ParamSet(255, 190, 1, 191, "CMP_ODOM", 1.0, dialect.MAV_PARAM_TYPE_REAL32)
    assert mm.decode_control(wire(mm.encode_param_request_list(MAV, 1, 0))) == mm.ParamRequestList(255, 190, 1, 0)
    assert mm.decode_control(wire(mm.encode_highres_imu(MAV, 5, (1, 2, 3), (4, 5, 6), 0))) is None


def test_names_sources_and_lengths() -> None:
    msg = wire(mm.encode_heartbeat(MAV, 0), 3, 7)
    assert mm.message_name(msg) == "HEARTBEAT" and mm.message_source(msg) == (3, 7)
    assert mm.wire_length(msg) == 12 + 9  # MAVLink 2 header + CRC, 9-byte payload


def test_param_encoders_refuse_bad_names() -> None:
    with pytest.raises(mm.MessageError):
        mm.encode_param_set(MAV, 1, 191, "X" * 17, 1.0)
    with pytest.raises(mm.MessageError):
        mm.encode_param_set(MAV, 1, 191, "", 1.0)
    with pytest.raises(mm.MessageError):
        mm.encode_sys_status(MAV, gyro_ok=True, accel_ok=True, estimate_ok=True, load_fraction=0.0,
                             errors_count=(1, 2))
