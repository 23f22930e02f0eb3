"""A burst of hostile packets in the middle of a live flight, and a `kill -9` while recording.

`companion sim` → `companion run` over real loopback UDP, twice with the same seed: clean, and
with a burst injected from another socket once the filter runs (infinite ATTITUDE angles from the
flight controller's own ids, times at and beyond 2^63 µs, gyro and ACCEL_ARRAY stamps seconds
and days ahead, PARAM_SETs from a stranger, garbage bytes).  The service must keep publishing at
its configured rate, end healthy, lose no genuine sample and end within the clean run's attitude
error.  Then a run killed with SIGKILL while recording: `replay --tlog` reads its recording to
the last whole record, and a restart resumes the drift estimate it saved.
"""

from __future__ import annotations

import json
import math
import signal
import socket
import subprocess
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from companion.mavlink import messages as cm
from companion.mavlink.dialect import companion as dialect
from companion.mavlink.tlog import read_tlog, whole_records_length
from tests.test_service_faults import wait_health
from tests.test_service_live import ROOT, companion, free_udp_ports, start_service, write_config

SIM_S = 14.0  # each of the two flights (≤ 30 s of simulated time in all)
BURST_AFTER_RUNNING_S = 2.0
RATE_HZ = 50.0  # outputs.attitude rate in config/default.yaml
ATTITUDE_TOLERANCE_DEG = 0.15
Flights = dict[str, tuple[dict[str, Any], dict[str, Any]]]  # "clean"/"hostile": (score, stats)


def _stranger() -> Any:
    return dialect.MAVLink(None, srcSystem=200, srcComponent=190)


def _fc() -> Any:
    return dialect.MAVLink(None, srcSystem=1, srcComponent=1)


def hostile_packets(fc_time_us: int) -> list[bytes]:
    """One round of the burst; `fc_time_us` the flight controller's time now (from our outputs)."""
    fc, stranger = _fc(), _stranger()
    inf, nan = math.inf, math.nan
    out: list[bytes] = []
    out.append(fc.attitude_encode(1000, inf, -inf, inf, 0.0, 0.0, 0.0).pack(fc))
    out.append(fc.attitude_quaternion_encode(1000, nan, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, (0.0,) * 4).pack(fc))
    for t in (2**63, 2**64 - 1):
        out.append(fc.highres_imu_encode(t, 0, 0, -9.8, 1, 1, 1, 0, 0, 0, 0, 0, 0, 0, 0x3F, 0).pack(fc))
    for ahead_us in (4_000_000, 86_400_000_000):  # 4 s and a day ahead, huge rates
        out.append(fc.highres_imu_encode(fc_time_us + ahead_us, 0, 0, -9.8, 5.0, -5.0, 5.0, 0, 0, 0, 0, 0, 0, 0,
                                         0x3F, 0).pack(fc))
        out.append(_far_array(fc, fc_time_us + ahead_us))
    for name, value in ((b"CMP_METHOD", 2.0), (b"CMP_STALE_S", 60.0), (b"CMP_MAX_REJ", 100000.0)):
        out.append(stranger.param_set_encode(1, 191, name, value, dialect.MAV_PARAM_TYPE_REAL32).pack(stranger))
    out.append(stranger.param_request_list_encode(1, 191).pack(stranger))
    rng = np.random.default_rng(fc_time_us % 2**32)
    out.append(bytes(rng.integers(0, 256, 200, dtype=np.uint8)))
    out.append(b"\xfd" + bytes(rng.integers(0, 256, 40, dtype=np.uint8)))
    return out


def _far_array(mav: Any, t_us: int) -> bytes:
    return bytes(cm.encode_accel_array(mav, t_us, 200, [[50.0] * 6] * 10).pack(mav))


