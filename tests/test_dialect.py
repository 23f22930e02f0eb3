"""The companion MAVLink dialect: committed module fresh, contract with the firmware, framing."""

from __future__ import annotations

import importlib.util
import math
import xml.etree.ElementTree as ET
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest
from pymavlink.generator.mavcrc import x25crc

from companion.mavlink.dialect import companion as dialect
from companion.mavlink.generate import DIALECT_MODULE, DIALECT_XML, DialectError, generate, is_stale

ROOT = Path(__file__).resolve().parent.parent

# The contract with the accelerometer board's firmware: (name, type, units) in XML order.
ACCEL_ARRAY_FIELDS = [
    ("time_usec", "uint64_t", "us"),
    ("sample_interval_us", "uint16_t", "us"),
    ("channels", "uint8_t", None),
    ("count", "uint8_t", None),
    ("accel", "float[60]", "m/s/s"),
]
GYRO_DRIFT_ESTIMATE_FIELDS = [
    ("time_usec", "uint64_t", "us"),
    ("gyro_bias", "float[3]", "rad/s"),
    ("gyro_bias_std", "float[3]", "rad/s"),
    ("accel_bias", "float[3]", "m/s/s"),
    ("nis", "float", None),
    ("method", "uint8_t", None),
    ("health", "uint8_t", None),
]


def _xml_fields(message_name: str) -> list[tuple[str, str, str | None]]:
    root = ET.parse(DIALECT_XML).getroot()
    (msg,) = [m for m in root.iter("message") if m.get("name") == message_name]
    return [(f.get("name") or "", f.get("type") or "", f.get("units")) for f in msg.iter("field")]


def test_committed_module_matches_regeneration(tmp_path: Path) -> None:
    fresh = generate(tmp_path / "companion.py")
    assert fresh.read_bytes() == DIALECT_MODULE.read_bytes(), (
        "companion/mavlink/dialect/companion.py is stale: run python tools/gen_dialect.py")
    assert not is_stale()


