"""One simulated run of a scenario: the truth and what the sensors measured.

The truth array and sensors are the scenario's `truth` section where it has one, else what the
filter config says (the filter then knows its sensors exactly).  One generator per seed: the
trajectory draws from it first, then each sensor from its own spawned child (sensors.py), so a
key a scenario does not use leaves every other realisation unchanged.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from companion.config import (
    ArrayConfig,
    Config,
    SensorsConfig,
    default_config_path,
    load_config,
    merged,
    parse_config,
    read_yaml,
)
from companion.errors import ConfigError
from companion.records import record
from companion.sim.scenario import Scenario
from companion.sim.sensors import Measurements, simulate
from companion.sim.truth import Truth, make_truth


@record
class SimulatedRun:
    scenario: Scenario
    truth: Truth
    meas: Measurements


def scenario_config(scenario: Scenario, config_path: str | None, method: str | None) -> Config:
    path = config_path or scenario.config_path or default_config_path()
    if scenario.config_overrides and config_path is None:
        # The scenario's own config with its overrides (a --config given instead is taken as is).
        try:
            cfg = parse_config(merged(read_yaml(path), scenario.config_overrides))
        except ConfigError as exc:
            raise ConfigError(f"{path} with the config_overrides of scenario {scenario.name}: {exc}") from None
    else:
        cfg = load_config(path)
    if cfg.filter.sample_rate_hz != scenario.sample_rate_hz:
        cfg = replace(cfg, filter=replace(cfg.filter, sample_rate_hz=scenario.sample_rate_hz))
    if scenario.latitude_given:
        cfg = replace(cfg, navigation=replace(cfg.navigation, latitude_deg=scenario.latitude_deg))
    return cfg.with_method(method) if method else cfg


def play(scenario: Scenario, array: ArrayConfig, sensors: SensorsConfig, seed: int) -> tuple[Truth, Measurements]:
    """(truth, measurements) of `scenario` for `seed`; `array` and `sensors` are the config's,
    used where the scenario's truth gives none."""
    rng = np.random.default_rng(seed)
    truth = make_truth(scenario.profile, scenario.duration_s, scenario.sample_rate_hz, rng,
                       rest_s=scenario.rest_s, airspeed_m_s=scenario.airspeed_m_s,
                       latitude_deg=scenario.latitude_deg, pose_hold_s=scenario.pose_hold_s,
                       pose_move_s=scenario.pose_move_s)
    true_array = scenario.truth_array or array
    true_sensors = scenario.truth_sensors or sensors
    meas = simulate(truth, true_array.positions_b_m, true_array.axes_b, true_sensors.gyro, true_sensors.accel,
                    rng, scale=true_array.scales, bias_m_s2=true_array.biases_m_s2)
    return truth, meas


def simulate_scenario(scenario: Scenario, cfg: Config, seed: int) -> SimulatedRun:
    truth, meas = play(scenario, cfg.array, cfg.sensors, seed)
    return SimulatedRun(scenario, truth, meas)
