"""`companion allan`: the Allan-variance model, streaming block means, recovery of simulated
noise figures, and refusals (a recording that moved, one too short)."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.analysis import allan
from companion.cli import main
from companion.config import default_config_path, load_config
from companion.sim.sensors import gauss_markov, simulate
from companion.sim.truth import make_truth

FS = 200.0


def test_gauss_markov_avar_limits_and_series_join() -> None:
    sigma, tc = 2.0, 10.0
    small = np.array([1e-3, 1e-2])
    # τ ≪ T_c: a rate random walk, ⅔ σ² τ / T_c
    np.testing.assert_allclose(allan.gauss_markov_avar(small, sigma, tc), 2 / 3 * sigma**2 * small / tc, rtol=2e-3)
    # τ ≫ T_c: white-like, 2 σ² T_c / τ
    big = np.array([1e4, 1e5])
    np.testing.assert_allclose(allan.gauss_markov_avar(big, sigma, tc), 2 * sigma**2 * tc / big, rtol=2e-3)
    # the series (x < 1e-2) and the closed form meet without a step
    x = np.array([0.99e-2 * tc, 1.01e-2 * tc])
    v = allan.gauss_markov_avar(x, sigma, tc) / x
    assert abs(v[1] / v[0] - 1) < 1e-3


def test_gauss_markov_avar_matches_allantools_on_a_simulated_process() -> None:
    """The closed form against the ADEV of a long exact Gauss–Markov realisation."""
    rng = np.random.default_rng(7)
    sigma, tc, fs = 1.0, 2.0, 50.0
    x = gauss_markov(400_000, 1, sigma, tc, fs, rng)[:, 0]
    curve = allan.allan_deviation(x, fs)
    pick = (curve.tau_s > 0.5) & (curve.tau_s < 20.0)
    model = np.sqrt(allan.gauss_markov_avar(curve.tau_s[pick], sigma, tc))
    np.testing.assert_allclose(curve.adev[pick], model, rtol=0.15)


@settings(max_examples=30, deadline=None)
@given(block=st.integers(1, 7), sizes=st.lists(st.integers(0, 40), min_size=1, max_size=8))
def test_block_averager_equals_one_reshape(block: int, sizes: list[int]) -> None:
    rng = np.random.default_rng(len(sizes))
    x = rng.standard_normal((sum(sizes), 2))
    avg = allan.BlockAverager(block, 2)
    start = 0
    for n in sizes:
        avg.push(x[start:start + n])
        start += n
    whole = (x.shape[0] // block) * block
    np.testing.assert_allclose(avg.means(), x[:whole].reshape(-1, block, 2).mean(axis=1))


def test_gauss_markov_continues_from_previous() -> None:
    """Chunks joined with `previous` have the one-step correlation of one realisation."""
    fs, tau, sigma = 10.0, 5.0, 1.0
    pole = math.exp(-1.0 / (fs * tau))
    rng = np.random.default_rng(3)
    a = gauss_markov(50_000, 1, sigma, tau, fs, rng)
    b = gauss_markov(50_000, 1, sigma, tau, fs, rng, previous=a[-1])
    # the join behaves like any other step: x[k] − pole·x[k−1] has variance σ²(1 − pole²)
    steps = np.concatenate([a[1:, 0] - pole * a[:-1, 0], [b[0, 0] - pole * a[-1, 0]]])
    assert abs(steps.var() / (sigma**2 * (1 - pole**2)) - 1) < 0.05
    assert abs(float(np.std(b)) - sigma) < 0.1


def _still_npz(path: Path, seconds: float, seed: int, gyro_tau_s: float = 10.0, accel_tau_s: float = 20.0,
               profile: str = "static") -> dict[str, float]:
    cfg = load_config(default_config_path())
    g = dataclasses.replace(cfg.sensors.gyro, markov_tau_s=gyro_tau_s)
    a = dataclasses.replace(cfg.sensors.accel, markov_tau_s=accel_tau_s)
    rng = np.random.default_rng(seed)
    truth = make_truth(profile, seconds, FS, rng)
    m = simulate(truth, cfg.array.positions_b_m, cfg.array.axes_b, g, a, rng)
    np.savez(path, t_s=m.t_s, gyro_rad_s=m.gyro_rad_s, accel_m_s2=m.accel_m_s2)
    return {"g_n": g.noise_density_rad_s_rthz, "g_s": g.markov_sigma_rad_s, "g_t": g.markov_tau_s,
            "a_n": a.noise_density_m_s2_rthz, "a_s": a.markov_sigma_m_s2, "a_t": a.markov_tau_s}


def test_allan_recovers_simulated_figures_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """600 s at 200 Hz with time constants of 10 s and 20 s (60 and 30 of them in the record).

    Tolerances: the densities are fitted on ~10⁵ independent samples (±3 %); a Gauss–Markov σ
    from 30–60 correlation times scatters by ~10–15 % per channel (±30 % on the median); its
    time constant more (±50 %).  The 1-hour figures of the README are tighter (tools/allan_check.py).
    """
    path = tmp_path / "still.npz"
    true = _still_npz(path, 600.0, seed=2)
    assert main(["allan", "--input", str(path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    gyro, accel = out["sensors"]["gyro"], out["sensors"]["accel"]
    assert set(gyro) == {"noise_density_rad_s_rthz", "markov_sigma_rad_s", "markov_tau_s"}
    assert set(accel) == {"noise_density_m_s2_rthz", "markov_sigma_m_s2", "markov_tau_s", "channels"}
    assert len(accel["channels"]) == 6
    assert set(accel["channels"][0]) == {"noise_density_m_s2_rthz", "markov_sigma_m_s2", "markov_tau_s"}
    assert gyro["noise_density_rad_s_rthz"] == pytest.approx(true["g_n"], rel=0.03)
    assert accel["noise_density_m_s2_rthz"] == pytest.approx(true["a_n"], rel=0.03)
    assert gyro["markov_sigma_rad_s"] == pytest.approx(true["g_s"], rel=0.3)
    assert accel["markov_sigma_m_s2"] == pytest.approx(true["a_s"], rel=0.3)
    assert gyro["markov_tau_s"] == pytest.approx(true["g_t"], rel=0.5)
    assert accel["markov_tau_s"] == pytest.approx(true["a_t"], rel=0.5)
    # the accelerometer figure is the median of its channels
    assert accel["markov_sigma_m_s2"] == pytest.approx(np.median([c["markov_sigma_m_s2"] for c in accel["channels"]]))


def test_allan_yaml_pastes_into_a_config(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import yaml

    path = tmp_path / "still.npz"
    _still_npz(path, 300.0, seed=4, gyro_tau_s=5.0, accel_tau_s=5.0)
    png = tmp_path / "adev.png"
    assert main(["allan", "--input", str(path), "--plot", str(png)]) == 0
    text = capsys.readouterr().out
    sensors = yaml.safe_load(text)["sensors"]
    assert set(sensors["gyro"]) == {"noise_density_rad_s_rthz", "markov_sigma_rad_s", "markov_tau_s"}
    assert png.stat().st_size > 10_000


def test_allan_refuses_a_recording_that_moved(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "flight.npz"
    _still_npz(path, 120.0, seed=1, profile="paper")
    assert main(["allan", "--input", str(path)]) == 2
    err = capsys.readouterr().err
    assert "moved" in err and "gyro" in err and len(err.strip().splitlines()) == 1


def test_allan_refuses_a_recording_too_short_for_the_drift(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "short.npz"
    _still_npz(path, 200.0, seed=1, gyro_tau_s=100.0, accel_tau_s=300.0)
    assert main(["allan", "--input", str(path)]) == 2
    err = capsys.readouterr().err
    assert "too short" in err and "time constant" in err


def test_allan_refuses_under_a_minute(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "tiny.npz"
    _still_npz(path, 20.0, seed=1)
    assert main(["allan", "--input", str(path)]) == 2
    assert "at least 60 s" in capsys.readouterr().err


def test_fit_is_not_biased_low_over_few_time_constants() -> None:
    """Seeded Monte Carlo: 30 records of 12 Gauss–Markov time constants each (the longest τ rest
    on two or three intervals): the median fitted σ is within 10 % of the truth."""
    fs, tc, sigma = 20.0, 30.0, 1.0
    density = 0.03 * sigma * math.sqrt(tc)
    ratios = []
    for seed in range(30):
        rng = np.random.default_rng(seed)
        n = int(12 * tc * fs)
        x = gauss_markov(n, 1, sigma, tc, fs, rng)[:, 0] + density * math.sqrt(fs) * rng.standard_normal(n)
        fit = allan.fit_noise(allan.allan_deviation(x, fs))
        ratios.append(fit.markov_sigma / sigma)
        assert fit.density == pytest.approx(density, rel=0.05)
    assert abs(float(np.median(ratios)) - 1.0) < 0.1, np.round(ratios, 2)


def test_allan_reads_a_tlog_like_the_npz(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The same still samples as HIGHRES_IMU (autopilot, id 0) and ACCEL_ARRAY in a tlog give the
    figures of the .npz (to the float32 of the messages)."""
    from companion.mavlink import messages as mm
    from companion.mavlink.dialect import companion as dialect
    from companion.mavlink.tlog import TlogWriter

    fs = 100.0
    npz = tmp_path / "still.npz"
    cfg = load_config(default_config_path())
    g = dataclasses.replace(cfg.sensors.gyro, markov_tau_s=5.0)
    a = dataclasses.replace(cfg.sensors.accel, markov_tau_s=5.0)
    rng = np.random.default_rng(11)
    truth = make_truth("static", 120.0, fs, rng)
    m = simulate(truth, cfg.array.positions_b_m, cfg.array.axes_b, g, a, rng)
    np.savez(npz, t_s=m.t_s, gyro_rad_s=m.gyro_rad_s, accel_m_s2=m.accel_m_s2)
    fc = dialect.MAVLink(None, srcSystem=1, srcComponent=1)
    board = dialect.MAVLink(None, srcSystem=1, srcComponent=158)
    tlog = tmp_path / "still.tlog"
    step_us = round(1e6 / fs)
    with TlogWriter(tlog) as w:
        for k in range(m.t_s.shape[0]):
            t_us = k * step_us
            w.write(1_700_000_000_000_000 + t_us,
                    mm.encode_highres_imu(fc, t_us, tuple(m.gyro_rad_s[k]), (0.0, 0.0, -9.8), 0).pack(fc))
            if k % 10 == 9:
                batch = m.accel_m_s2[k - 9:k + 1].tolist()
                w.write(1_700_000_000_000_000 + t_us,
                        mm.encode_accel_array(board, t_us - 9 * step_us, step_us, batch).pack(board))
    assert main(["allan", "--input", str(npz), "--json"]) == 0
    from_npz = json.loads(capsys.readouterr().out)["sensors"]
    assert main(["allan", "--tlog", str(tlog), "--json"]) == 0
    from_tlog = json.loads(capsys.readouterr().out)["sensors"]
    for sensor in ("gyro", "accel"):
        for key, value in from_npz[sensor].items():
            if key != "channels":
                assert from_tlog[sensor][key] == pytest.approx(value, rel=1e-3), (sensor, key)


