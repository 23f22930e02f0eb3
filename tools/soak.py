"""Soak: memory growth and lost samples over a long replay and a long live run.

Two parts, each a real process whose resident memory (VmRSS, /proc/<pid>/status) is sampled
every second (0.2 s for the replay):

* replay: ``companion replay --input FILE.npz`` over HOURS of 5 kHz data (600 s of the paper
  scenario simulated once and tiled; the replay reads the file in chunks), reporting the samples
  filtered against those in the file;
* live: ``companion run`` fed by ``companion sim --scenario paper`` over loopback UDP for MINUTES,
  reporting the service's own count of dropped, late and duplicate samples and the samples the
  simulator sent against those the service took in.

RSS growth is the last sample minus the first one taken after the warm-up (the first 10 % of the
run, at least 5 s): start-up allocations (imports, the first numpy buffers) are not growth.

    python tools/soak.py [--hours 1] [--minutes 10] [--skip-replay] [--skip-live] [--json]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from companion.bench import write_replay_file  # noqa: E402
from companion.config import default_config_path  # noqa: E402
from companion.live_bench import free_udp_port  # noqa: E402

_TILE_S = 600.0  # simulated once, tiled to the replay's length
_SAMPLE_RATE_HZ = 5000.0
_WARMUP_FRACTION = 0.1
_MIN_WARMUP_S = 5.0


def rss_mb(pid: int) -> float | None:
    """Resident memory of a process (MB), None once it has gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0  # kB
    except (OSError, ValueError):
        return None
    return None


class RssSampler:
    """(seconds since start, RSS MB) of one process, sampled by `poll`."""

    def __init__(self, pid: int) -> None:
        self.pid = pid
        self.t0 = time.monotonic()
        self.samples: list[tuple[float, float]] = []

    def poll(self) -> None:
        m = rss_mb(self.pid)
        if m is not None:
            self.samples.append((time.monotonic() - self.t0, m))

    def figures(self, run_s: float, start_s: float = 0.0) -> dict[str, Any]:
        """Growth after the warm-up of a run that started `start_s` after sampling began."""
        warm = start_s + max(_MIN_WARMUP_S, _WARMUP_FRACTION * run_s)
        after = [m for t, m in self.samples if t >= warm]
        if len(after) < 2:
            return {"rss_samples": len(self.samples), "rss_growth_mb": None}
        return {"rss_samples": len(self.samples), "rss_after_warmup_mb": round(after[0], 2),
                "rss_end_mb": round(after[-1], 2), "rss_peak_mb": round(max(m for _, m in self.samples), 2),
                "rss_growth_mb": round(after[-1] - after[0], 2),
                "rss_max_growth_mb": round(max(after) - after[0], 2)}


def soak_replay(hours: float, tmp: Path) -> dict[str, Any]:
    path = tmp / "soak.npz"
    tile = min(_TILE_S, hours * 3600.0)
    n = write_replay_file(path, tile, seed=3, repeat=max(1, round(hours * 3600.0 / tile)))
    cmd = [sys.executable, "-m", "companion.cli", "replay", "--input", str(path), "--config",
           str(default_config_path()), "--method", "ekf", "--json", "--quiet"]
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    sampler = RssSampler(proc.pid)
    while proc.poll() is None:
        sampler.poll()
        time.sleep(0.2)  # the replay of an hour takes tens of seconds
    out, err = proc.communicate()
    wall = time.monotonic() - t0
    path.unlink()
    if proc.returncode != 0:
        raise RuntimeError(f"replay failed: {err.strip()}")
    summary = json.loads(out)
    filtered = int(summary["samples"])
    skipped = n - filtered  # the alignment's samples before the filter starts
    return {"command": " ".join(["companion", *cmd[3:]]).replace(str(path), "SOAK.npz"),
            "hours": n / _SAMPLE_RATE_HZ / 3600.0, "samples_in_file": n, "samples_filtered": filtered,
            "samples_before_filter_start": skipped, "wall_s": round(wall, 1),
            "peak_rss_mb_reported": summary.get("peak_rss_mb"), **sampler.figures(wall)}


def soak_live(minutes: float, tmp: Path) -> dict[str, Any]:
    duration = minutes * 60.0
    port = free_udp_port()
    stats_path, score_path = tmp / "stats.json", tmp / "score.json"
    service = subprocess.Popen(
        [sys.executable, "-m", "companion.cli", "run", "--config", str(default_config_path()), "--link",
         f"udpin:127.0.0.1:{port}", "--stats", str(stats_path)],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    sampler = RssSampler(service.pid)
    try:
        assert service.stderr is not None
        for line in service.stderr:
            if "running on" in line:
                break
        sim = subprocess.Popen(
            [sys.executable, "-m", "companion.cli", "sim", "--scenario", "paper", "--link",
             f"udpout:127.0.0.1:{port}", "--duration", str(duration), "--score", str(score_path)],
            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        while sim.poll() is None:
            sampler.poll()
            time.sleep(1.0)
        if sim.returncode != 0:
            assert sim.stderr is not None
            raise RuntimeError(f"companion sim failed: {sim.stderr.read().strip()}")
    finally:
        service.terminate()
        service.wait(timeout=30)
    stats = json.loads(stats_path.read_text())
    score = json.loads(score_path.read_text())
    # The simulator generates its data before it plays: its playing time is its last `duration` s.
    end = sampler.samples[-1][0] if sampler.samples else 0.0
    figures = sampler.figures(duration, start_s=max(0.0, end - duration))
    return {"command": f"companion run --config config/default.yaml + companion sim --scenario paper "
                       f"--duration {duration:g} (udp loopback)",
            "minutes": minutes, "samples_dropped": stats["samples_dropped"], "late": stats["late"],
            "duplicates": stats["duplicates"], "accel_samples_sent": score["sent"]["accel_samples"],
            "accel_samples_in": stats["accel_samples"], "gyro_sent": score["sent"]["HIGHRES_IMU"],
            "gyro_in": stats["gyro_samples"], "final_health": score["companion"]["final_health"],
            "final_attitude_error_deg": score["attitude_error_deg"]["final"]["angle"],
            "output_rate_hz": score["output_rate_hz"], **figures}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--hours", type=float, default=1.0, help="replay length (h of 5 kHz data)")
    p.add_argument("--minutes", type=float, default=10.0, help="live run length (min)")
    p.add_argument("--skip-replay", action="store_true")
    p.add_argument("--skip-live", action="store_true")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    result: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="companion-soak-") as tmp:
        if not args.skip_replay:
            result["replay"] = soak_replay(args.hours, Path(tmp))
        if not args.skip_live:
            result["live"] = soak_live(args.minutes, Path(tmp))
    if args.json:
        print(json.dumps(result))
    else:
        for part, figures in result.items():
            print(f"{part}:")
            for k, v in figures.items():
                print(f"  {k}: {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
