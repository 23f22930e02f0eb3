"""`companion calibrate --tlog` and `--link`: the same fit from a recording of the service and live.

The tlog is what the service's link.tlog holds of the simulator playing the pose scenario (written
by `sim-record --output X.tlog`, the board's clock 2 s ahead and 150 ppm fast), so its samples
go through the service's clock maps and grid; its fit must agree with the fit of the same run's
.npz.  The live test plays a quick pose scenario with `companion sim` over a real UDP socket to
`companion calibrate --link`, which guides by STATUSTEXT and writes a config that must fit the
sensors' truth as the .npz path does; its own recording (link.tlog) re-fitted with `--tlog` gives
the same fit.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from companion.calibration.live import PoseGuide
from companion.calibration.recording import GridRecording
from companion.cli import main
from companion.config import load_config
from companion.errors import ConfigError
from companion.estimator import calibration as cal
from companion.ingest.grid import GridBlock
from companion.mavlink.tlog import TlogWriter, read_tlog
from companion.sim.run import play
from companion.sim.scenario import load_scenario
from companion.sim.truth import make_truth
from tests.test_service_live import DEFAULT_CONFIG, ROOT, Proc, companion, free_udp_ports

POSES = ROOT / "config" / "scenarios" / "calibration_poses.yaml"
QUICK = ROOT / "config" / "scenarios" / "calibration_poses_quick.yaml"  # 19 s of six poses, two clocks
RATE_HZ = 1000  # the array's rate here (and the gyro's: one HIGHRES_IMU per array sample)


def _config(path: Path, **link: Any) -> Path:
    doc = yaml.safe_load(DEFAULT_CONFIG.read_text())
    doc["filter"]["sample_rate_hz"] = RATE_HZ
    doc.setdefault("link", {}).update(link)
    path.write_text(yaml.safe_dump(doc))
    return path


def _scenario(path: Path, duration_s: float, hold_s: list[float], move_s: list[float], **extra: Any) -> Path:
    doc = yaml.safe_load(POSES.read_text())
    doc.update(duration_s=duration_s, sample_rate_hz=RATE_HZ, poses={"hold_s": hold_s, "move_s": move_s}, **extra)
    path.write_text(yaml.safe_dump(doc))
    return path


def _angle_rad(a: list[float], b: list[float] | np.ndarray) -> float:
    return float(np.linalg.norm(np.cross(a, b)) / (np.linalg.norm(a) * np.linalg.norm(b)))


def _truth(scenario: Path, cfg: Path) -> Any:
    c = load_config(cfg)
    return play(load_scenario(str(scenario)), c.array, c.sensors, 1)[1].sensor_truth


def _calibrate(capsys: pytest.CaptureFixture[str], *args: str) -> dict[str, Any]:
    capsys.readouterr()
    assert main(["calibrate", *args, "--json"]) == 0
    out: dict[str, Any] = json.loads(capsys.readouterr().out)
    return out


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path, Path]:
    """(scenario, config, .npz, .tlog) of one run of calibration_poses_quick: 19 s, six poses."""
    tmp = tmp_path_factory.mktemp("poses")
    scen = QUICK
    cfg = _config(tmp / "cfg.yaml")
    npz, tlog = tmp / "quick.npz", tmp / "quick.tlog"
    for out in (npz, tlog):
        assert main(["sim-record", "--scenario", str(scen), "--output", str(out), "--json"]) == 0
    return scen, cfg, npz, tlog


def test_tlog_fit_agrees_with_the_npz_fit_of_the_same_run(recorded: tuple[Path, Path, Path, Path],
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    scen, cfg, npz, tlog = recorded
    out = npz.parent / "from_tlog.yaml"
    by_npz = _calibrate(capsys, "--input", str(npz), "--config", str(cfg))
    by_tlog = _calibrate(capsys, "--tlog", str(tlog), "--config", str(cfg), "--output", str(out))
    rec = by_tlog["recording"]
    assert rec["source"] == "tlog" and rec["restarts"] == 0 and rec["samples_dropped"] == 0
    assert rec["grid_samples"] > 0.99 * load_scenario(str(scen)).duration_s * RATE_HZ
    assert by_tlog["poses"] == by_npz["poses"] >= 6
    st = _truth(scen, cfg)
    for a, b, n_true in zip(by_tlog["channels"], by_npz["channels"], st.axes_true_b, strict=True):
        assert _angle_rad(a["axis_b"], b["axis_b"]) < 5e-5  # 0.05 mrad: a fraction of the fit's own σ
        assert _angle_rad(a["axis_b"], b["axis_b"]) < 0.5e-3 * a["axis_sigma_mrad"]
        assert abs(a["scale"] - b["scale"]) < min(6e-5, 0.5e-6 * a["scale_sigma_ppm"])
        assert abs(a["bias_m_s2"] - b["bias_m_s2"]) < 5e-4
        assert _angle_rad(a["axis_b"], n_true) < 5e-4  # and it is a calibration: the axes 10 mrad off are found
    calibrated = load_config(out)
    np.testing.assert_allclose(calibrated.array.axes_b, [c["axis_b"] for c in by_tlog["channels"]], atol=1e-8)


def _filtered(src: Path, dst: Path, drop: str) -> Path:
    with TlogWriter(dst) as w:
        for t_us, msg in read_tlog(src):
            if msg.get_type() != drop:
                w.write(t_us, msg.get_msgbuf())
    return dst


@pytest.mark.parametrize(("drop", "says"), [("ACCEL_ARRAY", "no ACCEL_ARRAY from system 1"),
                                            ("HIGHRES_IMU", "no HIGHRES_IMU from 1/1 id 0")])
def test_tlog_without_one_stream_is_refused_in_one_line(recorded: tuple[Path, Path, Path, Path], drop: str,
                                                        says: str, capsys: pytest.CaptureFixture[str]) -> None:
    _, cfg, _, tlog = recorded
    bad = _filtered(tlog, tlog.parent / f"no_{drop}.tlog", drop)
    capsys.readouterr()
    assert main(["calibrate", "--tlog", str(bad), "--config", str(cfg)]) == 2
    err = capsys.readouterr().err.strip()
    assert says in err and len(err.splitlines()) == 1 and "Traceback" not in err


def test_tlog_with_too_few_poses_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    scen = _scenario(tmp_path / "static.yaml", 8.0, [2.5, 3.0], [1.2, 1.6])
    doc = yaml.safe_load(scen.read_text())
    doc["profile"] = "static"
    del doc["poses"]
    scen.write_text(yaml.safe_dump(doc))
    tlog = tmp_path / "still.tlog"
    assert main(["sim-record", "--scenario", str(scen), "--output", str(tlog)]) == 0
    capsys.readouterr()
    assert main(["calibrate", "--tlog", str(tlog), "--config", str(_config(tmp_path / "cfg.yaml"))]) == 2
    err = capsys.readouterr().err.strip()
    assert "1 distinct still poses" in err and len(err.splitlines()) == 1


def test_exactly_one_source(capsys: pytest.CaptureFixture[str]) -> None:
    for args in ([], ["--input", "a.npz", "--tlog", "b.tlog"], ["--tlog", "b.tlog", "--link", "udpin:0.0.0.0:1"]):
        with pytest.raises(SystemExit) as exc:
            main(["calibrate", *args, "--config", str(DEFAULT_CONFIG)])
        assert exc.value.code == 2
    assert "not allowed with argument" in capsys.readouterr().err
    assert main(["calibrate", "--input", "a.npz", "--config", str(DEFAULT_CONFIG), "--timeout-s", "5"]) == 2
    assert "only with --link" in capsys.readouterr().err


def test_pose_times_come_from_the_scenario(tmp_path: Path) -> None:
    truth = make_truth("calibration_poses", 6.0, 200.0, np.random.default_rng(3), pose_hold_s=(1.0, 1.0),
                       pose_move_s=(0.5, 0.5))
    rate = np.linalg.norm(truth.omega_b_rad_s, axis=1)
    t = truth.t_s
    for lo, hi, moving in ((0.0, 0.99, False), (1.05, 1.45, True), (1.51, 2.49, False), (2.55, 2.95, True)):
        span = rate[(t > lo) & (t < hi)]
        assert (span.min() > 0.1) if moving else (span.max() < 1e-9), (lo, hi)
    bad = _scenario(tmp_path / "bad.yaml", 10.0, [2.0, 1.0], [1.0, 1.0])
    with pytest.raises(ConfigError, match=r"poses\.hold_s: low must not exceed high"):
        load_scenario(str(bad))
    doc = yaml.safe_load(bad.read_text())
    doc.update(profile="static", poses={"hold_s": [1.0, 2.0]})
    bad.write_text(yaml.safe_dump(doc))
    with pytest.raises(ConfigError, match="poses: only the calibration_poses profile uses it"):
        load_scenario(str(bad))


def _segment(t_mid_s: float, f_b: list[float], held_s: float, fs: float = 100.0) -> cal.Segment:
    start = round((t_mid_s - held_s / 2) * fs)
    return cal.Segment(start, start + round(held_s * fs), t_mid_s, np.array(f_b), np.zeros(6), np.zeros(3))


def test_pose_guide_counts_distinct_poses_held_long_enough() -> None:
    g = PoseGuide(hold_s=2.0)
    level = [0.0, 0.0, -9.8]
    tilted_30 = [0.0, 9.8 * np.sin(np.radians(30)), -9.8 * np.cos(np.radians(30))]
    tilted_60 = [0.0, 9.8 * np.sin(np.radians(60)), -9.8 * np.cos(np.radians(60))]
    assert g.update([_segment(1.0, level, 1.5)], 100.0) == ["calibration: place level"]  # not held long enough
    said = g.update([_segment(1.0, level, 2.5)], 100.0)
    assert said == ["calibration: pose 1/6 held 2.5 s", "calibration: turn, then place upside down"]
    assert g.update([_segment(1.0, level, 2.5), _segment(5.0, tilted_30, 3.0)], 100.0) == []  # the same pose
    said = g.update([_segment(1.0, level, 2.5), _segment(5.0, tilted_30, 3.0), _segment(9.0, tilted_60, 2.0)], 100.0)
    assert said[0] == "calibration: pose 2/6 held 2.0 s" and not g.enough
    for k, f in enumerate(([0, 0, 9.8], [9.8, 0, 0], [-9.8, 0, 0], [0, -9.8, 0])):
        g.update([_segment(13.0 + 4 * k, [float(v) for v in f], 2.0)], 100.0)
    assert g.enough and len(g.poses) == 6


def _live_calibration(calibrate_args: list[str], scenario: Path, expect_rc: int, sim_timeout_s: float
                      ) -> tuple[Proc, subprocess.CompletedProcess[str]]:
    """`companion calibrate --link` on a fresh port fed by `companion sim`, as two real processes.

    In one of four full-suite runs on a loaded machine the calibration exited 1 without its stderr
    being kept; a second attempt on another port tells a race of the environment (the port, the
    start-up) from a fault, which fails both.  Returns the calibration and the simulator."""
    attempts = []
    for _ in range(2):
        (port,) = free_udp_ports()
        proc = Proc(companion("calibrate", "--link", f"udpin:127.0.0.1:{port}", *calibrate_args))
        try:  # (the simulator waits for the companion to answer before it plays)
            sim = subprocess.run(companion("sim", "--scenario", str(scenario), "--link", f"udpout:127.0.0.1:{port}",
                                           "--json"), cwd=ROOT, capture_output=True, text=True, timeout=sim_timeout_s)
            assert sim.returncode == 0, sim.stderr
            rc = proc.popen.wait(30)
        finally:
            proc.kill()
        proc.stop()
        attempts.append((rc, proc.stderr))
        if rc == expect_rc:
            return proc, sim
    raise AssertionError(f"calibrate exited {[rc for rc, _ in attempts]}, expected {expect_rc}: {attempts}")


def test_live_times_out_with_one_line_when_nothing_comes(tmp_path: Path) -> None:
    (port,) = free_udp_ports()
    done = subprocess.run(companion("calibrate", "--link", f"udpin:127.0.0.1:{port}", "--config",
                                    str(_config(tmp_path / "cfg.yaml")), "--timeout-s", "1"),
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    last = done.stderr.strip().splitlines()[-1]
    assert "no HIGHRES_IMU and no ACCEL_ARRAY within 1 s" in last and "Traceback" not in done.stderr


def test_live_gives_up_at_the_timeout_saying_how_far_it_got(tmp_path: Path) -> None:
    """The vehicle never moves: one pose, then the timeout, in one line on stderr and on the link."""
    scen = _scenario(tmp_path / "still.yaml", 3.0, [2.5, 3.0], [1.2, 1.6])
    doc = yaml.safe_load(scen.read_text())
    doc["profile"] = "static"
    del doc["poses"]
    scen.write_text(yaml.safe_dump(doc))
    proc, sim = _live_calibration(["--config", str(_config(tmp_path / "cfg.yaml")), "--hold-s", "1.5",
                                   "--timeout-s", "5"], scen, expect_rc=2, sim_timeout_s=60)
    assert "with 1 of 6 distinct poses held 1.5 s (next: place upside down)" in proc.stderr[-1]
    assert not any("Traceback" in line for line in proc.stderr)
    heard = [text for _, text in json.loads(sim.stdout)["companion"]["statustext"]]
    assert heard[0] == "calibration: place level" and heard[1].startswith("calibration: pose 1/6 held")
    assert not any("pose 2/6" in text for text in heard)


def test_live_calibration_guided_over_udp(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """calibration_poses_quick: about 17 s of poses (six, held 2.2–2.4 s, turned in 0.7–0.9 s) played
    in real time, the board's clock 2 s ahead of the flight controller's and 150 ppm fast."""
    scen = QUICK
    tlog = tmp_path / "calibration.tlog"
    cfg = _config(tmp_path / "cfg.yaml", tlog=str(tlog))
    out = tmp_path / "calibrated.yaml"
    proc, sim = _live_calibration(["--config", str(cfg), "--output", str(out), "--hold-s", "1.5", "--timeout-s", "60",
                                   "--json"], scen, expect_rc=0, sim_timeout_s=90)
    report = json.loads("\n".join(proc.stdout))
    # Guided on the link: the simulator (the ground station's seat) heard every step.
    heard = [text for _, text in json.loads(sim.stdout)["companion"]["statustext"]]
    assert heard[0] == "calibration: place level"
    assert "calibration: pose 6/6 held" in " ".join(heard) and heard[-1].startswith("calibration done: residual")
    assert any("calibration: pose 6/6 held" in line for line in proc.stderr)  # and on stderr
    assert report["recording"]["source"] == "link" and report["poses"] >= 6
    st = _truth(scen, cfg)
    calibrated = load_config(out)
    for acc, n_true, gain in zip(calibrated.array.accelerometers, st.axes_true_b, st.accel_gain, strict=True):
        assert _angle_rad(list(acc.axis_b), n_true) < 5e-4  # as the .npz path: within 0.5 mrad
        assert abs(acc.scale - gain) < 5e-4
    # The live run's own recording, fitted from the tlog, is the same fit.
    again = _calibrate(capsys, "--tlog", str(tlog), "--config", str(cfg))
    for a, b in zip(again["channels"], report["channels"], strict=True):
        assert _angle_rad(a["axis_b"], b["axis_b"]) < 2e-5


def test_a_recording_shorter_than_one_block_has_no_still_segment() -> None:
    """Fewer samples than one stillness block: no segment (the fit then refuses), not a reshape error."""
    gyro, accel = np.zeros((5, 3)), np.tile([0.0, 0.0, -9.80665], (5, 1))
    assert cal.still_segments(gyro, accel, 5000.0, gyro_noise_density=1e-4, accel_noise_density=1e-3) == []


def _grid_block(t0_us: int, n: int, restart: bool) -> GridBlock:
    t = t0_us + 200 * np.arange(n, dtype=np.int64)
    return GridBlock(t, np.zeros((n, 3)), np.zeros((n, 6)), np.zeros(n, dtype=bool), restart)


@pytest.mark.parametrize("keep_longest", [False, True])
def test_after_a_discontinuity_a_tlog_keeps_its_longest_part(keep_longest: bool) -> None:
    """A tlog whose last few samples follow a gap (datagrams lost while the live fit ran) still
    gives the poses before it; live, the recording restarts (the guidance counts from there)."""
    cfg = load_config(DEFAULT_CONFIG)
    rec = GridRecording(cfg, keep_longest=keep_longest)
    fc_t = np.arange(0, 1_000_000, 1000, dtype=np.int64)
    rec.add([_grid_block(0, 4000, True)], fc_t, np.zeros((fc_t.shape[0], 3)))
    rec.add([_grid_block(2_000_000, 5, True)], np.array([2_000_000], dtype=np.int64), np.zeros((1, 3)))
    data = rec.arrays("test")
    assert data["gyro_rad_s"].shape[0] == (4000 if keep_longest else 5) and rec.restarts == 1
    assert data["fc_accel_m_s2"].shape == (data["gyro_rad_s"].shape[0], 3)