class Injector:
    """A stranger on the network: heard by the udpin: service (so it gets our outputs, and learns
    the FC's time from them), sending the burst from its own socket."""

    def __init__(self, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.settimeout(0.1)
        self.dest = ("127.0.0.1", port)
        self.mav = _stranger()
        self.sent = 0

    def fc_time_us(self, timeout_s: float = 5.0) -> int:
        """The newest FC time in the service's HIGHRES_IMU outputs."""
        self.sock.sendto(self.mav.heartbeat_encode(6, 8, 0, 0, 0).pack(self.mav), self.dest)
        parser = dialect.MAVLink(None)
        parser.robust_parsing = True
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                data, _ = self.sock.recvfrom(65536)
            except TimeoutError:
                continue
            for m in parser.parse_buffer(data) or []:
                if m.get_type() == "HIGHRES_IMU":
                    return int(m.time_usec)
        raise AssertionError("no HIGHRES_IMU output heard")

    def burst(self, rounds: int, every_s: float) -> None:
        for _ in range(rounds):
            for packet in hostile_packets(self.fc_time_us()):
                self.sock.sendto(packet, self.dest)
                self.sent += 1
            time.sleep(every_s)

    def close(self) -> None:
        self.sock.close()


def _flight(tmp: Path, hostile: bool) -> tuple[dict[str, Any], dict[str, Any], Injector | None]:
    status, stats = tmp / "status.json", tmp / "stats.json"
    cfg = write_config(tmp / "c.yaml", service={"status_file": str(status)})
    (port,) = free_udp_ports()
    service = start_service(cfg, f"udpin:127.0.0.1:{port}", "--stats", str(stats))
    injector = Injector(port) if hostile else None
    try:
        sim = subprocess.Popen(companion("sim", "--scenario", "paper", "--link", f"udpout:127.0.0.1:{port}",
                                         "--duration", str(SIM_S), "--score", str(tmp / "score.json")),
                               cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        if injector is not None:
            assert wait_health(status, "running", 60.0)
            time.sleep(BURST_AFTER_RUNNING_S)
            injector.burst(rounds=10, every_s=0.1)
        _, err = sim.communicate(timeout=120)
        assert sim.returncode == 0, err
    finally:
        service.stop()
        if injector is not None:
            injector.close()
    return json.loads((tmp / "score.json").read_text()), json.loads(stats.read_text()), injector


@pytest.fixture(scope="module")
def flights(tmp_path_factory: pytest.TempPathFactory) -> Flights:
    # Side by side: both are real-time and mostly idle.
    with ThreadPoolExecutor(max_workers=2) as pool:
        clean_run = pool.submit(_flight, tmp_path_factory.mktemp("clean"), False)
        hostile_run = pool.submit(_flight, tmp_path_factory.mktemp("hostile"), True)
        clean, hostile = clean_run.result(), hostile_run.result()
    assert hostile[2] is not None and hostile[2].sent > 100
    return {"clean": clean[:2], "hostile": hostile[:2]}


def test_burst_mid_flight_changes_nothing_a_pilot_sees(flights: Flights) -> None:
    clean_score, _ = flights["clean"]
    score, _ = flights["hostile"]
    rates = score["output_rate_hz"]
    for name in ("ATTITUDE_QUATERNION", "ATTITUDE", "HIGHRES_IMU"):
        assert rates[name] == pytest.approx(RATE_HZ, rel=0.05), name
    c = score["companion"]
    assert c["final_health"] == 0  # ok
    assert score["companion_method"] == "ekf"  # the stranger's CMP_METHOD 2 was not obeyed
    final = score["attitude_error_deg"]["final"]["angle"]
    assert final <= clean_score["attitude_error_deg"]["final"]["angle"] + ATTITUDE_TOLERANCE_DEG
    assert score["attitude_error_deg"]["max_angle"] <= clean_score["attitude_error_deg"]["max_angle"] + \
        ATTITUDE_TOLERANCE_DEG


def test_burst_is_refused_and_counted_and_no_genuine_sample_lost(flights: Flights) -> None:
    score, stats = flights["hostile"]
    assert stats["implausible_stamps"] >= 20  # 2 gyro + 2 ACCEL_ARRAY stamps ahead per round
    assert stats["malformed"] >= 30  # the infinite/NaN attitudes and the 2^63 times
    assert stats["bad_packets"] >= 1  # the garbage
    assert stats["samples_dropped"] == 0 and stats["late"] == 0 and stats["duplicates"] == 0
    assert stats["gyro_samples"] == score["sent"]["HIGHRES_IMU"]
    assert stats["accel_samples"] == score["sent"]["accel_samples"]
    assert stats["restarts"] == 0 and stats["alignments"] == 1
    texts = [t for _, t in score["companion"]["statustext"]]
    assert sum("time implausible" in t for t in texts) == 2  # said once per source


# ---------------------------------------------------------------------------------------------
# kill -9 while recording


def test_kill_9_while_recording_then_replay_and_resume(tmp_path: Path) -> None:
    tlog, state, status = tmp_path / "run.tlog", tmp_path / "state.json", tmp_path / "status.json"
    cfg = write_config(tmp_path / "c.yaml", link={"tlog": str(tlog)},
                       service={"state_file": str(state), "state_save_interval_s": 1.0, "status_file": str(status)})
    (port,) = free_udp_ports()
    service = start_service(cfg, f"udpin:127.0.0.1:{port}")
    sim = subprocess.Popen(companion("sim", "--scenario", "paper", "--link", f"udpout:127.0.0.1:{port}",
                                     "--duration", "10"), cwd=ROOT, stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL)
    try:
        assert wait_health(status, "running", 60.0)
        deadline = time.monotonic() + 10.0
        while not state.exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(1.5)  # a save or two later, mid-flight
        service.popen.send_signal(signal.SIGKILL)
        service.popen.wait(10)
    finally:
        sim.kill()
        sim.wait()
        service.kill()
    saved = json.loads(state.read_text())  # whole: written atomically
    size = tlog.stat().st_size
    whole = whole_records_length(tlog)
    assert size - whole < 1000  # at most a record torn
    records = sum(1 for _ in read_tlog(tlog))
    assert records > 1000
    done = subprocess.run(companion("replay", "--tlog", str(tlog), "--config", str(cfg), "--json", "--quiet"),
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout)
    assert summary["samples"] > 5000 * 3 and summary["alignments"] == 1
    # A restart resumes the estimate saved before the kill (and appends to the recording).
    (port2,) = free_udp_ports()
    again = start_service(cfg, f"udpin:127.0.0.1:{port2}")
    try:
        line = next(x for x in again.stderr if "running on" in x)
        assert "resumed bias" in line
        resumed = json.loads(line.split("resumed bias ", 1)[1].split(" rad/s", 1)[0])
        np.testing.assert_allclose(resumed, saved["gyro_bias_rad_s"], atol=1e-6)
    finally:
        rc, _ = again.stop()
    assert rc == 0
    assert tlog.stat().st_size >= whole  # appended, not truncated
