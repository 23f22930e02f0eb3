"""The status file (``service.status_file``) and `companion health`, which a HEALTHCHECK runs."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import pytest

from companion.config import Config, parse_service
from companion.errors import ConfigError, InputDataError
from companion.service import status_file as st
from companion.service.health import Health
from companion.sim.loopback import Plan
from tests.conftest import ROOT
from tests.test_service_loop import Harness, plan  # noqa: F401 - the module's plan fixture

NOW = 1.8e9


def test_roundtrip_and_no_temporary_left(tmp_path: Path) -> None:
    path = tmp_path / "status.json"
    st.write_status(path, st.Status("running", NOW, 42))
    assert json.loads(path.read_text()) == {"health": "running", "t_unix_s": NOW, "pid": 42}
    assert st.read_status(path) == st.Status("running", NOW, 42)
    st.write_status(path, st.Status("degraded", NOW + 1, 42))
    assert st.read_status(path).health == "degraded"
    assert [p.name for p in tmp_path.iterdir()] == ["status.json"]


def test_states_are_the_health_values() -> None:
    assert set(st.STATES) == {h.value for h in Health}
    assert {Health.WAITING.value, Health.ALIGNING.value, Health.RUNNING.value} == st.HEALTHY


@pytest.mark.parametrize(("text", "why"), [
    (None, "no status file"),
    ("{", "not valid JSON"),
    ("[]", "not a JSON object"),
    ('{"health": "fine", "t_unix_s": 1, "pid": 1}', "unknown health 'fine'"),
    ('{"health": "running", "pid": 1}', "no t_unix_s"),
    ('{"health": "running", "t_unix_s": true, "pid": 1}', "no t_unix_s"),
    ('{"health": "running", "t_unix_s": 1.0}', "no pid"),
])
def test_unusable_files_say_why(tmp_path: Path, text: str | None, why: str) -> None:
    path = tmp_path / "status.json"
    if text is not None:
        path.write_text(text)
    with pytest.raises(InputDataError, match=why):
        st.read_status(path)


def test_judge_needs_a_fresh_file_and_a_working_state() -> None:
    for health in ("waiting", "aligning", "running"):
        ok, why = st.judge(st.Status(health, NOW, 7), NOW + 1.0, 5.0)
        assert ok and why == f"{health} (1.0 s ago, pid 7)"
    for health in ("degraded", "failed"):
        assert not st.judge(st.Status(health, NOW, 7), NOW + 1.0, 5.0)[0]
    ok, why = st.judge(st.Status("running", NOW, 7), NOW + 5.5, 5.0)
    assert not ok and why.startswith("stale: written 5.5 s ago (> 5 s), running")
    assert st.judge(st.Status("running", NOW, 7), NOW + 4.9, 5.0)[0]
    ok, why = st.judge(st.Status("running", NOW + 60, 7), NOW, 5.0)
    assert not ok and "clocks disagree" in why


def test_writer_checks_the_directory_and_logs_a_failed_write_once(tmp_path: Path,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(ConfigError, match=r"service\.status_file: directory .* does not exist"):
        st.StatusWriter(str(tmp_path / "nope" / "status.json"), print)
    logged: list[str] = []
    path = tmp_path / "status.json"
    w = st.StatusWriter(str(path), logged.append, clock=lambda: NOW)
    w.write(Health.ALIGNING)
    assert st.read_status(path) == st.Status("aligning", NOW, os.getpid())
    real_replace = os.replace

    def full_disk(src: str, dst: str) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", full_disk)
    w.write(Health.RUNNING)
    w.write(Health.RUNNING)
    assert logged == [f"warning: cannot write status to {path} (No space left on device)"]
    assert st.read_status(path).health == "aligning"  # the old file is untouched, no temporary left
    assert [p.name for p in tmp_path.iterdir()] == ["status.json"]
    monkeypatch.setattr(os, "replace", real_replace)
    w.write(Health.RUNNING)
    assert st.read_status(path).health == "running" and w.writes == 2


def test_writer_without_a_path_writes_nothing(tmp_path: Path) -> None:
    w = st.StatusWriter(None, print)
    w.write(Health.RUNNING)
    assert w.writes == 0


def test_the_loop_writes_its_health_about_once_a_second(default_cfg: Config, plan: Plan,  # noqa: F811
                                                        tmp_path: Path) -> None:
    path = tmp_path / "status.json"
    cfg = replace(default_cfg, service=replace(default_cfg.service, status_file=str(path)))
    h = Harness(cfg, plan)
    h.run_until(0.5, deliver=False)
    assert st.read_status(path).health == "waiting"
    h.run_until(1.5)
    assert st.read_status(path).health == "aligning"
    h.run_until(4.0)
    status = st.read_status(path)
    assert status.health == "running" and status.pid == os.getpid()
    assert abs(status.t_unix_s - time.time()) < 60
    assert h.svc.status_writer.writes == len(h.of("HEARTBEAT"))  # one per HEARTBEAT (1 Hz)
    assert 4 <= h.svc.status_writer.writes <= 5
    h.run_until(5.0, deliver=False)  # inputs silent > stale_timeout_s
    h.run_until(6.1, deliver=False)
    assert st.read_status(path).health == h.state().value == "degraded"


def _health(path: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "companion.cli", "health", "--status-file", str(path), *extra],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)


def test_health_command_exit_status_and_one_line(tmp_path: Path) -> None:
    path = tmp_path / "status.json"
    missing = _health(path)
    assert missing.returncode == 1 and missing.stdout.startswith("unhealthy: ") and "no status file" in missing.stdout
    st.write_status(path, st.Status("running", time.time(), 1))
    ok = _health(path)
    assert ok.returncode == 0 and ok.stdout.startswith("healthy: running (") and ok.stdout.count("\n") == 1
    st.write_status(path, st.Status("running", time.time() - 3.0, 1))
    assert _health(path).returncode == 0
    stale = _health(path, "--max-age", "2")
    assert stale.returncode == 1 and stale.stdout.startswith("unhealthy: stale: written 3.")
    st.write_status(path, st.Status("failed", time.time(), 1))
    failed = _health(path)
    assert failed.returncode == 1 and failed.stdout.startswith("unhealthy: failed (")
    path.write_text("garbage")
    assert _health(path).returncode == 1  # never 2: a container engine reserves it


def test_health_command_loads_nothing_heavy(tmp_path: Path) -> None:
    """It runs every few seconds in a container: reading a small JSON file must not import the
    estimator, numpy or pymavlink (0.7 s of CPU each time)."""
    path = tmp_path / "status.json"
    st.write_status(path, st.Status("running", time.time(), 1))
    code = ("import sys; from companion.cli import main; rc = main(['health', '--status-file', sys.argv[1]]); "
            "print(sorted(m for m in ('numpy', 'pymavlink', 'scipy', 'yaml') if m in sys.modules), rc)")
    out = subprocess.run([sys.executable, "-c", code, str(path)], cwd=ROOT, capture_output=True, text=True,
                         timeout=60)
    assert out.stdout.splitlines()[-1] == "[] 0", out.stdout + out.stderr


def test_run_loads_neither_scipy_nor_the_simulator() -> None:
    """`companion run`'s start-up (to ready for the first sample) pays only for what it runs: the
    dialect and pymavlink, not scipy, filterpy (the `paper` method's) or the simulator."""
    from tests.test_link import free_port

    code = ("import json, sys; from companion.cli import main; rc = main(sys.argv[1:]); "
            "print(json.dumps({'rc': rc, 'modules': sorted(sys.modules)}))")
    out = subprocess.run([sys.executable, "-c", code, "run", "--config", str(ROOT / "config" / "default.yaml"),
                          "--link", f"udpin:127.0.0.1:{free_port()}", "--duration", "0.2"],
                         cwd=ROOT, capture_output=True, text=True, timeout=60)
    probe = json.loads(out.stdout.splitlines()[-1])
    assert probe["rc"] == 0, out.stderr
    modules = probe["modules"]
    assert "companion.mavlink.dialect.companion" in modules and "companion.service.loop" in modules
    simulator = ("companion.sim.truth", "companion.sim.sensors", "companion.sim.run", "companion.sim.loopback")
    heavy = [m for m in modules if m.split(".")[0] in ("scipy", "filterpy") or m in simulator
             or m == "pymavlink.dialects.v10.all"]
    assert heavy == []


def test_config_key() -> None:
    assert parse_service({}).status_file is None
    assert parse_service({"status_file": "/run/c/status.json"}).status_file == "/run/c/status.json"
    with pytest.raises(ConfigError, match=r"service\.status_file: must be a file path"):
        parse_service({"status_file": " "})
    with pytest.raises(ConfigError, match=r"must differ from service\.state_file"):
        parse_service({"status_file": "/x.json", "state_file": "/x.json"})


_TRAFFIC_AFTER_WARM_UP = """
import json, sys
import numpy as np
from companion.config import default_config_path, load_config
from companion.ingest.build import warm_up
from companion.ingest.pipeline import IngestPipeline
from companion.mavlink import messages as mm
cfg = load_config(str(default_config_path()))
warm_up(cfg)
pipe = IngestPipeline(cfg)
rng = np.random.default_rng(1)
gyro = (0.01 + 1e-3 * rng.standard_normal((3000, 3))).tolist()
accel = (1e-2 * rng.standard_normal((1500, 60))).tolist()
before = set(sys.modules)
for k in range(3000):  # 3 s: gyro at 1 kHz, the array at 5 kHz in batches of 10, 1 ms in transit
    t_us = 1_000_000 + 1000 * k
    arrival_us = 5_000_000 + t_us + 1000
    pipe.route(mm.ImuSample(t_us, 1, 1, 0, tuple(gyro[k]), (0.0, 0.0, -9.80665)), arrival_us * 1e-6, arrival_us)
    if k % 2 == 0:
        pipe.route(mm.AccelArrayFlat(t_us, 200, 1, 2, 6, 10, accel[k // 2]), arrival_us * 1e-6, arrival_us)
    if k % 20 == 19:
        pipe.advance()
print(json.dumps({"phase": pipe.engine.phase.value, "imported": sorted(set(sys.modules) - before)}))
"""


def test_traffic_after_the_warm_up_imports_nothing() -> None:
    """What the ingest path first uses on live traffic (the clock maps, the alignment, the
    filter) is loaded by the warm-up: an import during the run is a stall of tens of ms in a
    tick (numpy's first median imports numpy.ma)."""
    out = subprocess.run([sys.executable, "-c", _TRAFFIC_AFTER_WARM_UP], cwd=ROOT, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    probe = json.loads(out.stdout.splitlines()[-1])
    assert probe == {"phase": "running", "imported": []}


def test_bad_packets_while_nothing_is_accepted_are_said_in_the_log() -> None:
    """A signed link hearing only unsigned or MAVLink 1 frames (or a wrong key) refuses every
    packet: the service stayed WAITING without a word.  Now the operator's log says so, at most
    every BAD_PACKETS_LOG_S; nothing goes back on the link (a refused sender gets no answer), and
    once input is accepted bad packets are only counted (SYS_STATUS errors_comm)."""
    from types import SimpleNamespace

    from companion.ingest.grid import GridCounters
    from companion.service.health import Health
    from companion.service.status import BAD_PACKETS_LOG_S, LoopStats, StatusReporter

    texts: list[str] = []
    log: list[str] = []
    link = SimpleNamespace(bad_packets=0)
    publisher = SimpleNamespace(link=link, statustext=lambda severity, text: texts.append(text),
                                sys_status=lambda **kwargs: None)
    pipe = SimpleNamespace(grid=SimpleNamespace(counters=GridCounters()),
                           router=SimpleNamespace(last_gyro_s=None, last_accel_s=None),
                           engine=SimpleNamespace(counters=SimpleNamespace(rejected_windows=0)))
    rep = StatusReporter(pipe, publisher, 0.5, 0.0, log=log.append)  # type: ignore[arg-type]
    rep.send(1.0, Health.WAITING, LoopStats())
    assert log == []
    link.bad_packets = 1500
    rep.send(2.0, Health.WAITING, LoopStats())
    assert len(log) == 1 and "1500 bad packets in 1 s and no input accepted" in log[0]
    link.bad_packets = 3000
    rep.send(3.0, Health.WAITING, LoopStats())  # within BAD_PACKETS_LOG_S: not again
    assert len(log) == 1
    link.bad_packets = 20000
    rep.send(2.0 + BAD_PACKETS_LOG_S, Health.WAITING, LoopStats())
    assert len(log) == 2 and "18500 bad packets in 10 s" in log[1]
    link.bad_packets = 21000
    rep.send(30.0, Health.RUNNING, LoopStats())
    assert len(log) == 2 and texts == []
