"""messages.py: unit conversions, attitude conversions, ACCEL_ARRAY layout, encoders, validation."""

from __future__ import annotations

import math
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from companion.errors import CompanionError
from companion.mavlink import messages as cm
from companion.mavlink.dialect import companion as dialect

G = 9.80665


def _through_wire(msg: Any, src: tuple[int, int] = (1, 1)) -> Any:
    """Pack with one MAVLink instance and parse with another, as on a real link."""
    tx = dialect.MAVLink(None, srcSystem=src[0], srcComponent=src[1])
    rx = dialect.MAVLink(None)
    parsed = rx.parse_buffer(msg.pack(tx))
    assert parsed is not None and len(parsed) == 1
    return parsed[0]


@pytest.fixture
def mav() -> Any:
    return dialect.MAVLink(None, srcSystem=1, srcComponent=191)


def _rotate(q: tuple[float, float, float, float], v: tuple[float, float, float]) -> tuple[float, ...]:
    """q ⊗ v ⊗ q* for a unit quaternion (scalar first)."""
    w, x, y, z = q
    r = [[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
         [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
         [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]]
    return tuple(sum(r[i][j] * v[j] for j in range(3)) for i in range(3))


# --------------------------------------------------------------------------------------------
# IMU messages


def test_raw_imu_units_are_mrad_s_and_mg(mav: Any) -> None:
    msg = _through_wire(mav.raw_imu_encode(123_456_789, 1000, -500, 2, 1000, -250, 7, 0, 0, 0, id=3),
                        src=(1, 1))
    sample = cm.decode(msg)
    assert isinstance(sample, cm.ImuSample)
    assert sample.t_us == 123_456_789
    assert (sample.system_id, sample.component_id, sample.imu_id) == (1, 1, 3)
    assert sample.message == "RAW_IMU"
    assert sample.omega_b_rad_s == pytest.approx((1.0, -0.25, 0.007))
    assert sample.accel_b_m_s2 == pytest.approx((G, -0.5 * G, 0.002 * G))


def test_scaled_imu_time_and_instances(mav: Any) -> None:
    base = (1234, -1000, 0, 1000, 100, -200, 300, 0, 0, 0)
    s1 = cm.decode(_through_wire(mav.scaled_imu_encode(*base)))
    s2 = cm.decode(_through_wire(mav.scaled_imu2_encode(*base)))
    s3 = cm.decode(_through_wire(mav.scaled_imu3_encode(*base)))
    for s in (s1, s2, s3):
        assert isinstance(s, cm.ImuSample)
        assert s.t_us == 1_234_000  # time_boot_ms → µs
        assert s.omega_b_rad_s == pytest.approx((0.1, -0.2, 0.3))
        assert s.accel_b_m_s2 == pytest.approx((-G, 0.0, G))
    assert isinstance(s1, cm.ImuSample) and isinstance(s2, cm.ImuSample) and isinstance(s3, cm.ImuSample)
    # SCALED_IMU has no `id` field in this common.xml: 0, not the class's message id (26).
    assert (s1.imu_id, s2.imu_id, s3.imu_id) == (0, 1, 2)
    assert (s1.message, s2.message, s3.message) == ("SCALED_IMU", "SCALED_IMU2", "SCALED_IMU3")


def test_highres_imu_is_si_already(mav: Any) -> None:
    msg = mav.highres_imu_encode(5_000_000, 0.1, -0.2, -9.8, 0.01, 0.02, -0.03, 0, 0, 0, 0, 0, 0, 0, 63, 4)
    sample = cm.decode(_through_wire(msg))
    assert isinstance(sample, cm.ImuSample)
    assert sample.t_us == 5_000_000 and sample.imu_id == 4
    assert sample.omega_b_rad_s == pytest.approx((0.01, 0.02, -0.03), rel=1e-6)
    assert sample.accel_b_m_s2 == pytest.approx((0.1, -0.2, -9.8), rel=1e-6)


def test_encode_highres_imu_flags_gyro_and_accel_only(mav: Any) -> None:
    msg = _through_wire(cm.encode_highres_imu(mav, 42, (0.1, 0.2, 0.3), (1.0, 2.0, 3.0), imu_id=9))
    assert msg.fields_updated == 0b111111
    assert all(math.isnan(getattr(msg, f)) for f in ("xmag", "ymag", "zmag", "abs_pressure", "temperature"))
    sample = cm.decode(msg)
    assert isinstance(sample, cm.ImuSample)
    assert (sample.t_us, sample.imu_id) == (42, 9)
    assert sample.omega_b_rad_s == pytest.approx((0.1, 0.2, 0.3), rel=1e-6)
    assert sample.accel_b_m_s2 == pytest.approx((1.0, 2.0, 3.0), rel=1e-6)


# --------------------------------------------------------------------------------------------
# Attitude


def test_euler_to_q_hand_values() -> None:
    h = math.sqrt(0.5)
    assert cm.euler_to_q_nb(0, 0, 0) == pytest.approx((1, 0, 0, 0))
    assert cm.euler_to_q_nb(0, 0, math.pi / 2) == pytest.approx((h, 0, 0, h))
    assert cm.euler_to_q_nb(math.pi / 2, 0, 0) == pytest.approx((h, h, 0, 0))
    assert cm.euler_to_q_nb(0, math.pi / 2, 0) == pytest.approx((h, 0, h, 0))
    # Yaw 90° east: body forward points east in NED; pitch up 90°: forward points up (-z).
    assert _rotate(cm.euler_to_q_nb(0, 0, math.pi / 2), (1, 0, 0)) == pytest.approx((0, 1, 0), abs=1e-12)
    assert _rotate(cm.euler_to_q_nb(0, math.pi / 2, 0), (1, 0, 0)) == pytest.approx((0, 0, -1), abs=1e-12)
    # Roll right 90°: body right wing points down.
    assert _rotate(cm.euler_to_q_nb(math.pi / 2, 0, 0), (0, 1, 0)) == pytest.approx((0, 0, 1), abs=1e-12)


@pytest.mark.parametrize("pitch", [math.pi / 2, -math.pi / 2])
@pytest.mark.parametrize(("roll", "yaw"), [(0.0, 0.7), (0.3, 0.0), (0.3, -2.9), (-3.0, 3.0)])
def test_gimbal_lock_keeps_the_rotation(roll: float, pitch: float, yaw: float) -> None:
    q = cm.euler_to_q_nb(roll, pitch, yaw)
    r2, p2, y2 = cm.q_nb_to_euler(q)
    assert (r2, p2) == (0.0, pitch)
    back = cm.euler_to_q_nb(r2, p2, y2)
    for v in ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)):
        assert _rotate(back, v) == pytest.approx(_rotate(q, v), abs=1e-9)


