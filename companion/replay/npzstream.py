"""Read arrays from an .npz in row chunks without loading them whole (replays of hours of data)."""

from __future__ import annotations

import zipfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO

import numpy as np
from numpy.lib import format as npformat
from numpy.typing import NDArray

from companion.errors import InputDataError


class NpzStream:
    """Row-chunked access to the members of an .npz (compressed or not)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            self._zip = zipfile.ZipFile(self.path)
        except FileNotFoundError:
            raise InputDataError(f"{self.path}: file not found") from None
        except (zipfile.BadZipFile, OSError) as exc:
            raise InputDataError(f"{self.path}: not an .npz file ({exc})") from None
        self.members = {n[:-4] for n in self._zip.namelist() if n.endswith(".npy")}

    def close(self) -> None:
        self._zip.close()

    def __enter__(self) -> NpzStream:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @contextmanager
    def _open(self, key: str) -> Iterator[tuple[IO[bytes], tuple[int, ...], np.dtype[np.generic]]]:
        if key not in self.members:
            raise InputDataError(f"{self.path}: missing array {key!r} (has: {', '.join(sorted(self.members))})")
        with self._zip.open(f"{key}.npy") as f:
            version = npformat.read_magic(f)
            if version == (1, 0):
                shape, fortran, dtype = npformat.read_array_header_1_0(f)
            else:
                shape, fortran, dtype = npformat.read_array_header_2_0(f)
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
        """Consecutive row blocks of `key` as float64."""
        with self._open(key) as (f, shape, dtype):
            row_items = int(np.prod(shape[1:])) if len(shape) > 1 else 1
            row_bytes = row_items * dtype.itemsize
            remaining = shape[0] if shape else 1
            while remaining > 0:
                n = min(rows, remaining)
                buf = f.read(n * row_bytes)
                if len(buf) != n * row_bytes:
                    raise InputDataError(f"{self.path}: array {key!r} is truncated")
                block = np.frombuffer(buf, dtype=dtype).reshape((n, *shape[1:]))
                yield block.astype(np.float64)
                remaining -= n
