"""`companion plot`: a picture of one run, from a replay output (.npz) or a recording (.tlog).

Four panels against time: the drift estimate per axis with its ±1σ band, the raw and corrected
rates, the attitude (roll, pitch, yaw), and health (the GYRO_DRIFT_ESTIMATE health code and its
NIS; a replay output has the NIS only).

Reading (``series_from_npz``, ``series_from_tlog``) is kept apart from drawing (``draw``): both
produce a ``RunSeries`` in SI units with one time axis in seconds from the start of the file.
"""

from __future__ import annotations

import math
import os
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.errors import InputDataError
from companion.progress import Progress
from companion.records import record

Array = NDArray[np.float64]
AXES = ("x", "y", "z")
HEALTH_NAMES = ("ok", "aligning", "degraded", "failed")  # COMPANION_HEALTH 0..3


@record
class Track:
    """One quantity sampled at its own times: t_s (n,), values (n, c)."""

    t_s: Array
    values: Array

    @staticmethod
    def empty(columns: int) -> Track:
        return Track(np.empty(0), np.empty((0, columns)))

    @property
    def size(self) -> int:
        return int(self.t_s.shape[0])


@record
class RunSeries:
    source: str
    bias_rad_s: Track  # (n, 3) drift estimate, body
    bias_std_rad_s: Track  # (n, 3) its 1σ (same times)
    raw_rate_rad_s: Track  # (n, 3) gyro as measured
    corrected_rate_rad_s: Track  # (n, 3) gyro minus the drift estimate
    euler_rad: Track  # (n, 3) roll, pitch, yaw of the estimate
    reference_euler_rad: Track  # (n, 3) the autopilot's own attitude (tlog), if recorded
    nis: Track  # (n, 1) NIS per degree of freedom
    health: Track  # (n, 1) COMPANION_HEALTH code (tlog only)


def euler_from_q(q_nb: Array) -> Array:
    """(n, 3) ZYX roll, pitch, yaw (rad) of unit quaternions (n, 4), scalar first."""
    from companion.estimator.quaternion import to_euler

    return np.asarray(to_euler(np.asarray(q_nb, dtype=float)), dtype=float).reshape(-1, 3)


def series_from_npz(path: str) -> RunSeries:
    """`companion replay … --output est.npz`: t_s, q_nb, rate_rad_s (corrected), bias_rad_s, …"""
    from companion.replay.npzstream import NpzStream

    with NpzStream(path) as npz:
        need = ("t_s", "q_nb", "rate_rad_s", "bias_rad_s", "bias_std_rad_s")
        missing = [k for k in need if k not in npz.members]
        if missing:
            raise InputDataError(f"{path}: not a replay output: missing {', '.join(missing)} "
                                 "(write one with companion replay … --output est.npz)")
        d = {k: npz.read(k) for k in (*need, "nis") if k in npz.members}
    t = d["t_s"] - d["t_s"][0] if d["t_s"].size else d["t_s"]
    n = t.shape[0]
    for k in need[1:]:
        if d[k].shape[0] != n:
            raise InputDataError(f"{path}: {k} has {d[k].shape[0]} rows, t_s {n}")
    corrected = d["rate_rad_s"]
    nis = d.get("nis", np.full(n, np.nan)).reshape(-1, 1)
    return RunSeries(path, Track(t, d["bias_rad_s"]), Track(t, d["bias_std_rad_s"]),
                     Track(t, corrected + d["bias_rad_s"]), Track(t, corrected), Track(t, euler_from_q(d["q_nb"])),
                     Track.empty(3), Track(t, nis), Track.empty(1))


# The rate series of a recording (the gyro's 1 kHz, the corrected rate's 50 Hz) are kept as every
# k-th sample, at most this many (memory bounded for any flight; drawn thinned to _MAX_POINTS).
_KEEP_RATES = 20_000
_STRIDED = ("raw", "corr")