def _angle_diff(a: float, b: float) -> float:
    return abs(math.remainder(a - b, 2 * math.pi))


angles = st.floats(-math.pi, math.pi, allow_nan=False)
pitches = st.floats(-math.pi / 2 + 1e-3, math.pi / 2 - 1e-3, allow_nan=False)


@given(angles, pitches, angles)
def test_euler_q_euler_roundtrip(roll: float, pitch: float, yaw: float) -> None:
    q = cm.euler_to_q_nb(roll, pitch, yaw)
    assert math.fsum(c * c for c in q) == pytest.approx(1.0)
    r2, p2, y2 = cm.q_nb_to_euler(q)
    assert _angle_diff(r2, roll) < 1e-6
    assert abs(p2 - pitch) < 1e-6
    assert _angle_diff(y2, yaw) < 1e-6


unit_cube = st.floats(-1, 1, allow_nan=False)


quaternions = st.tuples(unit_cube, unit_cube, unit_cube, unit_cube).filter(
    lambda q: math.fsum(c * c for c in q) > 0.01)


@given(quaternions)
def test_q_euler_q_roundtrip(raw: tuple[float, float, float, float]) -> None:
    n = math.sqrt(math.fsum(c * c for c in raw))
    w, x, y, z = (c / n for c in raw)
    q = (w, x, y, z)
    back = cm.euler_to_q_nb(*cm.q_nb_to_euler(q))
    sign = 1.0 if sum(a * b for a, b in zip(q, back, strict=True)) >= 0 else -1.0
    # Near gimbal lock roll and yaw trade off; compare the rotations, not the angles.
    for v in ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0)):
        assert _rotate(back, v) == pytest.approx(_rotate(q, v), abs=1e-6)
    if abs(2 * (q[0] * q[2] - q[3] * q[1])) < 0.999:
        assert tuple(sign * c for c in back) == pytest.approx(q, abs=1e-6)


