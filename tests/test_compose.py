"""docker-compose.yml: its shape, and its two command lines run for real against the simulator.

No compose engine is needed: the MAVProxy and companion command lines are taken from the file
and run as processes on loopback UDP, the simulator playing the autopilot (``AUTOPILOT``) and a
socket playing the ground station, with the file's fixed ports replaced by free ones.  (The
image itself is built and run in tests/test_container.py.)
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import dockerfile
import pytest
import yaml

from companion.mavlink.link import open_link
from tests.conftest import ROOT
from tests.test_service_live import DEFAULT_CONFIG, Proc, companion, free_udp_ports, start_service

COMPOSE = ROOT / "docker-compose.yml"
MAVPROXY = Path(sys.executable).parent / "mavproxy.py"
COMPANION_PORT, GCS_PORT = 14550, 14551


def services() -> dict[str, Any]:
    doc: dict[str, Any] = yaml.safe_load(COMPOSE.read_text())
    return dict(doc["services"])


def test_compose_shape_matches_the_image() -> None:
    svc = services()
    assert set(svc) == {"mavproxy", "companion"}
    comp, router = svc["companion"], svc["mavproxy"]
    assert comp["build"] == "." and comp["network_mode"] == router["network_mode"] == "host"
    cmds = {c.cmd: c for c in dockerfile.parse_file(str(ROOT / "Dockerfile"))}
    volume = cmds["VOLUME"].value[0]
    assert [v.split(":", 1)[1] for v in comp["volumes"]] == [volume]
    assert tuple(comp["command"]) == cmds["CMD"].value  # the image's own default, spelled out
    image_cfg = yaml.safe_load((ROOT / "config" / "container.yaml").read_text())
    assert image_cfg["link"]["url"] == f"udpin:0.0.0.0:{COMPANION_PORT}"
    outs = [a.split("=", 1)[1] for a in router["command"] if a.startswith("--out=")]
    assert outs == [f"udpout:127.0.0.1:{COMPANION_PORT}", f"udpout:127.0.0.1:{GCS_PORT}"]
    # the router's image pins the MAVProxy the tests run
    pinned = re.search(r'"MAVProxy==([\d.]+)"', router["build"]["dockerfile_inline"])
    assert pinned is not None
    from importlib.metadata import version

    assert version("MAVProxy") == pinned.group(1)


class Listener:
    """The ground station: counts what arrives on a UDP port, in the background."""

    def __init__(self, port: int) -> None:
        self.link = open_link(f"udpin:127.0.0.1:{port}", baud=0, system_id=255, component_id=190)
        self.counts: Counter[str] = Counter()
        self._stop = False
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop:
            if self.link.wait_readable(0.1):
                for msg in self.link.recv_all(1000):
                    self.counts[msg.get_type()] += 1

    def close(self) -> None:
        self._stop = True
        self._thread.join(timeout=5)
        self.link.close()


@pytest.mark.skipif(not MAVPROXY.exists() and shutil.which("mavproxy.py") is None, reason="MAVProxy not installed")
def test_compose_command_lines_route_between_autopilot_companion_and_ground_station(tmp_path: Path) -> None:
    autopilot, comp_port, gcs_port = free_udp_ports(3)
    exe = str(MAVPROXY) if MAVPROXY.exists() else str(shutil.which("mavproxy.py"))
    args = [a.replace("${AUTOPILOT:-tcp:127.0.0.1:5760}", f"udpin:127.0.0.1:{autopilot}")
            .replace(f":{COMPANION_PORT}", f":{comp_port}").replace(f":{GCS_PORT}", f":{gcs_port}")
            for a in services()["mavproxy"]["command"]]
    assert args[0] == "mavproxy.py" and "${" not in " ".join(args)
    gcs = Listener(gcs_port)
    # The image runs config/container.yaml: the same service, its files in the volume instead.
    service = start_service(DEFAULT_CONFIG, f"udpin:127.0.0.1:{comp_port}")
    router = Proc([exe, *args[1:]], cwd=tmp_path)
    try:
        assert router.wait_for("Waiting for heartbeat", 30.0, "stdout"), router.stdout
        done = subprocess.run(companion("sim", "--scenario", "paper", "--duration", "4", "--link",
                                        f"udpout:127.0.0.1:{autopilot}", "--score", str(tmp_path / "score.json")),
                              cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stderr
        time.sleep(0.3)
    finally:
        router.stop(timeout_s=10)
        rc, _ = service.stop()
        gcs.close()
    assert rc == 0
    score = json.loads((tmp_path / "score.json").read_text())
    # the autopilot got the companion's outputs back through the router, and the companion
    # aligned and ran (so the accelerometer array reached it through the router too) ...
    assert score["received"]["GYRO_DRIFT_ESTIMATE"] > 20
    assert any(text.startswith("CMP: RUNNING") for _, text in score["companion"]["statustext"])
    # ... and the ground station the autopilot's traffic, but not the companion's: MAVProxy does
    # not relay between its outputs (what the file's comment says)
    assert gcs.counts["HIGHRES_IMU"] > 1000 and gcs.counts["ACCEL_ARRAY"] > 500, gcs.counts
    assert gcs.counts["GYRO_DRIFT_ESTIMATE"] == 0 and gcs.counts["ATTITUDE_QUATERNION"] == 0, gcs.counts
