"""Offline replay: simulate a scenario (or read recorded samples) and run an estimator over it."""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.config import Config, default_config_path, load_config
from companion.estimator.stream import Windows
from companion.pipeline import (
    CHUNK_SAMPLES,
    Alignment,
    Progress,
    align_at_rest,
    array_chunks,
    concat_windows,
    in_flight,
    run_chunks,
    start_filter,
)
from companion.sim.scenario import Scenario
from companion.sim.scores import attitude_errors, nees
from companion.sim.sensors import Measurements
from companion.sim.truth import Truth
from companion.sim.world import play

Array = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class SimulatedRun:
    scenario: Scenario
    truth: Truth
    meas: Measurements


def scenario_config(scenario: Scenario, config_path: str | None, method: str | None) -> Config:
    path = config_path or scenario.config_path or default_config_path()
    cfg = load_config(path)
    if cfg.filter.sample_rate_hz != scenario.sample_rate_hz:
        cfg = replace(cfg, filter=replace(cfg.filter, sample_rate_hz=scenario.sample_rate_hz))
    return cfg.with_method(method) if method else cfg


def simulate_scenario(scenario: Scenario, cfg: Config, seed: int) -> SimulatedRun:
    truth, meas = play(scenario, cfg.array, cfg.sensors, seed)
    return SimulatedRun(scenario, truth, meas)


def scenario_alignment(run: SimulatedRun, cfg: Config) -> Alignment:
    if run.scenario.start == "flight":
        # The flight controller's ATTITUDE gives the initial attitude; no rest period.
        return in_flight(run.truth.q_nb[0])
    n = round(min(cfg.filter.align_s, run.scenario.rest_s) * run.scenario.sample_rate_hz)
    return align_at_rest(cfg, run.meas.gyro_rad_s[:n], run.meas.fc_accel_m_s2[:n])


def filter_run(cfg: Config, alignment: Alignment, gyro: Array, accel: Array,
               progress: Progress | None = None) -> tuple[Windows, dict[str, int]]:
    flt = start_filter(cfg, alignment)
    g, a = gyro[alignment.start_sample:], accel[alignment.start_sample:]
    parts: list[Windows] = []
    total = max(1, g.shape[0])
    for part in run_chunks(flt, array_chunks(g, a, CHUNK_SAMPLES)):
        parts.append(part)
        if progress is not None:
            progress(float(part.end_sample[-1]) / total)
    counters = {"windows": flt.windows_total, "rejected_windows": flt.rejected_total,
                "clamped_radicands": flt.clamped_total}
    return concat_windows(parts), counters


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
    finite = win.nis[np.isfinite(win.nis)]
    result["nis_mean"] = float(np.mean(finite)) if finite.size else None
    return result


def replay_scenario(scenario: Scenario, cfg: Config, seed: int, progress: Progress | None = None,
                    run: SimulatedRun | None = None) -> tuple[dict[str, Any], SimulatedRun, Windows]:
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
    summary["samples"] = int(run.meas.gyro_rad_s.shape[0] - alignment.start_sample)
    summary["wall_s"] = wall
    summary["simulate_wall_s"] = t_sim
    return summary, run, win
