"""Save the drift estimate atomically and resume it after a restart (``service.state_file``).

The file is JSON (readable, diffable) with the filter's state vector and covariance, so a restart
resumes the full estimate (gyro and accelerometer biases with their uncertainty), not only the
bias.  Writing goes to a temporary file in the same directory, flushed and fsync'ed, then
``os.replace``-d over the old one: a crash or power loss leaves either the old or the new file,
never a torn one; the directory is fsync'ed after the rename so the new name itself survives a
power cut.

What is refused, so a restart never resumes a wrong estimate:

* saving while the health is DEGRADED or FAILED (``save_state`` takes the health): the file
  keeps the last estimate made while the service was healthy;
* loading a file whose layout fingerprint (accelerometer positions and axes, method, state size)
  differs from the config's: a re-ordered or moved array would import x and P into the wrong
  channels;
* loading a file older than ``service.state_max_age_s`` (or stamped in the future): the bias
  drifts with time and temperature, and an old one is a worse start than the prior.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from companion.errors import ConfigError, InputDataError
from companion.records import record

if TYPE_CHECKING:
    from companion.config import Config

Array = NDArray[np.float64]
FORMAT_VERSION = 2  # 2: layout fingerprint
# A file stamped this far ahead of the clock is not believed (s): the clock or the file is wrong.
_FUTURE_TOLERANCE_S = 3600.0
# Health states (``companion.service.health.Health`` values) in which nothing is saved.
UNHEALTHY = ("degraded", "failed")


@record
class SavedState:
    method: str
    x: Array  # filter state vector (method specific)
    P: Array  # its covariance
    gyro_bias_rad_s: Array  # (3,) body FRD
    gyro_bias_std_rad_s: Array  # (3,)
    accel_bias: Array  # (k,) m/s² (ekf) or rad/s (paper)
    saved_unix_s: float  # wall clock: for the age limit and people reading the file, never for scheduling


def layout_fingerprint(positions_b_m: Array, axes_b: Array, method: str, state_size: int) -> str:
    """A short hash of what the saved x and P are laid out by (positions/axes to 0.1 mm / 1e-6)."""
    doc = json.dumps({"positions_mm": np.round(np.asarray(positions_b_m) * 1e4).astype(int).tolist(),
                      "axes": np.round(np.asarray(axes_b) * 1e6).astype(int).tolist(),
                      "method": method, "state_size": int(state_size)}, sort_keys=True)
    return hashlib.sha256(doc.encode("ascii")).hexdigest()[:16]


def fingerprint_for(cfg: Config, method: str, state_size: int) -> str:
    return layout_fingerprint(cfg.array.positions_b_m, cfg.array.axes_b, method, state_size)


def check_writable(path: str, key: str = "service.state_file") -> None:
    """At start-up: the directory of the file at `path` (config key `key`) must exist and be
    writable (ConfigError naming the key if not)."""
    directory = Path(path).resolve().parent
    if not directory.is_dir():
        raise ConfigError(f"{key}: directory {directory} does not exist")
    if not os.access(directory, os.W_OK):
        raise ConfigError(f"{key}: directory {directory} is not writable")


def save_state(path: str | Path, state: SavedState, *, health: str, cfg: Config | None = None) -> bool:
    """Write atomically unless ``health`` (a ``Health`` value) is degraded or failed (then False).

    ``cfg`` gives the layout fingerprint (without it the file has none and ``load_state`` with a
    config refuses it).  Raises OSError (the caller reports it and keeps running).
    """
    if health in UNHEALTHY:
        return False
    p = Path(path)
    fingerprint = None if cfg is None else fingerprint_for(cfg, state.method, state.x.shape[0])
    doc: dict[str, Any] = {
        "version": FORMAT_VERSION, "method": state.method, "saved_unix_s": state.saved_unix_s,
        "layout_fingerprint": fingerprint,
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
    _fsync_directory(p.resolve().parent)
    return True


def _fsync_directory(directory: Path) -> None:
    """Make a rename in ``directory`` durable (the new directory entry reaches the disk)."""
    fd = os.open(directory, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _array(doc: dict[str, Any], key: str, path: Path, ndim: int) -> Array:
    try:
        value = np.asarray(doc[key], dtype=float)
    except (KeyError, TypeError, ValueError):
        raise InputDataError(f"{path}: state file has no valid {key!r}") from None
    if value.ndim != ndim or not np.all(np.isfinite(value)):
        raise InputDataError(f"{path}: state file {key!r} must be a finite {ndim}-d array")
    return value


def load_state(path: str | Path, *, cfg: Config | None = None, max_age_s: float | None = None,
               now_unix_s: float | None = None) -> SavedState | None:
    """The saved estimate, or None when there is no file; InputDataError when it is unusable.

    With ``cfg`` the file's layout fingerprint must match it; with ``max_age_s`` the file must
    be younger than that (by ``now_unix_s``, default the clock) and not from the future.
    """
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
    saved_s = float(saved) if isinstance(saved, int | float) and not isinstance(saved, bool) else math.nan
    if cfg is not None:
        want = fingerprint_for(cfg, method, x.shape[0])
        have = doc.get("layout_fingerprint")
        if have != want:
            raise InputDataError(f"{p}: state file was saved for another array layout or method "
                                 f"(fingerprint {have}, config {want})")
    if max_age_s is not None:
        now = time.time() if now_unix_s is None else now_unix_s
        age = now - saved_s
        if not math.isfinite(age):
            raise InputDataError(f"{p}: state file has no valid saved_unix_s")
        if age > max_age_s:
            raise InputDataError(f"{p}: state file is {age / 86400:.1f} days old (limit {max_age_s / 86400:g})")
        if age < -_FUTURE_TOLERANCE_S:
            raise InputDataError(f"{p}: state file is stamped {-age:.0f} s in the future")
    return SavedState(method, x, P, bias, std, _array(doc, "accel_bias", p, 1), saved_s)


def now_unix_s() -> float:
    return time.time()
