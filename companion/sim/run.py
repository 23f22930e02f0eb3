"""One simulated run of a scenario: the truth and what the sensors measured."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from companion.config import Config, default_config_path, load_config
from companion.sim.scenario import Scenario
from companion.sim.sensors import Measurements, simulate
from companion.sim.truth import Truth, make_truth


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
    rng = np.random.default_rng(seed)
    truth = make_truth(scenario.profile, scenario.duration_s, scenario.sample_rate_hz, rng,
                       rest_s=scenario.rest_s)
    array = scenario.truth_array or cfg.array
    sensors = scenario.truth_sensors or cfg.sensors
    meas = simulate(truth, array.positions_b_m, array.axes_b, sensors.gyro, sensors.accel, rng)
    return SimulatedRun(scenario, truth, meas)
