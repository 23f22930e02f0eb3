"""tlog writing/reading, and pymavlink's mavlogdump decoding our dialect by name."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from companion.errors import InputDataError
from companion.mavlink import messages as cm
from companion.mavlink.dialect import companion as dialect
from companion.mavlink.tlog import TlogWriter, read_tlog

ROOT = Path(__file__).resolve().parent.parent
T0_US = 1_700_000_000_000_000  # 2023-11-14, µs since the Unix epoch


def _packets() -> list[tuple[int, bytes, str]]:
    mav = dialect.MAVLink(None, srcSystem=1, srcComponent=191)
    signed = dialect.MAVLink(None, srcSystem=1, srcComponent=192)
    signed.signing.secret_key = bytes(range(32))
    signed.signing.sign_outgoing = True
    msgs: list[tuple[Any, Any]] = [
        (mav, cm.encode_heartbeat(mav, 0)),
        (mav, cm.encode_accel_array(mav, 1000, 200, [[0.1 * c + s for c in range(6)] for s in range(10)])),
        (mav, cm.encode_drift_estimate(mav, 2000, (1e-3, 2e-3, 3e-3), (1e-4,) * 3, (0.0,) * 3, 1.5, 0, 0)),
        (signed, cm.encode_attitude_quaternion(signed, 3000, (1, 0, 0, 0), (0, 0, 0))),
    ]
    return [(T0_US + 4000 * i, m.pack(owner), m.get_type()) for i, (owner, m) in enumerate(msgs)]


@pytest.fixture
def tlog(tmp_path: Path) -> Path:
    path = tmp_path / "flight.tlog"
    with TlogWriter(path) as writer:
        for t, packet, _ in _packets():
            writer.write(t, packet)
    return path


def test_file_layout_is_stamp_then_packet(tlog: Path) -> None:
    data = tlog.read_bytes()
    offset = 0
    for t, packet, _ in _packets():
        assert int.from_bytes(data[offset:offset + 8], "big") == t
        assert data[offset + 8:offset + 8 + len(packet)] == packet
        offset += 8 + len(packet)
    assert offset == len(data)


def test_read_tlog_roundtrip(tlog: Path) -> None:
    records = read_tlog(tlog)
    assert iter(records) is records  # a generator: streams, no whole-file load
    got = [(t, m.get_type()) for t, m in records]
    assert got == [(t, name) for t, _, name in _packets()]
    batch = cm.decode(next(m for _, m in read_tlog(tlog) if m.get_type() == "ACCEL_ARRAY"))
    assert isinstance(batch, cm.AccelArrayBatch) and batch.samples_m_s2[9][5] == pytest.approx(9.5)


def test_read_tlog_errors(tmp_path: Path, tlog: Path) -> None:
    with pytest.raises(InputDataError, match="not found"):
        list(read_tlog(tmp_path / "missing.tlog"))
    cut = tmp_path / "cut.tlog"
    cut.write_bytes(tlog.read_bytes()[:-5])
    with pytest.raises(InputDataError, match="truncated"):
        list(read_tlog(cut, strict=True))
    garbage = tmp_path / "garbage.tlog"
    garbage.write_bytes(b"\x00" * 8 + b"\x42" * 20)
    with pytest.raises(InputDataError, match="magic 0x42"):
        list(read_tlog(garbage))
    corrupt = bytearray(tlog.read_bytes())
    corrupt[8 + 12] ^= 0xFF  # a payload byte of the first packet: CRC mismatch
    bad_crc = tmp_path / "crc.tlog"
    bad_crc.write_bytes(bytes(corrupt))
    with pytest.raises(InputDataError, match="byte 8: invalid MAVLink CRC"):
        list(read_tlog(bad_crc, strict=True))


def test_read_tlog_skips_a_damaged_record_to_the_next_good_one(tmp_path: Path, tlog: Path) -> None:
    """A bad CRC, stray bytes, or a record torn by a crashed writer that later appended: the
    damaged record is skipped (and reported), the rest of the file is read, not refused."""
    good = tlog.read_bytes()
    whole = [(t, m.get_msgbuf()) for t, m in read_tlog(tlog)]
    first = 8 + len(whole[0][1])  # offset of the second record
    bad_crc = bytearray(good)
    bad_crc[first + 8 + 12] ^= 0xFF
    stray = good[:first] + b"\x00" * 64 + good[first:]
    torn = good[:first + 13] + good[first:]  # the second record cut after 13 bytes, then written again
    # torn: the cut record's length, read from its header, takes in the record written after it
    for name, data, lost in (("crc", bytes(bad_crc), 1), ("stray", stray, 0), ("torn", torn, 1)):
        path = tmp_path / f"{name}.tlog"
        path.write_bytes(data)
        skipped: list[tuple[int, str]] = []
        # (A torn prefix can read as a message of an id outside the dialect, whose CRC pymavlink
        # cannot check; such UNKNOWN_ messages are ignored by every reader, as here.)
        got = [(t, m.get_msgbuf()) for t, m in read_tlog(path, on_skipped=lambda o, r, out=skipped: out.append((o, r)))
               if not m.get_type().startswith("UNKNOWN")]
        assert got == whole[:1] + whole[1 + lost:], name
        assert len(skipped) == 1 and skipped[0][0] >= first, (name, skipped)
        with pytest.raises(InputDataError, match=f"byte {skipped[0][0] + 8}"):
            list(read_tlog(path, strict=True))


def _run_logdump(args: list[str], **env: str) -> str:
    full_env = {k: v for k, v in os.environ.items() if k not in ("MAVLINK_DIALECT", "MAVLINK20")}
    full_env.update(env)
    result = subprocess.run([sys.executable, "-m", "companion.mavlink.logdump", *args],
                            capture_output=True, text=True, timeout=60, env=full_env, cwd=ROOT, check=False)
    assert result.returncode == 0, result.stderr
    return result.stdout


def test_mavlogdump_decodes_our_messages_by_name(tlog: Path) -> None:
    out = _run_logdump([str(tlog)])
    lines = out.splitlines()
    assert any("HEARTBEAT {" in line for line in lines)
    assert any("ACCEL_ARRAY {" in line and "channels : 6, count : 10" in line for line in lines)
    assert any("GYRO_DRIFT_ESTIMATE {" in line and "nis : 1.5" in line for line in lines)
    assert any("ATTITUDE_QUATERNION {" in line for line in lines)
    assert "UNKNOWN" not in out


def test_mavlogdump_options_pass_through_and_env_is_ignored(tlog: Path) -> None:
    # A stray MAVLINK_DIALECT naming no dialect would break a plain mavutil import.
    out = _run_logdump(["--types", "ACCEL_ARRAY", "--format", "json", str(tlog)], MAVLINK_DIALECT="bogus")
    assert out.count('"type": "ACCEL_ARRAY"') == 1
    assert "GYRO_DRIFT_ESTIMATE" not in out


def test_plain_mavlogdump_does_not_know_our_dialect(tlog: Path) -> None:
    # Why the wrapper exists: stock mavlogdump (ardupilotmega) shows our ids as UNKNOWN.
    result = subprocess.run([sys.executable, "-m", "pymavlink.tools.mavlogdump", str(tlog)],
                            capture_output=True, text=True, timeout=60, check=False)
    assert result.returncode == 0, result.stderr
    assert "UNKNOWN_53100" in result.stdout and "ACCEL_ARRAY" not in result.stdout
