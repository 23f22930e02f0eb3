"""`companion run` and `companion sim` as real processes over real loopback UDP sockets.

One end-to-end run (paper profile, 20 s, gyro 1 kHz in HIGHRES_IMU, array 5 kHz in ACCEL_ARRAY
batches of 10) is shared by the tests of its outputs, its recording (mavlogdump, tlog replay)
and its state file (restart and resume).  The helpers here are used by test_mavproxy.py too.
"""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from companion import loop_cost
from companion.errors import InputDataError

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_CONFIG = ROOT / "config" / "default.yaml"
E2E_DURATION_S = 20.0


def free_udp_ports(n: int = 1) -> list[int]:
    """n distinct free UDP ports on 127.0.0.1 (bound together so they differ, then released)."""
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [int(s.getsockname()[1]) for s in socks]
    finally:
        for s in socks:
            s.close()


def write_config(path: Path, **sections: dict[str, Any]) -> Path:
    """config/default.yaml with some keys replaced: write_config(p, link={"tlog": ...})."""
    doc = yaml.safe_load(DEFAULT_CONFIG.read_text())
    for section, values in sections.items():
        doc.setdefault(section, {}).update(values)
    path.write_text(yaml.safe_dump(doc))
    return path


class Proc:
    """A child process whose stderr is collected line by line in the background."""

    def __init__(self, args: list[str], cwd: Path = ROOT, stdin: bool = False) -> None:
        self.args = args
        self.popen = subprocess.Popen(args, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                      stdin=subprocess.PIPE if stdin else subprocess.DEVNULL, text=True)
        self.stderr: list[str] = []
        self.stdout: list[str] = []
        self._threads = [threading.Thread(target=self._pump, args=(self.popen.stderr, self.stderr), daemon=True),
                         threading.Thread(target=self._pump, args=(self.popen.stdout, self.stdout), daemon=True)]
        for t in self._threads:
            t.start()

    @staticmethod
    def _pump(stream: Any, into: list[str]) -> None:
        for line in stream:
            into.append(line.rstrip("\n"))

    def wait_for(self, text: str, timeout_s: float, stream: str = "stderr") -> bool:
        lines = self.stderr if stream == "stderr" else self.stdout
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if any(text in line for line in list(lines)):
                return True
            if self.popen.poll() is not None:
                time.sleep(0.1)  # let the pumps finish
                return any(text in line for line in list(lines))
            time.sleep(0.02)
        return False

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 10.0) -> tuple[int, float]:
        """Send `sig`, wait; (exit status, seconds it took)."""
        t0 = time.monotonic()
        if self.popen.poll() is None:
            self.popen.send_signal(sig)
        try:
            rc = self.popen.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.popen.kill()
            rc = self.popen.wait()
        elapsed = time.monotonic() - t0
        for t in self._threads:
            t.join(timeout=2)
        return rc, elapsed

    def kill(self) -> None:
        if self.popen.poll() is None:
            self.popen.kill()
            self.popen.wait()


def companion(*args: str) -> list[str]:
    return [sys.executable, "-m", "companion.cli", *args]


def start_service(config: Path, link: str, *extra: str) -> Proc:
    proc = Proc(companion("run", "--config", str(config), "--link", link, *extra))
    if not proc.wait_for("running on", 30.0):
        proc.kill()
        raise AssertionError(f"service did not start: {proc.stderr}")
    return proc


def run_sim(link: str, duration_s: float, score: Path, *extra: str, timeout_s: float = 120.0) -> dict[str, Any]:
    done = subprocess.run(companion("sim", "--scenario", "paper", "--link", link, "--duration", str(duration_s),
                                    "--score", str(score), "--json", *extra),
                          cwd=ROOT, capture_output=True, text=True, timeout=timeout_s)
    assert done.returncode == 0, done.stderr
    result: dict[str, Any] = json.loads(done.stdout)
    return result


# ---------------------------------------------------------------------------------------------
# The shared end-to-end run


