"""Measure the estimation acceptance figures and write them into the README.

    python tools/acceptance.py [--seeds 1,2,3,4,5]

Runs `companion.replay` on the scenarios in config/scenarios/ (medians over the seeds) and writes
docs/acceptance.md, spliced into README.md between the `acceptance` markers.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from companion.replay.scenario import replay_scenario, series
from companion.sim.run import scenario_config
from companion.sim.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))
from reproduce_paper import splice  # noqa: E402

CASES = (
    # scenario, what it shows
    ("aggressive_misaligned", "sensing axes 1–2 deg off their baselines, reference point off the pairs' "
                              "midpoints (given truthfully), 300 s aggressive"),
    ("aggressive", "seed layout, 300 s aggressive"),
    ("paper_rest", "paper profile starting with 10 s at rest: bias seeded by the alignment"),
    ("level", "mostly straight flight with occasional turns, 600 s: little rotation, little information"),
    ("static", "at rest for 300 s: the array carries almost no information"),
    ("fixed_wing", "aerobatic fixed wing at 15 m/s (ω × v in the specific force), misaligned layout given "
                   "truthfully, 300 s"),
    ("fixed_wing_miscalibrated", "the same with every axis 10 mrad and scale factor 1 % off the config and Earth "
                                 "rate at 47.4 deg N, no calibration"),
    ("fixed_wing_array_errors", "fixed wing, axes 1 mrad and scale factors 0.1 % off the config (1σ), no calibration"),
    ("paper", "the seed's case, 600 s (the reference of the two Earth-rate rows)"),
    ("paper_earth_rate", "the paper case with Earth rate at 47.4 deg N in the sensors, 600 s, latitude not given"),
    ("paper_earth_rate_given", "the same with the latitude given (navigation.latitude_deg): Earth rate removed"),
    ("aggressive_misaligned_gyro_errors", "aggressive_misaligned with gyro scale 1 % and cross-axis 2 mrad (1σ)"),
    ("aggressive_misaligned_gyro_errors_unmodelled", "the same with `filter.gyro_error_states: false`: the gyro's "
                                                     "scale and cross-axis errors not modelled"),
    ("fixed_wing_array_errors_self_calibration", "`fixed_wing_array_errors` with `filter.self_calibration` on "
                                                 "(priors 1 mrad, 0.1 %)"),
    ("aggressive_misaligned_array_errors", "the same array errors (axes 1 mrad, scale factors 0.1 %, 1σ) on the "
                                           "aggressive (no airspeed) profile, no calibration"),
    ("aggressive_misaligned_array_errors_self_calibration", "the same with `filter.self_calibration` on "
                                                            "(priors 1 mrad, 0.1 %)"),
    ("fixed_wing_cruise", "fixed wing cruising at 15 m/s: straight legs in light turbulence, coordinated turns at "
                          "20–45 deg of bank, misaligned layout given truthfully, 300 s: less rotation, less "
                          "information"),
    ("fixed_wing_cruise_array_errors", "the same with axes 1 mrad and scale factors 0.1 % off the config (1σ), "
                                       "no calibration"),
    ("fixed_wing_cruise_array_errors_self_calibration", "the same with `filter.self_calibration` on "
                                                        "(priors 1 mrad, 0.1 %)"),
)


def measure(name: str, seeds: list[int]) -> dict[str, Any]:
    sc = load_scenario(name)
    angles, yaws, worst_z, first_z, walls, suspect_at, scale_err, att_std = [], [], [], [], [], [], [], []
    for seed in seeds:
        t0 = time.perf_counter()
        cfg = scenario_config(sc, None, "ekf")
        summary, run, win, alignment = replay_scenario(sc, cfg, seed)
        s = series(run, alignment, win)
        z = (s["bias_rad_s"] - s["bias_true_rad_s"]) / s["bias_std_rad_s"]
        angles.append(summary["attitude_error_deg"]["final"]["angle"])
        yaws.append(abs(summary["attitude_error_deg"]["final"]["yaw"]))
        worst_z.append(float(np.max(np.abs(z))))
        first_z.append(float(np.max(np.abs(z[0]))))
        walls.append(summary["wall_s"])
        check = summary["calibration_check"]
        suspect_at.append(None if check is None else check["suspect_at_s"])
        att_std.append(summary["final_attitude_std_deg"])
        if summary["gyro_errors"] is not None:
            scale_err.append(float(np.max(np.abs(summary["gyro_errors"]["scale_factor_error"]))))
        print(f"{name} seed {seed}: angle {angles[-1]:.2f} deg, max |bias error|/σ {worst_z[-1]:.2f} "
              f"({time.perf_counter() - t0:.1f} s)", file=sys.stderr, flush=True)
    return {"angle": angles, "yaw": yaws, "z": worst_z, "z0": first_z, "duration": sc.duration_s,
            "suspect_at": suspect_at, "scale_err": scale_err, "att_std": att_std}


def _median_or_dash(values: list[float | None]) -> str:
    known = [v for v in values if v is not None]
    return f"{np.median(known):.2f}" if known else "—"


def suspect_cell(times: list[float | None]) -> str:
    """Seeds on which the calibration check was raised, and when (s after the filter's start)."""
    raised = sorted(t for t in times if t is not None)
    if not raised:
        return f"0 of {len(times)}"
    return f"{len(raised)} of {len(times)}, at {raised[0]:.0f}–{raised[-1]:.0f} s"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="1,2,3,4,5")
    ap.add_argument("--no-readme", action="store_true")
    ap.add_argument("--cases", help="comma-separated scenario names (default: all; implies --no-readme)")
    args = ap.parse_args()
    cases: tuple[tuple[str, str], ...] = CASES
    if args.cases:
        wanted = args.cases.split(",")
        cases = tuple(c for c in CASES if c[0] in wanted)
        args.no_readme = True
    seeds = [int(s) for s in args.seeds.split(",")]
    rows = [f"`ekf` method, medians over seeds {', '.join(map(str, seeds))} (`python tools/acceptance.py`).",
            "", "| scenario | what it shows | final attitude error (deg) median [min–max] | "
            "final yaw error (deg) | the filter's own final attitude 1σ (deg) | worst bias error over the run (σ) | "
            "worst at the first update (σ) | array calibration suspect |",
            "|---|---|---:|---:|---:|---:|---:|---|"]
    results = {}
    for name, what in cases:
        r = results[name] = measure(name, seeds)
        rows.append(f"| `{name}` | {what} | {np.median(r['angle']):.2f} [{min(r['angle']):.2f}–"
                    f"{max(r['angle']):.2f}] | {np.median(r['yaw']):.2f} | {_median_or_dash(r['att_std'])} | "
                    f"{max(r['z']):.2f} | {max(r['z0']):.2f} | "
                    f"{suspect_cell(r['suspect_at'])} |")
    rows += ["", "The bias error is |estimate − truth| / σ per axis, the worst over all windows, axes and seeds. "
             "At the first update it is the prior's own draw (the turn-on bias is drawn from the prior the "
             "filter is given), so it bounds what any later figure can be measured against.",
             "The filter's own 1σ is √trace of its final attitude covariance (median over the seeds): with a "
             "consistent filter (the NEES tests) it is what the data and the priors allow, so a row whose "
             "error is near it is at its information bound.",
             "The last column: on how many seeds the calibration check (innovations against specific force, "
             "`companion.estimator.leak_check`) was raised, and the earliest and latest first time."]
    if "paper" in results and "paper_earth_rate_given" in results:
        ref = float(np.median(results["paper"]["angle"]))
        given = float(np.median(results["paper_earth_rate_given"]["angle"]))
        off = float(np.median(results["paper_earth_rate"]["angle"]))
        rows += ["", f"Earth rate at 47.4 deg N over 600 s: median final error {off:.2f} deg with the latitude "
                 f"not given, {given:.2f} deg with it given, against {ref:.2f} deg without Earth rate "
                 f"({100.0 * (given / ref - 1.0):+.1f} %)."]
    real, ideal = results.get("aggressive_misaligned_gyro_errors"), results.get("aggressive_misaligned")
    if real is not None and ideal is not None:
        r_med, i_med = float(np.median(real["angle"])), float(np.median(ideal["angle"]))
        scale = (f"; the estimated scale factors within {100.0 * max(real['scale_err']):.3f} % of the truth "
                 f"(worst axis and seed, after {real['duration']:g} s)" if real["scale_err"] else
                 "; the gyro error states were off")
        rows += ["", f"Gyro scale 1 % and cross-axis 2 mrad (1σ) on `aggressive_misaligned`: median final error "
                 f"{r_med:.2f} deg against {i_med:.2f} deg with an ideal gyro ({100.0 * (r_med / i_med - 1.0):+.1f} %)"
                 f"{scale}."]
    md = "\n".join(rows) + "\n"
    (ROOT / "docs").mkdir(exist_ok=True)
    (ROOT / "docs" / "acceptance.md").write_text(md, encoding="utf-8")
    if not args.no_readme:
        splice(ROOT / "README.md", "acceptance", md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