def test_attitude_decode_and_encode(mav: Any) -> None:
    roll, pitch, yaw = 0.3, -0.2, 2.5
    msg = _through_wire(mav.attitude_encode(61_000, roll, pitch, yaw, 0.1, 0.2, 0.3))
    att = cm.decode(msg)
    assert isinstance(att, cm.AttitudeSample)
    assert att.t_us == 61_000_000
    assert att.q_nb == pytest.approx(cm.euler_to_q_nb(roll, pitch, yaw), abs=1e-6)
    out = _through_wire(cm.encode_attitude(mav, 61_000_999, att.q_nb, (0.1, 0.2, 0.3)))
    assert out.time_boot_ms == 61_000
    assert (out.roll, out.pitch, out.yaw) == pytest.approx((roll, pitch, yaw), abs=1e-6)
    assert (out.rollspeed, out.pitchspeed, out.yawspeed) == pytest.approx((0.1, 0.2, 0.3), rel=1e-6)


def test_attitude_quaternion_ignores_repr_offset(mav: Any) -> None:
    h = math.sqrt(0.5)
    # A tailsitter in forward flight: the display offset must not leak into the attitude.
    msg = mav.attitude_quaternion_encode(1000, 2 * h, 0, 0, 2 * h, 0, 0, 0, [h, 0, h, 0])
    att = cm.decode(_through_wire(msg))
    assert isinstance(att, cm.AttitudeSample)
    assert att.t_us == 1_000_000
    assert att.q_nb == pytest.approx((h, 0, 0, h), abs=1e-6)  # normalised q1..q4


def test_encode_attitude_quaternion(mav: Any) -> None:
    q = cm.euler_to_q_nb(0.1, 0.2, -3.0)
    msg = _through_wire(cm.encode_attitude_quaternion(mav, 2**32 * 1000 + 5000, q, (1.0, -1.0, 0.5)))
    assert msg.time_boot_ms == 5  # uint32 ms wraps
    assert (msg.q1, msg.q2, msg.q3, msg.q4) == pytest.approx(q, abs=1e-6)
    assert list(msg.repr_offset_q) == [0.0, 0.0, 0.0, 0.0]  # "not supported"
    assert (msg.rollspeed, msg.pitchspeed, msg.yawspeed) == (1.0, -1.0, 0.5)


def test_invalid_quaternions_raise(mav: Any) -> None:
    zero = mav.attitude_quaternion_encode(0, 0, 0, 0, 0, 0, 0, 0)
    with pytest.raises(cm.MessageError):
        cm.decode(_through_wire(zero))
    with pytest.raises(cm.MessageError):
        cm.encode_attitude(mav, 0, (math.nan, 0, 0, 0), (0, 0, 0))


# --------------------------------------------------------------------------------------------
# ACCEL_ARRAY


def test_accel_array_is_sample_major(mav: Any) -> None:
    count, channels = 10, 6
    samples = [[100.0 * s + c for c in range(channels)] for s in range(count)]
    msg = _through_wire(cm.encode_accel_array(mav, 7_000_000, 200, samples), src=(1, 42))
    assert (msg.channels, msg.count, msg.sample_interval_us, msg.time_usec) == (6, 10, 200, 7_000_000)
    for s in range(count):
        for c in range(channels):
            assert msg.accel[s * channels + c] == 100.0 * s + c
    assert msg.accel[count * channels:] == [0.0] * (60 - count * channels)
    batch = cm.decode(msg)
    assert isinstance(batch, cm.AccelArrayBatch)
    assert batch.samples_m_s2 == tuple(tuple(row) for row in samples)
    assert (batch.count, batch.channels) == (10, 6)
    assert (batch.t_us, batch.sample_interval_us) == (7_000_000, 200)
    assert (batch.system_id, batch.component_id) == (1, 42)


