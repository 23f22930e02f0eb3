"""``.tlog`` recording and reading (the MAVProxy / QGroundControl telemetry log format).

A tlog is a plain sequence of records: an 8-byte big-endian uint64 of microseconds since the Unix
epoch, then one raw MAVLink packet (v1 or v2, signed or not).  There is no file header and no
record length: the packet's own header gives its length.  mavutil reads the two low bits of the
timestamp as a link number (MAVProxy logs several links into one file), so writers that mean
"link 0" clear them (``companion.mavlink.link`` does).

Recording survives what a vehicle does to it: the file is opened for append (a supervisor
restart keeps the recording of the crash), records are written to the OS whole and at least every
``flush_interval_s`` (a ``kill -9`` loses at most that much and never tears a record), a torn tail
left by a power cut is cut off before appending, and a write error (a full disk: ENOSPC) stops
the recording with one message instead of stopping the service.  The reader reads up to the last
whole record of a torn file.

To print a tlog with pymavlink's own ``mavlogdump.py`` decoding our dialect by name, see
``companion.mavlink.logdump``.
"""

from __future__ import annotations

import os
import struct
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from types import TracebackType
from typing import Any, BinaryIO

from companion.errors import InputDataError, LinkError
from companion.mavlink.dialect import companion as dialect

_STAMP = struct.Struct(">Q")
# Bytes around the payload: v2 = 10-byte header + 2-byte CRC (+13 signature), v1 = 6 + 2.
_V2_OVERHEAD = dialect.HEADER_LEN_V2 + 2
_V1_OVERHEAD = dialect.HEADER_LEN_V1 + 2
# Records are handed to the OS at least this often (s), or when this many bytes are waiting.
FLUSH_INTERVAL_S = 0.1
_FLUSH_BYTES = 64 * 1024
_SCAN_CHUNK = 1 << 20


def _record_size(head: bytes | bytearray | memoryview) -> int | None:
    """Length of the record whose first 11 bytes (stamp + 3 packet bytes) are ``head``; None if not one."""
    magic, payload_len, incompat_flags = head[8], head[9], head[10]
    if magic == dialect.PROTOCOL_MARKER_V2:
        size = _STAMP.size + payload_len + _V2_OVERHEAD
        if incompat_flags & dialect.MAVLINK_IFLAG_SIGNED:
            size += dialect.MAVLINK_SIGNATURE_BLOCK_LEN
        return int(size)
    if magic == dialect.PROTOCOL_MARKER_V1:
        return int(_STAMP.size + payload_len + _V1_OVERHEAD)
    return None


def whole_records_length(path: str | Path) -> int:
    """Bytes of ``path`` taken by whole records from the start (stops at a torn or foreign record)."""
    end = 0
    buf = b""
    base = 0  # file offset of buf[0]
    with open(path, "rb") as f:
        while True:
            i = end - base
            if i + 11 > len(buf):
                chunk = f.read(_SCAN_CHUNK)
                if not chunk:
                    return end
                buf, base = buf[i:] + chunk, end
                continue
            size = _record_size(buf[i:i + 11])
            if size is None:
                return end
            if i + size > len(buf):
                chunk = f.read(_SCAN_CHUNK)
                if not chunk:
                    return end
                buf, base = buf[i:] + chunk, end
                continue
            end += size


class TlogWriter:
    """Append timestamped packets to a tlog (created if missing; a torn tail is cut off first).

    ``on_error`` is called once with a one-line text when a write fails; recording then stops
    (``failed`` holds the text) and ``write`` does nothing, so the link keeps running.
    """

    def __init__(self, path: str | Path, *, flush_interval_s: float = FLUSH_INTERVAL_S,
                 on_error: Callable[[str], None] | None = None) -> None:
        self.path = Path(path)
        self.on_error = on_error
        self.failed: str | None = None
        self.repaired_bytes = 0  # torn tail cut off when opening
        self._interval_s = flush_interval_s
        self._buf = bytearray()
        self._last_flush_s = time.monotonic()
        try:
            fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        except OSError as exc:
            raise LinkError(f"{self.path}: cannot create tlog ({exc.strerror})") from None
        self._fd: int | None = fd
        try:
            st = os.fstat(fd)
            if st.st_size and os.path.isfile(self.path):
                whole = whole_records_length(self.path)
                if whole < st.st_size:
                    os.ftruncate(fd, whole)
                    self.repaired_bytes = st.st_size - whole
        except OSError as exc:
            os.close(fd)
            self._fd = None
            raise LinkError(f"{self.path}: cannot open tlog ({exc.strerror})") from None

    def write(self, t_unix_us: int, packet: bytes | bytearray) -> None:
        if self._fd is None:
            if self.failed is not None:
                return
            raise LinkError(f"{self.path}: tlog is closed")
        self._buf += _STAMP.pack(t_unix_us)
        self._buf += packet
        if len(self._buf) >= _FLUSH_BYTES or time.monotonic() - self._last_flush_s >= self._interval_s:
            self.flush()

    def flush_due(self) -> None:
        """Flush if records have waited ``flush_interval_s`` (call it when idle, e.g. per drain)."""
        if self._buf and time.monotonic() - self._last_flush_s >= self._interval_s:
            self.flush()

    def flush(self) -> None:
        """Hand every waiting record to the OS in one write (whole records only)."""
        self._last_flush_s = time.monotonic()
        if self._fd is None or not self._buf:
            return
        fd = self._fd
        try:
            before = os.lseek(fd, 0, os.SEEK_END)
        except OSError:
            before = None  # not seekable (a device): nothing to cut back
        try:
            written = os.write(fd, self._buf)
            if written != len(self._buf):
                raise OSError(28, os.strerror(28))  # a short write on a regular file: the disk is full
        except OSError as exc:
            self._fail(exc, before)
            return
        self._buf.clear()

    def _fail(self, exc: OSError, before: int | None) -> None:
        text = f"tlog {self.path}: recording stopped ({exc.strerror or exc})"
        self.failed = text
        self._buf.clear()
        fd, self._fd = self._fd, None
        if fd is not None:
            try:
                if before is not None:
                    os.ftruncate(fd, before)  # no partial record left for the next append
            except OSError:
                pass  # the reader and the next open cut a torn tail anyway
            os.close(fd)
        if self.on_error is not None:
            self.on_error(text)

    def close(self) -> None:
        if self._fd is not None:
            self.flush()
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> TlogWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


