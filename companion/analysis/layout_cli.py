"""`companion layout`: what a mounting layout will achieve along a motion, before flying it.

The motion is a simulator profile (``sim.truth.make_truth``, same seed = same trajectory as
``companion replay --scenario``), a constant-rate rotation, or the gyro of a recording (the
replay .npz format).  ``layout_bound.predict`` runs the `ekf`'s covariance along it; the report
says which axis limits and why, and what doubling each baseline or a 4× quieter accelerometer
would give (the same recursion on the changed layout or figures).
"""

from __future__ import annotations

import argparse
import math
import os
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.analysis import layout_bound as lb
from companion.config import Config, default_config_path, load_config
from companion.errors import ConfigError, InputDataError, LayoutError
from companion.estimator.geometry import ArrayModel, array_model, check_layout, radial_pairs
from companion.progress import Progress, progress_printer, scaled
from companion.records import record

Array = NDArray[np.float64]
AXES = ("x", "y", "z")
NED = ("north", "east", "down")
DEFAULT_DURATION_S = 600.0


@record
class Motion:
    label: str
    omega_b_rad_s: Array  # (n, 3) at lb.ANALYSIS_RATE_HZ
    q0_nb: Array


def noise_figures(cfg: Config, accel_scale: float = 1.0) -> lb.NoiseFigures:
    g, a = cfg.sensors.gyro, cfg.sensors.accel
    return lb.NoiseFigures(g.noise_density_rad_s_rthz, g.bias_sigma_rad_s, g.markov_sigma_rad_s, g.markov_tau_s,
                           a.noise_density_m_s2_rthz * accel_scale, a.bias_sigma_m_s2, a.markov_sigma_m_s2,
                           a.markov_tau_s)


def timing(cfg: Config) -> lb.FilterTiming:
    f = cfg.filter
    return lb.FilterTiming(f.sample_rate_hz, f.window_s, f.derivative_half_window_s)


def profile_motion(profile: str, duration_s: float, seed: int) -> Motion:
    from companion.sim.truth import make_truth

    try:
        truth = make_truth(profile, duration_s, lb.ANALYSIS_RATE_HZ, np.random.default_rng(seed))
    except ValueError as exc:
        raise ConfigError(f"--profile: {exc}") from None
    return Motion(f"profile {profile}, seed {seed}", truth.omega_b_rad_s, truth.q_nb[0])


def rate_motion(rate: str, duration_s: float) -> Motion:
    """One number: |ω| in deg/s about the body diagonal (equal on x, y, z); three: body x,y,z deg/s."""
    try:
        parts = [float(v) for v in rate.split(",")]
    except ValueError:
        raise ConfigError(f"--rate-deg-s: a number or three comma-separated numbers, got {rate!r}") from None
    if len(parts) == 1:
        w = np.full(3, math.radians(parts[0]) / math.sqrt(3.0))
        label = f"constant {parts[0]:g} deg/s about the body diagonal"
    elif len(parts) == 3:
        w = np.radians(np.asarray(parts))
        label = f"constant ({', '.join(f'{v:g}' for v in parts)}) deg/s"
    else:
        raise ConfigError(f"--rate-deg-s: a number or three comma-separated numbers, got {rate!r}")
    n = round(duration_s * lb.ANALYSIS_RATE_HZ)
    return Motion(label, np.repeat(w[None, :], n, axis=0), np.array([1.0, 0.0, 0.0, 0.0]))


