"""The live-loop benchmark: `companion run` fed by `companion sim` over loopback UDP.

Both run as real processes.  The service's CPU time is sampled from /proc while the simulator
plays, and the CPU fraction is taken over the steady middle of the run (after the first 10 s,
before the last 5 s), so start-up and the simulator's data generation do not count.  The run is
made three times, one after the other: the speed of the host (a virtual machine) moves by more
between minutes than most changes to the loop do, so one run's figure says little on its own.

A further run of the service records its traffic (``link.tlog``), which is then played through the
same loop in this process (``companion.loop_cost``), once back to back and once sleeping between ticks as the
live loop does, with no simulator, no sockets and nothing else running: what the loop's own work
costs, and what the same work costs when every tick starts from a sleep.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import yaml

from companion.config import default_config_path, merged, read_yaml
from companion.loop_cost import measure as loop_cost
from companion.wake_cost import measure as wake_cost

CLOCK_TICKS = 100.0  # USER_HZ on Linux: /proc/<pid>/stat times are in 1/100 s
# Seconds of the recording played through the loop in process (after its first 10 s: start-up).
_IN_PROCESS_S = 30.0


def free_udp_port() -> int:
    """A loopback UDP port nobody holds right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _cpu_s(pid: int) -> float:
    """utime + stime of a process, s."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLOCK_TICKS


def _split(stats: dict[str, Any]) -> str:
    by = stats.get("cpu_s_by_stage")
    total = stats.get("cpu_s")
    if not by or not total:
        return "not reported"
    return " / ".join(f"{100 * by[k] / total:.0f} %" for k in ("receive", "estimator", "outputs", "rest"))


def _play(config: Path, duration_s: float, tmp: Path, name: str
          ) -> tuple[list[tuple[float, float]], dict[str, Any], dict[str, Any]]:
    """`companion run --config config` fed by `companion sim` for `duration_s`: the service's
    (monotonic time, CPU s) samples, its final statistics and the simulator's score."""
    port = free_udp_port()
    stats_path = tmp / f"{name}-stats.json"
    score_path = tmp / f"{name}-score.json"
    service = subprocess.Popen(
        [sys.executable, "-m", "companion.cli", "run", "--config", str(config), "--link",
         f"udpin:127.0.0.1:{port}", "--stats", str(stats_path)],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    samples: list[tuple[float, float]] = []
    try:
        sim = subprocess.Popen(
            [sys.executable, "-m", "companion.cli", "sim", "--scenario", "paper", "--link",
             f"udpout:127.0.0.1:{port}", "--duration", str(duration_s), "--score", str(score_path)],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        while sim.poll() is None:
            samples.append((time.monotonic(), _cpu_s(service.pid)))
            time.sleep(0.5)
        if sim.returncode != 0:
            assert sim.stderr is not None
            raise RuntimeError(f"companion sim failed: {sim.stderr.read().strip()}")
    finally:
        service.terminate()
        service.wait(timeout=10)
    return samples, json.loads(stats_path.read_text()), json.loads(score_path.read_text())


def _wake(w: dict[str, Any]) -> str:
    text = f"×{w['compute']['ratio']:.2f} / ×{w['memory']['ratio']:.2f}"
    huge = w.get("memory_huge_pages")
    if huge is None:
        return text + " (no huge pages here)"
    return (text + f" ({w['memory']['after_sleep_us'] * 1e-3:.2f} → {huge['after_sleep_us'] * 1e-3:.2f} ms "
            "a call)")


def _steady_cpu(samples: list[tuple[float, float]], duration_s: float) -> float:
    """The service's CPU fraction over the steady part of a run: from 10 s after the simulator
    started playing to 5 s before it stopped (``_play``'s samples)."""
    t_end = samples[-1][0]
    play_start = t_end - duration_s
    window = [(t, c) for t, c in samples if play_start + 10.0 <= t <= t_end - 5.0]
    (t0, c0), (t1, c1) = window[0], window[-1]
    return (c1 - c0) / (t1 - t0)


def live_benchmark(duration_s: float = 60.0, config: Path | None = None, runs: int = 3) -> dict[str, Any]:
    """The service (`config`, default config/default.yaml) fed by the simulator for `duration_s`,
    `runs` times (the host's speed moves between runs: the figures are the median run's, with the
    spread); then a further, recorded run, played through the loop in process both ways."""
    config = config or default_config_path()
    measured: list[tuple[float, dict[str, Any], dict[str, Any]]] = []
    with tempfile.TemporaryDirectory(prefix="companion-live-") as tmp_dir:
        tmp = Path(tmp_dir)
        for k in range(max(1, runs)):
            samples, stats, score = _play(config, duration_s, tmp, f"live{k}")
            measured.append((_steady_cpu(samples, duration_s), stats, score))
        # The recording is a run of its own: a service writing a tlog takes the per-datagram
        # receive path (the tlog gets every datagram), so the measured runs above write none.
        skip_s = min(10.0, duration_s / 3)
        seconds = min(_IN_PROCESS_S, max(1.0, duration_s - skip_s))
        tlog_path = tmp / "run.tlog"
        recording = tmp / "recording.yaml"  # the config, recording the run
        recording.write_text(yaml.safe_dump(merged(read_yaml(config), {"link": {"tlog": str(tlog_path)}})),
                             encoding="utf-8")
        _play(recording, skip_s + seconds + 2.0, tmp, "recorded")
        in_process = {mode: loop_cost(str(tlog_path), str(config), real_sleep=mode == "sleeping", seconds=seconds,
                                      skip_s=skip_s)
                      for mode in ("back_to_back", "sleeping")}
    # What a sleep between ticks costs the work after it on this machine, by kind of work.
    wake = wake_cost(sleep_s=0.019, calls=150)
    by_cpu = sorted(measured, key=lambda m: m[0])
    cpu_fraction, stats, score = by_cpu[(len(by_cpu) - 1) // 2]  # the median run (the lower of two)
    cpus = [m[0] for m in measured]
    p99s = [m[2]["latency_ms"]["all"]["p99"] for m in measured]
    ticks = sum(m[1]["ticks"] for m in measured)
    overruns = sum(m[1]["overruns"] for m in measured)
    dropped = sum(m[1]["samples_dropped"] for m in measured)
    n_runs = len(measured)
    of_runs = ("one run" if n_runs == 1 else f"the median of {n_runs} runs" if n_runs % 2
               else f"the lower middle of {n_runs} runs")
    lat = score["latency_ms"]["all"]
    rates = score["output_rate_hz"]
    rows = [
        {"figure": f"service CPU, fraction of one core (steady state; {of_runs}, and their range)",
         "target": "≤ 10 %",
         "measured": f"{100 * cpu_fraction:.1f} % [{100 * min(cpus):.1f}–{100 * max(cpus):.1f} %]"},
        {"figure": "service CPU over its whole life (incl. start-up, idle before and after)", "target": "",
         "measured": f"{100 * stats['cpu_fraction']:.1f} %"},
        {"figure": "of the service's CPU (its own per-thread count, whole life): receiving (reads, decoding, "
                   "routing, clock models) / estimator (grid, filter) / outputs (health, publishing) / rest",
         "target": "", "measured": _split(stats)},
        {"figure": f"the same loop on {in_process['back_to_back']['recorded_s']:.0f} s of a second run's recorded "
                   "traffic, in one process with nothing else running (`companion.loop_cost`): back to back / "
                   "sleeping between ticks as live (the same ticks, windows and outputs)",
         "target": "", "measured": (f"{100 * in_process['back_to_back']['cpu_fraction']:.1f} % / "
                                    f"{100 * in_process['sleeping']['cpu_fraction']:.1f} %")},
        {"figure": "this machine: CPU of the same Python work after a 19 ms sleep against back to back "
                   "(`python -m companion.wake_cost`): arithmetic in the caches / reads across 32 MiB "
                   "(and that after-sleep CPU in 4 KiB pages → 2 MiB pages)",
         "target": "", "measured": _wake(wake)},
        {"figure": "latency p50 / p99 / max (output arrival − send time of its newest sample; the median run's, "
                   "and the p99 of every run)",
         "target": "p99 ≤ 5 ms", "measured": (f"{lat['p50']:.2f} / {lat['p99']:.2f} / {lat['max']:.2f} ms "
                                             f"(p99 {', '.join(f'{p:.2f}' for p in p99s)} ms)")},
        {"figure": "tick overruns (all runs)", "target": "≤ 0.1 %",
         "measured": f"{overruns} of {ticks} ({100 * overruns / max(1, ticks):.3f} %)"},
        {"figure": "samples dropped (all runs)", "target": "0", "measured": str(dropped)},
        {"figure": "output rates (Hz)", "target": "50 ± 5 %",
         "measured": ", ".join(f"{k} {v:.2f}" for k, v in rates.items() if v is not None)},
    ]
    shown = "config/default.yaml" if config == default_config_path() else str(config)
    return {
        "description": (f"`companion run --config {shown}` and `companion sim --scenario paper "
                        f"--duration {duration_s:g}` (gyro 1 kHz HIGHRES_IMU, array 5 kHz in ACCEL_ARRAY "
                        f"batches of 10) on loopback UDP, both on this machine's 2 cores; {n_runs} runs "
                        "one after the other, the figures the median run's (by its CPU) unless said."),
        "rows": rows, "cpu_fraction_steady": cpu_fraction, "cpu_fraction_steady_runs": cpus,
        "latency_p99_ms_runs": p99s, "stats": stats, "in_process": in_process, "wake": wake,
        "latency_ms": score["latency_ms"], "output_rate_hz": rates,
    }
