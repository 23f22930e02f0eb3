"""Replay of a simulated scenario: simulate, run an estimator, score it against the truth."""

from __future__ import annotations

import time
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from companion.config import Config
from companion.estimator.base import Windows
from companion.estimator.startup import Alignment, in_flight
from companion.ingest.build import align_at_rest_cfg, start_driver
from companion.progress import Progress
from companion.replay.summary import (
    all_windows,
    array_chunks,
    array_error_parts,
    array_error_summary,
    calibration_summary,
    gyro_error_summary,
    nis_mean,
    run_chunks,
)
from companion.sim.run import SimulatedRun, simulate_scenario
from companion.sim.scenario import Scenario
from companion.sim.scores import attitude_errors, nees

Array = NDArray[np.float64]


def scenario_alignment(run: SimulatedRun, cfg: Config) -> Alignment:
    if run.scenario.start == "flight":
        # The flight controller's ATTITUDE gives the initial attitude; no rest period.
        return in_flight(run.truth.q_nb[0])
    n = round(min(cfg.filter.align_s, run.scenario.rest_s) * run.scenario.sample_rate_hz)
    return align_at_rest_cfg(cfg, run.meas.gyro_rad_s[:n], run.meas.fc_accel_m_s2[:n],
                             accel_m_s2=run.meas.accel_m_s2[:n])


def filter_run(cfg: Config, alignment: Alignment, gyro: Array, accel: Array,
               progress: Progress | None = None) -> tuple[Windows, dict[str, Any]]:
    drv = start_driver(cfg, alignment)
    g, a = gyro[alignment.start_sample:], accel[alignment.start_sample:]
    parts: list[Windows] = []
    total = max(1, g.shape[0])
    for part in run_chunks(drv, array_chunks(g, a)):
        parts.append(part)
        if progress is not None:
            progress(float(part.end_sample[-1]) / total)
    att_cov = drv.estimator.attitude_cov
    if att_cov is not None and alignment.attitude_sigma_rad is not None:
        # The scores align the estimate to the truth at the start, so the start's own σ (a heading
        # from gravity is unknown) is taken off: the error since the start is what is compared.
        att_cov = att_cov - np.diag(np.asarray(alignment.attitude_sigma_rad, dtype=float) ** 2)
    counters: dict[str, Any] = {
        # the filter's own 1σ of the final attitude error since the start, √trace (deg): what its
        # information allows
        "final_attitude_std_deg": None if att_cov is None else float(np.degrees(np.sqrt(max(0.0, np.trace(att_cov))))),
        "windows": drv.windows_total, "rejected_windows": drv.estimator.rejected_total,
        "clamped_radicands": drv.estimator.clamped_total,
        "latitude_deg": cfg.navigation.latitude_deg,  # None: Earth rate not removed
        **calibration_summary(drv.estimator.calibration_check, cfg.filter.window_s),
        **gyro_error_summary(drv.estimator.gyro_errors),
        **array_error_summary(drv.estimator.array_errors, np.asarray(cfg.array.axes_b, dtype=float))}
    return all_windows(parts), counters


def series(run: SimulatedRun, alignment: Alignment, win: Windows) -> dict[str, Array]:
    """Time series at every window end: time, attitude errors, bias estimate, its σ and truth."""
    idx = np.minimum(alignment.start_sample + win.end_sample, run.truth.t_s.shape[0] - 1)
    q_est = np.vstack((alignment.q0_nb[None, :], win.q_nb))
    q_true = np.vstack((run.truth.q_nb[alignment.start_sample][None, :], run.truth.q_nb[idx]))
    errs = attitude_errors(q_true, q_est, align_index=0)
    return {"t_s": run.truth.t_s[idx], "angle_deg": errs.angle_deg[1:], "rpy_deg": errs.rpy_deg[1:],
            "bias_rad_s": win.gyro_bias_rad_s, "bias_std_rad_s": win.gyro_bias_std_rad_s,
            "bias_true_rad_s": run.meas.sensor_truth.gyro_bias_rad_s[idx]}


