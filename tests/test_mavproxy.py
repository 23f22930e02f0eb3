"""Through a real MAVLink router: MAVProxy between the simulator and the companion.

MAVProxy parses with its ardupilotmega dialect, which does not know ACCEL_ARRAY (53100) or
GYRO_DRIFT_ESTIMATE (53101).  It does not need to: pymavlink turns an unknown MAVLink 2 message
into a ``MAVLink_unknown`` that keeps the raw packet, and MAVProxy forwards ``get_msgbuf()``, so
both custom messages pass unchanged in both directions (no --dialect, no wrapper).

Two topologies (all loopback UDP):

1. the usual deployment, the flight controller (simulator) as MAVProxy's master and the
   companion on one of its outputs, MAVProxy non-interactive::

       companion sim --udpout:A--> mavproxy --master udpin:A --out udpout:B --> companion run --link udpin:B

2. the companion as MAVProxy's master (vehicle 1, component 191), so that MAVProxy's own
   ``param`` commands, typed on its stdin, go to it (interactive mode reads a pipe as well as a
   terminal; --non-interactive does not read stdin at all); the simulator sits on an output::

       companion sim --udpout:C--> mavproxy --out udpin:C --master udpout:B --> companion run --link udpin:B

   ``param show CMP_*`` lists our parameters and ``param set CMP_OUT_HZ 25`` changes the output
   rate, which the simulator then measures.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from companion.service.params import PARAMS
from tests.test_service_live import DEFAULT_CONFIG, ROOT, Proc, companion, free_udp_ports, start_service

MAVPROXY = Path(sys.executable).parent / "mavproxy.py"
SIM_S = 14.0

pytestmark = pytest.mark.skipif(not MAVPROXY.exists() and shutil.which("mavproxy.py") is None,
                                reason="MAVProxy not installed")


def _send(proc: Proc, line: str) -> None:
    assert proc.popen.stdin is not None
    proc.popen.stdin.write(line + "\n")
    proc.popen.stdin.flush()


def test_mavproxy_routes_our_messages_between_flight_controller_and_companion(tmp_path: Path) -> None:
    a, b = free_udp_ports(2)
    exe = str(MAVPROXY) if MAVPROXY.exists() else str(shutil.which("mavproxy.py"))
    service = start_service(DEFAULT_CONFIG, f"udpin:127.0.0.1:{b}", "--stats", str(tmp_path / "stats.json"))
    router = Proc([exe, f"--master=udpin:127.0.0.1:{a}", f"--out=udpout:127.0.0.1:{b}", "--non-interactive",
                   "--no-state", "--default-modules=link"], cwd=tmp_path)
    try:
        assert router.wait_for("Waiting for heartbeat", 30.0, "stdout"), router.stdout
        done = subprocess.run(companion("sim", "--scenario", "paper", "--duration", "6", "--link",
                                        f"udpout:127.0.0.1:{a}", "--score", str(tmp_path / "score.json")),
                              cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stderr
    finally:
        router.stop(timeout_s=10)
        src, _ = service.stop()
    assert src == 0
    score = json.loads((tmp_path / "score.json").read_text())
    stats = json.loads((tmp_path / "stats.json").read_text())
    assert any("Detected vehicle 1:1" in line for line in router.stdout)
    assert stats["accel_samples"] == score["sent"]["accel_samples"]  # every ACCEL_ARRAY got through
    assert stats["samples_dropped"] == 0
    assert score["received"]["GYRO_DRIFT_ESTIMATE"] > 30 and score["companion"]["final_health"] == 0
    assert score["output_rate_hz"]["ATTITUDE_QUATERNION"] == pytest.approx(50.0, rel=0.05)


def test_mavproxy_lists_and_sets_our_params(tmp_path: Path) -> None:
    b, c = free_udp_ports(2)
    exe = str(MAVPROXY) if MAVPROXY.exists() else str(shutil.which("mavproxy.py"))
    service = start_service(DEFAULT_CONFIG, f"udpin:127.0.0.1:{b}", "--stats", str(tmp_path / "stats.json"))
    router = Proc([exe, f"--master=udpout:127.0.0.1:{b}", f"--out=udpin:127.0.0.1:{c}", "--target-system=1",
                   "--target-component=191", "--no-state", "--nowait", "--default-modules=link,param"],
                  cwd=tmp_path, stdin=True)
    sim: Proc | None = None
    try:
        # MAVProxy finds vehicle 1:191 from its heartbeat and fetches the parameter list itself.
        assert router.wait_for("Detected vehicle 1:191", 30.0, "stdout"), router.stdout
        assert router.wait_for(f"Received {len(PARAMS)} parameters", 30.0, "stdout"), router.stdout
        score_path = tmp_path / "score.json"
        sim = Proc(companion("sim", "--scenario", "paper", "--duration", str(SIM_S), "--link",
                             f"udpout:127.0.0.1:{c}", "--score", str(score_path), "--json"))
        time.sleep(5.0)  # let the simulator play: the companion aligns after 2 s
        _send(router, "param show CMP_*")
        assert router.wait_for("CMP_OUT_HZ       50.0", 10.0, "stdout"), router.stdout
        assert router.wait_for("CMP_METHOD       0.0", 1.0, "stdout")
        _send(router, "param set CMP_OUT_HZ 25")
        time.sleep(1.0)
        _send(router, "param show CMP_OUT_HZ")
        assert router.wait_for("CMP_OUT_HZ       25.0", 10.0, "stdout"), router.stdout
        rc = sim.popen.wait(timeout=SIM_S + 60)
        sim.stop()
        assert rc == 0, sim.stderr
        score = json.loads(score_path.read_text())
    finally:
        if sim is not None:
            sim.kill()
        if router.popen.stdin is not None and router.popen.poll() is None:
            router.popen.stdin.close()  # end of input: MAVProxy exits
        router.stop(timeout_s=10)
        src, _ = service.stop()
    assert src == 0
    # GYRO_DRIFT_ESTIMATE (53101) came back through MAVProxy, healthy: so ACCEL_ARRAY (53100) went in.
    assert score["received"]["GYRO_DRIFT_ESTIMATE"] > 50
    assert score["companion"]["final_health"] == 0
    assert any("RUNNING" in text for _, text in score["companion"]["statustext"])
    stats = json.loads((tmp_path / "stats.json").read_text())
    assert stats["accel_samples"] == score["sent"]["accel_samples"]  # nothing lost in the router
    assert stats["samples_dropped"] == 0
    # The parameter set through MAVProxy took effect: the attitude rate dropped to 25 Hz.
    assert score["output_rate_hz_last_5s"]["ATTITUDE_QUATERNION"] == pytest.approx(25.0, rel=0.05)
    assert score["attitude_error_deg"]["final"]["angle"] < 1.0
