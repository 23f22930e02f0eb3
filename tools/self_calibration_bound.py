"""How much the array's residual calibration uncertainty costs: the filter's own final attitude σ
against the self-calibration prior, on an exactly known array.

    python tools/self_calibration_bound.py [--scenarios fixed_wing,fixed_wing_cruise,aggressive_misaligned]
                                           [--priors 0,1e-5,1e-4,1e-3] [--seed 1] [--duration 300]
                                           [--readme]

For each prior σ (the same for the axis tilt, rad, and the scale error) the scenario is flown
with `filter.self_calibration` on and that prior (0: off); printed are the filter's final
attitude 1σ (√trace, deg) and its largest gyro-bias 1σ.  With a consistent filter (the NEES
tests) these are what the data and the priors allow.  --readme writes the table into README.md
between the `selfcal-bound` markers.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

from companion.replay.scenario import replay_scenario
from companion.sim.run import scenario_config, simulate_scenario
from companion.sim.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))
from reproduce_paper import splice  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", default="fixed_wing,fixed_wing_cruise,aggressive_misaligned")
    ap.add_argument("--priors", default="0,1e-5,1e-4,1e-3")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--duration", type=float, default=300.0)
    ap.add_argument("--readme", action="store_true")
    args = ap.parse_args()
    rows = [f"`python tools/self_calibration_bound.py` (seed {args.seed}, {args.duration:g} s, the array exactly "
            "as configured; prior = the axis-tilt σ in rad and the scale σ, 0 = self-calibration off):", "",
            "| scenario | prior | the filter's final attitude 1σ (deg) | its largest bias 1σ (rad/s) | "
            "final attitude error (deg) |", "|---|---:|---:|---:|---:|"]
    for name in args.scenarios.split(","):
        sc = dataclasses.replace(load_scenario(name), duration_s=args.duration)
        base = scenario_config(sc, None, "ekf")
        run = simulate_scenario(sc, base, args.seed)
        for prior in (float(p) for p in args.priors.split(",")):
            accel = dataclasses.replace(base.sensors.accel, misalignment_sigma_rad=prior, scale_factor_sigma=prior)
            cfg = dataclasses.replace(base, sensors=dataclasses.replace(base.sensors, accel=accel),
                                      filter=dataclasses.replace(base.filter, self_calibration=prior > 0))
            rep = replay_scenario(sc, cfg, args.seed, run=run)
            s = rep.summary
            row = {"scenario": name, "prior": prior, "final_angle_deg": s["attitude_error_deg"]["final"]["angle"],
                   "final_attitude_std_deg": s["final_attitude_std_deg"],
                   "bias_std_max_rad_s": float(np.max(rep.windows.gyro_bias_std_rad_s[-1]))}
            print(json.dumps(row), flush=True)
            rows.append(f"| `{name}` | {prior:g} | {row['final_attitude_std_deg']:.2f} | "
                        f"{row['bias_std_max_rad_s']:.2e} | {row['final_angle_deg']:.2f} |")
            print(f"{name:24s} prior {prior:8.0e}: attitude σ {row['final_attitude_std_deg']:.2f} deg, "
                  f"bias σ ≤ {row['bias_std_max_rad_s']:.2e} rad/s, error {row['final_angle_deg']:.2f} deg",
                  file=sys.stderr, flush=True)
    if args.readme:
        splice(ROOT / "README.md", "selfcal-bound", "\n".join(rows) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
