"""`companion bench`: replay speed, the filterpy per-sample baseline, memory, and the live loop.

Every figure is measured here, on this machine, when the command runs:

* replay: `companion replay --input FILE.npz --method ekf` on 600 s of 5 kHz data (3 M samples), as a
  separate process, timed from start to exit (imports and file reading included);
* baseline: the per-sample EKF (``estimator.reference``: filterpy's Joseph-form predict/update
  every sample, the same 15-state model), timed on a short slice (its per-sample cost is
  extrapolated, which the output says);
* memory: the same replay on 1 h of 5 kHz data (18 M samples), peak RSS of that process;
* live: `companion run` fed by `companion sim` over loopback UDP (gyro 1 kHz, array 5 kHz).
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.config import default_config_path, load_config
from companion.estimator.ekf import EkfEstimator

Array = NDArray[np.float64]


def _say(progress: bool, text: str) -> None:
    if progress:
        print(text, file=sys.stderr, flush=True)


def machine() -> dict[str, Any]:
    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(),
            "numpy": np.__version__, "platform": platform.platform()}


def write_replay_file(path: Path, duration_s: float, seed: int, repeat: int = 1) -> int:
    """Simulate the paper scenario and save it as a replay .npz (uncompressed); `repeat` tiles it."""
    import dataclasses

    from companion.sim.run import scenario_config, simulate_scenario
    from companion.sim.scenario import load_scenario

    sc = dataclasses.replace(load_scenario("paper"), duration_s=duration_s)
    run = simulate_scenario(sc, scenario_config(sc, None, "ekf"), seed)
    gyro = np.tile(run.meas.gyro_rad_s, (repeat, 1))
    accel = np.tile(run.meas.accel_m_s2, (repeat, 1))
    n = gyro.shape[0]
    t = np.arange(n) / sc.sample_rate_hz
    np.savez(path, t_s=t, gyro_rad_s=gyro, accel_m_s2=accel, q0_nb=run.truth.q_nb[0])
    return int(n)


def timed_process(args: list[str]) -> tuple[float, float, float, str]:
    """Run a command; return (wall s, user+sys CPU s, peak RSS MB, stdout)."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stderr is not None
    out = proc.stdout.read()
    err = proc.stderr.read()
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(args)} failed: {err.strip()}")
    # ru_maxrss is in KiB on Linux.
    return wall, usage.ru_utime + usage.ru_stime, usage.ru_maxrss / 1024.0, out


def replay_benchmark(path: Path, samples: int) -> dict[str, Any]:
    cmd = [sys.executable, "-m", "companion.cli", "replay", "--input", str(path), "--config",
           str(default_config_path()), "--method", "ekf", "--json", "--quiet"]
    wall, cpu, rss, out = timed_process(cmd)
    inner = json.loads(out)
    return {"command": "companion replay --input FILE.npz --config config/default.yaml --method ekf --json",
            "samples": samples, "wall_s": wall, "cpu_s": cpu, "samples_per_s": samples / wall,
            "realtime_factor": samples / 5000.0 / wall, "filter_wall_s": inner["wall_s"],
            # The replay reports its own VmHWM: a forked child's ru_maxrss would include the
            # parent's memory at fork time.
            "peak_rss_mb": inner["peak_rss_mb"], "ru_maxrss_mb": rss}


