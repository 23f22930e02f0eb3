"""Live equals replay on a layout that needs ω̇ (sensing axes 1–2 deg off their baselines).

`companion run` records its inputs and outputs; `companion replay --tlog --check-live` runs the
same ingest path on the recorded inputs and must reproduce every published bias (to 0.01 σ) and
attitude (to 0.01 deg) at the same sample.  With another filter setting the same check fails,
so it can tell.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from tests.test_service_live import ROOT, companion, free_udp_ports, run_sim, start_service

MISALIGNED = ROOT / "config" / "layouts" / "misaligned.yaml"


def _config(path: Path, **link: Any) -> Path:
    doc = yaml.safe_load(MISALIGNED.read_text())
    doc.setdefault("link", {}).update(link)
    path.write_text(yaml.safe_dump(doc))
    return path


def _replay(tlog: Path, cfg: Path) -> dict[str, Any]:
    done = subprocess.run(companion("replay", "--tlog", str(tlog), "--config", str(cfg), "--json", "--quiet",
                                    "--check-live"), cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    out: dict[str, Any] = json.loads(done.stdout)
    return out


@pytest.fixture(scope="module")
def misaligned_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, dict[str, Any]]:
    tmp = tmp_path_factory.mktemp("misaligned")
    tlog = tmp / "run.tlog"
    cfg = _config(tmp / "companion.yaml", tlog=str(tlog))
    (port,) = free_udp_ports()
    service = start_service(cfg, f"udpin:127.0.0.1:{port}", "--stats", str(tmp / "stats.json"))
    try:
        score = run_sim(f"udpout:127.0.0.1:{port}", 15.0, tmp / "score.json", "--scenario", "aggressive_misaligned")
    finally:
        service.stop()
    return tlog, cfg, score


def test_replay_of_the_recording_reproduces_every_published_estimate(
        misaligned_run: tuple[Path, Path, dict[str, Any]]) -> None:
    tlog, cfg, score = misaligned_run
    assert score["attitude_error_deg"]["final"]["angle"] < 1.0
    agree = _replay(tlog, cfg)["live_agreement"]
    assert agree["drift_estimates"] > 50 and agree["attitudes"] > 200
    assert agree["max_bias_diff_sigma"] < 0.01
    assert agree["max_attitude_diff_deg"] < 0.01


def test_the_check_notices_a_different_filter(misaligned_run: tuple[Path, Path, dict[str, Any]],
                                              tmp_path: Path) -> None:
    tlog, _, _ = misaligned_run
    doc = yaml.safe_load(MISALIGNED.read_text())
    doc["sensors"]["gyro"]["noise_density_rad_s_rthz"] *= 3.0
    other = tmp_path / "other.yaml"
    other.write_text(yaml.safe_dump(doc))
    agree = _replay(tlog, other)["live_agreement"]
    assert agree["max_bias_diff_sigma"] > 0.05


def test_replay_does_not_depend_on_how_the_recording_is_cut(misaligned_run: tuple[Path, Path, dict[str, Any]],
                                                           tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The live loop advances on whatever one drain took in (a stall makes that long); the same
    messages advanced in 7, 100 or 1000-message pieces (0.7 s) give the same estimate."""
    import numpy as np

    import companion.replay.tlog as tlog_replay

    tlog, cfg, _ = misaligned_run
    outputs = {}
    for pieces in (7, 100, 1000):
        monkeypatch.setattr(tlog_replay, "_CHUNK_MESSAGES", pieces)
        out = tmp_path / f"est{pieces}.npz"
        tlog_replay.replay_tlog(str(tlog), str(cfg), None, str(out), None)
        outputs[pieces] = np.load(out)
    for pieces in (7, 1000):
        for key in ("t_s", "q_nb", "bias_rad_s", "bias_std_rad_s"):
            np.testing.assert_allclose(outputs[pieces][key], outputs[100][key], rtol=0, atol=1e-12)


def test_the_check_counts_a_window_complete_at_its_sample_whatever_the_microsecond_rounding() -> None:
    """A window ends K samples before the publication's newest sample, but the two stamps, grid
    times mapped to the flight controller's µs and rounded, are K·dt less 1 µs apart (found in a
    live run: t − lag = 9,400,398 µs, the window's end 9,400,399 µs).  The service had filtered
    it, rightly; the check must count it as complete too, not compare with the window before."""
    from companion.estimator.base import Windows
    from companion.replay.live_check import LiveOutputs, compare

    dt_s, lag_us = 1 / 5000, 25_000.0
    ends = np.array([9_350_399, 9_400_399], dtype=np.int64)
    bias = np.array([[1e-3, 2e-3, 3e-3], [1.5e-3, 2.5e-3, 3.5e-3]])
    n = bias.shape[0]
    win = Windows(np.array([250, 500]), np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)), bias, np.full((n, 3), 1e-4),
                  np.zeros((n, 3)), np.ones(n), np.ones(n, dtype=bool), np.tile(np.eye(3) * 1e-8, (n, 1, 1)),
                  np.zeros((n, 3)), np.tile(np.eye(3), (n, 1, 1)), 0)
    live = LiveOutputs(drift_t_us=[9_425_398], drift_bias_rad_s=[tuple(bias[1])])
    agree = compare(live, ends, win, lag_us, None, dt_s)
    assert agree["drift_estimates"] == 1
    assert agree["max_bias_diff_sigma"] < 0.01
