"""`companion layout` against the `ekf`'s own replays: predicted final attitude σ vs errors.

    python tools/layout_check.py [--seeds 1,2,3,4,5] [--duration 600] [--readme]

For each seed of the paper scenario, the `ekf` replay (`companion replay --scenario paper
--seed N`) gives the final attitude error; `companion layout --profile paper --seed N` (the same
trajectory) predicts its 1σ (√trace of the attitude covariance, the rms of the error angle).
Over the seeds the errors' rms should match the predictions' rms.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from pathlib import Path

import numpy as np

from companion.analysis.layout_cli import analyse, profile_motion
from companion.replay.scenario import replay_scenario
from companion.sim.run import scenario_config
from companion.sim.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))
from reproduce_paper import splice  # noqa: E402


def check(seeds: list[int], duration_s: float) -> tuple[list[tuple[int, float, float]], float]:
    sc = dataclasses.replace(load_scenario("paper"), duration_s=duration_s)
    cfg = scenario_config(sc, None, "ekf")
    rows = []
    for seed in seeds:
        summary = replay_scenario(sc, cfg, seed).summary
        err = float(summary["attitude_error_deg"]["final"]["angle"])
        pred, _ = analyse(cfg, profile_motion(sc.profile, duration_s, seed), what_if=False)
        rows.append((seed, err, float(pred["final_attitude_sigma_deg"])))
        print(f"seed {seed}: error {err:.2f} deg, predicted σ {rows[-1][2]:.2f} deg", file=sys.stderr, flush=True)
    rms_err = math.sqrt(float(np.mean([r[1] ** 2 for r in rows])))
    rms_pred = math.sqrt(float(np.mean([r[2] ** 2 for r in rows])))
    return rows, rms_err / rms_pred


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    ap.add_argument("--seeds", default="1,2,3,4,5")
    ap.add_argument("--duration", type=float, default=600.0)
    ap.add_argument("--readme", action="store_true", help="write the table into README.md (layout-check)")
    args = ap.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    t0 = time.perf_counter()
    rows, ratio = check(seeds, args.duration)
    lines = [f"Paper scenario, {args.duration:.0f} s (`python tools/layout_check.py --duration {args.duration:.0f}`, "
             f"{time.perf_counter() - t0:.0f} s):", "",
             "| seed | `ekf` replay final attitude error (deg) | `companion layout` predicted σ (deg) |",
             "|---:|---:|---:|"]
    lines += [f"| {seed} | {err:.2f} | {pred:.2f} |" for seed, err, pred in rows]
    rms_e = math.sqrt(float(np.mean([r[1] ** 2 for r in rows])))
    rms_p = math.sqrt(float(np.mean([r[2] ** 2 for r in rows])))
    lines += [f"| rms | {rms_e:.2f} | {rms_p:.2f} |", "", f"rms error / rms predicted σ = {ratio:.2f}"]
    text = "\n".join(lines) + "\n"
    print(text, end="")
    if args.readme:
        splice(ROOT / "README.md", "layout-check", text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