def recorded_motion(path: str, duration_s: float | None) -> Motion:
    """The `gyro_rad_s` of a replay-format .npz, block-averaged to the analysis rate (streamed)."""
    from companion.analysis.allan import BlockAverager
    from companion.replay.npzstream import NpzStream

    with NpzStream(path) as npz:
        shape = npz.shape("gyro_rad_s")
        if len(shape) != 2 or shape[1] != 3:
            raise InputDataError(f"{path}: gyro_rad_s must have shape (n, 3), got {shape}")
        t = next(npz.chunks("t_s", 2))
        if t.shape[0] < 2 or not t[1] > t[0]:
            raise InputDataError(f"{path}: t_s must increase (at least two samples)")
        fs = 1.0 / float(t[1] - t[0])
        block = max(1, round(fs / lb.ANALYSIS_RATE_HZ))
        if abs(fs / block - lb.ANALYSIS_RATE_HZ) > 1e-6 * fs:
            raise InputDataError(f"{path}: samples at {fs:.6g} Hz; layout needs a multiple of "
                                 f"{lb.ANALYSIS_RATE_HZ:g} Hz")
        limit = shape[0] if duration_s is None else min(shape[0], round(duration_s * fs))
        avg = BlockAverager(block, 3)
        done = 0
        for g in npz.chunks("gyro_rad_s", 200_000):
            g = g[:max(0, limit - done)]
            if not np.isfinite(g).all():
                raise InputDataError(f"{path}: non-finite gyro sample near row {done}")
            avg.push(g)
            done += g.shape[0]
            if done >= limit:
                break
        q0 = npz.read("q0_nb").reshape(4) if "q0_nb" in npz.members else np.array([1.0, 0.0, 0.0, 0.0])
    return Motion(f"gyro of {os.path.basename(path)}", avg.means(), q0)


def baseline_groups(model: ArrayModel, names: tuple[str, ...]) -> list[tuple[str, list[int]]]:
    """Channels whose distance from O is one baseline: the radial pairs, else by dominant position axis."""
    try:
        pairs = radial_pairs(model.positions_b_m, model.axes_b)
        return [(f"{AXES[p.axis]} baseline ({names[p.plus]}/{names[p.minus]})", [p.plus, p.minus]) for p in pairs]
    except LayoutError:
        dom = np.argmax(np.abs(model.positions_b_m), axis=1)
        return [(f"{AXES[a]} baseline ({'/'.join(names[i] for i in np.flatnonzero(dom == a))})",
                 [int(i) for i in np.flatnonzero(dom == a)]) for a in range(3) if np.any(dom == a)]


def _summary(b: lb.Bound) -> dict[str, Any]:
    return {"final_attitude_sigma_deg": math.degrees(b.final_attitude_angle_rad),
            "bias_sigma_deg_s": [math.degrees(v) for v in b.bias_sigma_rad_s[-1]]}


def _run(cfg: Config, model: ArrayModel, motion: Motion, accel_scale: float = 1.0,
         progress: Progress | None = None) -> lb.Bound:
    noise = noise_figures(cfg, accel_scale)
    return lb.predict(lb.bound_params(model, noise, timing(cfg)), noise, motion.omega_b_rad_s, motion.q0_nb, progress)


