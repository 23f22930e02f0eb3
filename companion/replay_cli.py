"""The three sources of `companion replay`: a scenario, an .npz of samples, a .tlog."""

from __future__ import annotations

import argparse
import dataclasses
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.config import Config, default_config_path, load_config
from companion.errors import ConfigError, InputDataError
from companion.estimate_io import write_estimate
from companion.npzstream import NpzStream
from companion.pipeline import (
    CHUNK_SAMPLES,
    Progress,
    align_at_rest,
    array_specific_force,
    concat_windows,
    in_flight,
    layout_model,
    run_chunks,
    start_filter,
)

Array = NDArray[np.float64]


def main(args: argparse.Namespace, progress: Progress | None) -> dict[str, Any]:
    if args.scenario:
        return _scenario(args, progress)
    if args.input:
        return replay_npz(args.input, args.config, args.method, args.output, args.rest, progress)
    from companion.tlog_replay import replay_tlog

    result: dict[str, Any] = replay_tlog(args.tlog, args.config, args.method, args.output, progress)
    return result


def _scenario(args: argparse.Namespace, progress: Progress | None) -> dict[str, Any]:
    from companion.replay import replay_scenario, scenario_alignment, scenario_config
    from companion.sim.scenario import load_scenario

    scenario = load_scenario(args.scenario)
    if args.duration is not None:
        if not args.duration > scenario.rest_s:
            raise ConfigError(f"--duration: must be longer than the scenario's rest ({scenario.rest_s:g} s)")
        scenario = dataclasses.replace(scenario, duration_s=float(args.duration))
    cfg = scenario_config(scenario, args.config, args.method)
    summary, run, win = replay_scenario(scenario, cfg, args.seed, progress)
    if args.output:
        start = scenario_alignment(run, cfg).start_sample
        idx = np.minimum(start + win.end_sample, run.truth.t_s.shape[0] - 1)
        write_estimate(args.output, run.truth.t_s[idx], win, win.gyro_end_rad_s)
        summary["output"] = args.output
    return summary


def _load_cfg(config_path: str | None, method: str | None) -> Config:
    cfg = load_config(config_path or default_config_path())
    return cfg.with_method(method) if method else cfg


def replay_npz(path: str, config_path: str | None, method: str | None, output: str | None, rest: bool,
               progress: Progress | None) -> dict[str, Any]:
    """Stream an .npz of samples through the filter: memory stays bounded whatever the length."""
    t_start = time.perf_counter()
    cfg = _load_cfg(config_path, method)
    m = len(cfg.array.accelerometers)
    with NpzStream(path) as npz:
        n = _check_shapes(npz, m)
        t_head = next(npz.chunks("t_s", 2))
        if t_head.shape[0] >= 2:
            fs = 1.0 / float(t_head[1] - t_head[0])
            if abs(fs - cfg.filter.sample_rate_hz) > 1e-3 * cfg.filter.sample_rate_hz:
                raise InputDataError(f"{path}: samples are at {fs:.6g} Hz but filter.sample_rate_hz is "
                                     f"{cfg.filter.sample_rate_hz:g}; resample or change the config")
        n_align = min(n, round(cfg.filter.align_s * cfg.filter.sample_rate_hz))
        head_g = next(npz.chunks("gyro_rad_s", max(1, n_align)))
        head_a = next(npz.chunks("accel_m_s2", max(1, n_align)))
        q0 = npz.read("q0_nb").reshape(4) if "q0_nb" in npz.members else None
        # Specific force for alignment: the flight controller's accelerometer if recorded, else the
        # array's least-squares force over the first filter.align_s (valid at rest).
        f_b = (next(npz.chunks("fc_accel_m_s2", max(1, n_align))) if "fc_accel_m_s2" in npz.members
               else array_specific_force(layout_model(cfg), head_a)[None, :])
        if rest:
            alignment = align_at_rest(cfg, head_g, f_b, q0)
        elif q0 is not None:
            alignment = in_flight(q0)
        else:
            from companion.estimator.attitude import gravity_alignment

            alignment = in_flight(gravity_alignment(f_b))
        flt = start_filter(cfg, alignment)
        total = max(1, n - alignment.start_sample)
        parts = list(run_chunks(flt, _sample_chunks(npz, path, alignment.start_sample, progress, total)))
        t0 = float(t_head[0])
    win = concat_windows(parts)
    fs = cfg.filter.sample_rate_hz
    t_end = t0 + (alignment.start_sample + win.end_sample) / fs
    if output:
        write_estimate(output, t_end, win, win.gyro_end_rad_s)
    finite = win.nis[np.isfinite(win.nis)]
    return {
        "input": path, "method": cfg.filter.method, "samples": int(n - alignment.start_sample),
        "windows": int(win.end_sample.size), "rejected_windows": flt.rejected_total,
        "clamped_radicands": flt.clamped_total,
        "final_gyro_bias_rad_s": [float(v) for v in win.gyro_bias_rad_s[-1]],
        "final_gyro_bias_std_rad_s": [float(v) for v in win.gyro_bias_std_rad_s[-1]],
        "nis_mean": float(np.mean(finite)) if finite.size else None,
        "output": output, "wall_s": time.perf_counter() - t_start, "peak_rss_mb": peak_rss_mb(),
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
    g_shape = npz.shape("gyro_rad_s")
    if g_shape != (n, 3):
        raise InputDataError(f"{npz.path}: gyro_rad_s must have shape ({n}, 3), got {g_shape}")
    a_shape = npz.shape("accel_m_s2")
    if a_shape != (n, m):
        raise InputDataError(f"{npz.path}: accel_m_s2 must have shape ({n}, {m}) for the {m} "
                             f"accelerometers of the config, got {a_shape}")
    return n
