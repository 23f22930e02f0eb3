from __future__ import annotations

import json
import os
import subprocess
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from companion.errors import InputDataError
from companion.replay.npzstream import NpzStream
from companion.sim.sensors import simulate
from companion.sim.truth import make_truth
from tests.conftest import ROOT


def companion(*args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "companion", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


def test_scenario_replay_json() -> None:
    out = companion("replay", "--scenario", "paper", "--duration", "20", "--method", "ekf", "--seed", "1",
                    "--json")
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout)
    final = res["attitude_error_deg"]["final"]
    assert set(final) == {"roll", "pitch", "yaw", "angle"}
    assert len(res["bias_error_rad_s"]["final"]) == 3
    for key in ("nees_mean", "nis_mean", "samples", "wall_s"):
        assert key in res
    assert res["samples"] == 20 * 5000
    assert final["angle"] < 5.0  # 20 s of the paper profile; the 600 s figures are in the README


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, np.ndarray]:
    from companion.config import load_config

    cfg = load_config(ROOT / "config" / "default.yaml")
    rng = np.random.default_rng(4)
    truth = make_truth("paper", 15.0, 5000.0, rng)
    meas = simulate(truth, cfg.array.positions_b_m, cfg.array.axes_b, cfg.sensors.gyro, cfg.sensors.accel, rng)
    path = tmp_path_factory.mktemp("rec") / "data.npz"
    np.savez_compressed(path, t_s=truth.t_s, gyro_rad_s=meas.gyro_rad_s, accel_m_s2=meas.accel_m_s2,
                        q0_nb=truth.q_nb[0])
    return path, meas.sensor_truth.gyro_bias_rad_s[-1]


def test_npz_replay_writes_estimate(recorded: tuple[Path, np.ndarray], tmp_path: Path) -> None:
    path, true_bias = recorded
    est = tmp_path / "est.npz"
    out = companion("replay", "--input", str(path), "--config", "config/default.yaml", "--method", "ekf",
                    "--output", str(est), "--json")
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout)
    assert res["samples"] == 75_000
    with np.load(est) as e:
        n = e["t_s"].shape[0]
        assert e["q_nb"].shape == (n, 4) and e["rate_rad_s"].shape == (n, 3) and e["bias_rad_s"].shape == (n, 3)
        np.testing.assert_allclose(np.linalg.norm(e["q_nb"], axis=1), 1.0, atol=1e-12)
        assert np.all(np.diff(e["t_s"]) > 0)
        err = np.abs(e["bias_rad_s"][-1] - true_bias)
        assert np.all(err < 3 * e["bias_std_rad_s"][-1])


def test_npz_replay_summary_is_the_same_without_keeping_the_windows(recorded: tuple[Path, np.ndarray],
                                                                    tmp_path: Path) -> None:
    """Without --output the windows are summarised as they come (memory bounded whatever the
    length); the summary is the one computed from all of them."""
    path, _ = recorded
    args = ("replay", "--input", str(path), "--config", "config/default.yaml", "--method", "ekf", "--json", "--quiet")
    kept = json.loads(companion(*args, "--output", str(tmp_path / "est.npz")).stdout)
    streamed = json.loads(companion(*args).stdout)
    assert streamed["windows"] == kept["windows"] > 200
    assert streamed["final_gyro_bias_rad_s"] == kept["final_gyro_bias_rad_s"]
    assert streamed["final_gyro_bias_std_rad_s"] == kept["final_gyro_bias_std_rad_s"]
    assert streamed["nis_mean"] == pytest.approx(kept["nis_mean"], rel=1e-12)


def test_bad_inputs_exit_2_with_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.npz"
    np.savez(bad, t_s=np.arange(10) / 5000, gyro_rad_s=np.zeros((10, 3)), accel_m_s2=np.zeros((10, 5)))
    for args in (["--input", str(bad)], ["--input", str(tmp_path / "missing.npz")],
                 ["--scenario", "no_such_scenario"]):
        out = companion("replay", *args, "--json")
        assert out.returncode == 2, (args, out.stderr)
        assert out.stderr.count("\n") == 1 and "Traceback" not in out.stderr, out.stderr
    assert "accel_m_s2 must have shape (10, 6)" in companion("replay", "--input", str(bad)).stderr


