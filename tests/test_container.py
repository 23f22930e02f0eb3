"""The image built from the Dockerfile and run with podman, against `companion sim` over UDP.

Where podman is installed (``make container-test`` installs it): a Debian base with python3 is
made with mmdebstrap (no registry is needed; the tar and the image are kept between runs in
``$COMPANION_CONTAINER_CACHE``, default ~/.cache/companion-container), the wheelhouse with
tools/wheelhouse.sh, the image with ``podman build --format docker --network none --from BASE``
(``--format docker``: the OCI image format has no HEALTHCHECK, podman drops it otherwise), then
the container runs with ``--network host`` against the simulator on a free port.  The tests
check what the simulator received from the container, that ``podman healthcheck run`` follows
the service's own health (healthy while waiting and running, unhealthy once the inputs stop),
and that ``podman stop`` ends it cleanly with its statistics.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from tests.conftest import ROOT
from tests.test_service_live import free_udp_ports

PODMAN = shutil.which("podman")
BASE = "localhost/debian-python:bookworm"
IMAGE = "localhost/companion:test"
SIM_DURATION_S = 10.0

# `make container-test` sets COMPANION_REQUIRE_PODMAN=1: there a missing engine fails instead of skipping.
REQUIRED = os.environ.get("COMPANION_REQUIRE_PODMAN") == "1"
pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(PODMAN is None and not REQUIRED,
                       reason="podman is not installed (`make container-test` installs it)"),
]


def cache_dir() -> Path:
    path = Path(os.environ.get("COMPANION_CONTAINER_CACHE", Path.home() / ".cache" / "companion-container"))
    path.mkdir(parents=True, exist_ok=True)
    return path


def podman_env() -> dict[str, str]:
    env = dict(os.environ)
    env.setdefault("CONTAINERS_CONF", str(ROOT / "tools" / "podman" / "containers.conf"))
    return env


def podman(*args: str, timeout_s: float = 120.0, check: bool = True) -> subprocess.CompletedProcess[str]:
    assert PODMAN is not None, "podman is not installed"
    # runc where it is installed: crun fails on these hosts' hybrid cgroup layout.
    runtime = ["--runtime", "runc"] if shutil.which("runc") else []
    out = subprocess.run([PODMAN, *runtime, *args], capture_output=True, text=True, timeout=timeout_s,
                         env=podman_env())
    if check and out.returncode != 0:
        raise AssertionError(f"podman {' '.join(args)}: exit {out.returncode}\n{out.stdout}\n{out.stderr}")
    return out


def ensure_base(times: dict[str, float]) -> None:
    """The Debian base image with python3 and its venv module, made once and kept."""
    if podman("image", "exists", BASE, check=False).returncode == 0:
        return
    tar = cache_dir() / "debian-python-bookworm.tar"
    if not tar.exists():
        if shutil.which("mmdebstrap") is None:
            why = f"no {BASE} image and no mmdebstrap to make it (`make container-test` installs it)"
            (pytest.fail if REQUIRED else pytest.skip)(why)
        t0 = time.monotonic()
        partial = tar.with_name(f".{tar.stem}.partial.tar")  # mmdebstrap picks the format from the suffix
        subprocess.run(["mmdebstrap", "--quiet", "--variant=apt", "--include=python3,python3-venv,ca-certificates",
                        "bookworm", str(partial)], check=True, capture_output=True, timeout=900)
        partial.rename(tar)
        times["base_mmdebstrap_s"] = time.monotonic() - t0
    t0 = time.monotonic()
    podman("import", str(tar), BASE, timeout_s=300)
    times["base_import_s"] = time.monotonic() - t0


@dataclass
class Run:
    times: dict[str, float] = field(default_factory=dict)
    waiting_check: subprocess.CompletedProcess[str] | None = None
    running_check: subprocess.CompletedProcess[str] | None = None
    running_status: dict[str, Any] = field(default_factory=dict)
    stale_check: subprocess.CompletedProcess[str] | None = None
    health_log: list[dict[str, Any]] = field(default_factory=list)
    score: dict[str, Any] = field(default_factory=dict)
    uid: str = ""
    volume_listing: str = ""
    exit_code: int | None = None
    logs: str = ""


def _wait(what: str, timeout_s: float, probe: Any) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = probe()
        if value:
            return value
        time.sleep(0.25)
    raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Run]:
    r = Run()
    tmp = tmp_path_factory.mktemp("container")
    t0 = time.monotonic()
    ensure_base(r.times)
    wheels = subprocess.run(["bash", str(ROOT / "tools" / "wheelhouse.sh")], cwd=ROOT, capture_output=True,
                            text=True, timeout=600, env={**os.environ, "PYTHON": sys.executable})
    assert wheels.returncode == 0, wheels.stderr
    r.times["wheelhouse_s"] = time.monotonic() - t0 - sum(r.times.values())
    previous = podman("image", "inspect", "--format", "{{.Id}}", IMAGE, check=False).stdout.strip()
    t1 = time.monotonic()
    podman("build", "--format", "docker", "--network", "none", "--from", BASE, "-t", IMAGE, str(ROOT),
           timeout_s=900)
    r.times["build_s"] = time.monotonic() - t1
    if previous and podman("image", "inspect", "--format", "{{.Id}}", IMAGE).stdout.strip() != previous:
        podman("rmi", previous, check=False)  # the last run's image, untagged now (~700 MB)
    name = f"companion-test-{os.getpid()}"
    (port,) = free_udp_ports()
    t2 = time.monotonic()
    podman("run", "-d", "--name", name, "--network", "host", IMAGE,
           "run", "--config", "/etc/companion/default.yaml", "--link", f"udpin:127.0.0.1:{port}")
    try:
        _wait("the service to start", 60,
              lambda: "running on" in podman("logs", name, check=False).stderr)
        r.times["start_s"] = time.monotonic() - t2
        r.waiting_check = _wait("a healthy check while waiting for input", 20, lambda: (
            c if (c := podman("healthcheck", "run", name, check=False)).returncode == 0 else None))

        def status() -> dict[str, Any]:
            out = podman("exec", name, "cat", "/var/lib/companion/status.json", check=False)
            doc: dict[str, Any] = json.loads(out.stdout) if out.returncode == 0 and out.stdout else {}
            return doc

        score_path = tmp / "score.json"
        sim = subprocess.Popen([sys.executable, "-m", "companion.cli", "sim", "--scenario", "paper",
                                "--link", f"udpout:127.0.0.1:{port}", "--duration", str(SIM_DURATION_S),
                                "--score", str(score_path)], cwd=ROOT, stdout=subprocess.DEVNULL,
                               stderr=subprocess.PIPE, text=True)
        try:
            r.running_status = _wait("the service to report running", 60,
                                     lambda: s if (s := status()).get("health") == "running" else None)
            r.running_check = podman("healthcheck", "run", name, check=False)
            _, sim_err = sim.communicate(timeout=120)
        finally:
            if sim.poll() is None:
                sim.kill()
                sim.wait()
        assert sim.returncode == 0, sim_err
        r.score = json.loads(score_path.read_text())
        # The inputs have stopped: the service degrades (then fails), and the check follows it.
        r.stale_check = _wait("an unhealthy check after the inputs stopped", 30, lambda: (
            c if (c := podman("healthcheck", "run", name, check=False)).returncode != 0 else None))
        inspect = json.loads(podman("inspect", name).stdout)[0]
        r.health_log = list(inspect["State"].get("Health", inspect["State"].get("Healthcheck", {})).get("Log") or [])
        r.uid = podman("exec", name, "id", "-u").stdout.strip()
        r.volume_listing = podman("exec", name, "ls", "-ln", "/var/lib/companion").stdout
        t3 = time.monotonic()
        podman("stop", "--time", "10", name, timeout_s=60)
        r.times["stop_s"] = time.monotonic() - t3
        r.exit_code = int(podman("inspect", "--format", "{{.State.ExitCode}}", name).stdout.strip())
        r.logs = podman("logs", name).stderr
    finally:
        podman("rm", "--force", "--volumes", name, check=False)
    r.times["total_s"] = time.monotonic() - t0
    print("container test times:", json.dumps({k: round(v, 1) for k, v in r.times.items()}))
    yield r


def test_the_container_publishes_to_the_simulator(run: Run) -> None:
    rates = run.score["output_rate_hz"]
    assert rates["GYRO_DRIFT_ESTIMATE"] == pytest.approx(10.0, rel=0.1)
    assert rates["HEARTBEAT"] == pytest.approx(1.0, rel=0.2)
    for name in ("ATTITUDE_QUATERNION", "ATTITUDE", "HIGHRES_IMU"):
        assert rates[name] == pytest.approx(50.0, rel=0.1), name
    assert run.score["companion"]["final_health"] == 0  # ok while the simulator was playing
    assert run.score["companion_method"] == "ekf"
    assert run.score["bias_error_deg_s"]["final_norm"] < 0.2


def test_healthcheck_follows_the_service_health(run: Run) -> None:
    assert run.waiting_check is not None and run.waiting_check.returncode == 0
    assert run.running_status["health"] == "running" and run.running_status["pid"] == 1
    assert run.running_check is not None
    assert run.running_check.returncode == 0, run.running_check.stdout
    assert run.stale_check is not None and run.stale_check.returncode == 1
    outputs = [entry.get("Output", "") for entry in run.health_log]
    assert any(o.startswith("healthy: running (") for o in outputs), outputs
    assert any(o.startswith(("unhealthy: degraded", "unhealthy: failed")) for o in outputs), outputs


def test_runs_as_the_numeric_user_and_writes_into_the_volume(run: Run) -> None:
    assert run.uid == "10001"
    files = {line.split()[-1]: line.split()[2] for line in run.volume_listing.splitlines()[1:]}
    for name in ("status.json", "state.json", "companion.tlog"):
        assert files.get(name) == "10001", run.volume_listing


def test_stop_ends_it_cleanly_with_its_statistics(run: Run) -> None:
    assert run.exit_code == 0, run.logs
    stats = json.loads([line for line in run.logs.splitlines() if line.startswith('{"event": "stats"')][-1])
    # what it received of what the simulator sent (UDP on a loaded 2-core host may drop a few)
    assert 0.95 * run.score["sent"]["HIGHRES_IMU"] <= stats["gyro_samples"] <= run.score["sent"]["HIGHRES_IMU"]
    assert run.times["stop_s"] < 5.0
