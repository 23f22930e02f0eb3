"""`companion layout`: the ekf's covariance along a motion predicts what the ekf achieves."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from companion.analysis import layout_bound as lb
from companion.analysis.layout_cli import analyse, noise_figures, profile_motion, timing
from companion.cli import main
from companion.config import default_config_path, load_config
from companion.estimator.geometry import array_model
from companion.sim.truth import make_truth


def _cli_json(capsys: pytest.CaptureFixture[str], *argv: str) -> dict:  # type: ignore[type-arg]
    assert main(["layout", *argv, "--json"]) == 0
    out: dict = json.loads(capsys.readouterr().out)  # type: ignore[type-arg]
    return out


def test_bound_does_not_depend_on_the_analysis_rate() -> None:
    """Λ per window is Σ over fs·window samples of per-sample noise density²·fs: rate-free."""
    cfg = load_config(default_config_path())
    model = array_model(cfg.array.positions_b_m, cfg.array.axes_b)
    noise = noise_figures(cfg)
    out = []
    for rate in (500.0, 2500.0):
        truth = make_truth("paper", 20.0, rate, np.random.default_rng(3))
        b = lb.predict(lb.bound_params(model, noise, timing(cfg), rate), noise, truth.omega_b_rad_s, truth.q_nb[0])
        out.append((b.final_attitude_angle_rad, b.bias_sigma_rad_s[-1]))
    assert out[0][0] == pytest.approx(out[1][0], rel=0.02)
    np.testing.assert_allclose(out[0][1], out[1][1], rtol=0.02)


def test_predicted_sigma_matches_the_ekf_replays_seeds_1_to_5() -> None:
    """Paper scenario, seeds 1–5, 60 s at 1 kHz: rms of the final attitude errors within 1.5× of
    the predicted σ's rms (the 600 s, 5 kHz figures are in the README, tools/layout_check.py)."""
    from companion.replay.scenario import replay_scenario
    from companion.sim.run import scenario_config
    from companion.sim.scenario import load_scenario

    sc = dataclasses.replace(load_scenario("paper"), duration_s=60.0, sample_rate_hz=1000.0)
    cfg = scenario_config(sc, None, "ekf")
    errors, sigmas = [], []
    for seed in range(1, 6):
        summary = replay_scenario(sc, cfg, seed).summary
        errors.append(summary["attitude_error_deg"]["final"]["angle"])
        pred, _ = analyse(cfg, profile_motion("paper", 60.0, seed), what_if=False)
        sigmas.append(pred["final_attitude_sigma_deg"])
    ratio = math.sqrt(np.mean(np.square(errors))) / math.sqrt(np.mean(np.square(sigmas)))
    assert 1 / 1.5 < ratio < 1.5, (errors, sigmas)


def test_seed_layout_ranks_above_half_its_baselines(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    raw = yaml.safe_load(Path(default_config_path()).read_text())
    for acc in raw["array"]["accelerometers"]:
        acc["position_b_m"] = [0.5 * v for v in acc["position_b_m"]]
    half = tmp_path / "half.yaml"
    half.write_text(yaml.safe_dump(raw))
    seed = _cli_json(capsys, "--duration", "60")
    small = _cli_json(capsys, "--config", str(half), "--duration", "60")
    assert seed["final_attitude_sigma_deg"] < small["final_attitude_sigma_deg"]
    assert all(a < b for a, b in zip(seed["bias_sigma_deg_s"], small["bias_sigma_deg_s"], strict=True))
    # and the what-ifs go the way physics says: longer baselines and quieter sensors help
    for alt in seed["what_if"].values():
        assert alt["final_attitude_sigma_deg"] < seed["final_attitude_sigma_deg"]
    assert seed["limiting_axis"] in ("x", "y", "z") and seed["observability"]["observable_rates"] == 3


def test_recording_input_gives_the_profile_prediction(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """--input takes the motion from a recording's gyro: the same trajectory, the same bound."""
    truth = make_truth("paper", 30.0, 1000.0, np.random.default_rng(5))
    path = tmp_path / "flight.npz"
    np.savez(path, t_s=truth.t_s, gyro_rad_s=truth.omega_b_rad_s, q0_nb=truth.q_nb[0])
    rec = _cli_json(capsys, "--input", str(path))
    prof = _cli_json(capsys, "--profile", "paper", "--seed", "5", "--duration", "30")
    assert rec["duration_s"] == pytest.approx(30.0, abs=0.05)
    assert rec["final_attitude_sigma_deg"] == pytest.approx(prof["final_attitude_sigma_deg"], rel=0.02)
    np.testing.assert_allclose(rec["bias_sigma_deg_s"], prof["bias_sigma_deg_s"], rtol=0.02)


def test_at_rest_the_array_says_nothing(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    """Zero rate: no information, the bias keeps its prior and the report says why."""
    out = _cli_json(capsys, "--rate-deg-s", "0", "--duration", "10")
    cfg = load_config(default_config_path())
    g = cfg.sensors.gyro
    prior = math.degrees(math.hypot(g.bias_sigma_rad_s, g.markov_sigma_rad_s))
    np.testing.assert_allclose(out["bias_sigma_deg_s"], prior, rtol=1e-3)
    assert out["equivalent_rate_noise_rad_s_rthz"] == [None, None, None]
    assert "no channel" in out["why"]
    png = tmp_path / "bound.png"
    assert main(["layout", "--rate-deg-s", "20,10,5", "--duration", "5", "--plot", str(png), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["plot"] == str(png) and png.stat().st_size > 10_000


def test_too_short_a_motion_is_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["layout", "--rate-deg-s", "10", "--duration", "0.01"]) == 2
    assert "shorter than one filter window" in capsys.readouterr().err