def test_accel_array_full_capacity_and_single_channel(mav: Any) -> None:
    full = [[float(12 * s + c) for c in range(12)] for s in range(5)]
    batch = cm.decode(_through_wire(cm.encode_accel_array(mav, 0, 100, full)))
    assert isinstance(batch, cm.AccelArrayBatch)
    assert batch.samples_m_s2 == tuple(tuple(r) for r in full)
    one = [[float(s)] for s in range(60)]
    batch = cm.decode(_through_wire(cm.encode_accel_array(mav, 0, 100, one)))
    assert isinstance(batch, cm.AccelArrayBatch)
    assert batch.samples_m_s2 == tuple((float(s),) for s in range(60))


@pytest.mark.parametrize(("channels", "count"), [(0, 1), (13, 1), (6, 0), (6, 11), (12, 6)])
def test_bad_accel_array_raises_message_error(mav: Any, channels: int, count: int) -> None:
    msg = _through_wire(mav.accel_array_encode(0, 200, channels, count, [0.0] * 60))
    with pytest.raises(cm.MessageError) as info:
        cm.decode(msg)
    assert isinstance(info.value, CompanionError)
    assert "ACCEL_ARRAY" in str(info.value)


@pytest.mark.parametrize("samples", [[], [[]], [[0.0] * 13], [[0.0] * 6] * 11, [[0.0] * 3, [0.0] * 2]])
def test_encode_accel_array_validates(mav: Any, samples: list[list[float]]) -> None:
    with pytest.raises(cm.MessageError):
        cm.encode_accel_array(mav, 0, 200, samples)


def test_encode_accel_array_interval_range(mav: Any) -> None:
    with pytest.raises(cm.MessageError):
        cm.encode_accel_array(mav, 0, 70_000, [[0.0]])
    with pytest.raises(cm.MessageError):
        cm.encode_accel_array(mav, -1, 200, [[0.0]])


# --------------------------------------------------------------------------------------------
# Outputs


def test_drift_estimate_roundtrip(mav: Any) -> None:
    msg = cm.encode_drift_estimate(mav, 9_000_000, (1e-3, -2e-3, 3e-3), (1e-4, 1e-4, 2e-4),
                                   (0.01, 0.0, -0.01), 3.5, cm.METHOD_CODES["paper"],
                                   cm.HEALTH_CODES["degraded"])
    est = cm.decode(_through_wire(msg, src=(1, 191)))
    assert isinstance(est, cm.DriftEstimate)
    assert est.t_us == 9_000_000
    assert est.gyro_bias_rad_s == pytest.approx((1e-3, -2e-3, 3e-3), rel=1e-6)
    assert est.gyro_bias_std_rad_s == pytest.approx((1e-4, 1e-4, 2e-4), rel=1e-6)
    assert est.accel_bias_m_s2 == pytest.approx((0.01, 0.0, -0.01), rel=1e-6)
    assert (est.nis, est.method, est.health) == (3.5, 1, 2)
    with pytest.raises(cm.MessageError):
        cm.encode_drift_estimate(mav, 0, (0, 0, 0), (0, 0, 0), (0, 0, 0), 0.0, 3, 0)
    with pytest.raises(cm.MessageError):
        cm.encode_drift_estimate(mav, 0, (0, 0, 0), (0, 0, 0), (0, 0, 0), 0.0, 0, 4)
    with pytest.raises(cm.MessageError):
        cm.encode_drift_estimate(mav, 0, (0, 0), (0, 0, 0), (0, 0, 0), 0.0, 0, 0)


@pytest.mark.parametrize(("autopilot", "frame", "estimator"), [
    ("ardupilot", dialect.MAV_FRAME_LOCAL_FRD, dialect.MAV_ESTIMATOR_TYPE_UNKNOWN),
    ("px4", dialect.MAV_FRAME_LOCAL_NED, dialect.MAV_ESTIMATOR_TYPE_VISION)])
