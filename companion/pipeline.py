"""Glue between the validated config and the pure estimator: build filters, align, run arrays."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from companion.config import Config
from companion.errors import InputDataError
from companion.estimator import attitude as att
from companion.estimator.geometry import ArrayModel, array_model, radial_pairs
from companion.estimator.stream import DriftFilter, FilterSettings, Windows
from companion.estimator.stream import concat_windows as _concat

Array = NDArray[np.float64]
Progress = Callable[[float], None]

# Samples pushed per call in replays: large enough to amortise Python, small enough to stream.
CHUNK_SAMPLES = 50_000


def filter_settings(cfg: Config) -> FilterSettings:
    f, g, a = cfg.filter, cfg.sensors.gyro, cfg.sensors.accel
    return FilterSettings(
        method=f.method, sample_rate_hz=f.sample_rate_hz,
        samples_per_window=max(1, round(f.window_s * f.sample_rate_hz)),
        derivative_half_samples=max(1, round(f.derivative_half_window_s * f.sample_rate_hz)),
        gyro_density=g.noise_density_rad_s_rthz, gyro_bias_sigma=g.bias_sigma_rad_s,
        gyro_markov_sigma=g.markov_sigma_rad_s, gyro_tau_s=g.markov_tau_s,
        accel_density=a.noise_density_m_s2_rthz, accel_bias_sigma=a.bias_sigma_m_s2,
        accel_markov_sigma=a.markov_sigma_m_s2, accel_tau_s=a.markov_tau_s,
        nis_gate_probability=f.nis_gate_probability, paper_nominal_rate_rad_s=f.paper_nominal_rate_rad_s)


def layout_model(cfg: Config) -> ArrayModel:
    return array_model(cfg.array.positions_b_m, cfg.array.axes_b)


def build_filter(cfg: Config, q0_nb: Array) -> DriftFilter:
    model = layout_model(cfg)
    pairs = radial_pairs(model.positions_b_m, model.axes_b) if cfg.filter.method == "paper" else None
    return DriftFilter(filter_settings(cfg), model, pairs, q0_nb)


def array_specific_force(model: ArrayModel, accel_m_s2: Array) -> Array:
    """Least-squares specific force at O from the array at rest (rotation terms are zero)."""
    f, *_ = np.linalg.lstsq(model.axes_b, np.mean(np.atleast_2d(accel_m_s2), axis=0), rcond=None)
    return np.asarray(f, dtype=float)


@dataclass(frozen=True, slots=True)
class Alignment:
    q0_nb: Array
    start_sample: int  # first sample the filter sees
    bias_seed: Array | None  # mean gyro at rest (rad/s), or None when starting in flight
    bias_seed_var: float


def align_at_rest(cfg: Config, gyro_rad_s: Array, specific_force_b_m_s2: Array,
                  q_nb_reference: Array | None = None) -> Alignment:
    """Alignment while still: bias from the mean gyro, roll/pitch from gravity (yaw 0) unless the
    flight controller's attitude is known."""
    n = gyro_rad_s.shape[0]
    span_s = n / cfg.filter.sample_rate_hz
    mean = np.mean(gyro_rad_s, axis=0)
    g = cfg.sensors.gyro
    # White noise averages down as density²/T; the Gauss–Markov drift keeps moving while we
    # average, and the mean stands for the bias T/2 before the end: a random walk's mean over T
    # differs from its end value by variance q·T/3 (q = 2σ²/τ).
    var = g.noise_density_rad_s_rthz**2 / span_s + 2.0 * g.markov_sigma_rad_s**2 / g.markov_tau_s * span_s / 3.0
    q0 = q_nb_reference if q_nb_reference is not None else att.gravity_alignment(specific_force_b_m_s2)
    return Alignment(np.asarray(q0, dtype=float), n, mean, float(var))


def in_flight(q0_nb: Array) -> Alignment:
    """Start in flight from the flight controller's attitude: the bias must come from the array."""
    return Alignment(np.asarray(q0_nb, dtype=float), 0, None, 0.0)


def start_filter(cfg: Config, alignment: Alignment) -> DriftFilter:
    flt = build_filter(cfg, alignment.q0_nb)
    if alignment.bias_seed is not None:
        flt.seed_gyro_bias(alignment.bias_seed, alignment.bias_seed_var)
    return flt


def run_chunks(flt: DriftFilter, chunks: Iterable[tuple[Array, Array]]) -> Iterator[Windows]:
    """Push (gyro, accel) chunks through the filter, yielding each chunk's completed windows."""
    for gyro, accel in chunks:
        out = flt.push(gyro, accel)
        if out.end_sample.size:
            yield out


def concat_windows(parts: list[Windows]) -> Windows:
    """All windows of a run; an input shorter than one window is a user error."""
    if not parts:
        raise InputDataError("no complete filter window: the input is shorter than one window")
    return _concat(parts, 0)


def array_chunks(gyro: Array, accel: Array, chunk: int) -> Iterator[tuple[Array, Array]]:
    for i in range(0, gyro.shape[0], chunk):
        yield gyro[i:i + chunk], accel[i:i + chunk]