def score(s: dict[str, Array], win: Windows) -> dict[str, Any]:
    """Scores of the estimate against truth, from its `series`."""
    bias_err = s["bias_rad_s"] - s["bias_true_rad_s"]
    final = {name: float(s["rpy_deg"][-1, i]) for i, name in enumerate(("roll", "pitch", "yaw"))}
    final["angle"] = float(s["angle_deg"][-1])
    result: dict[str, Any] = {
        # max over the windows and the aligned start (where the error is 0 by construction)
        "attitude_error_deg": {"final": final, "max_angle": float(np.max(s["angle_deg"], initial=0.0))},
        "bias_error_rad_s": {"final": [float(v) for v in bias_err[-1]],
                             "rms": float(np.sqrt(np.mean(bias_err[-len(bias_err) // 2:] ** 2)))},
    }
    if np.any(win.bias_cov[-1]):
        e = nees(bias_err, win.bias_cov)
        result["nees_mean"] = float(np.mean(e))
        result["nees_final"] = float(e[-1])
    else:
        result["nees_mean"] = None
        result["nees_final"] = None
    result["nis_mean"] = nis_mean(win)
    return result


class ScenarioReplay(NamedTuple):
    summary: dict[str, Any]  # the JSON `companion replay --scenario` prints
    run: SimulatedRun
    windows: Windows
    alignment: Alignment


def replay_scenario(scenario: Scenario, cfg: Config, seed: int, progress: Progress | None = None,
                    run: SimulatedRun | None = None) -> ScenarioReplay:
    """Simulate (unless `run` is given), estimate, score.  Returns the JSON summary too."""
    t0 = time.perf_counter()
    if run is None:
        run = simulate_scenario(scenario, cfg, seed)
    t_sim = time.perf_counter() - t0
    alignment = scenario_alignment(run, cfg)
    t1 = time.perf_counter()
    win, counters = filter_run(cfg, alignment, run.meas.gyro_rad_s, run.meas.accel_m_s2, progress)
    wall = time.perf_counter() - t1
    summary: dict[str, Any] = {"scenario": scenario.name, "method": cfg.filter.method, "seed": seed,
                               "start": scenario.start}
    summary.update(score(series(run, alignment, win), win))
    summary.update(counters)
    truth_K = run.meas.sensor_truth.gyro_error_matrix
    summary["gyro_errors_truth"] = {"scale_factor": [float(v) for v in np.diag(truth_K)],
                                    "matrix": [[float(v) for v in row] for row in truth_K]}
    if summary["self_calibration"] is not None:
        # Truth rows: the gain and axis the simulator used against the configured axis (and the
        # config's calibrated scale, which the driver divides out).
        st = run.meas.sensor_truth
        axes = np.asarray(cfg.array.axes_b, dtype=float)
        true_rows = (st.accel_gain / cfg.array.scales)[:, None] * st.axes_true_b - axes
        est_rows = np.asarray(summary["self_calibration"]["rows"])
        e_scale, e_tilt = array_error_parts(est_rows - true_rows, axes)
        t_scale, t_tilt = array_error_parts(true_rows, axes)
        summary["self_calibration"]["scale_error_error"] = [float(v) for v in e_scale]
        summary["self_calibration"]["axis_tilt_error_mrad"] = [float(v) for v in 1e3 * np.linalg.norm(e_tilt, axis=1)]
        summary["self_calibration"]["truth_axis_tilt_mrad"] = [float(v) for v in 1e3 * np.linalg.norm(t_tilt, axis=1)]
        summary["self_calibration"]["truth_scale_error"] = [float(v) for v in t_scale]
    if summary["gyro_errors"] is not None:
        est_K = np.asarray(summary["gyro_errors"]["matrix"])
        summary["gyro_errors"]["scale_factor_error"] = [float(v) for v in np.diag(est_K - truth_K)]
        summary["gyro_errors"]["matrix_error"] = [[float(v) for v in row] for row in est_K - truth_K]
    summary["samples"] = int(run.meas.gyro_rad_s.shape[0] - alignment.start_sample)
    summary["wall_s"] = wall
    summary["simulate_wall_s"] = t_sim
    return ScenarioReplay(summary, run, win, alignment)