def filterpy_baseline(samples: int, seed: int = 1) -> dict[str, Any]:
    """The per-sample EKF (``estimator.reference``: filterpy's Joseph-form predict/update every
    sample, same model as `ekf`) on the first `samples` samples of the paper scenario."""
    import dataclasses

    from companion.estimator import reference
    from companion.ingest.build import build_driver
    from companion.sim.run import scenario_config, simulate_scenario
    from companion.sim.scenario import load_scenario

    sc = dataclasses.replace(load_scenario("paper"), duration_s=samples / 5000.0 + 0.1)
    cfg = scenario_config(sc, None, "ekf")
    run = simulate_scenario(sc, cfg, seed)
    est = build_driver(cfg, run.truth.q_nb[0]).estimator
    assert isinstance(est, EkfEstimator)
    g, a = cfg.sensors.gyro, cfg.sensors.accel
    gyro, accel = run.meas.gyro_rad_s[:samples], run.meas.accel_m_s2[:samples]
    t0 = time.perf_counter()
    reference.run_per_sample(
        est.model, est.state, gyro, accel, None, sample_rate_hz=cfg.filter.sample_rate_hz,
        gyro_density=g.noise_density_rad_s_rthz, gyro_markov_sigma=g.markov_sigma_rad_s, gyro_tau_s=g.markov_tau_s,
        accel_density=a.noise_density_m_s2_rthz, accel_markov_sigma=a.markov_sigma_m_s2, accel_tau_s=a.markov_tau_s)
    wall = time.perf_counter() - t0
    return {"samples": samples, "wall_s": wall, "per_sample_us": wall / samples * 1e6,
            "note": f"timed on {samples} samples; per-sample cost extrapolated to the full replay"}


def batched_in_process(path: Path) -> dict[str, Any]:
    """The batched filter alone on the same file, in this process (no start-up, no reading)."""
    from companion.estimator.startup import in_flight
    from companion.ingest.build import start_driver

    cfg = load_config(default_config_path())
    with np.load(path) as z:
        gyro, accel, q0 = z["gyro_rad_s"], z["accel_m_s2"], z["q0_nb"]
    drv = start_driver(cfg, in_flight(q0))
    t0 = time.perf_counter()
    for i in range(0, gyro.shape[0], 50_000):
        drv.push(gyro[i:i + 50_000], accel[i:i + 50_000])
    wall = time.perf_counter() - t0
    return {"samples": int(gyro.shape[0]), "wall_s": wall, "per_sample_us": wall / gyro.shape[0] * 1e6}


def run_bench(*, quick: bool = False, live: bool = True, progress: bool = True) -> dict[str, Any]:
    result: dict[str, Any] = {"machine": machine()}
    with tempfile.TemporaryDirectory(prefix="companion-bench-") as tmp:
        duration = 60.0 if quick else 600.0
        path = Path(tmp) / "replay.npz"
        _say(progress, f"bench: simulating {duration:g} s of 5 kHz data …")
        n = write_replay_file(path, duration, seed=1)
        _say(progress, "bench: replay (separate process, start to exit) …")
        result["replay"] = replay_benchmark(path, n)
        _say(progress, "bench: batched filter in process …")
        batched = batched_in_process(path)
        result["batched_filter"] = batched
        _say(progress, "bench: filterpy ExtendedKalmanFilter per sample …")
        base = filterpy_baseline(2000 if quick else 10_000)
        result["filterpy_baseline"] = base
        result["speedup_vs_filterpy"] = {
            "filter_only": base["per_sample_us"] / batched["per_sample_us"],
            "end_to_end": base["per_sample_us"] / (result["replay"]["wall_s"] / n * 1e6),
        }
        path.unlink()
        hours = 0.1 if quick else 1.0
        _say(progress, f"bench: memory, replay of {hours:g} h at 5 kHz …")
        long_path = Path(tmp) / "long.npz"
        m = write_replay_file(long_path, 600.0 if not quick else 60.0, seed=2, repeat=6)
        mem = replay_benchmark(long_path, m)
        result["memory"] = {"samples": m, "hours": m / 5000.0 / 3600.0, "peak_rss_mb": mem["peak_rss_mb"],
                            "wall_s": mem["wall_s"], "samples_per_s": mem["samples_per_s"],
                            "note": "600 s of simulated data tiled 6 times"}
    if live:
        from companion.live_bench import live_benchmark

        _say(progress, "bench: live loop over loopback UDP …")
        result["live"] = live_benchmark(20.0 if quick else 60.0)
    return result