def _with_stamps(src: Path, dst: Path, t_s: np.ndarray, keep: Any = slice(None)) -> Path:
    with np.load(src) as d:
        np.savez(dst, t_s=t_s, gyro_rad_s=d["gyro_rad_s"][keep], accel_m_s2=d["accel_m_s2"][keep], q0_nb=d["q0_nb"])
    return dst


def test_npz_replay_takes_jittered_stamps_on_their_grid(recorded: tuple[Path, np.ndarray], tmp_path: Path) -> None:
    """Stamps with a few µs of jitter (a logger's clock, float32 rounding) are still one grid: the
    samples are the same and so is the estimate; the rate is the whole recording's."""
    path, _ = recorded
    with np.load(path) as d:
        t = d["t_s"]
    jitter = np.random.default_rng(2).normal(0.0, 2e-6, t.shape[0])
    jittered = _with_stamps(path, tmp_path / "jitter.npz", t + 30.0 + jitter)
    args = ("--config", "config/default.yaml", "--method", "ekf", "--json", "--quiet")
    clean = companion("replay", "--input", str(path), *args)
    out = companion("replay", "--input", str(jittered), *args)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["final_gyro_bias_rad_s"] == json.loads(clean.stdout)["final_gyro_bias_rad_s"]


@pytest.mark.parametrize("fault", ["gap", "repeat", "back"])
def test_npz_replay_refuses_stamps_off_the_grid_and_names_the_row(fault: str, recorded: tuple[Path, np.ndarray],
                                                                 tmp_path: Path) -> None:
    """A gap (samples missing), a repeated or a backward stamp is not one grid: filtering the
    samples as consecutive would integrate the wrong rotation, so the replay refuses and says where."""
    path, _ = recorded
    with np.load(path) as d:
        t = d["t_s"]
    n, row = t.shape[0], 40_000
    if fault == "gap":  # 500 samples (0.1 s) lost
        keep = np.r_[0:row, row + 500:n]
        bad = _with_stamps(path, tmp_path / "gap.npz", t[keep], keep)
        expected = f"t_s jumps by 0.1002 s at row {row} (500 samples missing at 5000 Hz)"
    else:
        t2 = t.copy()
        t2[row] = t2[row - 1] if fault == "repeat" else t2[row - 1] - 1e-4
        bad = _with_stamps(path, tmp_path / f"{fault}.npz", t2)
        expected = f"t_s does not increase at row {row}"
    out = companion("replay", "--input", str(bad), "--config", "config/default.yaml", "--json", "--quiet")
    assert out.returncode == 2, out.stderr
    assert out.stderr.count("\n") == 1 and expected in out.stderr, out.stderr


@pytest.mark.parametrize(("fault", "expected"), [
    ("empty", "0 samples"),
    ("q0_shape", "q0_nb must have shape (4,)"),
    ("q0_zero", "q0_nb must be a unit quaternion"),
    ("q0_nan", "q0_nb must be a unit quaternion"),
    ("fc_shape", "fc_accel_m_s2 must have shape (75000, 3)"),
    ("fc_nan", "fc_accel_m_s2 holds non-finite values at row 3"),
    ("fc_zero", "not a specific force in m/s²"),
])
def test_npz_replay_refuses_bad_optional_keys_with_one_line(fault: str, expected: str,
                                                            recorded: tuple[Path, np.ndarray], tmp_path: Path) -> None:
    """The optional keys are checked like the required ones: a wrong q0_nb or fc_accel_m_s2 used to
    give a traceback, or every window rejected and a zero bias with exit 0."""
    path, _ = recorded
    with np.load(path) as d:
        data = {k: d[k] for k in d.files}
    n = data["t_s"].shape[0]
    fc = np.tile([0.0, 0.0, -9.80665], (n, 1))
    data["fc_accel_m_s2"] = fc
    if fault == "empty":
        data = {k: (v[:0] if v.ndim and v.shape[0] == n else v) for k, v in data.items()}
    elif fault == "q0_shape":
        data["q0_nb"] = np.array([1.0, 0.0, 0.0, 0.0, 0.0])
    elif fault == "q0_zero":
        data["q0_nb"] = np.zeros(4)
    elif fault == "q0_nan":
        data["q0_nb"] = np.full(4, np.nan)
    elif fault == "fc_shape":
        data["fc_accel_m_s2"] = fc[:, :2]
    elif fault == "fc_nan":
        fc[3, 1] = np.nan
    elif fault == "fc_zero":
        data["fc_accel_m_s2"] = np.zeros((n, 3))
    bad = tmp_path / f"{fault}.npz"
    np.savez(bad, **data)
    out = companion("replay", "--input", str(bad), "--config", "config/default.yaml", "--json", "--quiet")
    assert out.returncode == 2, out.stderr
    assert out.stderr.count("\n") == 1 and expected in out.stderr and "Traceback" not in out.stderr, out.stderr


