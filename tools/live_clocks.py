"""The two-clocks figures of the live path: `companion run` fed by `companion sim` over loopback UDP.

For each scenario (default: the board 2 s ahead of the flight controller, +150 ppm, stamps
jittered ±40 µs and truncated to the µs; the same with a board reboot 60 s in; the same with a
3 ms transport delay on the array) it runs the service and the simulator as real processes and
prints: the final attitude error (and `companion replay --scenario` on the same scenario and seed,
the offline reference of the live path), the output rate, alignments, STATUSTEXT count, the array clock's
offset and drift against the flight controller's (estimated by the service vs the simulator's
truth), the residual delay estimate and what was compensated, the longest gap of the outputs.

    python tools/live_clocks.py [--duration 120] [--scenario NAME ...] [--json]
"""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ("paper_clocks", "paper_clocks_reboot", "paper_clocks_delay", "aggressive_misaligned_clocks")


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def live_run(scenario: str, duration_s: float, seed: int, config: Path, *sim_args: str) -> dict[str, Any]:
    """One service + simulator run; the simulator's score, the service's statistics, figures."""
    with tempfile.TemporaryDirectory(prefix="companion-clocks-") as tmp:
        stats_path = Path(tmp) / "stats.json"
        port = _free_port()
        service = subprocess.Popen(
            [sys.executable, "-m", "companion.cli", "run", "--config", str(config), "--link",
             f"udpin:127.0.0.1:{port}", "--stats", str(stats_path)],
            cwd=ROOT, stderr=subprocess.PIPE, text=True)
        try:
            assert service.stderr is not None
            for line in service.stderr:
                if "running on" in line:
                    break
            # Keep reading what the service says, so a long or chatty run never blocks on a full pipe.
            threading.Thread(target=service.stderr.read, daemon=True).start()
            sim = subprocess.run(
                [sys.executable, "-m", "companion.cli", "sim", "--scenario", scenario, "--link",
                 f"udpout:127.0.0.1:{port}", "--duration", str(duration_s), "--seed", str(seed), "--json",
                 *sim_args],
                cwd=ROOT, capture_output=True, text=True, timeout=duration_s + 120)
            if sim.returncode != 0:
                raise RuntimeError(f"companion sim failed: {sim.stderr.strip()}")
            score: dict[str, Any] = json.loads(sim.stdout)
        finally:
            service.terminate()
            service.wait(timeout=30)
        stats: dict[str, Any] = json.loads(stats_path.read_text())
    return {"score": score, "stats": stats, "figures": figures(score, stats)}


def scenario_config(scenario: str, default: Path) -> Path:
    """The scenario's own filter config (its layout) when it names one, else `default`."""
    from companion.sim.scenario import load_scenario

    path = load_scenario(scenario).config_path
    return default if path is None else path


def replay_final_deg(scenario: str, duration_s: float, seed: int) -> float:
    """`companion replay --scenario` on the same scenario and seed: its final attitude error."""
    done = subprocess.run(
        [sys.executable, "-m", "companion.cli", "replay", "--scenario", scenario, "--seed", str(seed),
         "--duration", str(duration_s), "--json", "--quiet"], cwd=ROOT, capture_output=True, text=True, timeout=600)
    if done.returncode != 0:
        raise RuntimeError(f"companion replay failed: {done.stderr.strip()}")
    return float(json.loads(done.stdout)["attitude_error_deg"]["final"]["angle"])


