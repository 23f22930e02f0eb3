"""``.tlog`` recording and reading (the MAVProxy / QGroundControl telemetry log format).

A tlog is a plain sequence of records: an 8-byte big-endian uint64 of microseconds since the Unix
epoch, then one raw MAVLink packet (v1 or v2, signed or not).  There is no file header and no
record length: the packet's own header gives its length.  mavutil reads the two low bits of the
timestamp as a link number (MAVProxy logs several links into one file), so writers that mean
"link 0" clear them (``companion.mavlink.link`` does).

To print a tlog with pymavlink's own ``mavlogdump.py`` decoding our dialect by name, see
``companion.mavlink.logdump``.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from pathlib import Path
from types import TracebackType
from typing import Any, BinaryIO

from companion.errors import InputDataError, LinkError
from companion.mavlink.dialect import companion as dialect

_STAMP = struct.Struct(">Q")
# Bytes around the payload: v2 = 10-byte header + 2-byte CRC (+13 signature), v1 = 6 + 2.
_V2_OVERHEAD = dialect.HEADER_LEN_V2 + 2
_V1_OVERHEAD = dialect.HEADER_LEN_V1 + 2


class TlogWriter:
    """Append timestamped packets to a new tlog file (truncates an existing one)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            self._file: BinaryIO | None = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        except OSError as exc:
            raise LinkError(f"{self.path}: cannot create tlog ({exc.strerror})") from None

    def write(self, t_unix_us: int, packet: bytes | bytearray) -> None:
        if self._file is None:
            raise LinkError(f"{self.path}: tlog is closed")
        try:
            self._file.write(_STAMP.pack(t_unix_us) + bytes(packet))
        except OSError as exc:
            raise LinkError(f"{self.path}: cannot write tlog ({exc.strerror})") from None

    def flush(self) -> None:
        if self._file is not None:
            self._file.flush()

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def __enter__(self) -> TlogWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


def _read_exact(f: BinaryIO, n: int, path: Path, offset: int) -> bytes:
    data = f.read(n)
    if len(data) != n:
        raise InputDataError(f"{path}: truncated record at byte {offset} (file cut short?)")
    return data


def _next_packet(f: BinaryIO, path: Path, offset: int) -> bytes:
    """Read one raw MAVLink packet whose first byte is at the current position."""
    head = _read_exact(f, 3, path, offset)
    magic, payload_len, incompat_flags = head[0], head[1], head[2]
    if magic == dialect.PROTOCOL_MARKER_V2:
        size = payload_len + _V2_OVERHEAD
        if incompat_flags & dialect.MAVLINK_IFLAG_SIGNED:
            size += dialect.MAVLINK_SIGNATURE_BLOCK_LEN
    elif magic == dialect.PROTOCOL_MARKER_V1:
        size = payload_len + _V1_OVERHEAD
    else:
        raise InputDataError(f"{path}: byte {offset + 8}: not a MAVLink packet (magic 0x{magic:02x})")
    return head + _read_exact(f, size - 3, path, offset)


def read_tlog(path: str | Path) -> Iterator[tuple[int, Any]]:
    """Yield ``(t_unix_us, message)`` for each record, decoded with our dialect, one at a time.

    Messages of ids outside the dialect come back as pymavlink's ``UNKNOWN_<id>`` objects.  A
    corrupt or truncated record raises InputDataError naming its byte offset.
    """
    p = Path(path)
    mav = dialect.MAVLink(None)
    try:
        f = open(p, "rb")  # noqa: SIM115 - closed in the finally below, across yields
    except FileNotFoundError:
        raise InputDataError(f"{p}: file not found") from None
    except OSError as exc:
        raise InputDataError(f"{p}: cannot read ({exc.strerror})") from None
    try:
        offset = 0
        while True:
            stamp = f.read(_STAMP.size)
            if not stamp:
                return
            if len(stamp) != _STAMP.size:
                raise InputDataError(f"{p}: truncated record at byte {offset} (file cut short?)")
            packet = _next_packet(f, p, offset)
            try:
                msg = mav.decode(bytearray(packet))
            except dialect.MAVError as exc:
                raise InputDataError(f"{p}: byte {offset + 8}: {exc.message}") from None
            yield _STAMP.unpack(stamp)[0], msg
            offset += _STAMP.size + len(packet)
    finally:
        f.close()