class _TornError(Exception):
    """The file ends inside a record."""


def _read_exact(f: BinaryIO, n: int) -> bytes:
    data = f.read(n)
    if len(data) != n:
        raise _TornError
    return data


def _next_packet(f: BinaryIO, path: Path, offset: int) -> bytes:
    """Read one raw MAVLink packet whose first byte is at the current position."""
    head = _read_exact(f, 3)
    size = _record_size(b"\0" * 8 + head)
    if size is None:
        raise InputDataError(f"{path}: byte {offset + 8}: not a MAVLink packet (magic 0x{head[0]:02x})")
    return head + _read_exact(f, size - _STAMP.size - 3)


# A damaged record (bad CRC, stray bytes, a torn record followed by an appended one) is skipped:
# the reader looks for the next record within this many bytes whose packet decodes and whose
# stamp is within _RESYNC_STAMP_US of the last good one.
_RESYNC_WINDOW = 1 << 20
_RESYNC_STAMP_US = 3600 * 1_000_000


def read_tlog(path: str | Path, *, strict: bool = False,
              on_torn: Callable[[int], None] | None = None,
              on_skipped: Callable[[int, str], None] | None = None) -> Iterator[tuple[int, Any]]:
    """Yield ``(t_unix_us, message)`` for each record, decoded with our dialect, one at a time.

    Messages of ids outside the dialect come back as pymavlink's ``UNKNOWN_<id>`` objects.  A
    file that ends inside a record (killed writer, power cut) is read up to its last whole
    record and ``on_torn`` is told the byte offset of the torn one (``strict``: InputDataError
    instead).  A damaged record (a bad CRC, bytes that are no MAVLink packet: a writer that crashed
    mid-record and appended later) is skipped up to the next good record and ``on_skipped`` told
    its byte offset and why (``strict``, or no good record within 1 MiB: InputDataError naming the
    offset).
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
        last_stamp: int | None = None
        while True:
            stamp = f.read(_STAMP.size)
            if not stamp:
                return
            try:
                if len(stamp) != _STAMP.size:
                    raise _TornError
                packet = _next_packet(f, p, offset)
                msg = mav.decode(bytearray(packet))
            except _TornError:
                if strict:
                    raise InputDataError(f"{p}: truncated record at byte {offset} (file cut short?)") from None
                if on_torn is not None:
                    on_torn(offset)
                return
            except (InputDataError, dialect.MAVError) as exc:
                reason = exc.message if isinstance(exc, dialect.MAVError) else str(exc).rsplit(": ", 1)[-1]
                if strict:
                    raise InputDataError(f"{p}: byte {offset + 8}: {reason}") from None
                found = _resync(f, offset + 1, last_stamp)
                if found is None:
                    raise InputDataError(f"{p}: byte {offset + 8}: {reason}, and no whole record follows within "
                                         f"{_RESYNC_WINDOW >> 20} MiB") from None
                if on_skipped is not None:
                    on_skipped(offset, reason)
                offset = found
                f.seek(offset)
                continue
            t_us = _STAMP.unpack(stamp)[0]
            last_stamp = t_us
            yield t_us, msg
            offset += _STAMP.size + len(packet)
    finally:
        f.close()


def _resync(f: BinaryIO, start: int, last_stamp: int | None) -> int | None:
    """File offset of the first record at or after `start` (within _RESYNC_WINDOW) whose packet
    decodes, with a stamp near `last_stamp`; None if there is none."""
    f.seek(start)
    buf = f.read(_RESYNC_WINDOW)
    probe = dialect.MAVLink(None)  # its own parser: a failed probe leaves the reader's untouched
    i = 8
    while i + 3 <= len(buf):
        if buf[i] in (dialect.PROTOCOL_MARKER_V2, dialect.PROTOCOL_MARKER_V1):
            r = i - 8
            size = _record_size(buf[r:r + 11])
            stamp = _STAMP.unpack(buf[r:r + 8])[0]
            near = last_stamp is None or abs(stamp - last_stamp) <= _RESYNC_STAMP_US
            if size is not None and near and r + size <= len(buf):
                try:
                    probe.decode(bytearray(buf[r + 8:r + size]))
                except dialect.MAVError:
                    pass
                else:
                    return start + r
        i += 1
    return None
