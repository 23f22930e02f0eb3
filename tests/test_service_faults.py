"""Faults of the service's process and link, as real processes: SIGHUP, a serial device that goes
away and comes back, a TCP peer that cannot be reached or drops the connection."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import time
import tty
from pathlib import Path
from typing import Any

from companion.mavlink.dialect import companion as dialect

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


# ---------------------------------------------------------------------------------------------
# Serial device unplugged and plugged back (a pty behind a udev-like symlink)


class Pty:
    """A pseudo-terminal whose slave is reached through a stable path, as /dev/serial/by-id/."""

    def __init__(self, link: Path) -> None:
        self.link = link
        self.master, slave = os.openpty()
        tty.setraw(slave)
        link.unlink(missing_ok=True)
        link.symlink_to(os.ttyname(slave))
        os.close(slave)  # the service opens its own
        os.set_blocking(self.master, False)
        self.mav = dialect.MAVLink(None, srcSystem=1, srcComponent=1)

    def read_until(self, msg_type: str, timeout_s: float) -> list[Any]:
        """Messages the service wrote to the device, until one of `msg_type` (or the timeout)."""
        out: list[Any] = []
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                data = os.read(self.master, 4096)
            except (BlockingIOError, OSError):
                time.sleep(0.02)
                continue
            out += self.mav.parse_buffer(data) or []
            if any(m.get_type() == msg_type for m in out):
                break
        return out

    def unplug(self) -> None:
        os.close(self.master)
        self.link.unlink()


def test_serial_unplug_reconnects_and_the_service_goes_on(tmp_path: Path) -> None:
    status = tmp_path / "status.json"
    cfg = write_config(tmp_path / "c.yaml", service={"status_file": str(status)})
    dev = tmp_path / "ttyFC"
    pty = Pty(dev)
    service = start_service(cfg, str(dev))
    try:
        assert any(m.get_type() == "HEARTBEAT" for m in pty.read_until("HEARTBEAT", 3.0))  # it talks on it
        pty.unplug()
        assert service.wait_for("link lost", 5.0), service.stderr
        time.sleep(1.5)  # reopening fails meanwhile (no device): backoff, no exit
        assert service.popen.poll() is None, service.stderr
        assert wait_health(status, "waiting", 3.0)  # no data: not running on stale inputs
        pty = Pty(dev)  # plugged back (another pty under the same path)
        assert service.wait_for("link back", 8.0), service.stderr
        back = pty.read_until("HEARTBEAT", 3.0)
        assert any(m.get_type() == "HEARTBEAT" for m in back)
        texts = [m.text for m in back if m.get_type() == "STATUSTEXT"]
        assert any("link back" in t for t in texts), texts  # said on the link too
    finally:
        rc, _ = service.stop()
        with contextlib.suppress(OSError):
            os.close(pty.master)
    assert rc == 0, service.stderr
    assert not any("Traceback" in line for line in service.stderr)
