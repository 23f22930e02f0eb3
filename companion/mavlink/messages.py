"""The MAVLink boundary: pymavlink message objects ↔ frozen SI dataclasses.

This is the only module that reads or builds pymavlink message objects, and the only place where
MAVLink units (mG, mrad/s, ms, µs, Euler angles) are converted to and from SI.  Every vector is in
the body frame FRD and every quaternion is ``q_nb`` scalar first (see ``companion``).

Decoding: ``decode(msg)`` returns an ``ImuSample``, ``AccelArrayBatch``, ``AttitudeSample``,
``PositionFix`` or ``DriftEstimate``, or None for messages the companion does not use (and BAD_DATA).  A message of
a known type with impossible content raises ``MessageError``.  ``decode_control(msg)`` does the
same for the link-management messages (HEARTBEAT, SYS_STATUS, STATUSTEXT, the PARAM protocol
and TIMESYNC), which are not sensor inputs; ``message_name``/``message_source`` give any message's type and sender.

Encoding: ``encode_*(mav, ...)`` return the message object; send it with ``Link.send``.  ``mav``
is any ``MAVLink`` instance of our generated dialect (``Link.mav`` or ``dialect.MAVLink(None)``).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

from companion import STANDARD_GRAVITY_M_S2
from companion.errors import CompanionError
from companion.mavlink.dialect import companion as dialect
from companion.records import record

Vector3 = tuple[float, float, float]
Quaternion = tuple[float, float, float, float]

# 1 mG (milli standard gravity) in m/s², as used by RAW_IMU (ArduPilot) and SCALED_IMU*.
MG_TO_M_S2 = 0.001 * STANDARD_GRAVITY_M_S2
# 1 mrad/s in rad/s.
MRAD_S_TO_RAD_S = 0.001

ACCEL_ARRAY_MAX_CHANNELS = 12
ACCEL_ARRAY_CAPACITY = 60  # length of ACCEL_ARRAY.accel

METHOD_CODES = {"ekf": dialect.COMPANION_METHOD_EKF, "paper": dialect.COMPANION_METHOD_PAPER,
                "off": dialect.COMPANION_METHOD_OFF}
HEALTH_CODES = {"ok": dialect.COMPANION_HEALTH_OK, "aligning": dialect.COMPANION_HEALTH_ALIGNING,
                "degraded": dialect.COMPANION_HEALTH_DEGRADED, "failed": dialect.COMPANION_HEALTH_FAILED}
# HEARTBEAT.system_status for each COMPANION_HEALTH value.
HEALTH_TO_MAV_STATE = {
    dialect.COMPANION_HEALTH_OK: dialect.MAV_STATE_ACTIVE,
    dialect.COMPANION_HEALTH_ALIGNING: dialect.MAV_STATE_CALIBRATING,
    dialect.COMPANION_HEALTH_DEGRADED: dialect.MAV_STATE_CRITICAL,
    dialect.COMPANION_HEALTH_FAILED: dialect.MAV_STATE_EMERGENCY,
}

_HIGHRES_ACCEL_UPDATED = (
    dialect.HIGHRES_IMU_UPDATED_XACC | dialect.HIGHRES_IMU_UPDATED_YACC | dialect.HIGHRES_IMU_UPDATED_ZACC)
_HIGHRES_GYRO_ACCEL_UPDATED = (
    _HIGHRES_ACCEL_UPDATED | dialect.HIGHRES_IMU_UPDATED_XGYRO
    | dialect.HIGHRES_IMU_UPDATED_YGYRO | dialect.HIGHRES_IMU_UPDATED_ZGYRO)
# SCALED_IMU2/3 carry the instance in their name; the others in an `id` extension field.
_SCALED_IMU_INSTANCE = {"SCALED_IMU2": 1, "SCALED_IMU3": 2}
_UINT32_WRAP = 2**32


# Sensor times at or above this are refused: 2^53 µs is ~285 years, so no real clock gets there;
# below it every µs is exact in float64 (the clock maps fit in float64) and int64 sums of a time
# and a batch span stay exact.
TIME_LIMIT_US = 2**53


class MessageError(CompanionError):
    """A MAVLink message is malformed or a value cannot be encoded.

    ``reason`` is a short stable code for counting (``non_finite``, ``time_range``, ``shape``,
    ``encode``, ``malformed``); the text says which message and field.
    """

    def __init__(self, text: str, reason: str = "malformed") -> None:
        super().__init__(text)
        self.reason = reason


class MalformedCounter:
    """Counts MessageErrors by reason and keeps the first few texts (for STATUSTEXT / stats)."""

    def __init__(self, keep: int = 8) -> None:
        self.total = 0
        self.by_reason: dict[str, int] = {}
        self.first: list[str] = []
        self._keep = keep

    def add(self, exc: MessageError) -> None:
        self.total += 1
        self.by_reason[exc.reason] = self.by_reason.get(exc.reason, 0) + 1
        if len(self.first) < self._keep:
            self.first.append(str(exc))


# --------------------------------------------------------------------------------------------
# Decoded samples (SI units)


@record
class ImuSample:
    """One 3-axis gyro + accelerometer sample of a standard IMU message."""

    t_us: int  # sender's sensor time
    system_id: int
    component_id: int
    imu_id: int  # instance: HIGHRES_IMU/RAW_IMU `id`, SCALED_IMU2 → 1, SCALED_IMU3 → 2
    omega_b_rad_s: Vector3
    accel_b_m_s2: Vector3  # specific force (NaN when the sender did not measure it)
    message: str = "HIGHRES_IMU"  # source message type, for matching the configured input
    # False when the accelerometer fields are not a measurement (HIGHRES_IMU fields_updated
    # without the accel bits, or a non-finite value): they must not be used.
    accel_valid: bool = True


@record
class AccelArrayBatch:
    """One ACCEL_ARRAY: ``samples_m_s2[s][c]`` is channel c at ``t_us + s*sample_interval_us``."""

    t_us: int
    sample_interval_us: int
    system_id: int
    component_id: int
    samples_m_s2: tuple[tuple[float, ...], ...]  # shape (count, channels)

    @property
    def count(self) -> int:
        return len(self.samples_m_s2)

    @property
    def channels(self) -> int:
        return len(self.samples_m_s2[0])


@record
class AccelArrayFlat:
    """An ACCEL_ARRAY as one flat list (``decode_stream``): no tuple per sample, for hot loops.

    ``values_m_s2[s*channels + c]`` is channel c at ``t_us + s*sample_interval_us``.
    """

    t_us: int
    sample_interval_us: int
    system_id: int
    component_id: int
    channels: int
    count: int
    values_m_s2: list[float]  # channels*count values, sample-major


@record
class AttitudeSample:
    t_us: int
    q_nb: Quaternion  # unit, scalar first
    system_id: int = 0
    component_id: int = 0


@record
class PositionFix:
    """The latitude of a GLOBAL_POSITION_INT or GPS_RAW_INT (for the Earth rate, nothing else).

    ``valid`` is False for a GPS_RAW_INT without a 2D fix and for a GLOBAL_POSITION_INT at exactly
    0, 0 (what autopilots send before they have a position)."""

    latitude_deg: float
    valid: bool
    message: str
    system_id: int = 0
    component_id: int = 0


@record
class DriftEstimate:
    """A GYRO_DRIFT_ESTIMATE (what the companion publishes), decoded."""

    t_us: int
    system_id: int
    component_id: int
    gyro_bias_rad_s: Vector3
    gyro_bias_std_rad_s: Vector3
    accel_bias_m_s2: Vector3
    nis: float
    method: int  # COMPANION_METHOD
    health: int  # COMPANION_HEALTH


Decoded = ImuSample | AccelArrayBatch | AttitudeSample | PositionFix | DriftEstimate


@record
class Heartbeat:
    system_id: int
    component_id: int
    mav_type: int
    autopilot: int
    system_status: int  # MAV_STATE


@record
class SysStatus:
    system_id: int
    component_id: int
    load_fraction: float  # 0..1
    drop_rate_fraction: float  # 0..1
    errors_comm: int
    errors_count: tuple[int, int, int, int]  # errors_count1..4 (autopilot specific)
    sensors_health: int  # MAV_SYS_STATUS_SENSOR bitmask


@record
class StatusText:
    system_id: int
    component_id: int
    severity: int  # MAV_SEVERITY
    text: str


@record
class ParamValue:
    system_id: int
    component_id: int
    name: str
    value: float
    index: int
    count: int
    param_type: int = dialect.MAV_PARAM_TYPE_REAL32


@record
class ParamRequestList:
    system_id: int  # sender
    component_id: int
    target_system: int
    target_component: int


@record
class ParamRequestRead:
    system_id: int
    component_id: int
    target_system: int
    target_component: int
    name: str  # used when index is -1
    index: int


@record
class ParamSet:
    system_id: int
    component_id: int
    target_system: int
    target_component: int
    name: str
    value: float  # the REAL32 value as sent
    param_type: int  # MAV_PARAM_TYPE the sender claims
    signed: bool = False  # arrived with a valid MAVLink 2 signature


@record
class Timesync:
    """A TIMESYNC: a request (tc1 = 0, the sender's clock in ts1) or an answer (tc1 = the
    answerer's clock, ts1 = the request's mirrored); both fields int64 ns."""

    system_id: int
    component_id: int
    tc1_ns: int
    ts1_ns: int

    @property
    def is_request(self) -> bool:
        return self.tc1_ns == 0


Control = (Heartbeat | SysStatus | StatusText | ParamValue | ParamRequestList | ParamRequestRead | ParamSet
           | Timesync)


# --------------------------------------------------------------------------------------------
# Attitude conversions (ZYX Euler = yaw, pitch, roll applied in that order, NED → body)


def euler_to_q_nb(roll_rad: float, pitch_rad: float, yaw_rad: float) -> Quaternion:
    """q_nb = q_z(yaw) ⊗ q_y(pitch) ⊗ q_x(roll), scalar first."""
    cr, sr = math.cos(roll_rad / 2), math.sin(roll_rad / 2)
    cp, sp = math.cos(pitch_rad / 2), math.sin(pitch_rad / 2)
    cy, sy = math.cos(yaw_rad / 2), math.sin(yaw_rad / 2)
    return (cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy)


def q_nb_to_euler(q_nb: Sequence[float]) -> Vector3:
    """(roll, pitch, yaw) in rad of a unit q_nb; pitch in [-π/2, π/2], roll and yaw in [-π, π]."""
    w, x, y, z = q_nb
    # Clamp: rounding can push |sin(pitch)| a hair above 1 at ±90°.
    sin_pitch = max(-1.0, min(1.0, 2 * (w * y - z * x)))
    # atan2 keeps full precision near ±90° where asin loses half the digits.
    pitch = math.atan2(sin_pitch, math.sqrt(max(0.0, 1.0 - sin_pitch * sin_pitch)))
    roll_num, roll_den = 2 * (w * x + y * z), 1 - 2 * (x * x + y * y)
    yaw_num, yaw_den = 2 * (w * z + x * y), 1 - 2 * (y * y + z * z)
    if max(abs(roll_num), abs(roll_den), abs(yaw_num), abs(yaw_den)) < 1e-12:
        # Gimbal lock: only yaw ∓ roll is defined (both atan2 would read 0/0); put it all in
        # yaw.  At +90° yaw - roll = -2·atan2(x, w), at -90° yaw + roll = 2·atan2(x, w).
        yaw = math.remainder(-math.copysign(2.0, sin_pitch) * math.atan2(x, w), 2 * math.pi)
        return (0.0, math.copysign(math.pi / 2, sin_pitch), yaw)
    roll = math.atan2(roll_num, roll_den)
    yaw = math.atan2(yaw_num, yaw_den)
    return (roll, pitch, yaw)


def _unit_quaternion(q: Sequence[float], what: str) -> Quaternion:
    if len(q) != 4:
        raise MessageError(f"{what}: quaternion must have 4 elements, got {len(q)}", "shape")
    if not all(map(math.isfinite, q)):
        raise MessageError(f"{what}: quaternion not finite {tuple(q)}", "non_finite")
    norm = math.hypot(*q)  # no overflow for |components| near the float max
    if not math.isfinite(norm) or norm < 1e-6:
        raise MessageError(f"{what}: invalid quaternion {tuple(q)}", "non_finite")
    w, x, y, z = (float(c) / norm for c in q)
    return (w, x, y, z)


def _vector3(v: Sequence[float], what: str) -> Vector3:
    if len(v) != 3:
        raise MessageError(f"{what}: must have 3 elements, got {len(v)}")
    return (float(v[0]), float(v[1]), float(v[2]))


def _time_usec(t_us: int) -> int:
    t = int(t_us)
    if not 0 <= t < 2**64:
        raise MessageError(f"time must be a uint64 of µs, got {t_us}")
    return t


def _sensor_time_us(msg: Any, t_us: int) -> int:
    """A received sensor time (µs), refused when it is at or beyond TIME_LIMIT_US."""
    t = int(t_us)
    if not 0 <= t < TIME_LIMIT_US:
        raise MessageError(f"{msg.get_type()} from {msg.get_srcSystem()}/{msg.get_srcComponent()}: "
                           f"time {t} us out of range", "time_range")
    return t


def _finite(msg: Any, values: Sequence[float], what: str) -> None:
    if not all(map(math.isfinite, values)):
        raise MessageError(f"{msg.get_type()} from {msg.get_srcSystem()}/{msg.get_srcComponent()}: "
                           f"{what} not finite", "non_finite")


def _time_boot_ms(t_us: int) -> int:
    # time_boot_ms is uint32 ms and wraps after 49.7 days by definition.
    return (_time_usec(t_us) // 1000) % _UINT32_WRAP


# --------------------------------------------------------------------------------------------
# Decoding


# (message class, field name) → whether the class has that field: a generated message class's
# fields are fixed (its `fieldnames`), so it is looked up once per class, not per message.
_FIELD_OF_CLASS: dict[tuple[type, str], bool] = {}


def _has_field(msg: Any, name: str) -> bool:
    # Not getattr(): the message class has an `id` class attribute (the message id) that a
    # missing `id` extension field would silently fall back to.
    cls = type(msg)
    known = _FIELD_OF_CLASS.get((cls, name))
    if known is None:
        known = name in msg.get_fieldnames()
        if isinstance(msg, dialect.MAVLink_message):
            _FIELD_OF_CLASS[(cls, name)] = known
    return known


_NAN_VECTOR = (math.nan, math.nan, math.nan)  # an accelerometer that did not measure


def _measured_accel(accel: Vector3, flagged: bool) -> tuple[Vector3, bool]:
    """The accelerometer of an IMU message and whether it is a measurement: flagged as one and
    finite, else NaN (it must not be used)."""
    if flagged and all(map(math.isfinite, accel)):
        return accel, True
    return _NAN_VECTOR, False


def _imu(msg: Any, t_us: int, imu_id: int, gyro_scale: float, accel_scale: float,
         accel_valid: bool = True) -> ImuSample:
    gyro = (msg.xgyro * gyro_scale, msg.ygyro * gyro_scale, msg.zgyro * gyro_scale)
    _finite(msg, gyro, "gyro")
    accel, accel_valid = _measured_accel((msg.xacc * accel_scale, msg.yacc * accel_scale, msg.zacc * accel_scale),
                                         accel_valid)
    return ImuSample(
        t_us=_sensor_time_us(msg, t_us), system_id=msg.get_srcSystem(), component_id=msg.get_srcComponent(),
        imu_id=imu_id, omega_b_rad_s=gyro, accel_b_m_s2=accel, message=msg.get_type(), accel_valid=accel_valid)


def _decode_highres_imu(msg: Any) -> ImuSample:
    imu_id = int(msg.id) if _has_field(msg, "id") else 0
    # fields_updated says which fields are measurements; the others may be NaN or stale.  Only
    # the accelerometer needs it: the gyro is required, so NaN there refuses the message.
    accel_flagged = (int(msg.fields_updated) & _HIGHRES_ACCEL_UPDATED) == _HIGHRES_ACCEL_UPDATED
    return _imu(msg, int(msg.time_usec), imu_id, 1.0, 1.0, accel_flagged)


def _decode_raw_imu(msg: Any) -> ImuSample:
    imu_id = int(msg.id) if _has_field(msg, "id") else 0
    return _imu(msg, int(msg.time_usec), imu_id, MRAD_S_TO_RAD_S, MG_TO_M_S2)


def _decode_scaled_imu(msg: Any) -> ImuSample:
    name = msg.get_type()
    imu_id = _SCALED_IMU_INSTANCE[name] if name in _SCALED_IMU_INSTANCE else int(msg.id) if _has_field(msg, "id") else 0
    return _imu(msg, int(msg.time_boot_ms) * 1000, imu_id, MRAD_S_TO_RAD_S, MG_TO_M_S2)


def _accel_array_shape_ok(channels: int, count: int) -> bool:
    return 1 <= channels <= ACCEL_ARRAY_MAX_CHANNELS and count >= 1 and channels * count <= ACCEL_ARRAY_CAPACITY


def _accel_array_shape(msg: Any) -> tuple[int, int]:
    channels, count = int(msg.channels), int(msg.count)
    if not _accel_array_shape_ok(channels, count):
        where = f"ACCEL_ARRAY from {msg.get_srcSystem()}/{msg.get_srcComponent()}"
        if not 1 <= channels <= ACCEL_ARRAY_MAX_CHANNELS:
            raise MessageError(f"{where}: channels must be in 1..{ACCEL_ARRAY_MAX_CHANNELS}, got {channels}",
                               "shape")
        if count < 1:
            raise MessageError(f"{where}: count must be >= 1, got {count}", "shape")
        raise MessageError(
            f"{where}: channels*count must be <= {ACCEL_ARRAY_CAPACITY}, got {channels}*{count}", "shape")
    return channels, count


def _decode_accel_array_flat(msg: Any) -> AccelArrayFlat:
    channels, count = _accel_array_shape(msg)
    # Non-finite accelerations are kept: the aligner drops (and counts) them sample by sample.
    return AccelArrayFlat(_sensor_time_us(msg, msg.time_usec), int(msg.sample_interval_us), msg.get_srcSystem(),
                          msg.get_srcComponent(), channels, count, list(msg.accel[:channels * count]))


def _decode_accel_array(msg: Any) -> AccelArrayBatch:
    channels, count = _accel_array_shape(msg)
    flat = msg.accel
    samples = tuple(tuple(float(a) for a in flat[s * channels:(s + 1) * channels]) for s in range(count))
    return AccelArrayBatch(t_us=_sensor_time_us(msg, msg.time_usec), sample_interval_us=int(msg.sample_interval_us),
                           system_id=msg.get_srcSystem(), component_id=msg.get_srcComponent(),
                           samples_m_s2=samples)


def _decode_attitude(msg: Any) -> AttitudeSample:
    _finite(msg, (msg.roll, msg.pitch, msg.yaw), "angles")  # math.cos(inf) would raise
    q = euler_to_q_nb(msg.roll, msg.pitch, msg.yaw)
    return AttitudeSample(int(msg.time_boot_ms) * 1000, _unit_quaternion(q, "ATTITUDE"),
                          msg.get_srcSystem(), msg.get_srcComponent())


def _decode_attitude_quaternion(msg: Any) -> AttitudeSample:
    # q1..q4 is the vehicle attitude itself (w, x, y, z).  repr_offset_q is only a display
    # rotation (e.g. tailsitters in forward flight) and must not be applied to it.
    q = _unit_quaternion((msg.q1, msg.q2, msg.q3, msg.q4), "ATTITUDE_QUATERNION")
    return AttitudeSample(int(msg.time_boot_ms) * 1000, q, msg.get_srcSystem(), msg.get_srcComponent())


def _latitude_deg(msg: Any) -> float:
    lat = msg.lat
    if isinstance(lat, bool) or not isinstance(lat, int) or not -900_000_000 <= lat <= 900_000_000:
        raise MessageError(f"{msg.get_type()}: latitude {lat!r} degE7 outside ±90 deg")
    return lat * 1e-7


def _decode_global_position_int(msg: Any) -> PositionFix:
    lat = _latitude_deg(msg)
    return PositionFix(lat, not (msg.lat == 0 and msg.lon == 0), "GLOBAL_POSITION_INT",
                       msg.get_srcSystem(), msg.get_srcComponent())


def _decode_gps_raw_int(msg: Any) -> PositionFix:
    lat = _latitude_deg(msg)
    return PositionFix(lat, int(msg.fix_type) >= dialect.GPS_FIX_TYPE_2D_FIX, "GPS_RAW_INT",
                       msg.get_srcSystem(), msg.get_srcComponent())


def _decode_drift_estimate(msg: Any) -> DriftEstimate:
    return DriftEstimate(
        t_us=_sensor_time_us(msg, msg.time_usec), system_id=msg.get_srcSystem(), component_id=msg.get_srcComponent(),
        gyro_bias_rad_s=_vector3(msg.gyro_bias, "gyro_bias"),
        gyro_bias_std_rad_s=_vector3(msg.gyro_bias_std, "gyro_bias_std"),
        accel_bias_m_s2=_vector3(msg.accel_bias, "accel_bias"), nis=float(msg.nis),
        method=int(msg.method), health=int(msg.health))


_DECODERS: dict[str, Callable[[Any], Decoded]] = {
    "HIGHRES_IMU": _decode_highres_imu,
    "RAW_IMU": _decode_raw_imu,
    "SCALED_IMU": _decode_scaled_imu,
    "SCALED_IMU2": _decode_scaled_imu,
    "SCALED_IMU3": _decode_scaled_imu,
    "ACCEL_ARRAY": _decode_accel_array,
    "ATTITUDE": _decode_attitude,
    "ATTITUDE_QUATERNION": _decode_attitude_quaternion,
    "GLOBAL_POSITION_INT": _decode_global_position_int,
    "GPS_RAW_INT": _decode_gps_raw_int,
    "GYRO_DRIFT_ESTIMATE": _decode_drift_estimate,
}


def decode(msg: Any) -> Decoded | None:
    """The SI sample in a pymavlink message, or None for a type we do not use (BAD_DATA too)."""
    decoder = _DECODERS.get(msg.get_type())
    return None if decoder is None else decoder(msg)


_STREAM_DECODERS: dict[str, Callable[[Any], Decoded | AccelArrayFlat]] = {
    **_DECODERS, "ACCEL_ARRAY": _decode_accel_array_flat}


def decode_stream(msg: Any) -> Decoded | AccelArrayFlat | None:
    """``decode``, except that ACCEL_ARRAY comes back as ``AccelArrayFlat`` (the service's hot path);
    an ``Arrived`` (decoded by the link from its frame) gives its sample."""
    if type(msg) is Arrived:
        return msg.sample
    decoder = _STREAM_DECODERS.get(msg.get_type())
    return None if decoder is None else decoder(msg)


# --------------------------------------------------------------------------------------------
# The two high-rate streams straight from their frames


class Arrived(NamedTuple):
    """A HIGHRES_IMU or ACCEL_ARRAY the link decoded from its frame (``decode_frame``), with its
    arrival on the link's clock (µs).  ``decode_stream`` and ``arrival_us`` take it like a
    message; it is what ``decode_stream`` of the parsed message would give.  (A tuple: one is made
    per received datagram, and a frozen dataclass costs three times as much to build.)"""

    sample: ImuSample | AccelArrayFlat
    rx_us: int


_MAGIC_V2 = 0xFD
_HEADER_LEN_V2 = 10
_IMU_CLASS = dialect.MAVLink_highres_imu_message
_ARRAY_CLASS = dialect.MAVLink_accel_array_message
_IMU_UNPACK = _IMU_CLASS.unpacker
_ARRAY_UNPACK = _ARRAY_CLASS.unpacker
_IMU_EXTRA = bytes((_IMU_CLASS.crc_extra,))
_ARRAY_EXTRA = bytes((_ARRAY_CLASS.crc_extra,))
_ZEROS = bytes(max(_IMU_UNPACK.size, _ARRAY_UNPACK.size))
# Positions in the unpacked tuples (wire order: mavgen sorts the fields by type size).
_IMU_AT = {name: i for i, name in enumerate(_IMU_CLASS.ordered_fieldnames)}
_IMU_T, _IMU_FIELDS, _IMU_ID = _IMU_AT["time_usec"], _IMU_AT["fields_updated"], _IMU_AT["id"]
_IMU_GYRO = slice(_IMU_AT["xgyro"], _IMU_AT["zgyro"] + 1)
_IMU_ACCEL = slice(_IMU_AT["xacc"], _IMU_AT["zacc"] + 1)
assert _IMU_GYRO.stop - _IMU_GYRO.start == 3 and _IMU_ACCEL.stop - _IMU_ACCEL.start == 3
_ARRAY_ACCEL_AT = _ARRAY_CLASS.ordered_fieldnames.index("accel")
_ARRAY_AFTER = _ARRAY_ACCEL_AT + ACCEL_ARRAY_CAPACITY  # sample_interval_us, channels, count follow


_MCRF4XX = dialect.mcrf4xx  # fastcrc's CRC-16/MCRF4XX (the X.25 CRC of MAVLink), or None


def _crc(body: bytes, extra: bytes) -> int:
    """MAVLink's CRC of a frame's bytes after the magic, with the message's CRC_EXTRA."""
    if _MCRF4XX is not None:
        # Two calls into fastcrc, no CRC object: a third of the decode's time otherwise.
        return int(_MCRF4XX(extra, _MCRF4XX(body)))
    c = dialect.x25crc(body)  # the dialect's pure-Python CRC
    c.accumulate(extra)
    return int(c.crc)


def _crc_ok(frame: bytes, extra: bytes) -> bool:
    return _crc(frame[1:-2], extra) == frame[-2] | (frame[-1] << 8)


def _payload(frame: bytes, size: int) -> bytes:
    # MAVLink 2 drops a payload's trailing zeros; the receiver puts them back.
    p = frame[_HEADER_LEN_V2:-2]
    return p + _ZEROS[:size - len(p)] if len(p) < size else p


def decode_frame_py(frame: bytes) -> ImuSample | AccelArrayFlat | None:
    """``decode_stream`` of the message in `frame` without a pymavlink message object, for the
    two streams that make most of the traffic (HIGHRES_IMU, ACCEL_ARRAY): `frame` must be exactly
    one unsigned MAVLink 2 packet with a valid CRC (our dialect's CRC_EXTRA).  None for any other
    frame, and for content ``decode_stream`` refuses: the parser then takes it, so counts, BAD_DATA
    and MessageError are as they always are.  Same result as the parser's (``tests/test_frames``)."""
    n = len(frame)
    if n < _HEADER_LEN_V2 + 2 or frame[0] != _MAGIC_V2 or frame[2] or frame[1] + _HEADER_LEN_V2 + 2 != n:
        return None
    msg_id = frame[7] | (frame[8] << 8) | (frame[9] << 16)
    if msg_id == dialect.MAVLINK_MSG_ID_HIGHRES_IMU:
        if not _crc_ok(frame, _IMU_EXTRA):
            return None
        v = _IMU_UNPACK.unpack_from(_payload(frame, _IMU_UNPACK.size))
        t, gyro = v[_IMU_T], v[_IMU_GYRO]
        if t >= TIME_LIMIT_US or not all(map(math.isfinite, gyro)):
            return None
        accel, valid = _measured_accel(v[_IMU_ACCEL],
                                       (v[_IMU_FIELDS] & _HIGHRES_ACCEL_UPDATED) == _HIGHRES_ACCEL_UPDATED)
        return ImuSample(t, frame[5], frame[6], v[_IMU_ID], gyro, accel, "HIGHRES_IMU", valid)
    if msg_id == dialect.MAVLINK_MSG_ID_ACCEL_ARRAY:
        if not _crc_ok(frame, _ARRAY_EXTRA):
            return None
        v = _ARRAY_UNPACK.unpack_from(_payload(frame, _ARRAY_UNPACK.size))
        t, (interval, channels, count) = v[0], v[_ARRAY_AFTER:_ARRAY_AFTER + 3]
        if t >= TIME_LIMIT_US or not _accel_array_shape_ok(channels, count):
            return None
        return AccelArrayFlat(t, interval, frame[5], frame[6], channels, count,
                              list(v[_ARRAY_ACCEL_AT:_ARRAY_ACCEL_AT + channels * count]))
    return None


def _compiled_frame_decoder() -> Callable[[bytes], ImuSample | AccelArrayFlat | None] | None:
    """``decode_frame_py`` compiled (``_fastrx.c``), where the extension was built and the wire
    layouts it was written for are our dialect's; else None."""
    try:
        from companion.mavlink import _fastrx
    except ImportError:
        return None
    layouts = (_IMU_UNPACK.format, _IMU_CLASS.ordered_fieldnames[:7], _IMU_CLASS.ordered_fieldnames[-2:],
               _ARRAY_UNPACK.format, _ARRAY_CLASS.ordered_fieldnames, ACCEL_ARRAY_CAPACITY)
    if layouts != ("<QfffffffffffffHB", ["time_usec", "xacc", "yacc", "zacc", "xgyro", "ygyro", "zgyro"],
                   ["fields_updated", "id"], "<Q60fHBB",
                   ["time_usec", "accel", "sample_interval_us", "channels", "count"], 60):
        return None
    _fastrx.configure(ImuSample, AccelArrayFlat, "HIGHRES_IMU", _NAN_VECTOR, dialect.MAVLINK_MSG_ID_HIGHRES_IMU,
                      dialect.MAVLINK_MSG_ID_ACCEL_ARRAY, _IMU_CLASS.crc_extra, _ARRAY_CLASS.crc_extra,
                      TIME_LIMIT_US, ACCEL_ARRAY_MAX_CHANNELS, _HIGHRES_ACCEL_UPDATED)
    decoder: Callable[[bytes], ImuSample | AccelArrayFlat | None] = _fastrx.decode_frame
    return decoder


# The link's decoder: the compiled one where there is one (in process ~7x the Python one on
# HIGHRES_IMU, ~3x on ACCEL_ARRAY, whose 60 floats it still has to make).
decode_frame: Callable[[bytes], ImuSample | AccelArrayFlat | None] = _compiled_frame_decoder() or decode_frame_py


def message_name(msg: Any) -> str:
    """The message type name (``"HEARTBEAT"``, ``"ACCEL_ARRAY"``, ``"BAD_DATA"``, ...)."""
    name: str = msg.get_type()
    return name


def wire_length(msg: Any) -> int:
    """Bytes of the packet on the wire (header, payload, CRC, signature)."""
    return len(msg.get_msgbuf())


def message_source(msg: Any) -> tuple[int, int]:
    """(system id, component id) of the sender."""
    return int(msg.get_srcSystem()), int(msg.get_srcComponent())


def _text(value: Any) -> str:
    # pymavlink gives char[] fields as str with the NUL padding stripped (bytes on some paths).
    if isinstance(value, bytes | bytearray):
        return bytes(value).split(b"\0", 1)[0].decode("utf-8", errors="replace")
    return str(value).split("\0", 1)[0]


def _decode_heartbeat(msg: Any) -> Heartbeat:
    return Heartbeat(msg.get_srcSystem(), msg.get_srcComponent(), int(msg.type), int(msg.autopilot),
                     int(msg.system_status))


def _decode_sys_status(msg: Any) -> SysStatus:
    # load is in 0.1 %, drop_rate_comm in 0.01 %.
    return SysStatus(msg.get_srcSystem(), msg.get_srcComponent(), msg.load / 1000.0,
                     msg.drop_rate_comm / 10000.0, int(msg.errors_comm),
                     (int(msg.errors_count1), int(msg.errors_count2), int(msg.errors_count3),
                      int(msg.errors_count4)),
                     int(msg.onboard_control_sensors_health))


def _decode_statustext(msg: Any) -> StatusText:
    return StatusText(msg.get_srcSystem(), msg.get_srcComponent(), int(msg.severity), _text(msg.text))


def _decode_param_value(msg: Any) -> ParamValue:
    return ParamValue(msg.get_srcSystem(), msg.get_srcComponent(), _text(msg.param_id),
                      float(msg.param_value), int(msg.param_index), int(msg.param_count), int(msg.param_type))


def _decode_param_request_list(msg: Any) -> ParamRequestList:
    return ParamRequestList(msg.get_srcSystem(), msg.get_srcComponent(), int(msg.target_system),
                            int(msg.target_component))


def _decode_param_request_read(msg: Any) -> ParamRequestRead:
    return ParamRequestRead(msg.get_srcSystem(), msg.get_srcComponent(), int(msg.target_system),
                            int(msg.target_component), _text(msg.param_id), int(msg.param_index))


def _decode_param_set(msg: Any) -> ParamSet:
    return ParamSet(msg.get_srcSystem(), msg.get_srcComponent(), int(msg.target_system),
                    int(msg.target_component), _text(msg.param_id), float(msg.param_value),
                    int(msg.param_type), bool(msg.get_signed()))


def _decode_timesync(msg: Any) -> Timesync:
    return Timesync(msg.get_srcSystem(), msg.get_srcComponent(), int(msg.tc1), int(msg.ts1))


_CONTROL_DECODERS: dict[str, Callable[[Any], Control]] = {
    "HEARTBEAT": _decode_heartbeat,
    "SYS_STATUS": _decode_sys_status,
    "STATUSTEXT": _decode_statustext,
    "PARAM_VALUE": _decode_param_value,
    "PARAM_REQUEST_LIST": _decode_param_request_list,
    "PARAM_REQUEST_READ": _decode_param_request_read,
    "PARAM_SET": _decode_param_set,
    "TIMESYNC": _decode_timesync,
}


def decode_control(msg: Any) -> Control | None:
    """The link-management content of a message (heartbeat, status, PARAM protocol), else None."""
    decoder = _CONTROL_DECODERS.get(msg.get_type())
    return None if decoder is None else decoder(msg)


# --------------------------------------------------------------------------------------------
# Encoding (each returns the message object; Link.send packs it).  The outputs sent on every
# tick also come as ``Fields`` (``*_fields``), which ``Link.send_fields`` packs straight into a
# frame (``pack_frame``): pymavlink's message object and its pack cost ~20 µs a message, at ~190
# messages a second.


@record
class Fields:
    """A message of our dialect as its generated class and its field values in the class's
    argument order (arrays as sequences), checked as ``encode_*`` checks them."""

    cls: type
    values: tuple[Any, ...]

    def message(self) -> Any:
        """The pymavlink message object (what ``mav.<name>_encode`` returns)."""
        return self.cls(*self.values)


_HEADER_V2 = struct.Struct("<BBBBBBBHB")  # magic, len, incompat, compat, seq, sys, comp, msgid (24 bit)


@record
class _Layout:
    payload: struct.Struct
    msg_id: int
    crc_extra: bytes
    plan: tuple[tuple[int, int], ...]  # wire order: (argument index, array length or 0)


_LAYOUTS: dict[type, _Layout] = {}


def _layout(cls: type) -> _Layout:
    """How a generated class packs: its struct, and its arguments in wire order (mavgen sorts the
    fields by type size, extensions last), from the class's own tables."""
    layout = _LAYOUTS.get(cls)
    if layout is None:
        names: list[str] = list(cls.fieldnames)  # type: ignore[attr-defined]
        ordered: list[str] = list(cls.ordered_fieldnames)  # type: ignore[attr-defined]
        if any("char" in t for t in cls.fieldtypes):  # type: ignore[attr-defined]
            raise ValueError(f"{cls.__name__}: text fields are packed by pymavlink only")
        lengths: list[int] = list(cls.array_lengths)  # type: ignore[attr-defined]
        plan = tuple((names.index(name), int(n)) for name, n in zip(ordered, lengths, strict=True))
        layout = _Layout(cls.unpacker, int(cls.id), bytes((cls.crc_extra,)), plan)  # type: ignore[attr-defined]
        _LAYOUTS[cls] = layout
    return layout


def pack_frame(fields: Fields, seq: int, system_id: int, component_id: int) -> bytes:
    """The unsigned MAVLink 2 frame pymavlink's ``pack`` makes of ``fields.message()`` (the same
    bytes: ``tests/test_messages.py``), without the message object."""
    layout = _layout(fields.cls)
    values = fields.values
    flat: list[Any] = []
    for i, n in layout.plan:
        if n:
            flat.extend(values[i][:n])
        else:
            flat.append(values[i])
    payload = layout.payload.pack(*flat)
    # MAVLink 2 drops the payload's trailing zeros (pymavlink keeps at least one byte).
    payload = payload.rstrip(b"\0") or payload[:1]
    msg_id = layout.msg_id
    header = _HEADER_V2.pack(0xFD, len(payload), 0, 0, seq, system_id, component_id, msg_id & 0xFFFF, msg_id >> 16)
    return header + payload + struct.pack("<H", _crc(header[1:] + payload, layout.crc_extra))


def attitude_quaternion_fields(t_us: int, q_nb: Sequence[float], omega_b_rad_s: Sequence[float]) -> Fields:
    w, x, y, z = _unit_quaternion(q_nb, "q_nb")
    p, q, r = _vector3(omega_b_rad_s, "omega_b_rad_s")
    # repr_offset_q all zero = "not supported": there is no display offset to report.
    return Fields(dialect.MAVLink_attitude_quaternion_message,
                  (_time_boot_ms(t_us), w, x, y, z, p, q, r, (0.0, 0.0, 0.0, 0.0)))


def encode_attitude_quaternion(mav: Any, t_us: int, q_nb: Sequence[float],
                               omega_b_rad_s: Sequence[float]) -> Any:
    return attitude_quaternion_fields(t_us, q_nb, omega_b_rad_s).message()


def encode_global_position_int(mav: Any, t_us: int, latitude_deg: float, longitude_deg: float = 0.0) -> Any:
    """GLOBAL_POSITION_INT with a position only (altitudes, velocities and heading 0 / unknown)."""
    return mav.global_position_int_encode(_time_boot_ms(t_us), round(latitude_deg * 1e7), round(longitude_deg * 1e7),
                                          0, 0, 0, 0, 0, 65535)


def attitude_fields(t_us: int, q_nb: Sequence[float], omega_b_rad_s: Sequence[float]) -> Fields:
    roll, pitch, yaw = q_nb_to_euler(_unit_quaternion(q_nb, "q_nb"))
    p, q, r = _vector3(omega_b_rad_s, "omega_b_rad_s")
    return Fields(dialect.MAVLink_attitude_message, (_time_boot_ms(t_us), roll, pitch, yaw, p, q, r))


def encode_attitude(mav: Any, t_us: int, q_nb: Sequence[float], omega_b_rad_s: Sequence[float]) -> Any:
    return attitude_fields(t_us, q_nb, omega_b_rad_s).message()


def highres_imu_fields(t_us: int, omega_b_rad_s: Sequence[float], accel_b_m_s2: Sequence[float],
                       imu_id: int) -> Fields:
    """HIGHRES_IMU with gyro and accel only: the other fields are NaN and flagged not updated."""
    gx, gy, gz = _vector3(omega_b_rad_s, "omega_b_rad_s")
    ax, ay, az = _vector3(accel_b_m_s2, "accel_b_m_s2")
    if not 0 <= imu_id <= 255:
        raise MessageError(f"imu_id must be in 0..255, got {imu_id}")
    nan = math.nan
    return Fields(dialect.MAVLink_highres_imu_message,
                  (_time_usec(t_us), ax, ay, az, gx, gy, gz, nan, nan, nan, nan, nan, nan, nan,
                   _HIGHRES_GYRO_ACCEL_UPDATED, imu_id))


def encode_highres_imu(mav: Any, t_us: int, omega_b_rad_s: Sequence[float], accel_b_m_s2: Sequence[float],
                       imu_id: int) -> Any:
    return highres_imu_fields(t_us, omega_b_rad_s, accel_b_m_s2, imu_id).message()


def drift_estimate_fields(t_us: int, gyro_bias: Sequence[float], gyro_bias_std: Sequence[float],
                          accel_bias: Sequence[float], nis: float, method: int, health: int) -> Fields:
    """GYRO_DRIFT_ESTIMATE: biases in rad/s (body FRD) and m/s²; method/health as in the enums."""
    if method not in METHOD_CODES.values():
        raise MessageError(f"method must be one of {sorted(METHOD_CODES.values())}, got {method}")
    if health not in HEALTH_CODES.values():
        raise MessageError(f"health must be one of {sorted(HEALTH_CODES.values())}, got {health}")
    return Fields(dialect.MAVLink_gyro_drift_estimate_message,
                  (_time_usec(t_us), _vector3(gyro_bias, "gyro_bias"), _vector3(gyro_bias_std, "gyro_bias_std"),
                   _vector3(accel_bias, "accel_bias"), float(nis), method, health))


def encode_drift_estimate(mav: Any, t_us: int, gyro_bias: Sequence[float], gyro_bias_std: Sequence[float],
                          accel_bias: Sequence[float], nis: float, method: int, health: int) -> Any:
    return drift_estimate_fields(t_us, gyro_bias, gyro_bias_std, accel_bias, nis, method, health).message()


# ODOMETRY as each autopilot accepts it (docs/design.md, "Autopilot integration (ODOMETRY)").
# ArduPilot's handle_odometry takes only frame_id LOCAL_FRD with child_frame_id BODY_FRD and reads
# the quaternion's 3-2-1 yaw as the heading; PX4 sets its pose frame only from a finite position
# and needs LOCAL_NED for an absolute heading, and estimator_type VISION (or VIO/NAIVE/UNKNOWN).
ODOMETRY_PRESETS: dict[str, tuple[int, int, int]] = {
    "ardupilot": (dialect.MAV_FRAME_LOCAL_FRD, dialect.MAV_FRAME_BODY_FRD, dialect.MAV_ESTIMATOR_TYPE_UNKNOWN),
    "px4": (dialect.MAV_FRAME_LOCAL_NED, dialect.MAV_FRAME_BODY_FRD, dialect.MAV_ESTIMATOR_TYPE_VISION),
}
# The position we do not measure: a finite placeholder (NaN makes ArduPilot's writeExtNavData
# drop the whole sample, yaw included) with a variance no filter would fuse (σ = 1 km).
ODOMETRY_PLACEHOLDER_POSITION_M = (0.0, 0.0, 0.0)
ODOMETRY_POSITION_VARIANCE_M2 = 1.0e6
# pose_covariance: row-major upper triangle of the 6×6 covariance of (x, y, z, roll, pitch, yaw);
# these are the diagonal's indices (MAVLink common.xml, ODOMETRY.pose_covariance).
POSE_COV_X, POSE_COV_Y, POSE_COV_Z, POSE_COV_ROLL, POSE_COV_PITCH, POSE_COV_YAW = 0, 6, 11, 15, 18, 20


def pose_covariance_upper(position_var_m2: Sequence[float], attitude_var_rpy_rad2: Sequence[float]) -> list[float]:
    """The 21 floats of ODOMETRY.pose_covariance with only the diagonal set (cross terms 0)."""
    px, py, pz = _vector3(position_var_m2, "position variance")
    vr, vp, vy = _vector3(attitude_var_rpy_rad2, "attitude variance")
    cov = [0.0] * 21
    for index, value in zip((POSE_COV_X, POSE_COV_Y, POSE_COV_Z, POSE_COV_ROLL, POSE_COV_PITCH, POSE_COV_YAW),
                            (px, py, pz, vr, vp, vy), strict=True):
        if not (math.isfinite(value) and value >= 0.0):
            raise MessageError(f"pose covariance: variances must be finite and >= 0, got {value}")
        cov[index] = value
    return cov


def encode_odometry(mav: Any, t_us: int, q_nb: Sequence[float], attitude_var_rpy_rad2: Sequence[float],
                    quality: int, reset_counter: int = 0, autopilot: str = "ardupilot") -> Any:
    """``odometry_fields`` as a message object."""
    return odometry_fields(t_us, q_nb, attitude_var_rpy_rad2, quality, reset_counter, autopilot).message()


def odometry_fields(t_us: int, q_nb: Sequence[float], attitude_var_rpy_rad2: Sequence[float],
                    quality: int, reset_counter: int = 0, autopilot: str = "ardupilot") -> Fields:
    """ODOMETRY carrying our attitude (body→NED) and its roll/pitch/yaw variances (rad²).

    Frames and estimator type follow ``ODOMETRY_PRESETS[autopilot]``; the position is the finite
    placeholder with a huge variance; velocity, rates and their covariance are unknown (NaN, the
    first velocity_covariance element NaN).  ``quality`` is the MAVLink percentage: -1 failed,
    0 unknown, 1 worst .. 100 best.  ``reset_counter`` wraps at 256.
    """
    if autopilot not in ODOMETRY_PRESETS:
        raise MessageError(f"autopilot must be one of {sorted(ODOMETRY_PRESETS)}, got {autopilot!r}")
    if not -1 <= quality <= 100:
        raise MessageError(f"quality must be in -1..100, got {quality}")
    frame, child, estimator = ODOMETRY_PRESETS[autopilot]
    q = _unit_quaternion(q_nb, "q_nb")
    pose_cov = pose_covariance_upper((ODOMETRY_POSITION_VARIANCE_M2,) * 3, attitude_var_rpy_rad2)
    nan = math.nan
    x, y, z = ODOMETRY_PLACEHOLDER_POSITION_M
    return Fields(dialect.MAVLink_odometry_message,
                  (_time_usec(t_us), frame, child, x, y, z, q, nan, nan, nan, nan, nan, nan,
                   pose_cov, [nan] * 21, int(reset_counter) % 256, estimator, int(quality)))


def odometry_time_usec(msg: Any) -> int:
    """ODOMETRY.time_usec of a received ODOMETRY (the simulator scores its age)."""
    return int(msg.time_usec)


def encode_sim_state(mav: Any, q_nb: Sequence[float], omega_b_rad_s: Sequence[float],
                     specific_force_b_m_s2: Sequence[float]) -> Any:
    """SIM_STATE as ArduPilot's SITL sends it: true attitude, body rates and specific force (body
    FRD); position and velocity not simulated (0)."""
    w, x, y, z = _unit_quaternion(q_nb, "q_nb")
    roll, pitch, yaw = q_nb_to_euler((w, x, y, z))
    p, q, r = _vector3(omega_b_rad_s, "omega_b_rad_s")
    fx, fy, fz = _vector3(specific_force_b_m_s2, "specific_force_b_m_s2")
    return mav.sim_state_encode(w, x, y, z, roll, pitch, yaw, fx, fy, fz, p, q, r, 0.0, 0.0, 0.0, 0.0, 0.0,
                                0.0, 0.0, 0.0)


@record
class SimState:
    """A SIM_STATE (the simulator's truth), decoded."""

    q_nb: Quaternion
    omega_b_rad_s: Vector3
    specific_force_b_m_s2: Vector3


def decode_sim_state(msg: Any) -> SimState | None:
    """The truth in a SIM_STATE, or None for any other message."""
    if msg.get_type() != "SIM_STATE":
        return None
    return SimState(_unit_quaternion((msg.q1, msg.q2, msg.q3, msg.q4), "SIM_STATE"),
                    (float(msg.xgyro), float(msg.ygyro), float(msg.zgyro)),
                    (float(msg.xacc), float(msg.yacc), float(msg.zacc)))


def encode_heartbeat(mav: Any, state: int) -> Any:
    """HEARTBEAT of an onboard controller; ``state`` is a COMPANION_HEALTH value."""
    if state not in HEALTH_TO_MAV_STATE:
        raise MessageError(f"state must be a COMPANION_HEALTH value {sorted(HEALTH_TO_MAV_STATE)}, "
                           f"got {state}")
    return mav.heartbeat_encode(dialect.MAV_TYPE_ONBOARD_CONTROLLER, dialect.MAV_AUTOPILOT_INVALID,
                                0, 0, HEALTH_TO_MAV_STATE[state])


def encode_statustext(mav: Any, severity: int, text: str) -> Any:
    """STATUSTEXT; the text is cut to the field's 50 bytes (UTF-8, never mid-character)."""
    if not 0 <= severity <= dialect.MAV_SEVERITY_DEBUG:
        raise MessageError(f"severity must be a MAV_SEVERITY (0..7), got {severity}")
    data = text.encode("utf-8")[:50].decode("utf-8", errors="ignore").encode("utf-8")
    return mav.statustext_encode(severity, data)


def encode_sys_status(mav: Any, *, gyro_ok: bool, accel_ok: bool, estimate_ok: bool, load_fraction: float,
                      drop_rate_fraction: float = 0.0, errors_comm: int = 0,
                      errors_count: Sequence[int] = (0, 0, 0, 0)) -> Any:
    """SYS_STATUS: gyro input, accelerometer array and our estimate (AHRS bit) as sensors.

    ``load_fraction`` is the main loop's busy fraction (0..1), ``drop_rate_fraction`` the share
    of packets lost on the link (0..1), ``errors_count`` the four autopilot-specific counters
    (each saturates at 65535).  No battery is measured.
    """
    if len(errors_count) != 4:
        raise MessageError(f"errors_count must have 4 elements, got {len(errors_count)}")
    e1, e2, e3, e4 = (min(max(int(e), 0), 65535) for e in errors_count)
    sensors = (dialect.MAV_SYS_STATUS_SENSOR_3D_GYRO | dialect.MAV_SYS_STATUS_SENSOR_3D_ACCEL
               | dialect.MAV_SYS_STATUS_AHRS)
    health = ((dialect.MAV_SYS_STATUS_SENSOR_3D_GYRO if gyro_ok else 0)
              | (dialect.MAV_SYS_STATUS_SENSOR_3D_ACCEL if accel_ok else 0)
              | (dialect.MAV_SYS_STATUS_AHRS if estimate_ok else 0))
    load_dpercent = round(min(max(load_fraction, 0.0), 1.0) * 1000)  # field unit: 0.1 %
    drop_cpercent = round(min(max(drop_rate_fraction, 0.0), 1.0) * 10000)  # field unit: 0.01 %
    # voltage UINT16_MAX, current -1 and remaining -1 mean "not measured".
    return mav.sys_status_encode(sensors, sensors, health, load_dpercent, 65535, -1, -1, drop_cpercent,
                                 min(max(errors_comm, 0), 65535), e1, e2, e3, e4)


def encode_param_value(mav: Any, name: str, value: float, index: int, count: int) -> Any:
    """PARAM_VALUE of a REAL32 parameter (name: at most 16 ASCII characters)."""
    try:
        param_id = name.encode("ascii")
    except UnicodeEncodeError:
        raise MessageError(f"parameter name must be ASCII, got {name!r}") from None
    if not 1 <= len(param_id) <= 16:
        raise MessageError(f"parameter name must have 1..16 characters, got {name!r}")
    return mav.param_value_encode(param_id, float(value), dialect.MAV_PARAM_TYPE_REAL32, count, index)


def _param_id(name: str) -> bytes:
    try:
        param_id = name.encode("ascii")
    except UnicodeEncodeError:
        raise MessageError(f"parameter name must be ASCII, got {name!r}") from None
    if len(param_id) > 16:
        raise MessageError(f"parameter name must have at most 16 characters, got {name!r}")
    return param_id


def encode_param_request_list(mav: Any, target_system: int, target_component: int) -> Any:
    return mav.param_request_list_encode(target_system, target_component)


def encode_param_request_read(mav: Any, target_system: int, target_component: int, name: str = "",
                              index: int = -1) -> Any:
    """Read one parameter by ``name`` (``index`` -1) or by ``index``."""
    return mav.param_request_read_encode(target_system, target_component, _param_id(name), index)


def encode_param_set(mav: Any, target_system: int, target_component: int, name: str, value: float) -> Any:
    """PARAM_SET of a REAL32 parameter."""
    if not name:
        raise MessageError("parameter name must not be empty")
    return mav.param_set_encode(target_system, target_component, _param_id(name), float(value),
                                dialect.MAV_PARAM_TYPE_REAL32)


def arrival_us(msg: Any, default_us: int) -> int:
    """When the link received `msg` (µs on the link's clock), or `default_us` if not recorded."""
    if type(msg) is Arrived:
        return msg.rx_us
    t = getattr(msg, "_link_rx_us", None)
    return int(t) if isinstance(t, int) else int(default_us)


def encode_timesync(mav: Any, tc1_ns: int, ts1_ns: int) -> Any:
    """TIMESYNC: tc1 = 0 for a request, else the answerer's clock; ts1 the requester's (ns)."""
    tc1, ts1 = int(tc1_ns), int(ts1_ns)
    for name, v in (("tc1", tc1), ("ts1", ts1)):
        if not -(2**63) <= v < 2**63:
            raise MessageError(f"TIMESYNC {name} must fit int64 ns, got {v}")
    return mav.timesync_encode(tc1, ts1)


def encode_param_set_typed(mav: Any, target_system: int, target_component: int, name: str, value: float,
                           integer: bool) -> Any:
    """PARAM_SET of an autopilot parameter: REAL32, or INT32 carried bytewise (PX4's encoding;
    ArduPilot reads every value as a float and accepts either)."""
    if not integer:
        return encode_param_set(mav, target_system, target_component, name, value)
    raw = struct.unpack("<f", struct.pack("<i", round(value)))[0]
    return mav.param_set_encode(target_system, target_component, _param_id(name), raw,
                                dialect.MAV_PARAM_TYPE_INT32)


def param_value_number(value: float, param_type: int, bytewise: bool) -> float:
    """The number in a PARAM_VALUE: INT32 values sent bytewise (PX4) are unpacked."""
    if bytewise and param_type == dialect.MAV_PARAM_TYPE_INT32:
        return float(struct.unpack("<i", struct.pack("<f", value))[0])
    return float(value)


def encode_set_message_interval(mav: Any, target_system: int, target_component: int, message_id: int,
                                interval_us: int) -> Any:
    """COMMAND_LONG MAV_CMD_SET_MESSAGE_INTERVAL: stream ``message_id`` every ``interval_us``."""
    return mav.command_long_encode(target_system, target_component, dialect.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                   float(message_id), float(interval_us), 0.0, 0.0, 0.0, 0.0, 0.0)


def encode_accel_array(mav: Any, t_us: int, interval_us: int, samples: Sequence[Sequence[float]]) -> Any:
    """ACCEL_ARRAY from ``samples[s][c]`` (shape (count, channels)), laid out sample-major."""
    count = len(samples)
    if count < 1:
        raise MessageError("ACCEL_ARRAY: need at least one sample")
    channels = len(samples[0])
    if not 1 <= channels <= ACCEL_ARRAY_MAX_CHANNELS:
        raise MessageError(f"ACCEL_ARRAY: channels must be in 1..{ACCEL_ARRAY_MAX_CHANNELS}, got {channels}")
    if channels * count > ACCEL_ARRAY_CAPACITY:
        raise MessageError(
            f"ACCEL_ARRAY: channels*count must be <= {ACCEL_ARRAY_CAPACITY}, got {channels}*{count}")
    if not 0 <= interval_us <= 65535:
        raise MessageError(f"ACCEL_ARRAY: sample interval must fit uint16 µs, got {interval_us}")
    flat: list[float] = []
    for s, row in enumerate(samples):
        if len(row) != channels:
            raise MessageError(f"ACCEL_ARRAY: sample {s} has {len(row)} channels, expected {channels}")
        flat.extend(float(a) for a in row)
    flat.extend([0.0] * (ACCEL_ARRAY_CAPACITY - len(flat)))
    return mav.accel_array_encode(_time_usec(t_us), int(interval_us), channels, count, flat)