def test_npz_replay_warns_when_the_samples_do_not_fit_the_config(recorded: tuple[Path, np.ndarray],
                                                                 tmp_path: Path) -> None:
    """Accelerometers recorded in mm/s²: every window is rejected; the run still ends (exit 0,
    the JSON says so) but a warning says why the estimate is worthless."""
    path, _ = recorded
    with np.load(path) as d:
        data = {k: d[k] for k in d.files}
    np.savez(tmp_path / "mm.npz", **dict(data, accel_m_s2=1000.0 * data["accel_m_s2"]))
    out = companion("replay", "--input", str(tmp_path / "mm.npz"), "--config", "config/default.yaml", "--json",
                    "--quiet")
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout)
    assert res["rejected_windows"] >= 0.5 * res["windows"]
    assert "filter windows were rejected by the NIS gate" in out.stderr
    clean = companion("replay", "--input", str(path), "--config", "config/default.yaml", "--json", "--quiet")
    assert "warning" not in clean.stderr


def test_npz_stream_chunks_equal_whole(recorded: tuple[Path, np.ndarray]) -> None:
    path, _ = recorded
    with NpzStream(path) as s, np.load(path) as whole:
        parts = np.concatenate(list(s.chunks("accel_m_s2", 7777)))
        np.testing.assert_array_equal(parts, whole["accel_m_s2"])


def test_misaligned_layout_needs_and_gets_the_zero_phase_omega_dot(monkeypatch: pytest.MonkeyPatch) -> None:
    """Axes 1–2 deg off their baselines let ω̇ into y; modelled (centred slope) it costs nothing."""
    import dataclasses

    import companion.estimator.ekf as ekf
    from companion.replay.scenario import replay_scenario
    from companion.sim.run import scenario_config
    from companion.sim.scenario import load_scenario

    sc = dataclasses.replace(load_scenario("aggressive_misaligned"), duration_s=60.0)
    cfg = scenario_config(sc, None, "ekf")
    with_wdot, run, _, _ = replay_scenario(sc, cfg, 1)
    assert with_wdot["attitude_error_deg"]["final"]["angle"] < 1.5
    assert abs(with_wdot["nis_mean"] - 1.0) < 0.02
    monkeypatch.setattr(ekf, "OMEGA_DOT_LEAK_THRESHOLD_M", float("inf"))  # pretend the layout were radial
    without, _, _, _ = replay_scenario(sc, cfg, 1, run=run)
    assert without["attitude_error_deg"]["final"]["angle"] > 5 * with_wdot["attitude_error_deg"]["final"]["angle"]
    assert without["nis_mean"] > 1.05  # the unmodelled term shows in the innovations


# Modules a replay of an .npz has no use for (the MAVLink side, scipy, filterpy: the `paper`
# method's and the per-sample reference's; the other methods' estimators; numpy.ma, which
# np.median imports on its first call; hashlib, which loads OpenSSL for the signing a replay
# does not do) and that cost start-up if imported on its path.
_NOT_FOR_NPZ_REPLAY = ("companion.mavlink.dialect", "pymavlink", "scipy", "filterpy", "numpy.ma", "hashlib",
                      "companion.estimator.paper", "companion.estimator.gyro_only")
_SYS_MODULES_AFTER_REPLAY = """
import json, sys
from companion.cli import main
code = main(sys.argv[1:])
print(json.dumps({"code": code, "modules": sorted(sys.modules)}))
"""