def analyse(cfg: Config, motion: Motion, what_if: bool = True,
            progress: Progress | None = None) -> tuple[dict[str, Any], lb.Bound]:
    rep = check_layout(cfg.array.positions_b_m, cfg.array.axes_b, method="ekf")
    model = array_model(cfg.array.positions_b_m, cfg.array.axes_b)
    groups = baseline_groups(model, cfg.array.names)
    stages = 1 + (len(groups) + 2 if what_if else 0)
    base = _run(cfg, model, motion, progress=scaled(progress, 0.0, 1.0 / stages))
    noise_eq = base.equivalent_rate_noise
    limiting = int(np.argmax(base.bias_sigma_rad_s[-1]))
    shares = lb.channel_shares(model, motion.omega_b_rad_s)
    names = cfg.array.names
    order = np.argsort(shares[limiting])[::-1]
    carriers = ", ".join(f"{names[i]} {100 * shares[limiting, i]:.0f} %" for i in order if shares[limiting, i] >= 0.05)
    rms_rate = np.sqrt(np.mean(motion.omega_b_rad_s**2, axis=0))
    gyro_density = cfg.sensors.gyro.noise_density_rad_s_rthz
    why = (f"body {AXES[limiting]} has the least information: the array's equivalent rate noise on it is "
           f"{noise_eq[limiting]:.3g} rad/s/√Hz (x {noise_eq[0]:.3g}, y {noise_eq[1]:.3g}, z {noise_eq[2]:.3g}"
           f"{', inf = no information' if not np.all(np.isfinite(noise_eq)) else ''}; "
           f"the gyro's own {gyro_density:.3g}); its information comes from {carriers or 'no channel'}, "
           f"and it grows with (baseline · rate)² — rms rates here x {math.degrees(rms_rate[0]):.1f}, "
           f"y {math.degrees(rms_rate[1]):.1f}, z {math.degrees(rms_rate[2]):.1f} deg/s")
    out: dict[str, Any] = {
        "config": None, "motion": motion.label, "duration_s": base.duration_s,
        "observability": {"channels": rep.channels, "force_free_rows": rep.rows, "observable_rates": rep.rate_rank,
                          "omega_dot_leak_m": rep.omega_dot_leak_m},
        **_summary(base),
        "final_attitude_sigma_ned_deg": dict(zip(NED, (math.degrees(v) for v in base.attitude_sigma_rad[-1]),
                                                 strict=True)),
        # None where the motion gives an axis no information at all (at rest, say)
        "equivalent_rate_noise_rad_s_rthz": [float(v) if math.isfinite(v) else None for v in noise_eq],
        "limiting_axis": AXES[limiting], "why": why,
    }
    if what_if:
        alt: dict[str, Any] = {}
        for j, (label, idx) in enumerate(groups):
            r = model.positions_b_m.copy()
            r[idx] *= 2.0
            b = _run(cfg, array_model(r, model.axes_b), motion,
                     progress=scaled(progress, (1 + j) / stages, (2 + j) / stages))
            alt[f"{label} doubled"] = _summary(b)
        b = _run(cfg, array_model(2.0 * model.positions_b_m, model.axes_b), motion,
                 progress=scaled(progress, (stages - 2) / stages, (stages - 1) / stages))
        alt["every baseline doubled"] = _summary(b)
        b = _run(cfg, model, motion, accel_scale=0.25, progress=scaled(progress, (stages - 1) / stages, 1.0))
        alt["accelerometers 4× quieter"] = _summary(b)
        out["what_if"] = alt
    return out, base


def save_plot(b: lb.Bound, title: str, path: str) -> None:
    from companion.analysis.allan_cli import require_matplotlib, save_figure

    plt = require_matplotlib()
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(12, 4.5), constrained_layout=True)
    for i, name in enumerate(NED):
        a1.semilogy(b.t_s, np.degrees(b.attitude_sigma_rad[:, i]), lw=1, label=name)
    a1.semilogy(b.t_s, np.degrees(np.sqrt(np.sum(b.attitude_sigma_rad**2, axis=1))), "k", lw=1.5, label="angle")
    a1.set_ylabel("predicted attitude 1σ (deg)")
    for i, name in enumerate(AXES):
        a2.semilogy(b.t_s, np.degrees(b.bias_sigma_rad_s[:, i]), lw=1, label=f"body {name}")
    a2.set_ylabel("predicted gyro bias 1σ (deg/s)")
    for ax in (a1, a2):
        ax.set_xlabel("time (s)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(title)
    save_figure(plt, fig, path, dpi=110)


def run(args: argparse.Namespace) -> dict[str, Any]:
    cfg = load_config(args.config or default_config_path())
    duration = args.duration
    if duration is not None and not duration > 0:
        raise ConfigError(f"--duration: must be > 0, got {duration:g}")
    if args.input:
        motion = recorded_motion(args.input, duration)
    elif args.rate_deg_s is not None:
        motion = rate_motion(args.rate_deg_s, duration or DEFAULT_DURATION_S)
    else:
        motion = profile_motion(args.profile or "paper", duration or DEFAULT_DURATION_S, args.seed)
    progress = progress_printer("layout", not args.json)
    try:
        out, base = analyse(cfg, motion, progress=progress)
    except ValueError as exc:
        raise InputDataError(f"{motion.label}: {exc}") from None
    out["config"] = args.config or str(default_config_path())
    if args.plot:
        save_plot(base, f"companion layout: {os.path.basename(out['config'])}, {motion.label}", args.plot)
        out["plot"] = args.plot
    return out