def series_from_tlog(path: str, config_path: str | None = None, progress: Progress | None = None) -> RunSeries:
    """A recording of the live service (link.tlog): its outputs and the autopilot's inputs.

    The companion's messages are those from `link.component_id` (GYRO_DRIFT_ESTIMATE, ATTITUDE,
    HIGHRES_IMU with `outputs.highres_imu_id`); the raw gyro is the configured `inputs.gyro`
    source and the reference attitude the autopilot's ATTITUDE.  Time is the tlog's record time.
    """
    from companion.config import default_config_path, load_config
    from companion.mavlink import messages as mm
    from companion.mavlink.tlog import read_tlog

    cfg = load_config(config_path or default_config_path())
    me = (cfg.link.system_id, cfg.link.component_id)
    gsrc = cfg.inputs.gyro
    cols: dict[str, tuple[list[float], list[Any]]] = {k: ([], []) for k in
                                                      ("bias", "std", "nis", "health", "raw", "corr", "att", "ref")}

    seen = dict.fromkeys(_STRIDED, 0)  # samples of each strided series so far
    stride = dict.fromkeys(_STRIDED, 1)

    def add(key: str, t: float, value: Any) -> None:
        if key in seen:
            # Every stride-th sample; past _KEEP_RATES kept, every other one of them goes and the
            # stride doubles (the same samples as a stride that large from the start).
            n, k = seen[key], stride[key]
            seen[key] = n + 1
            if n % k:
                return
            ts, vs = cols[key]
            if len(ts) >= _KEEP_RATES:
                del ts[1::2], vs[1::2]
                stride[key] = k = 2 * k
                if n % k:
                    return
        cols[key][0].append(t)
        cols[key][1].append(value)

    t0_us: int | None = None
    size = max(1, os.path.getsize(path)) if os.path.exists(path) else 1
    consumed = 0
    for n_read, (t_us, msg) in enumerate(read_tlog(path), start=1):
        consumed += 8 + mm.wire_length(msg)  # the record's time stamp and packet
        if progress is not None and n_read % 1000 == 0:
            progress(min(consumed / size, 0.999))
        try:
            item = mm.decode(msg)
        except mm.MessageError:
            continue
        if item is None:
            continue
        t0_us = t_us if t0_us is None else t0_us
        t = (t_us - t0_us) * 1e-6  # integers first: epoch µs do not fit a double's resolution
        if isinstance(item, mm.DriftEstimate) and (item.system_id, item.component_id) == me:
            add("bias", t, item.gyro_bias_rad_s)
            add("std", t, item.gyro_bias_std_rad_s)
            add("nis", t, (item.nis,))
            add("health", t, (float(item.health),))
        elif isinstance(item, mm.ImuSample):
            if (item.system_id, item.component_id) == me and item.imu_id == cfg.outputs.highres_imu_id:
                add("corr", t, item.omega_b_rad_s)
            elif (item.message == gsrc.message and item.system_id == gsrc.system_id
                  and item.component_id == gsrc.component_id and item.imu_id == gsrc.imu_id):
                add("raw", t, item.omega_b_rad_s)
        elif isinstance(item, mm.AttitudeSample) and mm.message_name(msg) == "ATTITUDE":
            add("att" if (item.system_id, item.component_id) == me else "ref", t, item.q_nb)
    if not cols["bias"][0] and not cols["att"][0]:
        raise InputDataError(f"{path}: no GYRO_DRIFT_ESTIMATE or ATTITUDE from the companion "
                             f"({me[0]}/{me[1]}): is this a recording of the service?")

    def track(key: str, width: int, euler: bool = False) -> Track:
        t, v = cols[key]
        if not t:
            return Track.empty(width)
        values = np.asarray(v, dtype=float)
        return Track(np.asarray(t), euler_from_q(values) if euler else values.reshape(-1, width))

    return RunSeries(path, track("bias", 3), track("std", 3), track("raw", 3), track("corr", 3),
                     track("att", 3, euler=True), track("ref", 3, euler=True), track("nis", 1), track("health", 1))


def load_series(path: str, config_path: str | None = None, progress: Progress | None = None) -> RunSeries:
    if path.endswith(".npz"):
        return series_from_npz(path)
    if path.endswith(".tlog"):
        return series_from_tlog(path, config_path, progress)
    raise InputDataError(f"{path}: expected a replay output (.npz) or a recording (.tlog)")


# Points drawn per line at most (every k-th sample): enough for a screen, keeps the file small.
_MAX_POINTS = 4000


