"""The gyro's scale and cross-axis error states (docs/design.md §4.13).

Tiers: what the array can see of E in a given motion (from the window information directly);
the STATUSTEXT reporter; a seeded Monte Carlo of the extended state's NEES on a real gyro.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np
import pytest
from scipy.stats import chi2

from companion.config import Config, load_config
from companion.estimator import ekf
from companion.estimator.base import GyroErrors
from companion.estimator.ekf import EkfEstimator
from companion.estimator.geometry import array_model
from companion.ingest.build import start_driver
from companion.ingest.gyro_report import CHECK_WINDOWS, LEARNED_SIGMA, REPEAT_WINDOWS, GyroErrorReporter, texts
from companion.replay.scenario import scenario_alignment
from companion.replay.summary import array_chunks
from companion.sim.run import scenario_config, simulate_scenario
from companion.sim.scenario import load_scenario
from companion.sim.scores import nees
from tests.conftest import ROOT


def _params(cfg: Config) -> ekf.EkfParams:
    model = array_model(cfg.array.positions_b_m, cfg.array.axes_b)
    return ekf.make_params(model, sample_rate_hz=1000.0, samples_per_window=50, gyro_density=8.7e-5,
                           gyro_markov_sigma=8.7e-4, gyro_tau_s=100.0, accel_density=1e-3,
                           accel_markov_sigma=1e-2, accel_tau_s=300.0, omega_dot_var_factor=0.0,
                           nis_gate_probability=0.999999, use_omega_dot=False, gyro_errors=True)


def _information(p: ekf.EkfParams, omega: np.ndarray) -> np.ndarray:
    """Σ Λ over the windows of noise-free rates `omega` (n, 3): what the motion tells about z."""
    y = p.model.predict(omega) + p.noise_square_mean
    info = ekf.accumulate(p, np.zeros(3 + p.model.rows + 9), omega, y, None)
    return np.asarray(info.Lam.sum(axis=0))


def test_a_turn_about_one_axis_shows_only_that_column_of_e() -> None:
    """ω = (0, 0, w(t)): δh_j = −2 w² (S_j e_z)·(δE e_z) sees E only through its third column
    (E_xz, E_yz, E_zz, and of those only where S_j couples z to the axis: E_zz here), and the other
    six entries get no information at all."""
    p = _params(load_config(ROOT / "config" / "default.yaml"))
    t = np.arange(4000) / 1000.0
    omega = np.column_stack((np.zeros_like(t), np.zeros_like(t), 1.0 + 0.5 * np.sin(2.0 * t)))
    lam = _information(p, omega)
    ze = slice(3 + p.model.rows, None)
    diag = np.diag(lam[ze, ze]).reshape(3, 3)
    assert diag[2, 2] > 1e6
    np.testing.assert_allclose(diag[:, :2], 0.0, atol=1e-9 * diag[2, 2])


def test_a_steady_turn_cannot_tell_the_scale_from_the_bias() -> None:
    """At a constant rate w about z, E_zz w and the bias ε_z move h identically: the information
    on [ε_z, E_zz] is singular along (w, −1) — a varying rate is what separates them."""
    p = _params(load_config(ROOT / "config" / "default.yaml"))
    w = 1.2
    omega = np.tile([0.0, 0.0, w], (4000, 1))
    lam = _information(p, omega)
    zz = [2, 3 + p.model.rows + 8]  # ε_z, E_zz
    sub = lam[np.ix_(zz, zz)]
    v = np.array([w, -1.0]) / np.hypot(w, 1.0)
    assert v @ sub @ v < 1e-9 * np.trace(sub)
    varying = np.column_stack((np.zeros(4000), np.zeros(4000), w + 0.6 * np.sin(np.arange(4000) / 300.0)))
    sub_v = _information(p, varying)[np.ix_(zz, zz)]
    assert v @ sub_v @ v > 1e-3 * np.trace(sub_v)


def test_reporter_says_the_errors_once_learned_then_every_minute_of_windows() -> None:
    K = np.diag([0.012, -0.0098, 0.0101])
    K[0, 1] = -0.0031
    rep = GyroErrorReporter()
    looked: list[int] = []

    def errors(e: GyroErrors | None, at: int) -> Callable[[], GyroErrors | None]:
        def read() -> GyroErrors | None:
            looked.append(at)
            return e
        return read

    assert rep.update(errors(None, 10), 10) == []
    unlearned = GyroErrors(K, np.full((3, 3), 2 * LEARNED_SIGMA))
    assert rep.update(errors(unlearned, 11), 11) == []  # not looked at: checked at 10
    assert rep.update(errors(unlearned, 10 + CHECK_WINDOWS), 10 + CHECK_WINDOWS) == []
    learned = GyroErrors(K, np.full((3, 3), 0.5 * LEARNED_SIGMA))
    at = 10 + 2 * CHECK_WINDOWS - 1
    assert rep.update(errors(learned, at), at) == []  # learned, but not yet looked at again
    at += 1
    first = rep.update(errors(learned, at), at)
    assert looked == [10, 10 + CHECK_WINDOWS, at]  # the errors are read only when looked at
    assert first == texts(learned) and first[0] == "gyro scale +1.20 -0.98 +1.01 % ±0.03"
    assert "3.1 mrad" in first[1]
    assert all(len("CMP: " + line) <= 50 for line in first)
    assert rep.update(errors(learned, 0), at + REPEAT_WINDOWS - 1) == []
    assert rep.update(errors(learned, 0), at + REPEAT_WINDOWS) == first
    assert looked == [10, 10 + CHECK_WINDOWS, at, 0]


RUNS = 10


@pytest.fixture(scope="module")
def real_gyro_runs() -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Per run: (E error, its covariance) at the end and (bias errors, their covariances) over the
    run, on the gyro-error scenario shortened to 60 s at 1 kHz."""
    sc = dataclasses.replace(load_scenario("aggressive_misaligned_gyro_errors"), duration_s=60.0,
                             sample_rate_hz=1000.0)
    cfg = scenario_config(sc, None, "ekf")
    out = []
    for seed in range(1, RUNS + 1):
        run = simulate_scenario(sc, cfg, seed)
        alignment = scenario_alignment(run, cfg)
        drv = start_driver(cfg, alignment)
        parts = [drv.push(g, a) for g, a in array_chunks(run.meas.gyro_rad_s, run.meas.accel_m_s2)]
        est = drv.estimator
        assert isinstance(est, EkfEstimator) and est.gyro_errors is not None
        L = est.params.layout
        K_true = run.meas.sensor_truth.gyro_error_matrix
        E_true = np.eye(3) - np.linalg.inv(np.eye(3) + K_true)  # the state's E for this K
        e_err = est.state.x[L.GYRO_ERROR] - E_true.ravel()
        ends = np.concatenate([p.end_sample for p in parts])
        bias = np.concatenate([p.gyro_bias_rad_s for p in parts])
        cov = np.concatenate([p.bias_cov for p in parts])
        idx = np.minimum(ends, run.truth.t_s.shape[0] - 1)
        out.append((e_err, est.state.P[L.GYRO_ERROR, L.GYRO_ERROR].copy(),
                    bias - run.meas.sensor_truth.gyro_bias_rad_s[idx], cov))
    return out


def test_gyro_error_nees_inside_95_percent_chi2_band(real_gyro_runs: list[tuple[np.ndarray, ...]]) -> None:
    """NEES of E (9 dof) at the end of each run, averaged over the runs: χ²(9N)/N."""
    e = [float(err @ np.linalg.solve(P, err)) for err, P, _, _ in real_gyro_runs]
    lo, hi = chi2.ppf([0.025, 0.975], RUNS * 9) / RUNS
    assert lo < float(np.mean(e)) < hi, np.round(e, 1)


def test_bias_nees_with_a_real_gyro_inside_95_percent_chi2_band(real_gyro_runs: list[tuple[np.ndarray, ...]]
                                                                 ) -> None:
    """The bias (reported in the gyro's frame, with E's share of its covariance) stays consistent
    when the gyro has scale and cross-axis errors: mean NEES over runs and the second half of
    each run inside χ²(3N)/N's 95 % band."""
    means = []
    for _, _, b_err, cov in real_gyro_runs:
        e = nees(b_err, cov)
        means.append(float(np.mean(e[len(e) // 2:])))
    lo, hi = chi2.ppf([0.025, 0.975], RUNS * 3) / RUNS
    assert lo < float(np.mean(means)) < hi, np.round(means, 2)
