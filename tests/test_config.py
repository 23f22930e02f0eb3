from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from companion.config import load_config
from companion.errors import ConfigError, LayoutError
from tests.conftest import ROOT

MINIMAL = {
    "array": {"accelerometers": [
        {"name": "A", "position_b_m": [0.0, 1.0, 0.0], "axis_b": [0, 2, 0]},  # not unit: normalised
        {"name": "B", "position_b_m": [0.0, -1.0, 0.0], "axis_b": [0, 1, 0]},
        {"name": "C", "position_b_m": [0.5, 0.0, 0.0], "axis_b": [1, 0, 0]},
        {"name": "D", "position_b_m": [-0.5, 0.0, 0.0], "axis_b": [1, 0, 0]},
        {"name": "E", "position_b_m": [0.0, 0.0, 0.15], "axis_b": [0, 0, 1]},
        {"name": "F", "position_b_m": [0.0, 0.0, -0.15], "axis_b": [0, 0, 1]},
    ]},
    "sensors": {
        "gyro": {"noise_density_rad_s_rthz": 8.7e-5, "bias_sigma_rad_s": 8.7e-3, "markov_sigma_rad_s": 8.7e-4,
                 "markov_tau_s": 100.0},
        "accel": {"noise_density_m_s2_rthz": 9.8e-4, "bias_sigma_m_s2": 0.049, "markov_sigma_m_s2": 0.0098,
                  "markov_tau_s": 300.0},
    },
    "filter": {"method": "ekf", "sample_rate_hz": 5000},
}


def write(tmp_path: Path, doc: object) -> Path:
    p = tmp_path / "cfg.yaml"
    p.write_text(yaml.safe_dump(doc) if not isinstance(doc, str) else doc)
    return p


def test_three_sections_are_a_complete_config(tmp_path: Path) -> None:
    cfg = load_config(write(tmp_path, MINIMAL))
    assert cfg.array.axes_b[0].tolist() == [0.0, 1.0, 0.0]
    assert cfg.link.component_id == 191 and cfg.inputs.gyro.message == "HIGHRES_IMU"
    assert cfg.outputs.rate_hz == 50.0


def test_early_drain_is_off_at_zero_and_the_drain_after_a_window_on(tmp_path: Path) -> None:
    cfg = load_config(write(tmp_path, MINIMAL))
    assert cfg.service.early_drain_s == 0.0 and cfg.service.drain_before_outputs
    doc = {**MINIMAL, "service": {"early_drain_s": 0.002, "drain_before_outputs": False}}
    cfg = load_config(write(tmp_path, doc))
    assert cfg.service.early_drain_s == 0.002 and not cfg.service.drain_before_outputs


def test_shipped_configs_load() -> None:
    for path in [ROOT / "config" / "default.yaml", *sorted((ROOT / "config" / "layouts").glob("*.yaml"))]:
        load_config(path)


def mutate(path: str, value: object) -> dict:  # type: ignore[type-arg]
    doc = yaml.safe_load(yaml.safe_dump(MINIMAL))
    node = doc
    keys = path.split(".")
    for key in keys[:-1]:
        node = node[int(key)] if key.isdigit() else node[key]
    if value is None:
        del node[keys[-1]]
    else:
        node[keys[-1]] = value
    return doc  # type: ignore[no-any-return]


@pytest.mark.parametrize(("path", "value", "message"), [
    ("sensors.gyro.markov_tau_s", None, "sensors.gyro.markov_tau_s: required key is missing"),
    ("sensors.accel.markov_tau_s", -1.0, "sensors.accel.markov_tau_s: must be >= 0"),
    ("filter.sample_rate_hz", "fast", "filter.sample_rate_hz: must be a number"),
    ("filter.method", "kalman", "filter.method: must be one of ekf, paper, off"),
    ("array.accelerometers.2.axis_b", [0, 0, 0], "array.accelerometers[2].axis_b: must not be the zero vector"),
    ("array.accelerometers.0.position_b_m", [1, 2], "array.accelerometers[0].position_b_m: must be a list of 3"),
    ("filter.windw_s", 0.01, "filter.windw_s: unknown key"),
    ("outputs", {"autopilot": "inav"}, "outputs.autopilot: must be one of ardupilot, px4, none"),
    ("outputs", {"odometry_rate_hz": 60.0}, "outputs.odometry_rate_hz: must be <= 50"),
    ("service", {"early_drain_s": -0.001}, "service.early_drain_s: must be >= 0"),
    ("service", {"tick_hz": 0.0}, "service.tick_hz: must be > 0"),
])
def test_errors_name_the_key(tmp_path: Path, path: str, value: object, message: str) -> None:
    with pytest.raises(ConfigError) as info:
        load_config(write(tmp_path, mutate(path, value)))
    assert message in str(info.value)


def test_invalid_yaml_names_the_line(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"line \d+ not valid YAML"):
        load_config(write(tmp_path, "filter:\n  method: [ekf\n"))


def test_degenerate_layout_is_refused_at_load(tmp_path: Path) -> None:
    doc = mutate("array.accelerometers", [{"name": n, "position_b_m": [float(i), 0, 0], "axis_b": [1, 0, 0]}
                                          for i, n in enumerate("ABCDEF")])
    with pytest.raises(LayoutError, match="span only 1"):
        load_config(write(tmp_path, doc))


def test_paper_method_refuses_non_pair_layout(tmp_path: Path) -> None:
    doc = mutate("filter.method", "paper")
    doc["array"] = yaml.safe_load((ROOT / "config" / "layouts" / "misaligned.yaml").read_text())["array"]
    doc["array"]["accelerometers"][0]["axis_b"] = [0.3, 1.0, 0.0]  # 17 deg off its baseline
    with pytest.raises(LayoutError, match="three opposite pairs"):
        load_config(write(tmp_path, doc))


def test_cli_bad_config_exits_2_with_one_line(tmp_path: Path) -> None:
    p = write(tmp_path, mutate("filter.method", "kalman"))
    out = subprocess.run([sys.executable, "-m", "companion.cli", "check", "--config", str(p)],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert out.stderr.count("\n") == 1 and "filter.method" in out.stderr and "Traceback" not in out.stderr


def test_shipped_scenarios_load() -> None:
    from companion.sim.scenario import available_scenarios, load_scenario
    from companion.sim.truth import PROFILES

    names = available_scenarios()
    assert {"paper", "level", "static", "aggressive", "aggressive_misaligned", "paper_rest"} <= set(names)
    for name in names:
        sc = load_scenario(name)
        assert sc.duration_s > 0 and sc.profile in PROFILES
