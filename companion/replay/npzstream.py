"""Read arrays from an .npz in row chunks without loading them whole (replays of hours of data).

An uncompressed member (``np.savez``) is read straight from the file into each chunk's array
(``readinto``: one copy, no intermediate bytes), its CRC-32 checked when the member has been read
to its end, as ``zipfile`` would; a compressed one (``np.savez_compressed``) through ``zipfile``,
which copies every chunk three times (its buffer, the concatenation, the conversion).
"""

from __future__ import annotations

import io
import os
import stat
import struct
import zipfile
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO

import numpy as np
from numpy.lib import format as npformat
from numpy.typing import NDArray

from companion.errors import InputDataError

# A zip member's local file header (APPNOTE.TXT 4.3.7): signature, …, name length, extra length.
_LOCAL_HEADER = struct.Struct("<4s2B4HL2L2H")
_LOCAL_SIGNATURE = b"PK\x03\x04"
_NAME_LENGTH, _EXTRA_LENGTH = 10, 11


class _StoredMember:
    """An uncompressed zip member read from its own file handle, CRC-checked at its end."""

    def __init__(self, path: Path, info: zipfile.ZipInfo) -> None:
        self._f: io.BufferedReader = open(path, "rb")  # noqa: SIM115  # closed by close()
        try:
            self._f.seek(info.header_offset)
            header = self._f.read(_LOCAL_HEADER.size)
            if len(header) != _LOCAL_HEADER.size:
                raise InputDataError(f"{path}: {info.filename} is truncated")
            fields = _LOCAL_HEADER.unpack(header)
            if fields[0] != _LOCAL_SIGNATURE:
                raise InputDataError(f"{path}: {info.filename}: bad zip member header")
            self._f.seek(fields[_NAME_LENGTH] + fields[_EXTRA_LENGTH], 1)
        except BaseException:
            self._f.close()
            raise
        self._path = path
        self._name = info.filename
        self._remaining = info.file_size
        self._expected_crc = info.CRC
        self._crc = 0

    def close(self) -> None:
        self._f.close()

    def read(self, size: int = -1, /) -> bytes:
        size = self._remaining if size < 0 else min(size, self._remaining)
        data = self._f.read(size)
        self._account(memoryview(data))
        return data

    def readinto(self, buf: memoryview) -> int:
        view = buf[:self._remaining]
        got = self._f.readinto(view)
        self._account(view[:got])
        return got

    def _account(self, data: memoryview) -> None:
        self._crc = zlib.crc32(data, self._crc)
        self._remaining -= len(data)
        if self._remaining == 0 and self._crc != self._expected_crc:
            raise InputDataError(f"{self._path}: {self._name} is corrupt (CRC-32 mismatch)")


class NpzStream:
    """Row-chunked access to the members of an .npz (compressed or not)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        # Only a regular file has an end to find the zip directory from: zipfile reads a device
        # such as /dev/zero until memory runs out, and opening a pipe blocks for a writer.
        try:
            mode = os.stat(self.path).st_mode
        except FileNotFoundError:
            raise InputDataError(f"{self.path}: file not found") from None
        except OSError as exc:
            raise InputDataError(f"{self.path}: cannot read ({exc.strerror})") from None
        if not stat.S_ISREG(mode):
            raise InputDataError(f"{self.path}: not a regular file (an .npz is needed)")
        try:
            self._zip = zipfile.ZipFile(self.path)
        except FileNotFoundError:
            raise InputDataError(f"{self.path}: file not found") from None
        except (zipfile.BadZipFile, OSError) as exc:
            raise InputDataError(f"{self.path}: not an .npz file ({exc})") from None
        self._infos = {i.filename[:-4]: i for i in self._zip.infolist() if i.filename.endswith(".npy")}
        self.members = set(self._infos)

    def close(self) -> None:
        self._zip.close()

    def __enter__(self) -> NpzStream:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @contextmanager
    def _member(self, key: str) -> Iterator[_StoredMember | IO[bytes]]:
        if key not in self.members:
            raise InputDataError(f"{self.path}: missing array {key!r} (has: {', '.join(sorted(self.members))})")
        info = self._infos[key]
        try:
            if info.compress_type == zipfile.ZIP_STORED and not info.flag_bits & 0x1:  # not encrypted
                member = _StoredMember(self.path, info)
                try:
                    yield member
                finally:
                    member.close()
            else:
                with self._zip.open(info) as f:
                    yield f
        except (zipfile.BadZipFile, zlib.error, EOFError) as exc:  # zipfile's CRC check, inflating
            raise InputDataError(f"{self.path}: array {key!r} is corrupt ({exc})") from None
        except OSError as exc:
            raise InputDataError(f"{self.path}: cannot read array {key!r} ({exc})") from None

    @contextmanager
    def _open(self, key: str) -> Iterator[tuple[_StoredMember | IO[bytes], tuple[int, ...], np.dtype[np.generic]]]:
        with self._member(key) as f:
            try:
                version = npformat.read_magic(f)
                if version == (1, 0):
                    shape, fortran, dtype = npformat.read_array_header_1_0(f)
                else:
                    shape, fortran, dtype = npformat.read_array_header_2_0(f)
            except ValueError as exc:
                raise InputDataError(f"{self.path}: array {key!r} is not a .npy array ({exc})") from None
            if fortran and len(shape) > 1:
                raise InputDataError(f"{self.path}: array {key!r} is Fortran-ordered; save it C-ordered")
            if dtype.hasobject:
                raise InputDataError(f"{self.path}: array {key!r} holds Python objects")
            yield f, shape, dtype

    def shape(self, key: str) -> tuple[int, ...]:
        with self._open(key) as (_, shape, _dtype):
            return shape

    def read(self, key: str) -> NDArray[np.float64]:
        """Whole (small) array as float64."""
        parts = list(self.chunks(key, 1 << 20))
        return np.concatenate(parts) if parts else np.empty(self.shape(key))

    def chunks(self, key: str, rows: int) -> Iterator[NDArray[np.float64]]:
        """Consecutive row blocks of `key` as float64 (each a new array the caller may keep)."""
        with self._open(key) as (f, shape, dtype):
            row_items = int(np.prod(shape[1:])) if len(shape) > 1 else 1
            row_bytes = row_items * dtype.itemsize
            remaining = shape[0] if shape else 1
            direct = isinstance(f, _StoredMember) and dtype == np.float64  # native float64: no conversion
            while remaining > 0:
                n = min(rows, remaining)
                if direct:
                    assert isinstance(f, _StoredMember)
                    block = np.empty((n, *shape[1:]))
                    got = f.readinto(block.data.cast("B"))
                    if got != n * row_bytes:
                        raise InputDataError(f"{self.path}: array {key!r} is truncated")
                else:
                    buf = f.read(n * row_bytes)
                    if len(buf) != n * row_bytes:
                        raise InputDataError(f"{self.path}: array {key!r} is truncated")
                    block = np.frombuffer(buf, dtype=dtype).reshape((n, *shape[1:])).astype(np.float64)
                yield block
                remaining -= n