def test_odometry_presets_and_covariance(mav: Any, autopilot: str, frame: int, estimator: int) -> None:
    """Frames and fields of each preset (docs/design.md, "Autopilot integration (ODOMETRY)").
    ArduPilot @ 2a929aeaf47c: GCS_Common.cpp:4021–4025 (LOCAL_FRD / BODY_FRD only), :4031–4033
    (the variances at [15], [18], [20], read when [0] is not NaN).  PX4 @ a294e011ab1a:
    mavlink_receiver.cpp:1313–1346 (the pose frame only from a finite position, LOCAL_NED → NED),
    :1386–1390 (orientation variances from [15], [18], [20] unless NAIVE), :1486–1493 (VISION is
    published as visual odometry)."""
    q = cm.euler_to_q_nb(0.1, 0.0, 1.0)
    msg = _through_wire(cm.encode_odometry(mav, 77, q, (1e-4, 2e-4, 3e-4), quality=80, reset_counter=258,
                                           autopilot=autopilot))
    assert (msg.frame_id, msg.child_frame_id, msg.estimator_type) == (frame, dialect.MAV_FRAME_BODY_FRD, estimator)
    assert msg.time_usec == 77 and msg.quality == 80 and msg.reset_counter == 2
    assert (msg.x, msg.y, msg.z) == cm.ODOMETRY_PLACEHOLDER_POSITION_M
    assert all(math.isnan(v) for v in (msg.vx, msg.vy, msg.vz, msg.rollspeed, msg.pitchspeed, msg.yawspeed))
    cov = list(msg.pose_covariance)
    assert [cov[i] for i in (0, 6, 11)] == [cm.ODOMETRY_POSITION_VARIANCE_M2] * 3
    assert [cov[i] for i in (15, 18, 20)] == pytest.approx([1e-4, 2e-4, 3e-4], rel=1e-6)
    assert sum(1 for v in cov if v != 0.0) == 6  # only the diagonal
    assert math.isnan(msg.velocity_covariance[0])
    assert list(msg.q) == pytest.approx(q, abs=1e-6)
    with pytest.raises(cm.MessageError):
        cm.encode_odometry(mav, 0, q, (0, 0, 0), quality=101)
    with pytest.raises(cm.MessageError):
        cm.encode_odometry(mav, 0, q, (0, 0, math.nan), quality=1)
    with pytest.raises(cm.MessageError):
        cm.encode_odometry(mav, 0, q, (0, 0, 0), quality=1, autopilot="none")


@pytest.mark.parametrize(("health", "state"), [
    (0, dialect.MAV_STATE_ACTIVE), (1, dialect.MAV_STATE_CALIBRATING),
    (2, dialect.MAV_STATE_CRITICAL), (3, dialect.MAV_STATE_EMERGENCY)])
def test_heartbeat(mav: Any, health: int, state: int) -> None:
    msg = _through_wire(cm.encode_heartbeat(mav, health))
    assert (msg.type, msg.autopilot, msg.system_status) == (
        dialect.MAV_TYPE_ONBOARD_CONTROLLER, dialect.MAV_AUTOPILOT_INVALID, state)
    assert msg.mavlink_version == 3
    assert cm.decode(msg) is None  # not an input of ours


def test_statustext_truncates_to_50_bytes(mav: Any) -> None:
    msg = _through_wire(cm.encode_statustext(mav, dialect.MAV_SEVERITY_WARNING, "x" * 70))
    assert msg.severity == dialect.MAV_SEVERITY_WARNING
    assert msg.text == "x" * 50
    # A multi-byte character straddling byte 50 is dropped, not cut in half.
    utf = _through_wire(cm.encode_statustext(mav, 6, "a" * 49 + "é" + "b"))
    assert utf.text == "a" * 49
    with pytest.raises(cm.MessageError):
        cm.encode_statustext(mav, 8, "bad severity")


def test_sys_status(mav: Any) -> None:
    msg = _through_wire(cm.encode_sys_status(mav, gyro_ok=True, accel_ok=False, estimate_ok=True,
                                            load_fraction=0.257, drop_rate_fraction=0.01))
    gyro, accel, ahrs = (dialect.MAV_SYS_STATUS_SENSOR_3D_GYRO, dialect.MAV_SYS_STATUS_SENSOR_3D_ACCEL,
                         dialect.MAV_SYS_STATUS_AHRS)
    assert msg.onboard_control_sensors_present == gyro | accel | ahrs
    assert msg.onboard_control_sensors_health == gyro | ahrs
    assert (msg.load, msg.drop_rate_comm) == (257, 100)
    assert (msg.voltage_battery, msg.current_battery, msg.battery_remaining) == (65535, -1, -1)


