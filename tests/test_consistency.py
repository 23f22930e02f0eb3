"""Seeded Monte Carlo: the `ekf` filter's bias covariance matches its actual errors.

Bar-Shalom's test: at each checkpoint time the NEES of the total gyro bias (3 dof), averaged over
N runs, times N is χ²(3N) for a consistent filter; its mean lies in the two-sided 95 % band
[χ²₀.₀₂₅(3N), χ²₀.₉₇₅(3N)] / N at about 95 % of the checkpoints.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.stats import chi2

from companion.replay.scenario import replay_scenario
from companion.sim.run import scenario_config
from companion.sim.scenario import load_scenario
from companion.sim.scores import nees

RUNS = 20
DOF = 3  # total gyro bias ε_c + ε_r, body FRD
CHECKPOINT_S = 2.0


@pytest.fixture(scope="module")
def monte_carlo() -> tuple[np.ndarray, np.ndarray]:
    """(RUNS, checkpoints) NEES and (RUNS,) mean NIS/dof of the paper scenario, shortened."""
    sc = dataclasses.replace(load_scenario("paper"), duration_s=60.0, sample_rate_hz=1000.0)
    cfg = scenario_config(sc, None, "ekf")
    rows, nis = [], []
    for seed in range(1, RUNS + 1):
        summary, run, win, _ = replay_scenario(sc, cfg, seed)
        idx = np.minimum(win.end_sample, run.truth.t_s.shape[0] - 1)
        err = win.gyro_bias_rad_s - run.meas.sensor_truth.gyro_bias_rad_s[idx]
        e = nees(err, win.bias_cov)
        step = round(CHECKPOINT_S * sc.sample_rate_hz / (win.end_sample[1] - win.end_sample[0]))
        rows.append(e[step - 1::step])
        nis.append(summary["nis_mean"])
    return np.array(rows), np.array(nis)


def test_mean_bias_nees_inside_95_percent_chi2_band(monte_carlo: tuple[np.ndarray, np.ndarray]) -> None:
    nees_runs, _ = monte_carlo
    lo, hi = chi2.ppf([0.025, 0.975], RUNS * DOF) / RUNS
    mean = nees_runs.mean(axis=0)
    inside = float(np.mean((mean > lo) & (mean < hi)))
    # Checkpoints 2 s apart are correlated, so allow some slack below the nominal 95 %.
    assert inside >= 0.8, (lo, hi, np.round(mean, 2))
    # and on average over the run the filter is neither optimistic nor pessimistic
    assert lo < float(mean.mean()) < hi


def test_mean_nis_per_dof_is_one(monte_carlo: tuple[np.ndarray, np.ndarray]) -> None:
    # Each run's NIS/dof averages ~3000 windows of 60 dof: its spread is tiny, so ±2 % around 1
    # already detects a 4 % error in R.
    _, nis = monte_carlo
    assert abs(float(np.mean(nis)) - 1.0) < 0.02
