"""tools/sitl_check.py end to end against `companion sim` standing in for SITL.

Topology (all loopback UDP): `companion sim` (flight controller: HIGHRES_IMU, ATTITUDE,
SIM_STATE, parameters; no accelerometer board) → sitl_check (forwards both ways, plays the board
from SIM_STATE, holds then forwards ODOMETRY) → `companion run`.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from tests.test_service_live import ROOT, Proc, companion, free_udp_ports, start_service, write_config


def test_sitl_check_runs_end_to_end_against_the_simulator(tmp_path: Path) -> None:
    cfg = write_config(tmp_path / "companion.yaml")
    sitl_port, comp_port = free_udp_ports(2)
    service = start_service(cfg, f"udpin:127.0.0.1:{comp_port}")
    check = Proc([sys.executable, str(ROOT / "tools" / "sitl_check.py"), "--sitl", f"udpin:127.0.0.1:{sitl_port}",
                  "--companion", f"udpout:127.0.0.1:{comp_port}", "--config", str(cfg), "--settle-s", "3",
                  "--phase-s", "3", "--json"])
    try:
        sim = subprocess.run(companion("sim", "--scenario", "paper", "--link", f"udpout:127.0.0.1:{sitl_port}",
                                       "--duration", "12", "--sim-state-rate", "200", "--no-accel-board", "--json"),
                             cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert sim.returncode == 0, sim.stderr
        assert check.popen.wait(60) == 0, check.stderr
    finally:
        check.kill()
        service.stop()
    result = json.loads("\n".join(check.stdout))
    # Every parameter of the guide set and read back from the flight controller.
    assert result["params"] and all(p["ok"] for p in result["params"].values())
    c = result["counts"]
    assert c["sim_state"] > 0.9 * 200 * 9  # SIM_STATE at 200 Hz through the phases
    assert c["accel_batches"] > 0.9 * 500 * 9  # the board at 5 kHz in batches of 10
    # ODOMETRY held back in the first measuring phase, passed on in the second.
    assert c["odometry_held"] > 50 and c["odometry_forwarded"] > 50
    for phase in ("heading_error_without_odometry", "heading_error_with_odometry"):
        s = result[phase]
        assert s["n"] >= 2 and abs(s["max_abs_deg"]) < 1.0  # the simulator's ATTITUDE is the truth
    score = json.loads(sim.stdout)
    assert score["companion"]["final_health"] == 0  # running on the board we played
    assert score["sent"]["SIM_STATE"] > 0 and "ACCEL_ARRAY" not in score["sent"]
