"""Faults of the service's process and link, as real processes: SIGHUP, a serial device that goes
away and comes back, a TCP peer that cannot be reached or drops the connection."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import time
import tty
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from companion.mavlink.dialect import companion as dialect
from companion.mavlink.reconnect import CONNECT_TIMEOUT_S
from tests.test_service_live import DEFAULT_CONFIG, ROOT, Proc, companion, free_udp_ports, start_service, write_config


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


# ---------------------------------------------------------------------------------------------
# tcp: a peer that does not answer, a peer that goes away and comes back


@contextlib.contextmanager
def unresponsive_tcp_port() -> Iterator[int]:
    """A port whose SYNs go unanswered, like a host that is off: a listener that never accepts,
    its accept queue filled, so the kernel drops further connection attempts."""
    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    listener.listen(0)
    port = int(listener.getsockname()[1])
    fill = [socket.socket() for _ in range(3)]
    for s in fill:
        s.setblocking(False)
        s.connect_ex(("127.0.0.1", port))
    time.sleep(0.1)
    try:
        yield port
    finally:
        for s in [*fill, listener]:
            s.close()


def test_tcp_connect_to_a_silent_peer_is_bounded(tmp_path: Path) -> None:
    with unresponsive_tcp_port() as port:
        t0 = time.monotonic()
        done = subprocess.run(companion("run", "--config", str(DEFAULT_CONFIG), "--link", f"tcp:127.0.0.1:{port}"),
                              cwd=ROOT, capture_output=True, text=True, timeout=60)
        took = time.monotonic() - t0
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "timed out" in lines[0] and str(port) in lines[0], done.stderr
    assert took < CONNECT_TIMEOUT_S + 5.0  # start-up included; mavutil's connect blocked ~2 min


class TcpPeer:
    """A tcp server (an autopilot's or a router's MAVLink port) that can go away and come back."""

    def __init__(self, port: int = 0) -> None:
        self.listener = socket.socket()
        self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.listener.bind(("127.0.0.1", port))
        self.listener.listen(1)
        self.port = int(self.listener.getsockname()[1])
        self.conn: socket.socket | None = None
        self.mav = dialect.MAVLink(None, srcSystem=1, srcComponent=1)

    def accept(self, timeout_s: float) -> None:
        self.listener.settimeout(timeout_s)
        self.conn, _ = self.listener.accept()
        self.conn.settimeout(0.2)

    def read_until(self, msg_type: str, timeout_s: float) -> list[Any]:
        assert self.conn is not None
        out: list[Any] = []
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and not any(m.get_type() == msg_type for m in out):
            try:
                data = self.conn.recv(4096)
            except TimeoutError:
                continue
            out += self.mav.parse_buffer(data) or []
        return out

    def close(self) -> None:
        for s in (self.conn, self.listener):
            if s is not None:
                s.close()


def test_tcp_peer_gone_and_back_reconnects(tmp_path: Path) -> None:
    peer = TcpPeer()
    service = Proc(companion("run", "--config", str(DEFAULT_CONFIG), "--link", f"tcp:127.0.0.1:{peer.port}"))
    try:
        peer.accept(30.0)
        assert service.wait_for("running on", 30.0), service.stderr
        assert any(m.get_type() == "HEARTBEAT" for m in peer.read_until("HEARTBEAT", 3.0))
        port = peer.port
        peer.close()  # the autopilot's port goes away (refusing reconnects for a while)
        assert service.wait_for("link lost", 5.0), service.stderr
        time.sleep(1.5)
        assert service.popen.poll() is None, service.stderr
        peer = TcpPeer(port)
        peer.accept(10.0)  # reconnected in the background, with backoff
        back = peer.read_until("HEARTBEAT", 3.0)
        assert any(m.get_type() == "HEARTBEAT" for m in back)
        assert service.wait_for("link back", 3.0), service.stderr
    finally:
        rc, _ = service.stop()
        peer.close()
    assert rc == 0, service.stderr
    assert not any("Traceback" in line for line in service.stderr)
