"""`companion bench`: replay speed, the filterpy per-sample baseline, memory, and the live loop.

Every figure is measured here, on this machine, when the command runs:

* replay: `companion replay --input FILE.npz --method ekf` on 600 s of 5 kHz data (3 M samples), as a
  separate process, timed from start to exit (imports and file reading included); the same with
  `--output` (every filter update kept and written), and on the misaligned layout
  (config/layouts/misaligned.yaml, the aggressive_misaligned scenario: ω̇ from the centred slope
  enters the model) with `--output`;
* start-up: the process's age when the first sample reaches the filter (`companion replay
  --input`, its `startup_s`) or when the service is ready for it (`companion run`, the
  `startup_s` of its statistics), the median of a few starts;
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
import yaml
from numpy.typing import NDArray

from companion.config import default_config_path, load_config, merged, read_yaml
from companion.estimator.ekf import EkfEstimator

Array = NDArray[np.float64]

# The layout of the acceptance's aggressive_misaligned scenario (sensing axes off their baselines).
MISALIGNED_LAYOUT = default_config_path().parent / "layouts" / "misaligned.yaml"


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
    from companion.estimator import kernels

    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(),
            "numpy": np.__version__, "platform": platform.platform(), "compiled_kernels": kernels.built()}


def write_replay_file(path: Path, duration_s: float, seed: int, repeat: int = 1, scenario: str = "paper") -> int:
    """Simulate a scenario (its own layout) and save it as a replay .npz (uncompressed); `repeat` tiles it."""
    import dataclasses

    from companion.sim.run import scenario_config, simulate_scenario
    from companion.sim.scenario import load_scenario

    sc = dataclasses.replace(load_scenario(scenario), duration_s=duration_s)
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


def replay_benchmark(path: Path, samples: int, config: Path | None = None,
                     output: Path | None = None, runs: int = 3) -> dict[str, Any]:
    """`companion replay --input` on `path` as a separate process, timed from start to exit; the
    run of median wall time of `runs` (this host's speed wanders by tens of per cent)."""
    config = config or default_config_path()
    shown = _shown_path(config)
    cmd = [sys.executable, "-m", "companion", "replay", "--input", str(path), "--config", str(config),
           "--method", "ekf", "--json", "--quiet"]
    if output is not None:
        cmd += ["--output", str(output)]
    timed = sorted((timed_process(cmd) for _ in range(runs)), key=lambda r: r[0])
    wall, cpu, rss, out = timed[len(timed) // 2]
    inner = json.loads(out)
    result = {"command": f"companion replay --input FILE.npz --config {shown} --method ekf --json"
                         + (" --output EST.npz" if output is not None else ""),
              "samples": samples, "wall_s": wall, "cpu_s": cpu, "samples_per_s": samples / wall,
              "realtime_factor": samples / 5000.0 / wall, "filter_wall_s": inner["wall_s"],
              "startup_s": inner.get("startup_s"),
              # The replay reports its own VmHWM: a forked child's ru_maxrss would include the
              # parent's memory at fork time.
              "peak_rss_mb": inner["peak_rss_mb"], "ru_maxrss_mb": rss,
              "runs": runs, "wall_s_min_max": [timed[0][0], timed[-1][0]]}
    if output is not None:
        with np.load(output) as est:
            result["output_updates"] = int(est["t_s"].shape[0])
        result["output_mb"] = output.stat().st_size / 1e6
        output.unlink()
    return result


def _shown_path(path: Path) -> str:
    """`path` relative to the repository when it lies in it (for the command shown)."""
    root = default_config_path().resolve().parents[1]
    try:
        return str(path.resolve().relative_to(root))
    except ValueError:
        return str(path)


def startup_benchmark(tmp: Path, starts: int = 5) -> dict[str, Any]:
    """Start-up to the first sample, the median (and range) over `starts` starts of each command.

    replay: `companion replay --input` on 3 s of data, its `startup_s` (process age when the first
    sample reaches the filter); run: `companion run --duration 0.2` on a UDP port nobody sends
    to, the `startup_s` of its statistics (process age when it is ready for the first sample:
    config read, link open, estimator built and warmed up).  Both at /proc's 10 ms resolution."""
    path = tmp / "startup.npz"
    write_replay_file(path, 3.0, seed=3)
    replay = [replay_benchmark(path, 0)["startup_s"] for _ in range(starts)]
    path.unlink()
    run = []
    for _ in range(starts):
        port = _free_udp_port()
        cmd = [sys.executable, "-m", "companion", "run", "--config", str(default_config_path()),
               "--link", f"udpin:127.0.0.1:{port}", "--duration", "0.2"]
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=60, check=False)
        if done.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed: {done.stderr.strip()}")
        run.append(json.loads(done.stderr.strip().splitlines()[-1])["startup_s"])

    def figures(values: list[Any]) -> dict[str, Any]:
        if any(v is None for v in values):
            return {"median_s": None, "min_s": None, "max_s": None, "starts": len(values)}
        return {"median_s": float(np.median(values)), "min_s": min(values), "max_s": max(values),
                "starts": len(values)}

    return {"replay": {"command": "companion replay --input FILE.npz (3 s) --config config/default.yaml "
                                  "--method ekf --json", **figures(replay)},
            "run": {"command": "companion run --config config/default.yaml --link udpin:127.0.0.1:PORT "
                               "--duration 0.2", **figures(run)}}


def _free_udp_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def load_average() -> list[float] | None:
    """1, 5 and 15 min load averages (os.getloadavg), None where unknown."""
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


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


def batched_in_process(path: Path, config: Path | None = None, *, numpy_forms: bool = False) -> dict[str, Any]:
    """The batched filter alone on the same file, in this process (no start-up, no reading); with
    `numpy_forms`, on the numpy forms of the compiled kernels (what runs where they are not built)."""
    import contextlib

    from companion.estimator import kernels
    from companion.estimator.startup import in_flight
    from companion.ingest.build import start_driver

    cfg = load_config(config or default_config_path())
    with np.load(path) as z:
        gyro, accel, q0 = z["gyro_rad_s"], z["accel_m_s2"], z["q0_nb"]
    with kernels.numpy_forms() if numpy_forms else contextlib.nullcontext():
        drv = start_driver(cfg, in_flight(q0))
        t0 = time.perf_counter()
        for i in range(0, gyro.shape[0], 50_000):
            drv.push(gyro[i:i + 50_000], accel[i:i + 50_000])
        wall = time.perf_counter() - t0
    return {"samples": int(gyro.shape[0]), "wall_s": wall, "per_sample_us": wall / gyro.shape[0] * 1e6,
            "kernels": "numpy forms" if numpy_forms or not kernels.built() else "compiled"}


def run_bench(*, quick: bool = False, live: bool = True, progress: bool = True) -> dict[str, Any]:
    result: dict[str, Any] = {"machine": machine(), "load_average_before": load_average()}
    with tempfile.TemporaryDirectory(prefix="companion-bench-") as tmp:
        duration = 60.0 if quick else 600.0
        path = Path(tmp) / "replay.npz"
        _say(progress, f"bench: simulating {duration:g} s of 5 kHz data …")
        n = write_replay_file(path, duration, seed=1)
        _say(progress, "bench: replay (separate process, start to exit) …")
        result["replay"] = replay_benchmark(path, n)
        _say(progress, "bench: replay with --output …")
        result["replay_output"] = replay_benchmark(path, n, output=Path(tmp) / "est.npz")
        _say(progress, "bench: batched filter in process …")
        batched = batched_in_process(path)
        result["batched_filter"] = batched
        _say(progress, "bench: batched filter in process, numpy forms of the kernels …")
        result["batched_filter_numpy"] = batched_in_process(path, numpy_forms=True)
        _say(progress, "bench: filterpy ExtendedKalmanFilter per sample …")
        base = filterpy_baseline(2000 if quick else 10_000)
        result["filterpy_baseline"] = base
        result["speedup_vs_filterpy"] = {
            "filter_only": base["per_sample_us"] / batched["per_sample_us"],
            "end_to_end": base["per_sample_us"] / (result["replay"]["wall_s"] / n * 1e6),
        }
        path.unlink()
        scenario = "aggressive_misaligned"
        duration_m = 60.0 if quick else 300.0  # the scenario's own length (acceptance)
        _say(progress, f"bench: simulating {duration_m:g} s of {scenario} …")
        mis_path = Path(tmp) / "misaligned.npz"
        n_m = write_replay_file(mis_path, duration_m, seed=1, scenario=scenario)
        _say(progress, "bench: replay, misaligned layout, with --output …")
        mis = replay_benchmark(mis_path, n_m, config=MISALIGNED_LAYOUT, output=Path(tmp) / "est.npz")
        result["replay_misaligned"] = {"scenario": scenario, **mis}
        result["batched_filter_misaligned"] = {
            form: batched_in_process(mis_path, MISALIGNED_LAYOUT, numpy_forms=form == "numpy")
            for form in ("compiled", "numpy")}
        # The same file with the optional states changed: what each costs.
        variants = {"replay_misaligned_self_calibration": (
                        "self-calibration on (priors 1 mrad, 0.1 %)",
                        {"filter": {"self_calibration": True},
                         "sensors": {"accel": {"misalignment_sigma_rad": 1e-3, "scale_factor_sigma": 1e-3}}}),
                    "replay_misaligned_no_gyro_errors": (
                        "gyro error states off", {"filter": {"gyro_error_states": False}})}
        for key, (what, overrides) in variants.items():
            _say(progress, f"bench: replay, misaligned layout, {what}, with --output …")
            cfg_path = Path(tmp) / f"{key}.yaml"
            cfg_path.write_text(yaml.safe_dump(merged(read_yaml(MISALIGNED_LAYOUT), overrides)), encoding="utf-8")
            run = replay_benchmark(mis_path, n_m, config=cfg_path, output=Path(tmp) / "est.npz")
            run["command"] = run["command"].replace(_shown_path(cfg_path), f"misaligned.yaml + {overrides}")
            result[key] = {"scenario": scenario, "what": what, **run}
        mis_path.unlink()
        hours = 0.1 if quick else 1.0
        _say(progress, f"bench: memory, replay of {hours:g} h at 5 kHz …")
        long_path = Path(tmp) / "long.npz"
        m = write_replay_file(long_path, 600.0 if not quick else 60.0, seed=2, repeat=6)
        mem = replay_benchmark(long_path, m, runs=1)
        result["memory"] = {"samples": m, "hours": m / 5000.0 / 3600.0, "peak_rss_mb": mem["peak_rss_mb"],
                            "wall_s": mem["wall_s"], "samples_per_s": mem["samples_per_s"],
                            "note": "600 s of simulated data tiled 6 times"}
        long_path.unlink()
        _say(progress, "bench: start-up to the first sample …")
        # The runs above wrote large files (the hour-long one 1.4 GB): their write-back would otherwise
        # share the cores with the starts measured next.
        os.sync()
        result["startup"] = startup_benchmark(Path(tmp))
    if live:
        from companion.live_bench import live_benchmark

        _say(progress, "bench: live loop over loopback UDP …")
        result["live"] = live_benchmark(20.0 if quick else 60.0)
    result["load_average_after"] = load_average()
    return result
