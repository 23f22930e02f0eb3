"""`companion plot`: a replay output and a recording of the service become one picture."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from companion.analysis import plot
from companion.cli import main
from companion.mavlink import messages as mm
from companion.mavlink.dialect import companion as dialect
from companion.mavlink.tlog import TlogWriter

T0_US = 1_700_000_000_000_000


def test_plot_of_a_replay_output(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    est = tmp_path / "est.npz"
    assert main(["replay", "--scenario", "paper", "--duration", "4", "--output", str(est), "--json"]) == 0
    windows = json.loads(capsys.readouterr().out)["windows"]
    s = plot.series_from_npz(str(est))
    d = np.load(est)
    # raw = corrected + estimated drift, and the series starts at 0 s
    np.testing.assert_allclose(s.raw_rate_rad_s.values - s.bias_rad_s.values, d["rate_rad_s"])
    assert s.bias_rad_s.t_s[0] == 0.0 and s.bias_rad_s.size == windows
    png = tmp_path / "est.png"
    assert main(["plot", str(est), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["output"] == str(png) and out["drift_estimates"] == windows
    assert png.stat().st_size > 20_000


def _service_tlog(path: Path, n: int) -> dict[str, list[float]]:
    """What the live service records: its outputs from 1/191 and the autopilot's from 1/1."""
    me = dialect.MAVLink(None, srcSystem=1, srcComponent=191)
    fc = dialect.MAVLink(None, srcSystem=1, srcComponent=1)
    truth: dict[str, list[float]] = {"bias_z": [], "yaw": [], "raw_z": [], "health": []}
    with TlogWriter(path) as w:
        for k in range(n):
            t_us = 100_000 * k
            bias = (1e-3, -2e-3, 0.01 * math.exp(-k / 10))
            yaw = 0.02 * k
            raw = (0.1, 0.2, 0.3 + bias[2])
            health = 1 if k < 3 else 0
            q = mm.euler_to_q_nb(0.0, 0.0, yaw)
            msgs = [(fc, mm.encode_highres_imu(fc, t_us, raw, (0.0, 0.0, -9.8), 0)),
                    (fc, mm.encode_attitude(fc, t_us, mm.euler_to_q_nb(0.0, 0.0, yaw + 0.01), raw)),
                    (me, mm.encode_highres_imu(me, t_us, (0.1, 0.2, 0.3), (0.0, 0.0, -9.8), 9)),
                    (me, mm.encode_attitude(me, t_us, q, (0.1, 0.2, 0.3))),
                    (me, mm.encode_drift_estimate(me, t_us, bias, (1e-4,) * 3, (0.0,) * 3, 1.1, 0, health))]
            for owner, msg in msgs:
                w.write(T0_US + t_us, msg.pack(owner))
            truth["bias_z"].append(bias[2])
            truth["yaw"].append(yaw)
            truth["raw_z"].append(raw[2])
            truth["health"].append(health)
    return truth


def test_plot_of_a_service_recording(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    tlog = tmp_path / "flight.tlog"
    truth = _service_tlog(tlog, 30)
    s = plot.series_from_tlog(str(tlog))
    assert s.bias_rad_s.size == s.euler_rad.size == s.raw_rate_rad_s.size == s.corrected_rate_rad_s.size == 30
    np.testing.assert_allclose(s.bias_rad_s.values[:, 2], truth["bias_z"], rtol=1e-6)
    np.testing.assert_allclose(s.euler_rad.values[:, 2], truth["yaw"], atol=1e-6)
    np.testing.assert_allclose(s.reference_euler_rad.values[:, 2], np.asarray(truth["yaw"]) + 0.01, atol=1e-6)
    np.testing.assert_allclose(s.raw_rate_rad_s.values[:, 2], truth["raw_z"], rtol=1e-6)
    np.testing.assert_array_equal(s.health.values[:, 0], truth["health"])
    np.testing.assert_allclose(s.bias_rad_s.t_s[:3], [0.0, 0.1, 0.2], atol=1e-9)
    out = tmp_path / "flight.png"
    assert main(["plot", str(tlog), "--out", str(out)]) == 0
    assert out.stat().st_size > 20_000


def test_plot_refuses_what_it_cannot_read(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    other = tmp_path / "x.csv"
    other.write_text("1,2\n")
    assert main(["plot", str(other)]) == 2
    assert ".npz" in capsys.readouterr().err
    bad = tmp_path / "samples.npz"
    np.savez(bad, t_s=np.arange(3.0), gyro_rad_s=np.zeros((3, 3)))
    assert main(["plot", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "not a replay output" in err and len(err.strip().splitlines()) == 1
    empty = tmp_path / "empty.tlog"
    empty.write_bytes(b"")
    assert main(["plot", str(empty)]) == 2
    assert "is this a recording of the service" in capsys.readouterr().err


def test_a_long_recording_keeps_a_bounded_stride_of_its_rates(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The rates (the gyro's 1 kHz, the outputs' 50 Hz) are kept as every k-th sample, k doubling
    whenever more than the cap have been kept, so memory stays bounded however long the flight (an
    hour of raw gyro as tuples was half a gigabyte); the picture draws at most _MAX_POINTS anyway.
    Here the cap is 8: of 30 samples every 4th stays, exactly those."""
    monkeypatch.setattr(plot, "_KEEP_RATES", 8)
    tlog = tmp_path / "long.tlog"
    truth = _service_tlog(tlog, 30)
    s = plot.series_from_tlog(str(tlog))
    assert s.raw_rate_rad_s.size == s.corrected_rate_rad_s.size == 8
    np.testing.assert_allclose(s.raw_rate_rad_s.values[:, 2], truth["raw_z"][::4], rtol=1e-6)
    np.testing.assert_allclose(s.raw_rate_rad_s.t_s, np.arange(0, 30, 4) * 0.1, atol=1e-9)
    assert s.bias_rad_s.size == s.euler_rad.size == 30  # the slow series whole (yaw unwraps on them)
