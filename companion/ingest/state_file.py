"""Save the drift estimate atomically and resume it after a restart (``service.state_file``).

The file is JSON (readable, diffable) with the filter's state vector and covariance, so a restart
resumes the full estimate (gyro and accelerometer biases with their uncertainty), not only the
bias.  Writing goes to a temporary file in the same directory, flushed and fsync'ed, then
``os.replace``-d over the old one: a crash or power loss leaves either the old or the new file,
never a torn one.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.errors import ConfigError, InputDataError

Array = NDArray[np.float64]
FORMAT_VERSION = 1


@dataclass(frozen=True, slots=True)
class SavedState:
    method: str
    x: Array  # filter state vector (method specific)
    P: Array  # its covariance
    gyro_bias_rad_s: Array  # (3,) body FRD
    gyro_bias_std_rad_s: Array  # (3,)
    accel_bias: Array  # (k,) m/s² (ekf) or rad/s (paper)
    saved_unix_s: float  # wall clock: for people reading the file, never for scheduling


def check_writable(path: str) -> None:
    """At start-up: the state file's directory must exist and be writable (ConfigError if not)."""
    directory = Path(path).resolve().parent
    if not directory.is_dir():
        raise ConfigError(f"service.state_file: directory {directory} does not exist")
    if not os.access(directory, os.W_OK):
        raise ConfigError(f"service.state_file: directory {directory} is not writable")


def save_state(path: str | Path, state: SavedState) -> None:
    """Write atomically; raises OSError (the caller reports it and keeps running)."""
    p = Path(path)
    doc: dict[str, Any] = {
        "version": FORMAT_VERSION, "method": state.method, "saved_unix_s": state.saved_unix_s,
        "gyro_bias_rad_s": state.gyro_bias_rad_s.tolist(),
        "gyro_bias_std_rad_s": state.gyro_bias_std_rad_s.tolist(),
        "accel_bias": state.accel_bias.tolist(), "x": state.x.tolist(), "P": state.P.tolist(),
    }
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.resolve().parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            json.dump(doc, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, p)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _array(doc: dict[str, Any], key: str, path: Path, ndim: int) -> Array:
    try:
        value = np.asarray(doc[key], dtype=float)
    except (KeyError, TypeError, ValueError):
        raise InputDataError(f"{path}: state file has no valid {key!r}") from None
    if value.ndim != ndim or not np.all(np.isfinite(value)):
        raise InputDataError(f"{path}: state file {key!r} must be a finite {ndim}-d array")
    return value


def load_state(path: str | Path) -> SavedState | None:
    """The saved estimate, or None when there is no file; InputDataError when it is unusable."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise InputDataError(f"{p}: cannot read state file ({exc.strerror})") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputDataError(f"{p}: state file is not valid JSON ({exc.msg})") from None
    if not isinstance(doc, dict) or doc.get("version") != FORMAT_VERSION:
        raise InputDataError(f"{p}: not a state file of version {FORMAT_VERSION}")
    method = doc.get("method")
    if not isinstance(method, str):
        raise InputDataError(f"{p}: state file has no method")
    x = _array(doc, "x", p, 1)
    P = _array(doc, "P", p, 2)
    if P.shape != (x.shape[0], x.shape[0]):
        raise InputDataError(f"{p}: state file P has shape {P.shape}, x has {x.shape}")
    bias = _array(doc, "gyro_bias_rad_s", p, 1)
    std = _array(doc, "gyro_bias_std_rad_s", p, 1)
    if bias.shape != (3,) or std.shape != (3,):
        raise InputDataError(f"{p}: state file gyro bias must have 3 elements")
    saved = doc.get("saved_unix_s", math.nan)
    return SavedState(method, x, P, bias, std, _array(doc, "accel_bias", p, 1),
                      float(saved) if isinstance(saved, int | float) else math.nan)


def now_unix_s() -> float:
    return time.time()