@dataclass
class E2E:
    score: dict[str, Any]
    stats: dict[str, Any]
    stop_rc: int
    stop_s: float
    config: Path
    tlog: Path
    state: Path
    tmp: Path


@pytest.fixture(scope="module")
def e2e(tmp_path_factory: pytest.TempPathFactory) -> Iterator[E2E]:
    tmp = tmp_path_factory.mktemp("e2e")
    tlog, state = tmp / "run.tlog", tmp / "state.json"
    cfg = write_config(tmp / "companion.yaml", link={"tlog": str(tlog)},
                       service={"state_file": str(state), "state_save_interval_s": 2.0})
    (port,) = free_udp_ports()
    service = start_service(cfg, f"udpin:127.0.0.1:{port}", "--stats", str(tmp / "stats.json"))
    try:
        score = run_sim(f"udpout:127.0.0.1:{port}", E2E_DURATION_S, tmp / "score.json")
    finally:
        rc, took = service.stop()
    stats = json.loads((tmp / "stats.json").read_text())
    yield E2E(score, stats, rc, took, cfg, tlog, state, tmp)


def test_outputs_arrive_at_the_configured_rates(e2e: E2E) -> None:
    rates = e2e.score["output_rate_hz"]
    for name in ("ATTITUDE_QUATERNION", "ATTITUDE", "HIGHRES_IMU"):
        assert rates[name] == pytest.approx(50.0, rel=0.05), name
    assert rates["GYRO_DRIFT_ESTIMATE"] == pytest.approx(10.0, rel=0.05)
    assert rates["HEARTBEAT"] == pytest.approx(1.0, rel=0.1)
    assert rates["SYS_STATUS"] == pytest.approx(1.0, rel=0.1)
    assert rates["ODOMETRY"] == pytest.approx(25.0, rel=0.05)  # on by default, its own rate


def test_attitude_and_bias_are_accurate(e2e: E2E) -> None:
    """Bound for 20 s: the acceptance figure is 2 deg after 120 s of this profile; the error is
    dominated by what the bias estimate has not yet removed (its σ ~0.02 deg/s after a few seconds),
    so at 20 s it is a fraction of that.  1 deg still fails a filter that did not correct: the raw
    gyro's heading is off by ~12 deg after 20 s (the seed's z bias is 0.64 deg/s)."""
    s = e2e.score
    att = s["attitude_error_deg"]
    assert att["paired_stamps"] == 1.0  # every attitude matched to its µs stamp
    assert att["final"]["angle"] < 1.0
    assert att["max_angle"] < 1.5
    assert abs(s["heading_error_deg"]["raw_final"]) > 5.0
    assert abs(s["heading_error_deg"]["compensated_final"]) < 1.0
    assert s["bias_error_deg_s"]["final_norm"] < 0.1
    assert s["companion_method"] == "ekf"
    assert att["first_output_s"] == pytest.approx(2.0, abs=0.1)  # after filter.align_s


def test_latency_and_no_sample_dropped(e2e: E2E) -> None:
    s = e2e.score
    assert s["latency_ms"]["all"]["n"] > 1000
    assert s["latency_ms"]["all"]["p99"] <= 20.0
    c = s["companion"]
    assert c["samples_dropped"] == 0 and c["late_or_duplicate"] == 0 and c["max_drop_rate"] == 0.0
    assert c["final_health"] == 0
    st = e2e.stats
    assert st["samples_dropped"] == 0 and st["late"] == 0 and st["duplicates"] == 0
    assert st["accel_samples"] == s["sent"]["accel_samples"]
    assert st["gyro_samples"] == s["sent"]["HIGHRES_IMU"]
    assert st["rejected_batches"] == 0 and st["discontinuities"] == 0


