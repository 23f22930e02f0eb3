"""Faults of the service's process and link, as real processes: SIGHUP, a serial device that goes
away and comes back, a TCP peer that cannot be reached or drops the connection."""

from __future__ import annotations

import json
import signal
import subprocess
import time
from pathlib import Path

from tests.test_service_live import ROOT, companion, free_udp_ports, start_service, write_config


def wait_health(status_file: Path, health: str, timeout_s: float) -> bool:
    """Wait until the service's status file (service.status_file) says `health`."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if json.loads(status_file.read_text())["health"] == health:
                return True
        except (OSError, ValueError, KeyError):
            pass
        time.sleep(0.1)
    return False


def test_sighup_saves_the_estimate_and_exits_cleanly(tmp_path: Path) -> None:
    state, status = tmp_path / "state.json", tmp_path / "status.json"
    # No periodic save within the run: the file can only come from the save on the signal.
    cfg = write_config(tmp_path / "c.yaml", service={"state_file": str(state), "state_save_interval_s": 3600.0,
                                                      "status_file": str(status)})
    (port,) = free_udp_ports()
    service = start_service(cfg, f"udpin:127.0.0.1:{port}")
    sim = subprocess.Popen(companion("sim", "--scenario", "paper", "--link", f"udpout:127.0.0.1:{port}",
                                     "--duration", "5"), cwd=ROOT, stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL)
    try:
        assert wait_health(status, "running", 20.0)
        assert not state.exists()
        rc, took = service.stop(signal.SIGHUP)
    finally:
        sim.kill()
        sim.wait()
    assert rc == 0, service.stderr
    assert took < 2.0
    assert not any("Traceback" in line for line in service.stderr)
    assert json.loads(service.stderr[-1])["event"] == "stats"
    saved = json.loads(state.read_text())
    assert saved["method"] == "ekf" and len(saved["gyro_bias_rad_s"]) == 3