@pytest.mark.parametrize("layout", ["seed", "misaligned"])
def test_npz_replay_imports_neither_mavlink_nor_scipy(layout: str, tmp_path: Path) -> None:
    """Start-up of `companion replay --input` (to the first sample) pays only for what it runs: a
    top-level import of the dialect (0.3 s from source), scipy or filterpy on its path fails this."""
    from companion.config import load_config

    config = ROOT / "config" / "layouts" / f"{layout}.yaml"
    cfg = load_config(config)
    rng = np.random.default_rng(2)
    truth = make_truth("aggressive", 3.0, 5000.0, rng)
    meas = simulate(truth, cfg.array.positions_b_m, cfg.array.axes_b, cfg.sensors.gyro, cfg.sensors.accel, rng)
    data, est = tmp_path / "data.npz", tmp_path / "est.npz"
    np.savez(data, t_s=truth.t_s, gyro_rad_s=meas.gyro_rad_s, accel_m_s2=meas.accel_m_s2, q0_nb=truth.q_nb[0])
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", _SYS_MODULES_AFTER_REPLAY, "replay", "--input", str(data),
                          "--config", str(config), "--output", str(est), "--json", "--quiet"],
                         capture_output=True, text=True, timeout=120, cwd=ROOT)
    wall_s = time.perf_counter() - t0
    assert out.returncode == 0, out.stderr
    summary, probe = (json.loads(line) for line in out.stdout.splitlines()[-2:])
    assert probe["code"] == 0 and summary["windows"] > 0 and est.is_file()
    # Process age at the first sample, at /proc's clock-tick resolution (10 ms).
    assert 0 < summary["startup_s"] < wall_s + 0.01
    modules = probe["modules"]
    assert "companion.estimator.ekf" in modules  # the probe sees what the replay imported
    heavy = [m for m in modules if any(m == p or m.startswith(p + ".") for p in _NOT_FOR_NPZ_REPLAY)]
    assert heavy == []


@pytest.mark.parametrize("save", [np.savez, np.savez_compressed])
def test_npz_stream_reads_stored_and_compressed_members_alike(save: Any, tmp_path: Path) -> None:
    """Stored members are read straight from the file, compressed ones through zipfile: the same
    float64 rows either way, whatever the dtype and however the chunks fall."""
    rng = np.random.default_rng(5)
    arrays = {"a": rng.standard_normal((1001, 6)), "b": rng.standard_normal((1001, 3)).astype(np.float32),
              "c": rng.standard_normal(17).astype(">f8"), "d": np.arange(12, dtype=np.int16).reshape(4, 3)}
    path = tmp_path / "x.npz"
    save(path, **arrays)
    with NpzStream(path) as s:
        assert s.members == set(arrays)
        for key, whole in arrays.items():
            assert s.shape(key) == whole.shape
            for rows in (1, 7, 1000, 5000):
                parts = list(s.chunks(key, rows))
                assert all(p.dtype == np.float64 and p.flags.writeable for p in parts)
                np.testing.assert_array_equal(np.concatenate(parts), whole.astype(np.float64))
        np.testing.assert_array_equal(s.read("c"), arrays["c"])


def test_corrupt_npz_member_is_an_input_error(tmp_path: Path) -> None:
    """A flipped byte in the samples is caught by the member's CRC-32 (as zipfile would), and
    the replay says so in one line."""
    path = tmp_path / "bad.npz"
    n = 25_000
    np.savez(path, t_s=np.arange(n) / 5000, gyro_rad_s=np.zeros((n, 3)), accel_m_s2=np.zeros((n, 6)))
    raw = bytearray(path.read_bytes())
    with NpzStream(path) as s:
        offset = s._infos["gyro_rad_s"].header_offset
    raw[offset + 4000] ^= 0x01  # inside the gyro member's data (past its headers)
    path.write_bytes(bytes(raw))
    with NpzStream(path) as s:
        assert next(s.chunks("gyro_rad_s", 10)).shape == (10, 3)  # a partial read checks nothing
        with pytest.raises(InputDataError, match=r"gyro_rad_s\.npy is corrupt \(CRC-32 mismatch\)"):
            list(s.chunks("gyro_rad_s", 1000))
    out = companion("replay", "--input", str(path), "--config", "config/default.yaml", "--json", "--quiet")
    assert out.returncode == 2 and out.stderr.count("\n") == 1 and "CRC-32" in out.stderr, out.stderr


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_npz_replay_names_the_first_non_finite_row(bad: float, tmp_path: Path) -> None:
    n, row = 20_000, 15_123  # past the 2 s alignment, in the second chunk of samples
    rng = np.random.default_rng(6)
    gyro = 1e-3 * rng.standard_normal((n, 3))
    accel = rng.standard_normal((n, 6))
    accel[row, 4] = bad
    accel[row + 10, 1] = np.nan
    path = tmp_path / "nonfinite.npz"
    np.savez(path, t_s=np.arange(n) / 5000, gyro_rad_s=gyro, accel_m_s2=accel)
    out = companion("replay", "--input", str(path), "--config", "config/default.yaml", "--json", "--quiet")
    assert out.returncode == 2, out.stderr
    assert out.stderr.strip().endswith(f"non-finite sample at row {row}"), out.stderr