def test_sigterm_after_a_run_exits_0_within_a_second_with_stats(e2e: E2E) -> None:
    assert e2e.stop_rc == 0
    assert e2e.stop_s < 1.0
    st = e2e.stats
    for key in ("cpu_fraction", "ticks", "overruns", "overrun_fraction", "samples_dropped", "wall_s"):
        assert key in st
    # 200 Hz deadlines; those with nothing due are slept through (service.skip_idle_ticks).
    assert st["ticks"] + st["idle_ticks"] + st["skipped_ticks"] > 180 * E2E_DURATION_S
    assert st["ticks"] > 50 * E2E_DURATION_S  # at least every output
    assert st["outputs"]["HEARTBEAT"] >= E2E_DURATION_S - 1
    # Its CPU by stage: every stage worked, and the stages are the CPU it counted (rest ≥ 0 up
    # to the rounding of each to 1 ms).
    by = st["cpu_s_by_stage"]
    assert min(by["receive"], by["estimator"], by["outputs"]) > 0 and by["rest"] >= -0.002
    assert sum(by.values()) == pytest.approx(st["cpu_s"], abs=0.003)


def test_mavlogdump_prints_our_messages_by_name(e2e: E2E) -> None:
    done = subprocess.run([sys.executable, "-m", "companion.mavlink.logdump", "--types",
                           "ACCEL_ARRAY,GYRO_DRIFT_ESTIMATE", str(e2e.tlog)],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    arrays = [line for line in lines if "ACCEL_ARRAY {" in line]
    drift = [line for line in lines if "GYRO_DRIFT_ESTIMATE {" in line]
    assert len(arrays) == e2e.score["sent"]["ACCEL_ARRAY"]  # everything received was recorded
    assert len(drift) == e2e.stats["outputs"]["GYRO_DRIFT_ESTIMATE"]  # and everything sent
    assert "channels : 6" in arrays[0] and "gyro_bias" in drift[-1]


def test_replay_of_the_recording_matches_the_live_estimate(e2e: E2E, tmp_path: Path) -> None:
    out = tmp_path / "replay.npz"
    done = subprocess.run(companion("replay", "--tlog", str(e2e.tlog), "--config", str(e2e.config),
                                    "--output", str(out), "--json", "--quiet", "--check-live"),
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout)
    # Every published bias and attitude is reproduced at the same sample (live equals replay).
    agree = summary["live_agreement"]
    assert agree["drift_estimates"] > 150 and agree["attitudes"] > 800
    assert agree["max_bias_diff_sigma"] < 0.01
    assert agree["max_attitude_diff_deg"] < 0.01
    assert summary["samples"] == e2e.stats["grid_samples"]
    assert summary["samples_dropped"] == 0 and summary["alignments"] == 1
    assert summary["windows"] == e2e.stats["windows"]
    # The saved estimate (the last save while the service was running: nothing is saved once the
    # inputs went stale at the end) is one the replay passed through.
    live = np.asarray(json.loads(e2e.state.read_text())["gyro_bias_rad_s"])
    with np.load(out) as npz:
        nearest = np.min(np.max(np.abs(npz["bias_rad_s"] - live), axis=1))
    assert nearest < 1e-6
    with np.load(out) as npz:
        assert {"t_s", "q_nb", "rate_rad_s", "bias_rad_s"} <= set(npz.files)
        assert npz["q_nb"].shape == (summary["windows"], 4)
        assert npz["t_s"][-1] == pytest.approx(summary["last_window_t_s"])


def test_loop_cost_plays_the_recording_through_the_same_loop(e2e: E2E) -> None:
    """companion.loop_cost: the recorded traffic through the service loop in process, back to back
    and sleeping between ticks for real: the same work either way (the live benchmark's rows)."""
    runs = [loop_cost.measure(str(e2e.tlog), str(e2e.config), real_sleep=sleeping, seconds=2.0, skip_s=8.0)
            for sleeping in (False, True)]
    for run in runs:
        assert run["health"] == "running" and run["samples_dropped"] == 0
        assert run["recorded_s"] == pytest.approx(2.0, abs=0.05) and run["cpu_s"] > 0
    work = [(r["ticks"], r["windows"], r["packets_out"], r["packets_in"]) for r in runs]
    assert work[0] == work[1]
    assert runs[0]["windows"] > 8.0 * 20  # every window of the start-up and the counted span
    with pytest.raises(InputDataError, match="nothing after"):
        loop_cost.measure(str(e2e.tlog), str(e2e.config), skip_s=10 * E2E_DURATION_S)


@dataclass
class _LoopCounts:
    """What the loop did on the recorded traffic: ticks, drains outside a tick (each tick's own,
    in the loop, and any early one) and inside it, and the filter windows run outside a tick
    (early) and in it, with the number of ticks whose advance ran one."""

    ticks: int = 0
    drains_outside: int = 0
    drains_in_tick: int = 0
    early_windows: int = 0
    tick_windows: int = 0
    window_ticks: int = 0


def _loop_counts(e2e: E2E, tmp_path: Path, **service: Any) -> _LoopCounts:
    """The e2e recording through the loop (its clock the recording's) with `service` keys set."""
    from companion.service import loop as loop_mod

    doc = yaml.safe_load(e2e.config.read_text())
    doc.setdefault("service", {}).update(service)
    config = tmp_path / "loop.yaml"
    config.write_text(yaml.safe_dump(doc))

    counts = _LoopCounts()
    in_tick = False
    tick, drain, process = loop_mod.Service._tick, loop_mod.Service._drain, loop_mod.Service._process

    def on_tick(self: loop_mod.Service, now: float) -> None:
        nonlocal in_tick
        counts.ticks += 1
        in_tick = True
        before = self.engine.counters.windows
        try:
            tick(self, now)
        finally:
            in_tick = False
        counts.window_ticks += self.engine.counters.windows != before

    def on_drain(self: loop_mod.Service, now: float) -> None:
        if in_tick:
            counts.drains_in_tick += 1
        else:
            counts.drains_outside += 1
        drain(self, now)

    def on_process(self: loop_mod.Service, now: float) -> None:
        before = self.engine.counters.windows
        process(self, now)
        new = self.engine.counters.windows - before
        if in_tick:
            counts.tick_windows += new
        else:
            counts.early_windows += new

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(loop_mod.Service, "_tick", on_tick)
        mp.setattr(loop_mod.Service, "_drain", on_drain)
        mp.setattr(loop_mod.Service, "_process", on_process)
        run = loop_cost.measure(str(e2e.tlog), str(config), seconds=6.0, skip_s=8.0)
    assert run["health"] == "running" and run["samples_dropped"] == 0
    return counts


def test_by_default_the_loop_drains_again_after_a_window_not_before_the_tick(e2e: E2E, tmp_path: Path) -> None:
    """The default loop (no ``service.early_drain_s``, ``service.drain_before_outputs``) wakes
    once per tick it has work for, runs the windows on the tick, and drains again after every
    tick's advance that ran one (and only then), before the outputs."""
    c = _loop_counts(e2e, tmp_path)
    windows = c.early_windows + c.tick_windows
    assert windows > 8.0 * 20 and c.ticks > 2 * windows  # 50 Hz ticks, 20 Hz windows
    assert c.early_windows == 0 and c.drains_outside == c.ticks  # no early wake-up
    assert c.window_ticks >= 0.9 * windows  # one window a tick, nearly always
    assert c.drains_in_tick == c.window_ticks
    off = _loop_counts(e2e, tmp_path, drain_before_outputs=False)
    assert off.drains_in_tick == 0 and off.drains_outside == off.ticks
    assert (off.ticks, off.tick_windows) == (c.ticks, c.tick_windows)  # the same work, one drain less


def test_the_loop_can_wake_early_only_before_the_ticks_a_window_completes_by(e2e: E2E, tmp_path: Path) -> None:
    """With ``service.early_drain_s`` and ``service.early_drain_every_tick`` false the early
    wake-up comes before the ticks at which a filter window will be complete, and runs that
    window then; the other ticks are not woken early."""
    c = _loop_counts(e2e, tmp_path, early_drain_s=0.002, early_drain_every_tick=False)
    windows = c.early_windows + c.tick_windows
    assert windows > 8.0 * 20 and c.ticks > 2 * windows  # 50 Hz ticks, 20 Hz windows
    # The loop woke early about once a window, not before every tick (every tick drains once more
    # just before it runs: those are the `ticks` drains outside _tick) ...
    woke_early = c.drains_outside - c.ticks
    assert 0.5 * windows <= woke_early <= 0.6 * c.ticks, (woke_early, windows, c.ticks)
    # ... and those wake-ups ran windows.  How many of them depends on the recording's timing: a
    # window whose last batch arrives after the early wake-up runs on the tick (on a quiet machine
    # ~5 % of them; a recording made under load, with its batches late, left ~45 % to the tick).
    assert c.early_windows >= 0.3 * windows, (c.early_windows, c.tick_windows, windows)


def test_restart_resumes_the_saved_bias(e2e: E2E) -> None:
    saved = json.loads(e2e.state.read_text())
    assert saved["method"] == "ekf" and len(saved["x"]) == len(saved["P"])
    (port,) = free_udp_ports()
    service = start_service(e2e.config, f"udpin:127.0.0.1:{port}")
    try:
        assert any("resumed bias" in line for line in service.stderr)
        score = run_sim(f"udpout:127.0.0.1:{port}", 3.0, e2e.tmp / "score2.json")
    finally:
        rc, _ = service.stop()
    assert rc == 0
    first = score["first_drift_estimate"]
    assert first is not None and first["health"] == 1  # published while aligning
    np.testing.assert_allclose(first["gyro_bias_rad_s"], saved["gyro_bias_rad_s"], rtol=1e-6)  # float32
    assert any("resumed" in text for _, text in score["companion"]["statustext"])


# ---------------------------------------------------------------------------------------------
# Stopping and errors


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_stops_the_service_within_a_second(sig: int) -> None:
    (port,) = free_udp_ports()
    service = start_service(DEFAULT_CONFIG, f"udpin:127.0.0.1:{port}")
    time.sleep(0.3)
    rc, took = service.stop(sig)
    assert rc == 0, service.stderr
    assert took < 1.0
    assert json.loads(service.stderr[-1])["event"] == "stats"
    assert not any("Traceback" in line for line in service.stderr)


def _one_line_error(args: list[str]) -> str:
    done = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2, (done.stdout, done.stderr)
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1, done.stderr
    assert lines[0].startswith("companion: error: ") and "Traceback" not in done.stderr
    return lines[0]


def test_config_error_is_one_line(tmp_path: Path) -> None:
    bad = write_config(tmp_path / "bad.yaml", filter={"sample_rate_hz": -5})
    line = _one_line_error(companion("run", "--config", str(bad)))
    assert "filter.sample_rate_hz" in line


def test_unreachable_serial_device_is_one_line() -> None:
    line = _one_line_error(companion("run", "--config", str(DEFAULT_CONFIG), "--link", "/dev/ttyNOPE"))
    assert "/dev/ttyNOPE" in line


def test_port_in_use_is_one_line() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        line = _one_line_error(companion("run", "--config", str(DEFAULT_CONFIG), "--link",
                                         f"udpin:127.0.0.1:{port}"))
    assert str(port) in line


def test_signed_link_end_to_end(tmp_path: Path) -> None:
    """With link.signing_key_hex both ends sign (the simulator takes the key from --config)."""
    cfg = write_config(tmp_path / "signed.yaml", link={"signing_key_hex": "ab" * 32})
    (port,) = free_udp_ports()
    service = start_service(cfg, f"udpin:127.0.0.1:{port}", "--stats", str(tmp_path / "stats.json"))
    try:
        score = run_sim(f"udpout:127.0.0.1:{port}", 3.0, tmp_path / "score.json", "--config", str(cfg))
    finally:
        rc, _ = service.stop()
    assert rc == 0
    stats = json.loads((tmp_path / "stats.json").read_text())
    assert stats["bad_packets"] == 0 and stats["accel_samples"] == score["sent"]["accel_samples"]
    assert score["received"]["ATTITUDE_QUATERNION"] > 0
