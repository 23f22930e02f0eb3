"""`companion replay --input`: recorded samples on one grid, streamed through the filter."""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.errors import InputDataError
from companion.estimator.attitude import gravity_alignment
from companion.estimator.startup import array_specific_force, given_attitude_sigma, gravity_attitude_sigma, in_flight
from companion.ingest.build import align_at_rest_cfg, calibrated_accel, layout_model, start_driver
from companion.process import process_age_s
from companion.progress import Progress
from companion.replay.grid import check_grid
from companion.replay.npzstream import NpzStream
from companion.replay.output import write_estimate
from companion.replay.summary import (
    CHUNK_SAMPLES,
    SummaryStream,
    all_windows,
    calibration_summary,
    estimate_summary,
    gyro_error_summary,
    peak_rss_mb,
    replay_config,
    run_chunks,
)

Array = NDArray[np.float64]


def replay_npz(path: str, config_path: str | None, method: str | None, output: str | None, rest: bool,
               progress: Progress | None) -> dict[str, Any]:
    """Stream an .npz of samples through the filter: memory stays bounded whatever the length."""
    t_start = time.perf_counter()
    cfg = replay_config(config_path, method)
    m = len(cfg.array.accelerometers)
    with NpzStream(path) as npz:
        n = _check_shapes(npz, m)
        t_head = next(npz.chunks("t_s", 2))
        check_grid(npz.chunks("t_s", CHUNK_SAMPLES), cfg.filter.sample_rate_hz, path)
        n_align = min(n, round(cfg.filter.align_s * cfg.filter.sample_rate_hz))
        head_g = next(npz.chunks("gyro_rad_s", max(1, n_align)))
        head_a = next(npz.chunks("accel_m_s2", max(1, n_align)))
        q0 = _unit_quaternion(npz.read("q0_nb").reshape(4), path) if "q0_nb" in npz.members else None
        # Specific force for alignment: the flight controller's accelerometer if recorded, else the
        # array's least-squares force over the first filter.align_s (valid at rest).
        f_b = (_finite_force(next(npz.chunks("fc_accel_m_s2", max(1, n_align))), path)
               if "fc_accel_m_s2" in npz.members
               else array_specific_force(layout_model(cfg), calibrated_accel(cfg, head_a))[None, :])
        # A q0_nb that comes with the recording is given (startup.GIVEN_ATTITUDE_SIGMA_RAD); from
        # gravity the heading is unknown.
        if rest:
            alignment = align_at_rest_cfg(cfg, head_g, f_b, q0, accel_m_s2=head_a,
                                          reference_sigma_rad=given_attitude_sigma())
        elif q0 is not None:
            alignment = in_flight(q0)
        else:
            alignment = in_flight(gravity_alignment(f_b),
                                  attitude_sigma_rad=gravity_attitude_sigma(cfg.sensors.accel.bias_sigma_m_s2))
        drv = start_driver(cfg, alignment)
        total = max(1, n - alignment.start_sample)
        startup_s: list[float | None] = []  # process age when the first sample reaches the filter
        chunks = run_chunks(drv, _first_noted(_sample_chunks(npz, path, alignment.start_sample, progress, total),
                                              startup_s))
        if output:
            win = all_windows(list(chunks))  # every window goes to the file
            summary = estimate_summary(win)
        else:
            stream = SummaryStream()  # nothing kept per window: memory bounded whatever the length
            for part in chunks:
                stream.add(part)
            summary = stream.summary()
        t0 = float(t_head[0])
    if output:
        t_end = t0 + (alignment.start_sample + win.end_sample) / cfg.filter.sample_rate_hz
        write_estimate(output, t_end, win)
    return {
        "input": path, "method": cfg.filter.method, "samples": int(n - alignment.start_sample),
        **summary, "rejected_windows": drv.estimator.rejected_total,
        "clamped_radicands": drv.estimator.clamped_total, "latitude_deg": cfg.navigation.latitude_deg,
        **calibration_summary(drv.estimator.calibration_check, cfg.filter.window_s),
        **gyro_error_summary(drv.estimator.gyro_errors),
        "output": output, "wall_s": time.perf_counter() - t_start, "peak_rss_mb": peak_rss_mb(),
        "startup_s": startup_s[0] if startup_s else None,
    }


