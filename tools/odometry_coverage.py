"""Does the yaw σ we send in ODOMETRY.pose_covariance[20] cover the actual yaw error?

    python tools/odometry_coverage.py [--scenarios a,b,…] [--seeds 1,2,3,4,5] [--duration S] [--json]

For each scenario and seed: simulate it as `companion replay` does (same truth, sensors and
alignment), run the `ekf` filter the way the live service does (samples pushed as they arrive,
here one filter window at a time), and after every push take what ODOMETRY would carry: the
attitude at the newest sample and the roll/pitch/yaw variances from the filter's attitude-error
covariance (``DriftFilter.attitude_cov`` through ``estimator.euler.euler_covariance``).  The yaw
error is the 3-2-1 Euler yaw of that attitude minus the truth's, with the truth aligned to the
filter's start in NED (what the filter could not know at its start does not count, as in the
replay scores).  Both ends are taken at the instants the strapdown means: a gyro sample stands
for the middle of its interval, so the attitude after sample k is the truth's at t_k + dt/2 and
the start q0 the truth's at t_s0 − dt/2 (the truth carried by its own rate over dt/2).
Coverage = share of outputs with |yaw error| ≤ 3 σ_yaw; the target is ≥ 99 % of all outputs.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from typing import Any

import numpy as np

from companion.estimator import quaternion as quat
from companion.estimator.euler import euler_covariance, wrap_pi
from companion.ingest.build import start_driver
from companion.replay.scenario import scenario_alignment
from companion.sim.run import scenario_config, simulate_scenario
from companion.sim.scenario import load_scenario

ACCEPTANCE_SCENARIOS = ("aggressive_misaligned", "aggressive", "paper_rest", "level", "static")
TARGET = 0.99
# Outputs an autopilot configured as the README says would fuse: quality ≥ 20, i.e. σ_yaw ≤ 5 deg
# (ArduPilot VISO_QUAL_MIN = 20).
FUSED_SIGMA_RAD = np.radians(5.0)


def coverage(scenario: str, seed: int, duration_s: float | None = None) -> dict[str, Any]:
    """Yaw error against the 3 σ we would send, at every ODOMETRY-like output of one run."""
    scen = load_scenario(scenario)
    if duration_s is not None:
        scen = replace(scen, duration_s=float(duration_s))
    cfg = scenario_config(scen, None, "ekf")
    run = simulate_scenario(scen, cfg, seed)
    alignment = scenario_alignment(run, cfg)
    flt = start_driver(cfg, alignment)
    s0 = alignment.start_sample
    g, a = run.meas.gyro_rad_s[s0:], run.meas.accel_m_s2[s0:]
    M = flt.samples_per_window
    q_true = run.truth.q_nb
    half_dt_s = 0.5 / run.truth.sample_rate_hz

    def truth_at(k: int, offset_s: float) -> np.ndarray:
        """The truth's attitude offset_s after sample k (its body rate held over that span)."""
        return quat.multiply(q_true[k], quat.from_rotation_vector(run.truth.omega_b_rad_s[k] * offset_s))

    # Truth aligned to the filter's start in NED: q_c ⊗ q_true with q_c = q̂0 ⊗ q_true(t_s0 − dt/2)⁻¹.
    q_c = quat.multiply(np.asarray(alignment.q0_nb, dtype=float), quat.conjugate(truth_at(s0, -half_dt_s)))
    n_out = g.shape[0] // M
    err = np.empty(n_out)
    sigma = np.empty(n_out)
    t_s = np.empty(n_out)
    for i in range(n_out):
        flt.push(g[i * M:(i + 1) * M], a[i * M:(i + 1) * M])
        k = s0 + (i + 1) * M - 1  # newest sample pushed
        q_est = flt.head_attitude()
        cov = flt.head_attitude_cov()
        assert cov is not None
        yaw_var = float(euler_covariance(q_est, cov)[2, 2])
        truth = quat.multiply(q_c, truth_at(k, half_dt_s))
        err[i] = float(wrap_pi(np.asarray(quat.to_euler(q_est)[2] - quat.to_euler(truth)[2])))
        sigma[i] = np.sqrt(max(yaw_var, 0.0))
        t_s[i] = run.truth.t_s[k]
    z = np.abs(err) / sigma
    fused = sigma <= FUSED_SIGMA_RAD
    return {"scenario": scenario, "seed": seed, "duration_s": scen.duration_s, "outputs": int(n_out),
            "covered_3sigma": float(np.mean(z <= 3.0)), "covered_2sigma": float(np.mean(z <= 2.0)),
            "fused_outputs": int(np.count_nonzero(fused)),
            "fused_covered_3sigma": float(np.mean(z[fused] <= 3.0)) if fused.any() else None,
            "covered_1sigma": float(np.mean(z <= 1.0)), "max_z": float(np.max(z)),
            "final_yaw_error_deg": float(np.rad2deg(err[-1])), "final_yaw_sigma_deg": float(np.rad2deg(sigma[-1])),
            "max_yaw_error_deg": float(np.rad2deg(np.max(np.abs(err)))),
            "worst_t_s": float(t_s[int(np.argmax(z))])}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", default=",".join(ACCEPTANCE_SCENARIOS))
    ap.add_argument("--seeds", default="1,2,3,4,5")
    ap.add_argument("--duration", type=float, help="seconds per run (default: each scenario's)")
    ap.add_argument("--json", action="store_true", help="print every run as JSON")
    args = ap.parse_args()
    seeds = [int(s) for s in args.seeds.split(",") if s]
    rows = []
    for name in (s for s in args.scenarios.split(",") if s):
        for seed in seeds:
            t0 = time.perf_counter()
            r = coverage(name, seed, args.duration)
            rows.append(r)
            print(f"{name} seed {seed}: {100 * r['covered_3sigma']:.2f} % within 3σ, max |e|/σ "
                  f"{r['max_z']:.2f}, final yaw error {r['final_yaw_error_deg']:.2f} deg "
                  f"(σ {r['final_yaw_sigma_deg']:.2f}) [{time.perf_counter() - t0:.0f} s]",
                  file=sys.stderr, flush=True)
    total = sum(r["outputs"] for r in rows)
    covered = sum(r["covered_3sigma"] * r["outputs"] for r in rows) / max(1, total)
    worst = min(rows, key=lambda r: r["covered_3sigma"])
    if args.json:
        print(json.dumps({"runs": rows, "covered_3sigma": covered, "outputs": total}, indent=1))
    else:
        print("| scenario | seeds | outputs | within 3σ | within 1σ | max \\|e\\|/σ | worst seed within 3σ "
              "| outputs with σ_yaw ≤ 5° | of those within 3σ |")
        print("|---|---|---:|---:|---:|---:|---:|---:|---:|")
        for name in dict.fromkeys(r["scenario"] for r in rows):
            rs = [r for r in rows if r["scenario"] == name]
            n = sum(r["outputs"] for r in rs)
            c3 = sum(r["covered_3sigma"] * r["outputs"] for r in rs) / n
            c1 = sum(r["covered_1sigma"] * r["outputs"] for r in rs) / n
            nf = sum(r["fused_outputs"] for r in rs)
            cf = (sum((r["fused_covered_3sigma"] or 0.0) * r["fused_outputs"] for r in rs) / nf) if nf else None
            worst_run = min(rs, key=lambda r: r["covered_3sigma"])
            cf_text = "–" if cf is None else f"{100 * cf:.2f} %"
            print(f"| `{name}` | {','.join(str(r['seed']) for r in rs)} | {n} | {100 * c3:.2f} % | "
                  f"{100 * c1:.1f} % | {max(r['max_z'] for r in rs):.2f} | "
                  f"{100 * worst_run['covered_3sigma']:.2f} % (seed {worst_run['seed']}) | "
                  f"{100 * nf / n:.1f} % | {cf_text} |")
        print(f"\nAll runs: {100 * covered:.2f} % of {total} outputs within 3σ "
              f"(worst run {worst['scenario']} seed {worst['seed']}: {100 * worst['covered_3sigma']:.2f} %).")
    # The target is on all outputs together: yaw is unobservable without a heading reference, so
    # one run's yaw error is one slowly varying draw, and a consistent σ still leaves a run now
    # and then outside 3 σ for much of its length (README, "Yaw σ against the truth").
    return 0 if covered >= TARGET else 1


if __name__ == "__main__":
    raise SystemExit(main())
