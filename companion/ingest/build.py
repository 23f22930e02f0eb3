"""From the validated config to a running estimator: settings, layout, start-up, driver.

The one place the config meets the pure estimator (``companion.estimator`` never imports the
config); the offline replays and the live service all start filters through here.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from numpy.typing import NDArray

from companion.config import Config
from companion.estimator.base import AccelNoise, FilterSettings, GyroNoise
from companion.estimator.calibration import correct_array
from companion.estimator.driver import WindowDriver
from companion.estimator.earth import earth_rate_n
from companion.estimator.geometry import ArrayModel, array_model, quadratic_form
from companion.estimator.registry import make_estimator
from companion.estimator.startup import Alignment, align_at_rest, reference_attitude_sigma

Array = NDArray[np.float64]


def gyro_noise(cfg: Config) -> GyroNoise:
    g = cfg.sensors.gyro
    errors = cfg.filter.gyro_error_states
    return GyroNoise(g.noise_density_rad_s_rthz, g.bias_sigma_rad_s, g.markov_sigma_rad_s, g.markov_tau_s,
                     scale_factor_sigma=g.scale_factor_sigma if errors else 0.0,
                     misalignment_sigma_rad=g.misalignment_sigma_rad if errors else 0.0)


def accel_noise(cfg: Config) -> AccelNoise:
    a = cfg.sensors.accel
    return AccelNoise(a.noise_density_m_s2_rthz, a.bias_sigma_m_s2, a.markov_sigma_m_s2, a.markov_tau_s,
                      scale_factor_sigma=a.scale_factor_sigma, misalignment_sigma_rad=a.misalignment_sigma_rad)


def samples_per_window(cfg: Config) -> int:
    return max(1, round(cfg.filter.window_s * cfg.filter.sample_rate_hz))


def filter_settings(cfg: Config) -> FilterSettings:
    f = cfg.filter
    return FilterSettings(
        method=f.method, sample_rate_hz=f.sample_rate_hz, samples_per_window=samples_per_window(cfg),
        derivative_half_samples=max(1, round(f.derivative_half_window_s * f.sample_rate_hz)),
        gyro=gyro_noise(cfg), accel=accel_noise(cfg), nis_gate_probability=f.nis_gate_probability,
        paper_nominal_rate_rad_s=f.paper_nominal_rate_rad_s, latitude_deg=cfg.navigation.latitude_deg,
        self_calibration=f.self_calibration)


def layout_model(cfg: Config) -> ArrayModel:
    return array_model(cfg.array.positions_b_m, cfg.array.axes_b)


def calibrated_accel(cfg: Config, accel_m_s2: Array) -> Array:
    """Array readings with the ground calibration of the config applied (`scale`, `bias_m_s2`)."""
    return correct_array(accel_m_s2, cfg.array.scales, cfg.array.biases_m_s2)


def build_driver(cfg: Config, q0_nb: Array) -> WindowDriver:
    """A new estimator of the configured method, in its windowing driver, at attitude q0_nb."""
    settings = filter_settings(cfg)
    estimator = make_estimator(settings, layout_model(cfg), q0_nb)
    return WindowDriver(estimator, samples_per_window=settings.samples_per_window,
                        derivative_half_samples=settings.derivative_half_samples, dt_s=settings.dt_s,
                        gyro_density_rad_s_rthz=settings.gyro.density_rad_s_rthz,
                        accel_scale=cfg.array.scales, accel_bias_m_s2=cfg.array.biases_m_s2)


def reference_sigma(cfg: Config) -> Array:
    """(3,) NED 1σ (rad) of the flight controller's attitude (navigation.reference_*_sigma_deg)."""
    nav = cfg.navigation
    return reference_attitude_sigma(math.radians(nav.reference_tilt_sigma_deg),
                                    math.radians(nav.reference_yaw_sigma_deg))