def test_param_value(mav: Any) -> None:
    msg = _through_wire(cm.encode_param_value(mav, "CMP_GATE", 0.5, 3, 10))
    assert (msg.param_id, msg.param_value, msg.param_type) == ("CMP_GATE", 0.5, dialect.MAV_PARAM_TYPE_REAL32)
    assert (msg.param_index, msg.param_count) == (3, 10)
    with pytest.raises(cm.MessageError):
        cm.encode_param_value(mav, "X" * 17, 0.0, 0, 1)
    with pytest.raises(cm.MessageError):
        cm.encode_param_value(mav, "ÄÖ", 0.0, 0, 1)


def test_decode_ignores_unknown_and_bad_data() -> None:
    rx = dialect.MAVLink(None)
    rx.robust_parsing = True
    bad = rx.parse_char(b"\x01\x02\x03")
    assert bad is not None and bad.get_type() == "BAD_DATA"
    assert cm.decode(bad) is None
    tx = dialect.MAVLink(None, 1, 1)
    assert cm.decode(_through_wire(tx.system_time_encode(1, 2))) is None


# --------------------------------------------------------------------------------------------
# The per-tick outputs packed straight into their frames (pack_frame) are pymavlink's bytes.

_F32 = st.floats(width=32, allow_nan=True, allow_infinity=False)
_UNIT = st.tuples(*[st.floats(-1.0, 1.0)] * 4).filter(lambda q: sum(v * v for v in q) > 0.25)
_VEC = st.tuples(*[st.floats(-1e3, 1e3, width=32)] * 3)


def _fields_cases(t: int, q: tuple[float, ...], v: tuple[float, ...], w: tuple[float, ...], nis: float,
                  var: tuple[float, ...], quality: int, counter: int) -> list[cm.Fields]:
    n = math.sqrt(sum(c * c for c in q))
    qn = tuple(c / n for c in q)
    return [
        cm.attitude_fields(t, qn, v),
        cm.attitude_quaternion_fields(t, qn, v),
        cm.highres_imu_fields(t, v, w, counter % 256),
        cm.drift_estimate_fields(t, v, w, v, nis, cm.METHOD_CODES["ekf"], cm.HEALTH_CODES["ok"]),
        cm.odometry_fields(t, qn, var, quality, counter, "ardupilot"),
        cm.odometry_fields(t, qn, var, quality, counter, "px4"),
        # All zeros but the stamp: MAVLink 2 cuts the payload to its first non-zero bytes.
        cm.attitude_fields(0, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
    ]


@given(t=st.integers(0, 2**40), q=_UNIT, v=_VEC, w=_VEC, nis=_F32,
       var=st.tuples(*[st.floats(0.0, 10.0)] * 3), quality=st.integers(-1, 100), counter=st.integers(0, 1000),
       seq=st.integers(0, 255), system=st.integers(0, 255), component=st.integers(0, 255))
def test_pack_frame_makes_pymavlinks_bytes(t: int, q: tuple[float, ...], v: tuple[float, ...],
                                           w: tuple[float, ...], nis: float, var: tuple[float, ...], quality: int,
                                           counter: int, seq: int, system: int, component: int) -> None:
    for fields in _fields_cases(t, q, v, w, nis, var, quality, counter):
        tx = dialect.MAVLink(None, srcSystem=system, srcComponent=component)
        tx.seq = seq
        assert cm.pack_frame(fields, seq, system, component) == bytes(fields.message().pack(tx))


def test_fields_are_checked_as_the_encoders_check() -> None:
    with pytest.raises(cm.MessageError):
        cm.attitude_fields(0, (0.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    with pytest.raises(cm.MessageError):
        cm.highres_imu_fields(0, (0.0, 0.0), (0.0, 0.0, 0.0), 0)
    with pytest.raises(cm.MessageError):
        cm.odometry_fields(0, (1.0, 0.0, 0.0, 0.0), (0.1, 0.1, 0.1), 101)
    with pytest.raises(ValueError):
        cm.pack_frame(cm.Fields(dialect.MAVLink_statustext_message, (6, b"x", 0, 0)), 0, 1, 1)