def test_allan_takes_its_rate_from_the_grid_not_from_two_stamps(tmp_path: Path) -> None:
    """Jittered stamps give the figures of clean ones (the rate came from the first two stamps,
    so 40 µs of jitter moved every density by several percent); a gap, and stamps that are not
    in seconds, are refused with one line."""
    from companion.analysis.allan_cli import read_npz
    from companion.errors import InputDataError

    clean = tmp_path / "clean.npz"
    _still_npz(clean, 20.0, seed=3)
    with np.load(clean) as d:
        data = {k: d[k] for k in d.files}
    step = 1.0 / FS
    jittered = dict(data, t_s=data["t_s"] + np.random.default_rng(1).uniform(-0.2, 0.2, data["t_s"].shape) * step)
    np.savez(tmp_path / "jitter.npz", **jittered)
    a, b = read_npz(str(clean)), read_npz(str(tmp_path / "jitter.npz"))
    assert a.gyro_base_rate_hz == pytest.approx(b.gyro_base_rate_hz, rel=1e-6)
    np.testing.assert_array_equal(a.gyro_means, b.gyro_means)
    keep = np.r_[0:1000, 1100:data["t_s"].shape[0]]
    np.savez(tmp_path / "gap.npz", **{k: v[keep] for k, v in data.items()})
    with pytest.raises(InputDataError, match=r"t_s jumps by .* at row 1000 \(100 samples missing"):
        read_npz(str(tmp_path / "gap.npz"))
    np.savez(tmp_path / "ms.npz", **dict(data, t_s=data["t_s"] * 1e3))
    with pytest.raises(InputDataError, match=r"in seconds"):
        read_npz(str(tmp_path / "ms.npz"))