def _load_tool() -> ModuleType:
    spec = importlib.util.spec_from_file_location("gen_dialect_tool", ROOT / "tools" / "gen_dialect.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_tool_check_mode_reports_stale_module(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    tool = _load_tool()
    assert tool.main(["--check"]) == 0
    stale = tmp_path / "companion.py"
    stale.write_text(DIALECT_MODULE.read_text(encoding="utf-8") + "# edited\n", encoding="utf-8")
    monkeypatch.setattr(tool, "DIALECT_MODULE", stale)
    assert tool.main(["--check"]) == 1
    assert tool.main([]) == 0  # regenerates the (redirected) module
    assert stale.read_bytes() == DIALECT_MODULE.read_bytes()


def test_invalid_xml_raises_dialect_error(tmp_path: Path) -> None:
    bad = tmp_path / "bad.xml"
    bad.write_text(DIALECT_XML.read_text(encoding="utf-8").replace('type="uint16_t"', 'type="uint17_t"'),
                   encoding="utf-8")
    with pytest.raises(DialectError):
        generate(tmp_path / "bad.py", bad)
    assert not (tmp_path / "bad.py").exists()


def test_xml_is_the_contract() -> None:
    assert _xml_fields("ACCEL_ARRAY") == ACCEL_ARRAY_FIELDS
    assert _xml_fields("GYRO_DRIFT_ESTIMATE") == GYRO_DRIFT_ESTIMATE_FIELDS
    root = ET.parse(DIALECT_XML).getroot()
    assert [i.text for i in root.findall("include")] == ["common.xml"]
    assert {m.get("name"): m.get("id") for m in root.iter("message")} == {
        "ACCEL_ARRAY": "53100", "GYRO_DRIFT_ESTIMATE": "53101"}
    assert all((m.findtext("description") or "").strip() for m in root.iter("message"))


@pytest.mark.parametrize(("cls", "msg_id", "fields"), [
    (dialect.MAVLink_accel_array_message, 53100, ACCEL_ARRAY_FIELDS),
    (dialect.MAVLink_gyro_drift_estimate_message, 53101, GYRO_DRIFT_ESTIMATE_FIELDS),
])
def test_generated_class_follows_xml(cls: Any, msg_id: int,
                                     fields: list[tuple[str, str, str | None]]) -> None:
    assert cls.id == msg_id
    assert dialect.mavlink_map[msg_id] is cls
    # `fieldnames` keeps the XML order; `ordered_fieldnames` is the wire order (sorted by size).
    assert cls.fieldnames == [name for name, _, _ in fields]
    assert cls.fieldtypes == [t.split("[")[0] for _, t, _ in fields]
    assert sorted(cls.ordered_fieldnames) == sorted(cls.fieldnames)
    wire_lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    for name, ftype, units in fields:
        expected_len = int(ftype.split("[")[1].rstrip("]")) if "[" in ftype else 0
        assert wire_lengths[name] == expected_len, name
        assert cls.fieldunits_by_name.get(name) == units, name


def test_wire_order_and_crc_extra_are_pinned() -> None:
    # CRC_EXTRA is what the firmware checks: it changes with any name/type edit.
    acc = dialect.MAVLink_accel_array_message
    est = dialect.MAVLink_gyro_drift_estimate_message
    assert acc.ordered_fieldnames == ["time_usec", "accel", "sample_interval_us", "channels", "count"]
    assert acc.crc_extra == 86
    assert est.crc_extra == 83
    assert acc.unpacker.size == 8 + 60 * 4 + 2 + 1 + 1
    assert est.unpacker.size == 8 + 9 * 4 + 4 + 1 + 1


def _crc_extra(name: str, wire_fields: list[tuple[str, str, int]]) -> int:
    """CRC_EXTRA as the MAVLink spec defines it (what a C firmware's mavgen computes)."""
    crc = x25crc((name + " ").encode())
    for ftype, fname, array_len in wire_fields:
        crc.accumulate_str(ftype + " ")
        crc.accumulate_str(fname + " ")
        if array_len:
            crc.accumulate(bytes([array_len]))
    value: int = (crc.crc & 0xFF) ^ (crc.crc >> 8)
    return value


def test_crc_extra_matches_the_spec_computation() -> None:
    assert _crc_extra("ACCEL_ARRAY", [("uint64_t", "time_usec", 0), ("float", "accel", 60),
                                      ("uint16_t", "sample_interval_us", 0), ("uint8_t", "channels", 0),
                                      ("uint8_t", "count", 0)]) == 86
    assert _crc_extra("GYRO_DRIFT_ESTIMATE", [
        ("uint64_t", "time_usec", 0), ("float", "gyro_bias", 3), ("float", "gyro_bias_std", 3),
        ("float", "accel_bias", 3), ("float", "nis", 0), ("uint8_t", "method", 0),
        ("uint8_t", "health", 0)]) == 83


def test_enums_are_defined() -> None:
    assert (dialect.COMPANION_METHOD_EKF, dialect.COMPANION_METHOD_PAPER,
            dialect.COMPANION_METHOD_OFF) == (0, 1, 2)
    assert (dialect.COMPANION_HEALTH_OK, dialect.COMPANION_HEALTH_ALIGNING, dialect.COMPANION_HEALTH_DEGRADED,
            dialect.COMPANION_HEALTH_FAILED) == (0, 1, 2, 3)
    assert dialect.MAVLink_gyro_drift_estimate_message.fieldenums_by_name == {
        "method": "COMPANION_METHOD", "health": "COMPANION_HEALTH"}


def test_module_is_mavlink2_with_common_messages() -> None:
    assert dialect.WIRE_PROTOCOL_VERSION == "2.0"
    assert dialect.DIALECT == "companion"
    for name in ("HEARTBEAT", "HIGHRES_IMU", "ATTITUDE_QUATERNION", "ODOMETRY"):
        assert hasattr(dialect, f"MAVLINK_MSG_ID_{name}")


def _roundtrip(msg: Any) -> tuple[bytes, Any]:
    tx = dialect.MAVLink(None, srcSystem=7, srcComponent=191)
    rx = dialect.MAVLink(None)
    packet = msg.pack(tx)
    parsed = rx.parse_buffer(packet)
    assert parsed is not None and len(parsed) == 1
    return packet, parsed[0]


def test_accel_array_roundtrip_is_mavlink2() -> None:
    accel = [0.25 * i - 7.0 for i in range(60)]
    packet, out = _roundtrip(dialect.MAVLink_accel_array_message(2**40 + 5, 200, 6, 10, accel))
    assert packet[0] == 0xFD  # MAVLink 2 magic
    assert int.from_bytes(packet[7:10], "little") == 53100
    assert out.get_type() == "ACCEL_ARRAY"
    assert (out.time_usec, out.sample_interval_us, out.channels, out.count) == (2**40 + 5, 200, 6, 10)
    assert out.accel == accel  # exactly representable in float32
    assert (out.get_srcSystem(), out.get_srcComponent()) == (7, 191)


def test_gyro_drift_estimate_roundtrip() -> None:
    msg = dialect.MAVLink_gyro_drift_estimate_message(
        123456789, [1e-3, -2e-3, 3e-3], [1e-4, 2e-4, 3e-4], [0.01, -0.02, 0.03], 2.5, 1, 2)
    packet, out = _roundtrip(msg)
    assert packet[0] == 0xFD
    assert out.get_type() == "GYRO_DRIFT_ESTIMATE"
    assert out.time_usec == 123456789
    for name in ("gyro_bias", "gyro_bias_std", "accel_bias"):
        assert getattr(out, name) == pytest.approx(getattr(msg, name), rel=1e-6)
    assert (out.nis, out.method, out.health) == (2.5, 1, 2)


def test_nan_nis_survives() -> None:
    msg = dialect.MAVLink_gyro_drift_estimate_message(1, [0.0] * 3, [0.0] * 3, [0.0] * 3, math.nan, 0, 1)
    _, out = _roundtrip(msg)
    assert math.isnan(out.nis)