def figures(score: dict[str, Any], stats: dict[str, Any]) -> dict[str, Any]:
    truth = score["clocks"]
    clocks = stats.get("clocks") or {}
    delay = stats.get("delay") or {}
    out: dict[str, Any] = {
        "final_attitude_deg": score["attitude_error_deg"]["final"]["angle"],
        "raw_heading_deg": score["heading_error_deg"]["raw_final"],
        "attitude_rate_hz": score["output_rate_hz"].get("ATTITUDE_QUATERNION"),
        "max_attitude_gap_s": score.get("max_attitude_gap_s"),
        "alignments": stats["alignments"], "restarts": stats["restarts"], "bridges": stats["bridges"],
        "statustext": len(score["companion"]["statustext"]),
        "samples_dropped": stats["samples_dropped"], "final_health": score["companion"]["final_health"],
        "max_tick_ms": stats["max_tick_ms"], "max_tick_running_ms": stats.get("max_tick_running_ms"),
        "max_tick_running_at_s": stats.get("max_tick_running_at_s"),
        "delay_estimate_ms": delay.get("delay_estimate_ms"), "delay_compensated_ms": delay.get("delay_compensated_ms"),
        "array_reboots": clocks.get("array_reboots"),
    }
    at, est = clocks.get("at_fc_us"), clocks.get("array_offset_at_ms")
    # The clock offset's truth (no reboot, no transport delay: with one, what the time base should
    # hold is the clock offset plus the delay, which is the delay figure's business).
    if at is not None and est is not None and truth["array"]["reboot_s"] is None and not truth["array"]["delay_ms"]:
        true_ms = (truth["array_offset_us_at_fc0"] + truth["array_drift_ppm"] * 1e-6 * at) * 1e-3
        out["offset_error_ms"] = round(est - true_ms, 4)
    if clocks.get("array_drift_ppm") is not None:
        out["drift_error_ppm"] = round(clocks["array_drift_ppm"] - truth["array_drift_ppm"], 3)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", action="append", help=f"default: {', '.join(SCENARIOS)}")
    ap.add_argument("--duration", type=float, default=120.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--config", default=str(ROOT / "config" / "default.yaml"))
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--readme", action="store_true", help="write the table into README.md (live-clocks markers)")
    ap.add_argument("--from-json", help="render the figures of an earlier --json run instead of running")
    args = ap.parse_args()
    results: dict[str, dict[str, Any]] = {}
    if args.from_json:
        results = json.loads(Path(args.from_json).read_text())
        for sc, f in results.items():
            if "delay" in sc:  # see figures(): no clock-offset truth with a transport delay
                f["offset_error_ms"] = None
    for sc in [] if args.from_json else (args.scenario or SCENARIOS):
        t0 = time.perf_counter()
        r = live_run(sc, args.duration, args.seed, scenario_config(sc, Path(args.config)))
        f = r["figures"]
        f["replay_final_deg"] = round(replay_final_deg(sc, args.duration, args.seed), 4)
        f["live_vs_replay_pct"] = round(100.0 * (f["final_attitude_deg"] / f["replay_final_deg"] - 1.0), 1)
        results[sc] = f
        print(f"{sc}: {r['figures']} ({time.perf_counter() - t0:.0f} s)", file=sys.stderr, flush=True)
    if args.json:
        print(json.dumps(results))
        return 0
    table = _table(results, args.duration, args.seed)
    print(table)
    if args.readme:
        readme = ROOT / "README.md"
        text = readme.read_text(encoding="utf-8")
        start, end = "<!-- live-clocks:start -->", "<!-- live-clocks:end -->"
        a, b = text.index(start) + len(start), text.index(end)
        readme.write_text(text[:a] + "\n" + table + "\n" + text[b:], encoding="utf-8")
    return 0


_COLUMNS = (("final_attitude_deg", "final attitude error (deg)"),
            ("replay_final_deg", "`replay --scenario` (deg)"), ("live_vs_replay_pct", "live vs replay (%)"),
            ("raw_heading_deg", "raw gyro heading (deg)"),
            ("attitude_rate_hz", "outputs (Hz)"), ("alignments", "alignments"), ("statustext", "STATUSTEXT"),
            ("offset_error_ms", "offset error (ms)"), ("drift_error_ppm", "drift error (ppm)"),
            ("delay_compensated_ms", "delay compensated (ms)"), ("max_attitude_gap_s", "longest output gap (s)"),
            ("samples_dropped", "samples dropped"), ("max_tick_ms", "longest tick (ms)"),
            ("max_tick_running_ms", "longest tick after start-up (ms)"),
            ("final_health", "final health"))


def _table(results: dict[str, dict[str, Any]], duration_s: float, seed: int) -> str:
    lines = ["| scenario | " + " | ".join(h for _, h in _COLUMNS) + " |", "|---|" + "---:|" * len(_COLUMNS)]
    for sc, f in results.items():
        cells = ("—" if f.get(k) is None else str(f.get(k)) for k, _ in _COLUMNS)
        lines.append(f"| `{sc}` | " + " | ".join(cells) + " |")
    lines.append("")
    lines.append(f"{duration_s:g} s, seed {seed} (`python tools/live_clocks.py --readme`). The offset error is the "
                 "estimated array-minus-FC clock at the last sample against the simulator's truth (not defined "
                 "across a reboot or with a transport delay, whose figure is the delay compensated: 3 ms in "
                 "truth); the reboot's dropped samples are its 0.5 s of silence; final health 0 = ok.")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
