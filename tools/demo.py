"""`make demo`: the companion and its loopback simulator, end to end, for about a minute.

Starts ``companion run`` listening on a free loopback UDP port and ``companion sim --scenario
paper --duration 60`` sending to it (the companion answers to the address the simulator's
packets come from), waits for the simulator, stops the service with SIGTERM and prints what the
simulator measured: heading error of the raw gyro against the compensated attitude, final
attitude and bias errors, output rate, latency and dropped samples.

    .venv/bin/python tools/demo.py [--duration 60] [--scenario paper] [--seed 1]
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from companion.live_bench import free_udp_port

ROOT = Path(__file__).resolve().parents[1]
STOP_TIMEOUT_S = 1.0  # the service must exit this soon after SIGTERM


def _companion(*args: str) -> list[str]:
    return [sys.executable, "-m", "companion.cli", *args]


def _wait_running(proc: subprocess.Popen[str], timeout_s: float) -> None:
    """Read the service's stderr until its start line (it prints one when the link is open)."""
    assert proc.stderr is not None
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        if not line:
            raise SystemExit(f"demo: the service exited with status {proc.wait()}")
        if "running on" in line:
            return
    raise SystemExit("demo: the service did not start")


def _f(value: Any, digits: int = 2) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def table(score: dict[str, Any], stats: dict[str, Any], stop_s: float) -> str:
    head = score.get("heading_error_deg") or {}
    att = score.get("attitude_error_deg") or {}
    bias = score.get("bias_error_deg_s") or {}
    lat = score["latency_ms"]["all"]
    rates = score["output_rate_hz"]
    comp = score["companion"]
    rows = [
        ("heading error, raw gyro (deg)", _f(head.get("raw_final"))),
        ("heading error, compensated (deg)", _f(head.get("compensated_final"))),
        ("final attitude error (deg)", _f((att.get("final") or {}).get("angle"))),
        ("max attitude error (deg)", _f(att.get("max_angle"))),
        ("final bias error |b - b_true| (deg/s)", _f(bias.get("final_norm"), 4)),
        ("output rate ATTITUDE_QUATERNION (Hz)", _f(rates.get("ATTITUDE_QUATERNION"))),
        ("output rate GYRO_DRIFT_ESTIMATE (Hz)", _f(rates.get("GYRO_DRIFT_ESTIMATE"))),
        ("latency p50 / p99 (ms)", f"{_f(lat['p50'])} / {_f(lat['p99'])}"),
        ("samples dropped (companion)", str(comp.get("samples_dropped"))),
        ("service CPU, whole run (% of a core)", _f(100 * stats["cpu_fraction"], 1) if stats else "n/a"),
        ("tick overruns", f"{stats.get('overruns')} of {stats.get('ticks')}" if stats else "n/a"),
        ("service stop after SIGTERM (s)", _f(stop_s, 3)),
    ]
    width = max(len(name) for name, _ in rows)
    lines = [f"{score['scenario']} profile, {score['duration_s']:g} s, gyro {score['gyro_rate_hz']:g} Hz, "
             f"array {score['accel_rate_hz']:g} Hz in batches of {score['accel_batch']}, "
             f"method {score.get('companion_method')}", ""]
    lines += [f"  {name:<{width}}  {value}" for name, value in rows]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--scenario", default="paper")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args(argv)
    port = free_udp_port()
    with tempfile.TemporaryDirectory(prefix="companion-demo-") as tmp:
        stats_path = Path(tmp) / "stats.json"
        score_path = Path(tmp) / "score.json"
        service = subprocess.Popen(
            _companion("run", "--config", str(ROOT / "config" / "default.yaml"), "--link",
                       f"udpin:127.0.0.1:{port}", "--stats", str(stats_path)),
            cwd=ROOT, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
        stop_s = float("nan")
        try:
            _wait_running(service, 60.0)
            print(f"demo: companion listening on udpin:127.0.0.1:{port}; playing {args.scenario} for "
                  f"{args.duration:g} s ...", file=sys.stderr, flush=True)
            sim = subprocess.run(
                _companion("sim", "--scenario", args.scenario, "--duration", str(args.duration), "--seed",
                           str(args.seed), "--link", f"udpout:127.0.0.1:{port}", "--score", str(score_path),
                           "--json"),
                cwd=ROOT, stdout=subprocess.DEVNULL, text=True)
        finally:
            t0 = time.monotonic()
            service.send_signal(signal.SIGTERM)
            try:
                status = service.wait(timeout=10)
            except subprocess.TimeoutExpired:
                service.kill()
                status = service.wait()
            stop_s = time.monotonic() - t0
        if sim.returncode != 0:
            print(f"demo: companion sim failed (status {sim.returncode})", file=sys.stderr)
            return 1
        score = json.loads(score_path.read_text())
        stats = json.loads(stats_path.read_text()) if stats_path.exists() else {}
    print(table(score, stats, stop_s))
    if status != 0 or stop_s > STOP_TIMEOUT_S:
        print(f"demo: the service exited with status {status} after {stop_s:.2f} s "
              f"(expected 0 within {STOP_TIMEOUT_S:g} s)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
