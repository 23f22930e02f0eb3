"""What every replay shares: loading the config, pushing chunks, and the summary it prints."""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.config import Config, default_config_path, load_config
from companion.errors import InputDataError
from companion.estimator.base import ArrayErrors, GyroErrors, Windows
from companion.estimator.base import concat_windows as _concat
from companion.estimator.driver import WindowDriver
from companion.estimator.leak_check import LeakCheck

Array = NDArray[np.float64]

# Samples pushed per call in replays: large enough to amortise Python, small enough to stream.
CHUNK_SAMPLES = 50_000


def replay_config(config_path: str | None, method: str | None) -> Config:
    """The config a replay runs with: the file (default config/default.yaml), --method applied."""
    cfg = load_config(config_path or default_config_path())
    return cfg.with_method(method) if method else cfg


def run_chunks(drv: WindowDriver, chunks: Iterable[tuple[Array, Array]]) -> Iterator[Windows]:
    """Push (gyro, accel) chunks through the driver, yielding each chunk's completed windows."""
    for gyro, accel in chunks:
        out = drv.push(gyro, accel)
        if out.end_sample.size:
            yield out


def array_chunks(gyro: Array, accel: Array, chunk: int = CHUNK_SAMPLES) -> Iterator[tuple[Array, Array]]:
    for i in range(0, gyro.shape[0], chunk):
        yield gyro[i:i + chunk], accel[i:i + chunk]


def all_windows(parts: list[Windows]) -> Windows:
    """All windows of a run; an input shorter than one window is a user error."""
    if not parts:
        raise InputDataError("no complete filter window: the input is shorter than one window")
    return _concat(parts, 0)


def nis_mean(win: Windows) -> float | None:
    """Mean NIS per degree of freedom over the windows that had a measurement."""
    finite = win.nis[np.isfinite(win.nis)]
    return float(np.mean(finite)) if finite.size else None


def estimate_summary(win: Windows) -> dict[str, Any]:
    """The final bias, its σ and the mean NIS: the part of every replay's JSON about the estimate."""
    return {
        "windows": int(win.end_sample.size),
        "final_gyro_bias_rad_s": [float(v) for v in win.gyro_bias_rad_s[-1]],
        "final_gyro_bias_std_rad_s": [float(v) for v in win.gyro_bias_std_rad_s[-1]],
        "nis_mean": nis_mean(win),
    }


class SummaryStream:
    """``estimate_summary`` of a run whose windows are not kept: the last part and running NIS
    sums only, so a replay's memory does not grow with its length (~230 B per window otherwise,
    17 MB an hour at 20 windows/s)."""

    def __init__(self) -> None:
        self.windows = 0
        self.last: Windows | None = None
        self._nis_sum = 0.0
        self._nis_n = 0

    def add(self, part: Windows) -> None:
        self.windows += int(part.end_sample.size)
        finite = part.nis[np.isfinite(part.nis)]
        self._nis_sum += float(np.sum(finite))
        self._nis_n += int(finite.size)
        self.last = part

    def summary(self) -> dict[str, Any]:
        if self.last is None:
            raise InputDataError("no complete filter window: the input is shorter than one window")
        return {
            "windows": self.windows,
            "final_gyro_bias_rad_s": [float(v) for v in self.last.gyro_bias_rad_s[-1]],
            "final_gyro_bias_std_rad_s": [float(v) for v in self.last.gyro_bias_std_rad_s[-1]],
            "nis_mean": self._nis_sum / self._nis_n if self._nis_n else None,
        }


def gyro_error_summary(errors: GyroErrors | None) -> dict[str, Any]:
    """The estimated gyro scale factors and cross-axis terms (None without gyro error states)."""
    if errors is None:
        return {"gyro_errors": None}
    K, std = errors
    return {"gyro_errors": {
        "scale_factor": [float(v) for v in np.diag(K)],
        "scale_factor_sigma": [float(v) for v in np.diag(std)],
        "matrix": [[float(v) for v in row] for row in K],  # K: ω_g = (I + K) ω + bias
        "matrix_sigma": [[float(v) for v in row] for row in std],
    }}


def array_error_parts(rows: Array, axes_b: Array) -> tuple[Array, Array]:
    """(scale errors (m,), axis tilts (m, 3) rad) of error rows D_i = δs_i n_i + δn_i."""
    scale = np.einsum("ic,ic->i", rows, axes_b)
    return scale, rows - scale[:, None] * axes_b


def array_error_summary(errors: ArrayErrors | None, axes_b: Array) -> dict[str, Any]:
    """The self-calibration's estimate per channel: scale error and axis tilt with their σ."""
    if errors is None:
        return {"self_calibration": None}
    scale, tilt = array_error_parts(errors.rows, axes_b)
    m = axes_b.shape[0]
    scale_sd, tilt_sd = np.empty(m), np.empty(m)
    for i in range(m):
        n = axes_b[i]
        C = errors.cov[3 * i:3 * i + 3, 3 * i:3 * i + 3]
        scale_sd[i] = math.sqrt(max(float(n @ C @ n), 0.0))
        perp = np.eye(3) - np.outer(n, n)
        tilt_sd[i] = math.sqrt(max(float(np.trace(perp @ C @ perp)), 0.0))  # of |δn| (2 dof)
    return {"self_calibration": {
        "scale_error": [float(v) for v in scale], "scale_error_sigma": [float(v) for v in scale_sd],
        "axis_tilt_mrad": [float(v) for v in 1e3 * np.linalg.norm(tilt, axis=1)],
        "axis_tilt_sigma_mrad": [float(v) for v in 1e3 * tilt_sd],
        "rows": [[float(v) for v in row] for row in errors.rows],
    }}


def calibration_summary(check: LeakCheck | None, window_s: float) -> dict[str, Any]:
    """The calibration check's verdict (estimator.leak_check): ``calibration_suspect`` is whether
    any test over the run failed (None for a method without the check); times from the first
    filtered sample."""
    if check is None:
        return {"calibration_suspect": None, "calibration_check": None}
    first, worst, last = check.first_suspect, check.worst, check.last
    return {
        "calibration_suspect": first is not None,
        "calibration_check": {
            "tests": check.tests,
            "suspect_at_s": None if first is None else first.window * window_s,
            "suspect_at_end": check.suspect,
            "chi2_last": None if last is None else last.chi2,
            "chi2_worst": None if worst is None else worst.chi2,
            "dof": None if last is None else last.dof,
            "threshold": None if last is None else last.threshold,
        },
    }


def peak_rss_mb() -> float | None:
    """This process's peak resident memory (VmHWM), MB; None where /proc is unavailable."""
    try:
        with open("/proc/self/status", encoding="ascii") as status:
            for line in status:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None