def _unit_quaternion(q: Array, path: str) -> Array:
    """q0_nb as given, if it is one: finite and of unit norm (to 1e-3; it is normalised)."""
    norm = float(np.linalg.norm(q))
    if not (np.all(np.isfinite(q)) and abs(norm - 1.0) <= 1e-3):
        raise InputDataError(f"{path}: q0_nb must be a unit quaternion (scalar first), got {q.tolist()}")
    return np.asarray(q / norm, dtype=float)


def _finite_force(f_b: Array, path: str) -> Array:
    """The flight controller's specific force used for the alignment: finite, and not zero."""
    if not np.all(np.isfinite(f_b)):
        raise InputDataError(f"{path}: fc_accel_m_s2 holds non-finite values at row "
                             f"{int(np.argmax(~np.isfinite(f_b).all(axis=1)))}")
    mean_norm = float(np.linalg.norm(f_b.mean(axis=0)))
    if not mean_norm > 1.0:
        raise InputDataError(f"{path}: fc_accel_m_s2 averages {mean_norm:.3g} m/s² over the alignment: not a "
                             "specific force in m/s² (gravity alone is 9.8)")
    return f_b


def _first_noted(parts: Iterator[tuple[Array, Array]], note: list[float | None]) -> Iterator[tuple[Array, Array]]:
    """`parts` unchanged; the process's age when the first one is taken goes into `note`."""
    for part in parts:
        if not note:
            note.append(process_age_s())
        yield part


def _sample_chunks(npz: NpzStream, path: str, skip: int, progress: Progress | None,
                   total: int) -> Iterator[tuple[Array, Array]]:
    """(gyro, accel) blocks from the file, after the first `skip` rows, checked finite."""
    row = 0
    done = 0
    for g, a in zip(npz.chunks("gyro_rad_s", CHUNK_SAMPLES), npz.chunks("accel_m_s2", CHUNK_SAMPLES),
                    strict=True):
        first = row
        row += g.shape[0]
        if row <= skip:
            continue
        cut = max(0, skip - first)
        g, a = g[cut:], a[cut:]
        # A sum is finite only if every term is (NaN and ±inf propagate; an overflow to inf just
        # takes the row-wise look): one pass instead of three.
        with np.errstate(over="ignore", invalid="ignore"):
            sums_finite = bool(np.isfinite(g.sum()) and np.isfinite(a.sum()))
        if not sums_finite:
            finite = np.isfinite(g).all(axis=1) & np.isfinite(a).all(axis=1)
            if not finite.all():
                bad = first + cut + int(np.argmax(~finite))
                raise InputDataError(f"{path}: non-finite sample at row {bad}")
        done += g.shape[0]
        yield g, a
        if progress is not None:
            progress(done / total)


def _check_shapes(npz: NpzStream, m: int) -> int:
    t_shape = npz.shape("t_s")
    if len(t_shape) != 1:
        raise InputDataError(f"{npz.path}: t_s must have shape (n,), got {t_shape}")
    n = t_shape[0]
    if n < 2:
        raise InputDataError(f"{npz.path}: {n} samples; a replay needs at least one filter window of them")
    if "q0_nb" in npz.members and npz.shape("q0_nb") not in ((4,), (1, 4)):
        raise InputDataError(f"{npz.path}: q0_nb must have shape (4,) (a unit quaternion, scalar first), "
                             f"got {npz.shape('q0_nb')}")
    if "fc_accel_m_s2" in npz.members and npz.shape("fc_accel_m_s2") != (n, 3):
        raise InputDataError(f"{npz.path}: fc_accel_m_s2 must have shape ({n}, 3), got {npz.shape('fc_accel_m_s2')}")
    g_shape = npz.shape("gyro_rad_s")
    if g_shape != (n, 3):
        raise InputDataError(f"{npz.path}: gyro_rad_s must have shape ({n}, 3), got {g_shape}")
    a_shape = npz.shape("accel_m_s2")
    if a_shape != (n, m):
        raise InputDataError(f"{npz.path}: accel_m_s2 must have shape ({n}, {m}) for the {m} "
                             f"accelerometers of the config, got {a_shape}")
    return n
