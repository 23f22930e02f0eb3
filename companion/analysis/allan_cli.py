"""`companion allan`: noise figures for the config from a still recording (.npz or .tlog).

Reads the recording in chunks into block means (``allan.BlockAverager``), so an hour at 5 kHz
stays small in memory, then fits every gyro axis and accelerometer channel (``allan.fit_sensor``)
and prints the ``sensors:`` section ready to paste into a config (or JSON with exactly its keys).
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Iterator
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.analysis import allan
from companion.errors import InputDataError
from companion.progress import Progress, progress_printer
from companion.records import record

Array = NDArray[np.float64]
_CHUNK_ROWS = 200_000
# A still recording's sample rate (Hz) outside these bounds means t_s is not in seconds.
_MIN_RATE_HZ = 10.0
_MAX_RATE_HZ = 1e6
_TLOG_FLUSH = 20_000  # samples collected from messages before they are block-averaged


@record
class StillRecording:
    """Block means of a still recording: gyro (n, 3) rad/s and accelerometers (n', m) m/s²."""

    source: str
    gyro_means: Array
    gyro_base_rate_hz: float
    gyro_rate_hz: float
    accel_means: Array
    accel_base_rate_hz: float
    accel_rate_hz: float


def _grid_step(t_chunks: Iterator[Array], n: int) -> float:
    """Least-squares slope of the stamps against their index, streamed (µs-safe: t − t₀, i − n/2)."""
    t0: float | None = None
    s_t = s_it = 0.0
    row = 0
    for c in t_chunks:
        if not c.shape[0]:
            continue
        t0 = float(c[0]) if t0 is None else t0
        i = np.arange(row, row + c.shape[0], dtype=float) - 0.5 * (n - 1)
        dt = np.asarray(c, dtype=float) - t0
        s_t += float(dt.sum())
        s_it += float(i @ dt)
        row += c.shape[0]
    s_ii = n * (n * n - 1) / 12.0  # Σ (i − (n−1)/2)²
    return float(s_it / s_ii) if s_ii > 0 and np.isfinite(s_t) else float("nan")


def read_npz(path: str, progress: Progress | None = None) -> StillRecording:
    """`t_s` (n,), `gyro_rad_s` (n, 3), `accel_m_s2` (n, channels) on one grid, streamed."""
    from companion.replay.grid import check_grid
    from companion.replay.npzstream import NpzStream

    with NpzStream(path) as npz:
        for key in ("t_s", "gyro_rad_s", "accel_m_s2"):
            if key not in npz.members:
                raise InputDataError(f"{path}: missing array {key!r} (a still recording needs t_s, gyro_rad_s, "
                                     "accel_m_s2)")
        t_shape = npz.shape("t_s")
        if len(t_shape) != 1 or t_shape[0] < 2:
            raise InputDataError(f"{path}: t_s must have shape (n,) with at least two samples, got {t_shape}")
        n = t_shape[0]
        g_shape, a_shape = npz.shape("gyro_rad_s"), npz.shape("accel_m_s2")
        if g_shape != (n, 3) or len(a_shape) != 2 or a_shape[0] != n:
            raise InputDataError(f"{path}: gyro_rad_s {g_shape} and accel_m_s2 {a_shape} must have {n} rows "
                                 "(gyro 3 columns)")
        # The step is the least-squares slope of t_s over the sample index, the whole recording's
        # (the stamps' jitter averages out); check_grid then finds any gap.
        step = _grid_step(npz.chunks("t_s", _CHUNK_ROWS), n)
        if not (step > 0 and np.isfinite(step) and _MIN_RATE_HZ <= 1.0 / step <= _MAX_RATE_HZ):
            raise InputDataError(f"{path}: t_s steps by {step:g} on average: it must increase, in seconds, at "
                                 f"{_MIN_RATE_HZ:g} Hz to {_MAX_RATE_HZ:g} Hz")
        fs = 1.0 / step
        # Gaps are judged (and counted) on the typical step; the rate itself is the fit's.
        check_grid(npz.chunks("t_s", _CHUNK_ROWS), None, path)
        block = allan.base_block(fs)
        g_avg, a_avg = allan.BlockAverager(block, 3), allan.BlockAverager(block, a_shape[1])
        done = 0
        for g, a in zip(npz.chunks("gyro_rad_s", _CHUNK_ROWS), npz.chunks("accel_m_s2", _CHUNK_ROWS), strict=True):
            if not (np.isfinite(g).all() and np.isfinite(a).all()):
                raise InputDataError(f"{path}: non-finite sample in rows {done}…{done + g.shape[0] - 1}")
            g_avg.push(g)
            a_avg.push(a)
            done += g.shape[0]
            if progress is not None:
                progress(0.5 * done / max(n, 1))
    return StillRecording(path, g_avg.means(), fs / block, fs, a_avg.means(), fs / block, fs)


def read_tlog(path: str, config_path: str | None, progress: Progress | None = None) -> StillRecording:
    """The configured gyro (HIGHRES_IMU by default) and the ACCEL_ARRAY batches of a .tlog."""
    from companion.config import default_config_path, load_config
    from companion.mavlink import messages as mm
    from companion.mavlink.tlog import read_tlog as records

    cfg = load_config(config_path or default_config_path())
    src = cfg.inputs.gyro
    if cfg.inputs.accel.message != "ACCEL_ARRAY":
        raise InputDataError(f"{path}: allan reads the array from ACCEL_ARRAY; the config takes it from "
                             f"{cfg.inputs.accel.message}")
    size = max(1, os.path.getsize(path)) if os.path.exists(path) else 1
    g_t: list[int] = []
    g_v: list[tuple[float, float, float]] = []
    a_v: list[float] = []
    channels = 0
    interval_us = 0
    g_avg: allan.BlockAverager | None = None
    a_avg: allan.BlockAverager | None = None
    g_first: list[int] = []
    consumed = 0
    records_read = 0

    def flush_gyro(final: bool) -> None:
        nonlocal g_avg
        if len(g_t) < (2 if final else _TLOG_FLUSH):
            return
        if g_avg is None:
            g_first.extend(g_t[:2000])
            g_avg = allan.BlockAverager(allan.base_block(_rate_from_times(g_first, path)), 3)
        g_avg.push(np.asarray(g_v, dtype=float))
        g_t.clear()
        g_v.clear()

    def flush_accel(final: bool) -> None:
        nonlocal a_avg
        if not a_v or (not final and len(a_v) < _TLOG_FLUSH * channels):
            return
        if a_avg is None:
            a_avg = allan.BlockAverager(allan.base_block(1e6 / interval_us), channels)
        a_avg.push(np.asarray(a_v, dtype=float).reshape(-1, channels))
        a_v.clear()

    for _, msg in records(path):
        consumed += 8 + mm.wire_length(msg)
        records_read += 1
        try:
            item = mm.decode_stream(msg)
        except mm.MessageError:
            continue
        if isinstance(item, mm.ImuSample):
            if (item.message == src.message and item.system_id == src.system_id
                    and item.component_id == src.component_id and item.imu_id == src.imu_id):
                g_t.append(item.t_us)
                g_v.append(item.omega_b_rad_s)
                flush_gyro(False)
        elif isinstance(item, mm.AccelArrayFlat) and item.system_id == cfg.inputs.accel.system_id and (
                cfg.inputs.accel.component_id is None or item.component_id == cfg.inputs.accel.component_id):
            if channels and (item.channels != channels or item.sample_interval_us != interval_us):
                raise InputDataError(f"{path}: ACCEL_ARRAY changes from {channels} channels at {interval_us} µs "
                                     f"to {item.channels} at {item.sample_interval_us} µs")
            channels, interval_us = item.channels, item.sample_interval_us
            a_v.extend(item.values_m_s2)
            flush_accel(False)
        if progress is not None and records_read % 1000 == 0:
            progress(0.5 * consumed / size)
    flush_gyro(True)
    flush_accel(True)
    if g_avg is None:
        raise InputDataError(f"{path}: no {src.message} from {src.system_id}/{src.component_id} id {src.imu_id}")
    if a_avg is None or interval_us <= 0:
        raise InputDataError(f"{path}: no ACCEL_ARRAY samples")
    g_fs = _rate_from_times(g_first, path)
    a_fs = 1e6 / interval_us
    return StillRecording(path, g_avg.means(), g_fs / g_avg.block, g_fs, a_avg.means(), a_fs / a_avg.block, a_fs)


def _rate_from_times(t_us: list[int], path: str) -> float:
    dt = np.diff(np.asarray(t_us, dtype=float))
    if dt.size == 0 or not np.median(dt) > 0:
        raise InputDataError(f"{path}: gyro time stamps do not increase")
    return float(1e6 / np.median(dt))


@record
class AllanResult:
    recording: StillRecording
    gyro: allan.SensorFit
    accel: allan.SensorFit


def analyse(rec: StillRecording) -> AllanResult:
    gyro = allan.fit_sensor(rec.gyro_means, rec.gyro_base_rate_hz, "gyro", allan.MAX_GYRO_SPREAD_RAD_S, "rad/s")
    accel = allan.fit_sensor(rec.accel_means, rec.accel_base_rate_hz, "accelerometer",
                             allan.MAX_ACCEL_SPREAD_M_S2, "m/s²")
    return AllanResult(rec, gyro, accel)


def _gyro_keys(f: allan.NoiseFit | allan.SensorFit) -> dict[str, float]:
    return {"noise_density_rad_s_rthz": f.density, "markov_sigma_rad_s": f.markov_sigma,
            "markov_tau_s": f.markov_tau_s}


def _accel_keys(f: allan.NoiseFit | allan.SensorFit) -> dict[str, float]:
    return {"noise_density_m_s2_rthz": f.density, "markov_sigma_m_s2": f.markov_sigma,
            "markov_tau_s": f.markov_tau_s}


def as_json(res: AllanResult) -> dict[str, Any]:
    """{"sensors": {"gyro": {config keys}, "accel": {config keys, "channels": [...]}}}."""
    accel: dict[str, Any] = _accel_keys(res.accel)
    accel["channels"] = [_accel_keys(c) for c in res.accel.channels]
    return {"sensors": {"gyro": _gyro_keys(res.gyro), "accel": accel}}


def as_yaml(res: AllanResult) -> str:
    """The `sensors:` section with the fitted figures, and comments on every channel."""
    rec = res.recording
    dur = rec.gyro_means.shape[0] / rec.gyro_base_rate_hz
    lines = [f"# companion allan {rec.source}: {dur:.0f} s still, gyro {rec.gyro_rate_hz:.6g} Hz, "
             f"{rec.accel_means.shape[1]} accelerometers at {rec.accel_rate_hz:.6g} Hz",
             "# per channel: N white-noise density (slope −½ line at τ = 1 s), Gauss–Markov σ and τ,",
             "# B bias instability (min ADEV / 0.664, at τ), K rate random walk beyond the Gauss–Markov drift"]
    for name, fit, unit in (("gyro", res.gyro, "rad/s"), ("accel", res.accel, "m/s²")):
        labels = ("x", "y", "z") if name == "gyro" else tuple(str(i) for i in range(len(fit.channels)))
        for label, c in zip(labels, fit.channels, strict=True):
            lines.append(f"#   {name} {label}: N {c.density:.4g} {unit}/√Hz, σ {c.markov_sigma:.4g} {unit}, "
                         f"τ {c.markov_tau_s:.4g} s, B {c.bias_instability:.3g} {unit} "
                         f"at {c.bias_instability_tau_s:.3g} s, "
                         f"K {c.rate_random_walk:.3g} {unit}/√s, fit rms {c.rms_log_residual:.3f} (ln)")
    lines.append("# the turn-on bias (bias_sigma_*) does not show in one recording: keep the datasheet's")
    lines.append("sensors:")
    lines.append("  gyro:")
    lines.extend(f"    {k}: {v:.5g}" for k, v in _gyro_keys(res.gyro).items())
    lines.append("  accel:                 # median over the channels")
    lines.extend(f"    {k}: {v:.5g}" for k, v in _accel_keys(res.accel).items())
    return "\n".join(lines)


def save_plot(res: AllanResult, path: str) -> None:
    """Log-log ADEV of every channel with the fitted model and its white and Gauss–Markov parts."""
    plt = require_matplotlib()
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8), constrained_layout=True)
    for ax, name, fit, unit in ((axes[0], "gyro", res.gyro, "rad/s"), (axes[1], "accelerometers", res.accel, "m/s²")):
        for i, (c, curve) in enumerate(zip(fit.channels, fit.curves, strict=True)):
            col = f"C{i}"
            tau = curve.tau_s
            label = f"gyro {'xyz'[i]}" if fit is res.gyro else f"channel {i}"
            ax.loglog(tau, curve.adev, ".", color=col, ms=3, label=label)
            ax.loglog(tau, np.sqrt(allan.model_avar(tau, c.density, c.markov_sigma, c.markov_tau_s, 0.0)),
                      "-", color=col, lw=1)
        tau = fit.curves[0].tau_s
        ax.loglog(tau, fit.density / np.sqrt(tau), "k--", lw=1, label=f"white N = {fit.density:.3g} {unit}/√Hz")
        ax.loglog(tau, np.sqrt(allan.gauss_markov_avar(tau, fit.markov_sigma, fit.markov_tau_s)), "k:", lw=1.2,
                  label=f"Gauss–Markov σ = {fit.markov_sigma:.3g} {unit}, τ = {fit.markov_tau_s:.3g} s")
        ax.set_xlabel("τ (s)")
        ax.set_ylabel(f"Allan deviation ({unit})")
        ax.set_title(f"{name}: points measured, lines fitted")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(f"companion allan {os.path.basename(res.recording.source)}")
    save_figure(plt, fig, path, dpi=110)


def save_figure(plt: Any, fig: Any, path: str, *, dpi: int) -> None:
    """Write `fig` to `path` and close it; a one-line InputDataError when the file cannot be written."""
    try:
        fig.savefig(path, dpi=dpi)
    except OSError as exc:
        raise InputDataError(f"{path}: cannot write the plot ({exc.strerror})") from None
    finally:
        plt.close(fig)


def require_matplotlib() -> Any:
    """matplotlib.pyplot with a file-only backend, or a one-line InputDataError naming the package."""
    try:
        import matplotlib
    except ImportError:
        raise InputDataError("--plot needs matplotlib: pip install 'matplotlib>=3.8'") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def run(args: argparse.Namespace) -> tuple[dict[str, Any] | str, bool]:
    """(output, is_json) for `companion allan`."""
    progress = progress_printer("allan", not args.json)
    rec = read_npz(args.input, progress) if args.input else read_tlog(args.tlog, args.config, progress)
    res = analyse(rec)
    if progress is not None:
        progress(1.0)
    if args.plot:
        save_plot(res, args.plot)
    if args.json:
        return as_json(res), True
    return as_yaml(res), False
