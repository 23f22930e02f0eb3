"""Where the time of `companion replay --input` goes outside the filter, in process.

    python tools/replay_cost.py --input FILE.npz [--config cfg.yaml] [--output] [--repeat 3]
    python tools/replay_cost.py --scenario aggressive_misaligned --duration 300 --output

Times (the best of `--repeat`, wall and CPU) of the parts a replay runs around the estimator on
the same file: reading the samples from the .npz, the finite check of each chunk, the centred
slope of the gyro (only where the layout lets ω̇ in), writing the estimate (`--output`), and the
whole `replay_npz` call (everything after the imports); what is left of the whole is the filter.
With `--scenario` the file is simulated first (its own layout, seed 1) into a temporary
directory; `--profile out.prof` also writes a cProfile of one whole replay.
"""

from __future__ import annotations

import argparse
import cProfile
import json
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

# isort: off
import companion  # noqa: F401  # before numpy: one BLAS thread, as the command line runs
# isort: on
import numpy as np

from companion.bench import write_replay_file
from companion.config import default_config_path
from companion.estimator.derivative import centred_slope
from companion.estimator.startup import in_flight
from companion.ingest.build import start_driver
from companion.replay.npz import _sample_chunks, replay_npz
from companion.replay.npzstream import NpzStream
from companion.replay.output import write_estimate
from companion.replay.summary import CHUNK_SAMPLES, all_windows, replay_config, run_chunks

ROOT = Path(__file__).resolve().parents[1]


def best(fn: Callable[[], Any], repeat: int) -> dict[str, float]:
    walls, cpus = [], []
    for _ in range(repeat):
        w0, c0 = time.perf_counter(), time.process_time()
        fn()
        walls.append(time.perf_counter() - w0)
        cpus.append(time.process_time() - c0)
    return {"wall_s": min(walls), "cpu_s": min(cpus)}


def measure(path: Path, config: Path, output: bool, repeat: int, profile: str | None) -> dict[str, Any]:
    cfg = replay_config(str(config), None)
    with NpzStream(path) as npz:
        n = npz.shape("t_s")[0]
        q0 = npz.read("q0_nb").reshape(4) if "q0_nb" in npz.members else None

    def read() -> None:
        with NpzStream(path) as npz:
            for _ in zip(npz.chunks("gyro_rad_s", CHUNK_SAMPLES), npz.chunks("accel_m_s2", CHUNK_SAMPLES),
                         strict=True):
                pass

    def read_checked() -> None:
        with NpzStream(path) as npz:
            for _ in _sample_chunks(npz, str(path), 0, None, n):
                pass

    with NpzStream(path) as npz:
        chunks = list(_sample_chunks(npz, str(path), 0, None, n))
    q_start = in_flight(q0 if q0 is not None else np.array([1.0, 0.0, 0.0, 0.0]))
    drv = start_driver(cfg, q_start)
    K = drv.lag_samples

    def slope() -> None:
        for g, _ in chunks:  # the driver's blocks: each push's new samples and K of history on each side
            centred_slope(np.concatenate((g[:K], g, g[-K:])), K, drv.dt_s)

    with tempfile.TemporaryDirectory(prefix="companion-cost-") as tmp:
        est = Path(tmp) / "est.npz"
        out = str(est) if output else None

        def whole() -> None:
            replay_npz(str(path), str(config), None, out, False, None)

        parts: dict[str, Any] = {"read_npz": best(read, repeat)}
        checked = best(read_checked, repeat)
        parts["finite_check"] = {k: max(0.0, checked[k] - parts["read_npz"][k]) for k in checked}
        parts["centred_slope"] = best(slope, repeat) if K else {"wall_s": 0.0, "cpu_s": 0.0}
        if output:
            win = all_windows(list(run_chunks(start_driver(cfg, q_start), iter(chunks))))
            parts["write_output"] = best(lambda: write_estimate(est, np.zeros(win.end_sample.shape[0]), win),
                                         repeat)
        total = best(whole, repeat)
        if profile:
            cProfile.runctx("whole()", globals(), {"whole": whole}, profile)
    outside = {k: sum(p[k] for p in parts.values()) for k in ("wall_s", "cpu_s")}
    parts["filter_and_rest"] = {k: max(0.0, total[k] - outside[k]) for k in total}
    return {"input": str(path), "config": str(config), "samples": n, "lag_samples": K, "output": output,
            "repeat": repeat, "whole_replay_npz": total, "parts": parts,
            "share_of_whole_wall": {k: p["wall_s"] / total["wall_s"] for k, p in parts.items()}}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--input", help=".npz with t_s, gyro_rad_s, accel_m_s2")
    src.add_argument("--scenario", help="simulate this scenario first (its own layout)")
    ap.add_argument("--duration", type=float, default=60.0, help="--scenario: seconds to simulate")
    ap.add_argument("--config", help="filter config (default: the scenario's layout, else config/default.yaml)")
    ap.add_argument("--output", action="store_true", help="write the estimate, as --output does")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--profile", help="write a cProfile of one whole replay here")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="companion-cost-") as tmp:
        if args.scenario:
            from companion.sim.scenario import load_scenario

            path = Path(tmp) / "data.npz"
            write_replay_file(path, args.duration, seed=1, scenario=args.scenario)
            config = Path(args.config or load_scenario(args.scenario).config_path or default_config_path())
        else:
            path = Path(args.input)
            config = Path(args.config) if args.config else default_config_path()
        result = measure(path, config, args.output, args.repeat, args.profile)
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