def start_driver(cfg: Config, alignment: Alignment) -> WindowDriver:
    """build_driver at the alignment's attitude and its σ, the gyro bias seeded when it was at rest."""
    drv = build_driver(cfg, alignment.q0_nb)
    if alignment.attitude_sigma_rad is not None:
        drv.estimator.set_attitude_sigma(alignment.attitude_sigma_rad)
        drv.start_attitude_sigma_rad = np.asarray(alignment.attitude_sigma_rad, dtype=float).copy()
    if alignment.bias_seed is not None:
        drv.estimator.seed_gyro_bias(alignment.bias_seed, alignment.bias_seed_var)
    if alignment.accel_rows_seed is not None and alignment.rest_force_b_m_s2 is not None:
        drv.estimator.seed_accel_bias(alignment.accel_rows_seed, alignment.accel_rows_seed_var,
                                      alignment.rest_force_b_m_s2)
    return drv


def align_at_rest_cfg(cfg: Config, gyro_rad_s: Array, specific_force_b_m_s2: Array,
                      q_nb_reference: Array | None = None, accel_m_s2: Array | None = None,
                      reference_sigma_rad: Array | None = None) -> Alignment:
    """startup.align_at_rest with the configured gyro model, rate and latitude; with the array's
    readings over the same span (`accel_m_s2`) the accelerometer bias is seeded too.

    A reference attitude is the flight controller's (σ from navigation.reference_*_sigma_deg)
    unless `reference_sigma_rad` says otherwise (a replay's recorded start: given); from gravity
    the tilt σ is the accelerometer bias σ over g (the same MEMS class for the flight controller's
    accelerometer; the mean's noise over a second of 100 µg/√Hz is 50× smaller)."""
    alignment = align_at_rest(gyro_noise(cfg), cfg.filter.sample_rate_hz, gyro_rad_s, specific_force_b_m_s2,
                              q_nb_reference, earth_rate_n(cfg.navigation.latitude_deg),
                              force_sigma_m_s2=cfg.sensors.accel.bias_sigma_m_s2,
                              reference_sigma_rad=reference_sigma(cfg) if reference_sigma_rad is None
                              else reference_sigma_rad)
    if accel_m_s2 is None or np.asarray(accel_m_s2).shape[0] == 0:
        return alignment
    a = calibrated_accel(cfg, np.asarray(accel_m_s2, dtype=float))
    rows = layout_model(cfg).P @ np.mean(a, axis=0)
    n = a.shape[0]
    # Each row's per-sample variance is σ_a² fs (P's rows are orthonormal); over n samples, /n.
    var = cfg.sensors.accel.noise_density_m_s2_rthz**2 * cfg.filter.sample_rate_hz / n
    f = np.mean(np.atleast_2d(np.asarray(specific_force_b_m_s2, dtype=float)), axis=0)
    return dataclasses.replace(alignment, accel_rows_seed=np.asarray(rows, dtype=float), accel_rows_seed_var=var,
                               rest_force_b_m_s2=f)


def warm_up(cfg: Config) -> None:
    """Build the configured estimator and run it over a few windows of synthetic samples.

    The live loop calls this before it accepts the first sample, so every import, table and code
    path the filter needs (the centred ω̇ slope, the χ² quantile, LAPACK) is loaded and exercised
    during start-up instead of stalling the first tick that carries real data.
    """
    settings = filter_settings(cfg)
    model = layout_model(cfg)
    drv = build_driver(cfg, np.array([1.0, 0.0, 0.0, 0.0]))
    n = 3 * settings.samples_per_window + 2 * settings.derivative_half_samples + 1
    t = np.arange(n) * settings.dt_s
    gyro = np.column_stack((0.3 * np.sin(2 * np.pi * t), 0.2 * np.cos(2 * np.pi * t), np.full(n, 0.1)))
    # Readings of a rotating but otherwise still array (gravity along body z plus the rotation terms).
    f_b = np.array([0.0, 0.0, -9.80665])
    S_i = quadratic_form(model.positions_b_m, model.axes_b)
    accel = np.einsum("ni,mij,nj->nm", gyro, S_i, gyro) + model.axes_b @ f_b
    drv.push(gyro, accel)
    drv.head_attitude()
    # (The clock maps' medians are companion.timing.median: no first-call import of numpy.ma.)
