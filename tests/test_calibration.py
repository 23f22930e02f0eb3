"""Ground calibration: the maths by hand, the done-when figures on a simulated pose recording,
the refusals, and the `companion calibrate` / `sim-record` commands end to end."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from companion.calibration.tool import calibrate, gyro_priors
from companion.cli import main
from companion.config import default_config_path, load_config
from companion.errors import InputDataError
from companion.estimator import calibration as cal
from companion.sim.run import play
from companion.sim.scenario import load_scenario

CFG = load_config(default_config_path())
FACES = np.vstack((np.eye(3), -np.eye(3))) * -9.80665  # f at rest on each face


def test_correct_array_by_hand() -> None:
    a = np.array([[1.01, -2.0, 3.0], [0.0, 0.0, 0.0]])
    out = cal.correct_array(a, np.array([1.01, 0.5, 1.0]), np.array([0.0, 1.0, -1.0]))
    np.testing.assert_allclose(out, [[1.0, -6.0, 4.0], [0.0, -2.0, 1.0]])


def test_channel_fit_is_exact_without_noise() -> None:
    axes = np.array([[0.0, 1.0, 0.0], [0.6, 0.0, 0.8]])
    scale, bias = np.array([1.01, 0.995]), np.array([0.02, -0.1])
    f = np.vstack((FACES, [[-5.0, -5.0, -7.0]]))
    a = f @ (axes * scale[:, None]).T + bias
    fits = cal.fit_channels(f, a, np.eye(f.shape[0]) * 1e-6)
    for fit, n, s, b in zip(fits, axes, scale, bias, strict=True):
        np.testing.assert_allclose(fit.axis_b, n, atol=1e-12)
        assert fit.scale == pytest.approx(s, abs=1e-12) and fit.bias_m_s2 == pytest.approx(b, abs=1e-12)
        assert fit.residual_rms_m_s2 < 1e-12


def test_coverage_names_the_missing_direction() -> None:
    full = cal.coverage(FACES)
    assert full.poses == 6 and full.min_singular_value == pytest.approx(1 / np.sqrt(3))
    # level and upside down missing: nothing along z but the tilt of the side poses
    no_z = cal.coverage(np.array([[-9.8, 0, -0.5], [9.8, 0, -0.5], [0, -9.8, -0.5], [0, 9.8, -0.5],
                                  [-6.9, -6.9, -0.5], [6.9, 6.9, -0.5]]))
    assert no_z.min_singular_value < cal.MIN_COVERAGE
    assert abs(no_z.weakest_direction_b[2]) > 0.9


def test_still_segments_found_and_trimmed() -> None:
    fs, n = 1000.0, 20000
    g = np.random.default_rng(0)
    gyro = 1e-4 * g.standard_normal((n, 3)) * np.sqrt(fs) + 0.01  # biased and noisy at rest
    acc = np.tile([0.0, 0.0, -9.8], (n, 1)) + 1e-3 * np.sqrt(fs) * g.standard_normal((n, 3))
    moving = slice(8000, 11000)
    gyro[moving] += 0.5
    acc[moving, 0] += 3.0
    found = cal.still_segments(gyro, acc, fs, gyro_noise_density=1e-4, accel_noise_density=1e-3,
                               gyro_bias_bound_rad_s=0.05)
    assert len(found) == 2
    (a0, a1), (b0, b1) = found
    assert a0 == 200 and 7000 < a1 <= 7800 and 11000 <= b0 < 11500 and b1 == 19800


@pytest.fixture(scope="module")
def pose_run() -> tuple[object, object, list[cal.Segment], float]:
    """The calibration_poses scenario at 1 kHz (the same noise densities, so the same figures)."""
    sc = dataclasses.replace(load_scenario("calibration_poses"), sample_rate_hz=1000.0)
    truth, meas = play(sc, CFG.array, CFG.sensors, 1)
    fs = 1000.0
    ranges = cal.still_segments(meas.gyro_rad_s, meas.fc_accel_m_s2, fs, gyro_noise_density=8.7266e-5,
                                accel_noise_density=9.80665e-4)
    return truth, meas, cal.segment_means(meas.t_s, meas.gyro_rad_s, meas.accel_m_s2, meas.fc_accel_m_s2,
                                          ranges), fs


def test_axes_and_scales_of_a_10_mrad_1_percent_array_are_recovered(pose_run) -> None:  # type: ignore[no-untyped-def]
    _, meas, segments, _ = pose_run
    st = meas.sensor_truth
    tilt = np.arccos(np.clip(np.sum(st.axes_true_b * CFG.array.axes_b, axis=1), -1, 1))
    assert np.median(tilt) > 5e-3 and np.abs(st.accel_gain - 1).max() > 5e-3  # really that far off
    f = np.array([s.f_b_m_s2 for s in segments])
    t = np.array([s.t_mid_s for s in segments])
    d = np.array([(s.stop - s.start) / 1000.0 for s in segments])
    noise = cal.Noise(np.hypot(9.80665e-4, 9.80665e-4), 0.00980665, 300.0)
    fits = cal.fit_channels(f, np.array([s.accel_m_s2 for s in segments]), cal.segment_covariance(t, d, noise))
    err = np.array([np.arccos(min(1.0, float(fit.axis_b @ n))) for fit, n in zip(fits, st.axes_true_b, strict=True)])
    scale_err = np.array([fit.scale for fit in fits]) - st.accel_gain
    assert np.sqrt(np.mean(err**2)) < 1e-4  # within 0.1 mrad (rms over the channels)
    assert err.max() < 2e-4
    assert np.abs(scale_err).max() < 2e-4  # within 0.02 %
    # the σ it reports are honest: errors within 3σ, and the noise model's χ² near 1
    assert np.all(err < 3 * np.array([fit.axis_sigma_rad for fit in fits]) + 1e-5)
    assert np.all(np.abs(scale_err) < 3 * np.array([fit.scale_sigma for fit in fits]))
    assert 0.3 < np.median([fit.chi2_per_dof for fit in fits]) < 2.0


def test_gyro_scale_cross_axis_and_g_sensitivity_are_seen(pose_run) -> None:  # type: ignore[no-untyped-def]
    _, meas, segments, fs = pose_run
    st = meas.sensor_truth
    t = np.array([s.t_mid_s for s in segments])
    d = np.array([(s.stop - s.start) / fs for s in segments])
    cov = cal.segment_covariance(t, d, cal.Noise(8.7266e-5, 8.7266e-4, 100.0), 7.3e-5**2)
    g = cal.fit_gyro(meas.gyro_rad_s, meas.fc_accel_m_s2, fs, segments, cov)
    assert g.turns >= 20
    k_err = g.error_matrix - st.gyro_error_matrix
    assert np.abs(np.diag(st.gyro_error_matrix)).max() > 5e-3
    assert np.abs(np.diag(k_err)).max() < 2e-4  # scale factors within 0.02 %
    assert np.abs(k_err).max() < 6e-4  # cross-axis within 0.6 mrad
    assert np.all(np.abs(k_err) < 4 * g.error_matrix_sigma)
    assert np.abs(g.g_sensitivity - st.gyro_g_sensitivity).max() < 3e-5  # of 1.8e-4 (1σ) terms
    priors = gyro_priors(g)
    assert priors["scale_factor_sigma"] == pytest.approx(np.sqrt(np.mean(np.diag(st.gyro_error_matrix) ** 2)),
                                                         rel=0.05)
    weak = dataclasses.replace(g, g_sensitivity_sigma=np.full((3, 3), 1e-3))
    assert gyro_priors(weak)["g_sensitivity_sigma_rad_s_per_m_s2"] is None


def _scenario_file(tmp_path: Path, profile: str, duration_s: float) -> Path:
    src = yaml.safe_load((Path(__file__).parents[1] / "config" / "scenarios" / "calibration_poses.yaml").read_text())
    src.update(profile=profile, duration_s=duration_s, sample_rate_hz=500)
    path = tmp_path / f"{profile}.yaml"
    path.write_text(yaml.safe_dump(src), encoding="utf-8")
    return path


def test_sim_record_then_calibrate_end_to_end(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    scen = _scenario_file(tmp_path, "calibration_poses", 65.0)
    npz, truth_json, out = tmp_path / "cal.npz", tmp_path / "truth.json", tmp_path / "calibrated.yaml"
    assert main(["sim-record", "--scenario", str(scen), "--output", str(npz), "--truth", str(truth_json),
                 "--json"]) == 0
    with np.load(npz) as z:
        assert {"t_s", "gyro_rad_s", "accel_m_s2", "fc_accel_m_s2"} <= set(z.files)
        assert z["accel_m_s2"].shape == (z["t_s"].shape[0], 6)
    capsys.readouterr()
    assert main(["calibrate", "--input", str(npz), "--config", str(default_config_path()), "--output", str(out),
                 "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["poses"] >= 10 and len(report["channels"]) == 6
    truth = json.loads(truth_json.read_text())
    calibrated = load_config(out)  # a valid config
    for acc, n_true, gain in zip(calibrated.array.accelerometers, truth["axes_true_b"], truth["accel_gain"],
                                 strict=True):
        assert np.arccos(min(1.0, float(np.dot(acc.axis_b, n_true)))) < 5e-4
        assert abs(acc.scale - gain) < 5e-4
    assert calibrated.sensors.gyro.scale_factor_sigma > 0  # determined, so written as the prior
    assert calibrated.array.positions_b_m.tolist() == CFG.array.positions_b_m.tolist()
    assert "assumptions" in report and report["gyro"]["turns"] >= 8
    # the human-readable form names every channel
    assert main(["calibrate", "--input", str(npz), "--config", str(default_config_path())]) == 0
    text = capsys.readouterr().out
    assert all(f"\n{name} " in text for name in "ABCDEF")


def test_refuses_a_recording_without_enough_poses(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    scen = _scenario_file(tmp_path, "static", 20.0)
    npz = tmp_path / "still.npz"
    assert main(["sim-record", "--scenario", str(scen), "--output", str(npz)]) == 0
    capsys.readouterr()
    assert main(["calibrate", "--input", str(npz), "--config", str(default_config_path())]) == 2
    err = capsys.readouterr().err.strip()
    assert "1 distinct still poses" in err and len(err.splitlines()) == 1
    with pytest.raises(InputDataError, match="missing fc_accel_m_s2"):
        bad = tmp_path / "bad.npz"
        with np.load(npz) as z:
            np.savez(bad, t_s=z["t_s"], gyro_rad_s=z["gyro_rad_s"], accel_m_s2=z["accel_m_s2"])
        calibrate(str(bad), str(default_config_path()), None)
    with pytest.raises(InputDataError, match=r"accel_m_s2 must have shape"):
        with np.load(npz) as z:
            np.savez(bad, t_s=z["t_s"], gyro_rad_s=z["gyro_rad_s"], accel_m_s2=z["accel_m_s2"][:, :5],
                     fc_accel_m_s2=z["fc_accel_m_s2"])
        calibrate(str(bad), str(default_config_path()), None)


def test_refuses_poses_that_miss_a_direction(tmp_path: Path) -> None:
    # Eight tilted poses, none anywhere near level or upside down.
    fs, hold, n_pose = 200.0, 600, 8
    up = np.array([[np.cos(a), np.sin(a), 0.15] for a in np.linspace(0, 2 * np.pi, n_pose, endpoint=False)])
    f = -9.80665 * up / np.linalg.norm(up, axis=1, keepdims=True)
    g = np.random.default_rng(1)
    fc = np.repeat(f, hold, axis=0)
    gap = np.zeros(n_pose * hold, dtype=bool)
    gap[hold - 100::hold] = True  # a jolt between poses stands in for the turn
    fc[np.convolve(gap, np.ones(200), mode="same") > 0] += 2.0
    gyro = 1e-4 * g.standard_normal(fc.shape) * np.sqrt(fs)
    accel = fc @ CFG.array.axes_b.T
    t = np.arange(fc.shape[0]) / fs
    path = tmp_path / "tilted.npz"
    np.savez(path, t_s=t, gyro_rad_s=gyro, accel_m_s2=accel, fc_accel_m_s2=fc)
    with pytest.raises(InputDataError, match=r"mostly z: poses level / upside down"):
        calibrate(str(path), str(default_config_path()), None)


def test_the_pose_scenario_is_the_same_vehicle_as_its_flight() -> None:
    flight, poses = load_scenario("fixed_wing_miscalibrated"), load_scenario("calibration_poses_fixed_wing")
    assert flight.truth_array == poses.truth_array and flight.truth_sensors == poses.truth_sensors
    assert flight.config_path == poses.config_path and flight.latitude_deg == poses.latitude_deg
    assert flight.truth_array is not None
    assert np.abs(flight.truth_array.scales - 1.0).max() == pytest.approx(0.01)


def test_a_recording_whose_header_lies_about_its_length_is_refused_in_one_line(tmp_path: Path) -> None:
    """A .npy header promising 10¹² rows over a few bytes of data: refused as truncated, never
    allocated (np.load allocated it first: a MemoryError traceback)."""
    import io
    import zipfile

    def npy(shape: tuple[int, ...], data: bytes) -> bytes:
        buf = io.BytesIO()
        np.lib.format.write_array_header_1_0(buf, {"descr": "<f8", "fortran_order": False, "shape": shape})
        return buf.getvalue() + data

    n = 10
    path = tmp_path / "lying.npz"
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("t_s.npy", npy((10**12,), np.arange(n, dtype="<f8").tobytes()))
        z.writestr("gyro_rad_s.npy", npy((10**12, 3), np.zeros((n, 3)).tobytes()))
        z.writestr("accel_m_s2.npy", npy((10**12, 6), np.zeros((n, 6)).tobytes()))
        z.writestr("fc_accel_m_s2.npy", npy((10**12, 3), np.zeros((n, 3)).tobytes()))
    with pytest.raises(InputDataError, match="truncated"):
        calibrate(str(path), str(default_config_path()), None)