def test_npz_replay_accepts_finite_samples_whose_sum_overflows() -> None:
    """The finite check sums each chunk first; an overflow to inf must not be taken for a bad sample."""
    from companion.replay.npz import _sample_chunks

    class _Stream:
        path = "big.npz"

        def chunks(self, key: str, rows: int) -> Any:
            block = np.full((4, 3 if key == "gyro_rad_s" else 6), 1e308)
            yield block

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # nor warn about the overflow
        parts = list(_sample_chunks(_Stream(), "big.npz", 0, None, 4))  # type: ignore[arg-type]
    assert len(parts) == 1 and np.all(parts[0][1] == 1e308)


def test_blas_runs_one_thread_unless_the_environment_chooses(tmp_path: Path) -> None:
    """numpy's OpenBLAS would spin a thread per core beside the filter for no wall time: the
    package asks for one thread before numpy loads, and a replay's CPU time stays within its wall
    time; a thread count the user sets is left alone."""
    code = "import os, companion, numpy; print(os.environ.get('OPENBLAS_NUM_THREADS'))"
    base = {k: v for k, v in os.environ.items()
            if k not in ("OPENBLAS_NUM_THREADS", "GOTO_NUM_THREADS", "OMP_NUM_THREADS")}
    for extra, want in (({}, "1"), ({"OMP_NUM_THREADS": "2"}, "None"), ({"OPENBLAS_NUM_THREADS": "2"}, "2")):
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                             env={**base, **extra}, check=True)
        assert out.stdout.strip() == want, extra
    from companion.config import load_config

    config = ROOT / "config" / "layouts" / "misaligned.yaml"
    cfg = load_config(config)
    rng = np.random.default_rng(3)
    truth = make_truth("aggressive", 30.0, 5000.0, rng)
    meas = simulate(truth, cfg.array.positions_b_m, cfg.array.axes_b, cfg.sensors.gyro, cfg.sensors.accel, rng)
    data = tmp_path / "data.npz"
    np.savez(data, t_s=truth.t_s, gyro_rad_s=meas.gyro_rad_s, accel_m_s2=meas.accel_m_s2, q0_nb=truth.q_nb[0])
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "companion", "replay", "--input", str(data), "--config",
                             str(config), "--json", "--quiet"], stdout=subprocess.DEVNULL, env=base, cwd=ROOT)
    _, status, usage = os.wait4(proc.pid, 0)
    wall_s = time.perf_counter() - t0
    assert os.waitstatus_to_exitcode(status) == 0
    # One thread cannot use more CPU than wall time; spinning BLAS threads took ~1.9× on 2 cores.
    assert usage.ru_utime + usage.ru_stime < 1.15 * wall_s


@pytest.mark.parametrize("path", ["/dev/zero", "DIR", "FIFO"])
def test_an_input_that_is_not_a_regular_file_is_refused_before_it_is_read(path: str, tmp_path: Path) -> None:
    """A device, a directory or a pipe given as the .npz: zipfile seeks to the end of what it is
    given and reads back from there, and /dev/zero has no end (it read until memory ran out)."""
    if path == "DIR":
        path = str(tmp_path)
    elif path == "FIFO":
        path = str(tmp_path / "fifo")
        os.mkfifo(path)  # opening it would block until a writer came
    with pytest.raises(InputDataError, match="not a regular file"):
        NpzStream(path)
    out = companion("replay", "--input", path, "--config", "config/default.yaml", "--json", "--quiet")
    assert out.returncode == 2 and out.stderr.count("\n") == 1 and "not a regular file" in out.stderr, out.stderr
