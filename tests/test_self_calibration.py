"""In-flight self-calibration of the array (docs/design.md §4.14).

Tiers: the linear model of a channel's error row against noise-free simulated readings; what a
motion shows of D; the config and parameter rules; a seeded Monte Carlo of D's NEES.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.stats import chi2

from companion.config import AccelModel, Config, ConfigError, load_config, merged, parse_config, read_yaml
from companion.estimator import ekf
from companion.estimator.ekf import EkfEstimator
from companion.estimator.geometry import array_model
from companion.ingest.build import start_driver
from companion.replay.scenario import scenario_alignment
from companion.replay.summary import array_chunks
from companion.service.params import ParamTable
from companion.sim.run import scenario_config, simulate_scenario
from companion.sim.scenario import load_scenario
from companion.sim.sensors import simulate
from companion.sim.truth import make_truth
from tests.conftest import ROOT

MISALIGNED = ROOT / "config" / "layouts" / "misaligned.yaml"


def _params(cfg: Config, fs: float, M: int) -> ekf.EkfParams:
    model = array_model(cfg.array.positions_b_m, cfg.array.axes_b)
    return ekf.make_params(model, sample_rate_hz=fs, samples_per_window=M, gyro_density=8.7e-5,
                           gyro_markov_sigma=8.7e-4, gyro_tau_s=100.0, accel_density=1e-3, accel_markov_sigma=1e-2,
                           accel_tau_s=300.0, omega_dot_var_factor=0.0, nis_gate_probability=0.999999,
                           use_omega_dot=True, self_calibration=True)


def test_the_window_regressor_explains_a_miscalibrated_array() -> None:
    """Noise-free readings of an array whose true axes and gains differ from the config's by a known
    D: the window mean of y − h(ω) is Ḡ vec(D) to second order in D (here 2 mrad and 0.2 %)."""
    cfg = load_config(MISALIGNED)
    fs, M = 1000.0, 50
    p = _params(cfg, fs, M)
    rng = np.random.default_rng(3)
    truth = make_truth("fixed_wing", 6.0, fs, rng, airspeed_m_s=15.0)
    axes = np.asarray(cfg.array.axes_b, dtype=float)
    m = axes.shape[0]
    tilt = 2e-3 * rng.standard_normal((m, 3))
    true_axes = axes + np.cross(tilt, axes)
    true_axes /= np.linalg.norm(true_axes, axis=1)[:, None]
    gain = 1.0 + 2e-3 * rng.standard_normal(m)
    quiet = AccelModel(0.0, 0.0, 0.0, 300.0)
    gyro = dataclasses.replace(cfg.sensors.gyro, noise_density_rad_s_rthz=0.0, bias_sigma_rad_s=0.0,
                               markov_sigma_rad_s=0.0, scale_factor_sigma=0.0, misalignment_sigma_rad=0.0)
    meas = simulate(truth, cfg.array.positions_b_m, true_axes, gyro, quiet, rng, scale=gain)
    n = (truth.t_s.shape[0] - 200) // M * M
    sl = slice(100, 100 + n)
    omega, omega_dot = truth.omega_b_rad_s[sl], truth.inertial_rate_dot(sl)
    y = meas.accel_m_s2[sl] @ p.model.P.T
    D = gain[:, None] * true_axes - axes
    info = ekf.accumulate(p, np.zeros(3 + p.model.rows + 3 * m), omega, y, omega_dot, meas.accel_m_s2[sl])
    residual_mean = info.r_sum / M  # y − h at z0 = 0, window means
    predicted = np.einsum("wjp,p->wj", info.G_mean, D.ravel())
    leak = float(np.sqrt(np.mean(predicted**2)))
    assert leak > 5e-3  # a real leak: several mg of the specific force and rotation terms
    assert float(np.sqrt(np.mean((residual_mean - predicted) ** 2))) < 0.02 * leak


def test_a_constant_specific_force_cannot_tell_the_leak_from_the_accelerometer_bias() -> None:
    """At rest f is constant: D f adds a constant to y, exactly as ∇ does, so the information on
    [∇, D] is singular along (P D f, −D) — the leak is separated only as f turns in the body."""
    cfg = load_config(MISALIGNED)
    fs, M = 1000.0, 50
    p = _params(cfg, fs, M)
    k, m = p.model.rows, p.model.axes_b.shape[0]
    n = 40 * M
    f_b = np.array([0.0, 0.0, -9.80665])
    accel = np.tile(p.model.axes_b @ f_b, (n, 1))
    y = accel @ p.model.P.T + p.noise_square_mean
    info = ekf.accumulate(p, np.zeros(3 + k + 3 * m), np.zeros((n, 3)), y, np.zeros((n, 3)), accel)
    lam = info.Lam.sum(axis=0)
    D = np.random.default_rng(1).standard_normal((m, 3)) * 1e-3
    v = np.zeros(3 + k + 3 * m)
    v[3:3 + k] = -p.model.P @ (D @ f_b)  # the bias change that cancels D's leak
    v[3 + k:] = D.ravel()
    assert v @ lam @ v < 1e-12 * np.trace(lam) * (v @ v)


def test_self_calibration_needs_priors_in_the_config_and_in_the_parameters() -> None:
    raw = read_yaml(MISALIGNED)
    with pytest.raises(ConfigError, match=r"filter\.self_calibration: needs the priors"):
        parse_config(merged(raw, {"filter": {"self_calibration": True}}))
    table = ParamTable(parse_config(raw))
    r = table.set("CMP_SELFCAL", 1.0)
    assert r is not None and not r.accepted and "needs the priors" in (r.message or "")
    with_priors = parse_config(merged(raw, {"sensors": {"accel": {"misalignment_sigma_rad": 1e-3}}}))
    table = ParamTable(with_priors)
    r = table.set("CMP_SELFCAL", 1.0)
    assert r is not None and r.accepted and table.cfg.filter.self_calibration


def test_merged_lays_mappings_over_and_replaces_the_rest() -> None:
    base = {"a": {"b": 1, "c": [1, 2]}, "d": 2}
    assert merged(base, {"a": {"c": [3]}, "e": 5}) == {"a": {"b": 1, "c": [3]}, "d": 2, "e": 5}
    assert base == {"a": {"b": 1, "c": [1, 2]}, "d": 2}


RUNS = 8


@pytest.fixture(scope="module")
def self_calibrated_runs() -> list[tuple[np.ndarray, np.ndarray, bool]]:
    """Per run: D's error and covariance at the end, and whether the calibration check rose, on the
    aggressive array-errors scenario with self-calibration, shortened to 60 s at 1 kHz."""
    sc = dataclasses.replace(load_scenario("aggressive_misaligned_array_errors_self_calibration"), duration_s=60.0,
                             sample_rate_hz=1000.0)
    cfg = scenario_config(sc, None, "ekf")
    assert cfg.filter.self_calibration
    axes = np.asarray(cfg.array.axes_b, dtype=float)
    out = []
    for seed in range(1, RUNS + 1):
        run = simulate_scenario(sc, cfg, seed)
        alignment = scenario_alignment(run, cfg)
        drv = start_driver(cfg, alignment)
        for g, a in array_chunks(run.meas.gyro_rad_s, run.meas.accel_m_s2):
            drv.push(g, a)
        est = drv.estimator
        assert isinstance(est, EkfEstimator) and est.array_errors is not None
        st = run.meas.sensor_truth
        true_rows = st.accel_gain[:, None] * st.axes_true_b - axes
        check = est.calibration_check
        out.append(((est.array_errors.rows - true_rows).ravel(), est.array_errors.cov,
                    check is not None and check.first_suspect is not None))
    return out


def test_array_error_nees_inside_95_percent_chi2_band(self_calibrated_runs: list[tuple[np.ndarray, ...]]) -> None:
    """NEES of D (3m = 18 dof) at the end of each run, averaged over the runs: χ²(18N)/N."""
    e = [float(err @ np.linalg.solve(P, err)) for err, P, _ in self_calibrated_runs]
    dof = self_calibrated_runs[0][0].size
    lo, hi = chi2.ppf([0.025, 0.975], RUNS * dof) / RUNS
    assert lo < float(np.mean(e)) < hi, np.round(e, 1)


def test_with_self_calibration_the_calibration_check_stays_quiet(
        self_calibrated_runs: list[tuple[np.ndarray, ...]]) -> None:
    """The leak the check looks for is now in the model: the innovations no longer correlate with f."""
    assert not any(raised for _, _, raised in self_calibrated_runs)