def _thin(track: Track) -> Track:
    step = max(1, track.size // _MAX_POINTS)
    return Track(track.t_s[::step], track.values[::step])


def _unwrap_yaw(track: Track) -> Track:
    """Yaw unwrapped (continuous through ±180 deg), roll and pitch as they are."""
    if not track.size:
        return track
    v = track.values.copy()
    v[:, 2] = np.unwrap(v[:, 2])
    return Track(track.t_s, v)


def draw(s: RunSeries, out: str) -> None:
    """Save the four panels to `out` (.png)."""
    from companion.analysis.allan_cli import require_matplotlib, save_figure

    plt = require_matplotlib()
    nis_all = s.nis
    s = RunSeries(s.source, _thin(s.bias_rad_s), _thin(s.bias_std_rad_s), _thin(s.raw_rate_rad_s),
                  _thin(s.corrected_rate_rad_s), _thin(_unwrap_yaw(s.euler_rad)),
                  _thin(_unwrap_yaw(s.reference_euler_rad)), _thin(s.nis), s.health)
    fig, ax = plt.subplots(4, 1, figsize=(11, 11), sharex=True, constrained_layout=True)
    deg = math.degrees(1.0)
    for i, name in enumerate(AXES):
        col = f"C{i}"
        if s.bias_rad_s.size:
            b = s.bias_rad_s.values[:, i] * deg
            sd = s.bias_std_rad_s.values[:, i] * deg
            ax[0].plot(s.bias_rad_s.t_s, b, color=col, lw=1, label=f"{name}")
            ax[0].fill_between(s.bias_rad_s.t_s, b - sd, b + sd, color=col, alpha=0.25, lw=0)
        if s.raw_rate_rad_s.size:
            ax[1].plot(s.raw_rate_rad_s.t_s, s.raw_rate_rad_s.values[:, i] * deg, color=col, lw=0.6, alpha=0.45,
                       label=f"{name} raw")
        if s.corrected_rate_rad_s.size:
            ax[1].plot(s.corrected_rate_rad_s.t_s, s.corrected_rate_rad_s.values[:, i] * deg, color=col, lw=0.8,
                       ls="--", label=f"{name} corrected")
    for i, name in enumerate(("roll", "pitch", "yaw")):
        if s.euler_rad.size:
            ax[2].plot(s.euler_rad.t_s, s.euler_rad.values[:, i] * deg, color=f"C{i}", lw=1, label=name)
        if s.reference_euler_rad.size:
            ax[2].plot(s.reference_euler_rad.t_s, s.reference_euler_rad.values[:, i] * deg, color=f"C{i}", lw=0.8,
                       ls=":", label=f"{name} (autopilot)")
    ax[0].set_ylabel("drift estimate ±1σ (deg/s)")
    ax[1].set_ylabel("rate (deg/s)")
    ax[1].set_title("raw (solid) and corrected (dashed) rates: they differ by the drift estimate above", fontsize=9)
    ax[2].set_ylabel("attitude (deg, yaw unwrapped)")
    if s.nis.size:
        ax[3].plot(s.nis.t_s, s.nis.values[:, 0], "k.", ms=1.0, alpha=0.4, label="NIS / dof")
        finite = np.isfinite(nis_all.values[:, 0])
        k = max(1, min(100, int(np.count_nonzero(finite)) // 10))
        if np.count_nonzero(finite) >= k > 1:
            mean = np.convolve(nis_all.values[finite, 0], np.ones(k) / k, mode="valid")
            thin = _thin(Track(nis_all.t_s[finite][k - 1:], mean[:, None]))
            ax[3].plot(thin.t_s, thin.values[:, 0], "C1", lw=1.2, label=f"mean of {k}")
        ax[3].axhline(1.0, color="k", lw=0.6, ls=":")
    ax[3].set_ylabel("NIS per dof (≈ 1 when the model fits)")
    if s.health.size:
        h = ax[3].twinx()
        h.step(s.health.t_s, s.health.values[:, 0], where="post", color="C3", lw=1.2)
        h.set_yticks(range(len(HEALTH_NAMES)), HEALTH_NAMES)
        h.set_ylim(-0.5, len(HEALTH_NAMES) - 0.5)
        h.set_ylabel("health", color="C3")
    ax[3].set_xlabel("time (s)")
    for a in ax:
        a.grid(True, alpha=0.3)
        if a.get_legend_handles_labels()[0]:
            a.legend(fontsize=7, ncol=3, loc="upper right")
    fig.suptitle(f"companion plot {os.path.basename(s.source)}")
    save_figure(plt, fig, out, dpi=100)


def run(path: str, out: str | None, config_path: str | None = None, progress: Progress | None = None
        ) -> dict[str, Any]:
    s = load_series(path, config_path, progress)
    if progress is not None:
        progress(1.0)
    target = out or os.path.splitext(path)[0] + ".png"
    draw(s, target)
    return {"input": path, "output": target, "drift_estimates": s.bias_rad_s.size,
            "attitudes": s.euler_rad.size, "raw_rates": s.raw_rate_rad_s.size,
            "corrected_rates": s.corrected_rate_rad_s.size}
