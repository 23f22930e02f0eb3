"""Ground calibration, then flight: how much `companion calibrate` gives back on a miscalibrated array.

    python tools/calibration_chain.py [--seeds 1,2,3,4,5] [--flight fixed_wing_miscalibrated]
                                      [--poses calibration_poses_fixed_wing] [--pose-seed-offset 100]
                                      [--cases latitude-not-given,latitude-given,no-earth-rate]

For each seed: record the vehicle's pose scenario (seed + offset, so the calibration sees other
turn-on biases, drift and noise than the flight), calibrate it against the flight scenario's
config, compare the fitted axes and scale factors with the truth array, then replay the flight
with the calibrated config as `companion replay --config calibrated.yaml` does (the fitted axes
in the model, the readings corrected by the fitted scale factors and offsets in the driver,
`estimator.calibration.correct_array`).  Prints one JSON object per seed and the medians.
Each of `--cases` flies all seeds: `latitude-not-given` (the flight scenario as it is),
`latitude-given` (the filter told `navigation.latitude_deg`, so that it removes the Earth rate) and
`no-earth-rate` (the flight with the Earth taken as inertial; the calibration recording keeps it), to
tell the error sources apart.

Two references come with each seed: the same flight with the true array in the config (a perfect
calibration: what no fit can beat), and the fit's own σ once more with the accelerometers' bias
drift left out of its noise model (how much of the fit's σ is white noise, how much the drift of
the array's offsets between the poses).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from companion.calibration.tool import calibrate, find_segments, load_recording
from companion.config import Config, load_config
from companion.estimator import calibration as cal
from companion.replay.scenario import replay_scenario
from companion.sim.record import record
from companion.sim.run import scenario_config
from companion.sim.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))
from reproduce_paper import splice  # noqa: E402


def fit_sigma_without_drift_mrad(cal_npz: Path, config_path: str) -> float:
    """The fit's worst tilt 1σ over the body axes (mrad) for this recording's still segments, with
    the white noise of the channel and the reference alone (no Gauss–Markov drift of the offsets)."""
    cfg: Config = load_config(config_path)
    data = load_recording(str(cal_npz), len(cfg.array.accelerometers))
    fs, segments = find_segments(data, cfg)
    f = np.array([s.f_b_m_s2 for s in segments])
    density = float(np.hypot(cfg.sensors.accel.noise_density_m_s2_rthz, cfg.sensors.accel.noise_density_m_s2_rthz))
    cov = cal.segment_covariance(np.array([s.t_mid_s for s in segments]),
                                 np.array([(s.stop - s.start) / fs for s in segments]),
                                 cal.Noise(density, 0.0, cfg.sensors.accel.markov_tau_s))
    white = np.linalg.cholesky(cov)
    design = np.linalg.solve(white, np.hstack((f, np.ones((f.shape[0], 1)))))
    info_inv = np.linalg.inv(design.T @ design)[:3, :3]
    tilts = [np.sqrt(np.trace((np.eye(3) - np.outer(u, u)) @ info_inv @ (np.eye(3) - np.outer(u, u))))
             for u in cfg.array.axes_b]
    return 1e3 * float(max(tilts))


def one_seed(flight: str, poses: str, seed: int, pose_seed: int, workdir: Path,
             earth_rate: bool = True, latitude_given: bool = False) -> dict[str, Any]:
    sc = load_scenario(flight)
    if not earth_rate:
        sc = dataclasses.replace(sc, latitude_deg=None)
    elif latitude_given:
        if sc.latitude_deg is None:
            raise SystemExit(f"{flight}: --latitude-given needs a scenario with latitude_deg")
        sc = dataclasses.replace(sc, latitude_given=True)
    if sc.truth_array is None or sc.config_path is None:
        raise SystemExit(f"{flight}: needs an explicit truth array and a config")
    cal_npz, cal_yaml = workdir / f"cal_{seed}.npz", workdir / f"calibrated_{seed}.yaml"
    record(poses, str(cal_npz), config_path=str(sc.config_path), seed=pose_seed)
    report = calibrate(str(cal_npz), str(sc.config_path), str(cal_yaml))
    truth = sc.truth_array
    axis_err = [1e3 * float(np.arccos(np.clip(np.dot(c["axis_b"], a.axis_b), -1.0, 1.0)))
                for c, a in zip(report["channels"], truth.accelerometers, strict=True)]
    scale_err = [100.0 * (c["scale"] - a.scale) for c, a in zip(report["channels"], truth.accelerometers, strict=True)]
    cfg = scenario_config(sc, str(cal_yaml), "ekf")
    # As `companion replay --config calibrated.yaml` flies it: the fitted axes in the model, the
    # readings corrected by the fitted scale factors and offsets (the driver's correct_array).
    first = replay_scenario(sc, cfg, seed)
    full, run = first.summary, first.run
    # The same simulated flight (the truth array is the scenario's), filtered with the nominal config.
    raw = replay_scenario(sc, scenario_config(sc, None, "ekf"), seed, run=run).summary
    # And with the calibrated config plus in-flight self-calibration, its priors the fit's own 1σ
    # (the largest over the channels): what is left of the calibration error is learned in flight.
    axis_sd = 1e-3 * max(c["axis_sigma_mrad"] for c in report["channels"])
    scale_sd = 1e-6 * max(c["scale_sigma_ppm"] for c in report["channels"])
    accel = dataclasses.replace(cfg.sensors.accel, misalignment_sigma_rad=axis_sd, scale_factor_sigma=scale_sd)
    cfg_self = dataclasses.replace(cfg, sensors=dataclasses.replace(cfg.sensors, accel=accel),
                                   filter=dataclasses.replace(cfg.filter, self_calibration=True))
    selfcal = replay_scenario(sc, cfg_self, seed, run=run).summary
    # A perfect calibration: the true axes, scale factors and offsets in the config.
    perfect = replay_scenario(sc, dataclasses.replace(cfg, array=truth), seed, run=run).summary
    return {"seed": seed, "pose_seed": pose_seed, "poses": report["poses"],
            "axis_error_mrad_max": max(axis_err), "axis_error_mrad_rms": float(np.sqrt(np.mean(np.square(axis_err)))),
            "scale_error_pct_max": max(abs(v) for v in scale_err),
            "angle_deg_uncalibrated": raw["attitude_error_deg"]["final"]["angle"],
            "angle_deg_calibrated": full["attitude_error_deg"]["final"]["angle"],
            "nis_mean_calibrated": full["nis_mean"],
            "attitude_std_deg_calibrated": full["final_attitude_std_deg"],
            "angle_deg_calibrated_self_calibration": selfcal["attitude_error_deg"]["final"]["angle"],
            "attitude_std_deg_calibrated_self_calibration": selfcal["final_attitude_std_deg"],
            "angle_deg_true_array": perfect["attitude_error_deg"]["final"]["angle"],
            "attitude_std_deg_true_array": perfect["final_attitude_std_deg"],
            "fit_axis_sigma_mrad_max": 1e3 * axis_sd, "fit_scale_sigma_ppm_max": 1e6 * scale_sd,
            "fit_axis_sigma_mrad_max_without_drift": fit_sigma_without_drift_mrad(cal_npz, str(sc.config_path))}


CASES = {  # name: (Earth rate in the flight, latitude given to the filter), see the module doc
    "latitude-not-given": (True, False),
    "latitude-given": (True, True),
    "no-earth-rate": (False, False),
}
CASE_TITLES = {"latitude-not-given": "Earth rate, latitude not given", "latitude-given": "Earth rate, latitude given",
               "no-earth-rate": "no Earth rate"}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="1,2,3,4,5")
    ap.add_argument("--flight", default="fixed_wing_miscalibrated")
    ap.add_argument("--poses", default="calibration_poses_fixed_wing")
    ap.add_argument("--pose-seed-offset", type=int, default=100)
    ap.add_argument("--cases", default="latitude-not-given,latitude-given",
                    help=f"comma-separated, of {', '.join(CASES)}: whether the flight has Earth rate and "
                         "whether the filter is told the latitude (navigation.latitude_deg)")
    ap.add_argument("--readme", action="store_true", help="write the medians into README.md (calibration-chain)")
    args = ap.parse_args()
    cases = [c.strip() for c in args.cases.split(",") if c.strip()]
    unknown = [c for c in cases if c not in CASES]
    if unknown or not cases:
        ap.error(f"--cases: unknown {', '.join(unknown) or '(none given)'}; known: {', '.join(CASES)}")
    seeds = [int(s) for s in args.seeds.split(",")]
    rows: dict[str, list[dict[str, Any]]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for case in cases:
            earth_rate, latitude_given = CASES[case]
            rows[case] = []
            for seed in seeds:
                row = one_seed(args.flight, args.poses, seed, seed + args.pose_seed_offset, Path(tmp),
                               earth_rate=earth_rate, latitude_given=latitude_given)
                print(json.dumps({"case": case, **row}), flush=True)
                rows[case].append(row)
            keys = [k for k in rows[case][0] if k not in ("seed", "pose_seed")]
            medians = {k: float(np.median([r[k] for r in rows[case]])) for k in keys}
            print(json.dumps({"case": case, "medians": medians}), flush=True)
            print(case + ": " + " ".join(f"{k}={v:.3g}" for k, v in medians.items()), file=sys.stderr)
    if args.readme:
        splice(ROOT / "README.md", "calibration-chain", readme_block(args, rows))
    return 0


def readme_block(args: argparse.Namespace, rows: dict[str, list[dict[str, Any]]]) -> str:
    cases = list(rows)

    def cells(key: str, fmt: str = ".2f") -> str:
        out = []
        for case in cases:
            v = [r[key] for r in rows[case]]
            out.append(f"{np.median(v):{fmt}} [{min(v):{fmt}}–{max(v):{fmt}}]")
        return " | ".join(out)

    seeds = ", ".join(str(r["seed"]) for r in rows[cases[0]])
    lines = [
        f"`python tools/calibration_chain.py --flight {args.flight} --poses {args.poses} --cases {','.join(cases)}` "
        f"(seeds {seeds}; median [min–max]):", "",
        "| | " + " | ".join(CASE_TITLES[c] for c in cases) + " |", "|---|" + "---:|" * len(cases),
        f"| fitted axes, rms over the channels (mrad from the truth) | {cells('axis_error_mrad_rms', '.3f')} |",
        f"| fitted axes, worst channel (mrad) | {cells('axis_error_mrad_max', '.3f')} |",
        f"| fitted scale factors, worst channel (% from the truth) | {cells('scale_error_pct_max', '.4f')} |",
        f"| the fit's own 1σ, worst channel: axis (mrad) | {cells('fit_axis_sigma_mrad_max', '.3f')} |",
        f"| the same without the accelerometers' offset drift in the noise model (mrad) | "
        f"{cells('fit_axis_sigma_mrad_max_without_drift', '.3f')} |",
        f"| the fit's own 1σ, worst channel: scale (ppm) | {cells('fit_scale_sigma_ppm_max', '.0f')} |",
        f"| final attitude error, nominal config (deg) | {cells('angle_deg_uncalibrated', '.1f')} |",
        f"| final attitude error, calibrated config (deg) | {cells('angle_deg_calibrated')} |",
        f"| the filter's own final attitude 1σ, calibrated (deg) | {cells('attitude_std_deg_calibrated')} |",
        f"| final attitude error, calibrated + self-calibration with the fit's σ as priors (deg) | "
        f"{cells('angle_deg_calibrated_self_calibration')} |",
        f"| the filter's own final attitude 1σ, calibrated + self-calibration (deg) | "
        f"{cells('attitude_std_deg_calibrated_self_calibration')} |",
        f"| final attitude error, the true array in the config: a perfect calibration (deg) | "
        f"{cells('angle_deg_true_array')} |",
        f"| the filter's own final attitude 1σ, true array (deg) | {cells('attitude_std_deg_true_array')} |",
    ]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
