"""Monte Carlo consistency of the `ekf` filter: NEES of the gyro bias and of the attitude.

    python tools/nees_monte_carlo.py [--scenario level] [--seeds 20] [--duration 200]
                                     [--rate 5000] [--truth-gyro-noise D]

For each seed the scenario is simulated (at `--rate`, shortened to `--duration`), the `ekf`
filter runs over it one window at a time, and at every window end the errors are compared with
the filter's own covariance: the 3-axis total gyro bias ε_c + ε_r and the attitude error as a
small NED rotation (truth aligned to the filter's start, as in the replay scores).  Printed: the
NEES averaged over seeds and windows (3 for a consistent filter), then at ten checkpoints the
seed-averaged NEES, the per-axis rms of bias error / σ and the rms of yaw error / σ_yaw.
`--truth-gyro-noise` replaces the simulated gyro's white-noise density (rad/s/√Hz) while the
filter keeps the configured one: with 0 the gyro noise cannot enter the measurement Jacobian.
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np
from numpy.typing import NDArray

from companion.estimator import quaternion as quat
from companion.estimator.ekf import EkfEstimator
from companion.ingest.build import start_driver
from companion.replay.scenario import scenario_alignment
from companion.sim.run import scenario_config, simulate_scenario
from companion.sim.scenario import Scenario, load_scenario

Array = NDArray[np.float64]


def _nees(err: Array, cov: Array) -> Array:
    return np.asarray(np.einsum("ni,nij,nj->n", err, np.linalg.inv(cov), err), dtype=float)


def run_seed(scen: Scenario, seed: int) -> dict[str, Array]:
    """Per window end: time, attitude and bias errors and the filter's covariances of them."""
    cfg = scenario_config(scen, None, "ekf")
    run = simulate_scenario(scen, cfg, seed)
    alignment = scenario_alignment(run, cfg)
    flt = start_driver(cfg, alignment)
    est = flt.estimator
    if not isinstance(est, EkfEstimator):
        raise SystemExit("the ekf method is needed")
    s0, M = alignment.start_sample, flt.samples_per_window
    g, a = run.meas.gyro_rad_s[s0:], run.meas.accel_m_s2[s0:]
    q_true = run.truth.q_nb
    q_c = quat.multiply(np.asarray(alignment.q0_nb, dtype=float), quat.conjugate(q_true[s0]))
    bias_true = run.meas.sensor_truth.gyro_bias_rad_s
    n = g.shape[0] // M
    p_att0 = est.attitude_cov
    t_s, d_att, p_att, d_bias, p_bias = (np.empty(n), np.empty((n, 3)), np.empty((n, 3, 3)),
                                         np.empty((n, 3)), np.empty((n, 3, 3)))
    for i in range(n):
        flt.push(g[i * M:(i + 1) * M], a[i * M:(i + 1) * M])
        k = s0 + flt.samples_filtered - 1
        truth = quat.multiply(q_c, q_true[k])
        d_att[i] = quat.to_rotation_vector(quat.multiply(truth, quat.conjugate(est.q_nb)))
        # The error is taken relative to the start attitude (q_c), so the start's own σ comes off.
        p_att[i] = est.attitude_cov - p_att0
        d_bias[i] = est.gyro_bias_rad_s - bias_true[k]
        p_bias[i] = est.gyro_bias_cov
        t_s[i] = run.truth.t_s[k]
    return {"t_s": t_s, "nees_att": _nees(d_att, p_att), "nees_bias": _nees(d_bias, p_bias),
            "z_bias": d_bias / np.sqrt(np.diagonal(p_bias, axis1=1, axis2=2)),
            "z_yaw": d_att[:, 2] / np.sqrt(p_att[:, 2, 2])}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="level")
    ap.add_argument("--seeds", type=int, default=20, help="seeds 1..N")
    ap.add_argument("--duration", type=float, default=200.0)
    ap.add_argument("--rate", type=float, default=5000.0, help="sample rate, Hz")
    ap.add_argument("--truth-gyro-noise", type=float, help="simulated gyro noise density, rad/s/√Hz")
    args = ap.parse_args()
    scen = replace(load_scenario(args.scenario), duration_s=args.duration, sample_rate_hz=args.rate)
    if args.truth_gyro_noise is not None:
        sensors = scen.truth_sensors or scenario_config(scen, None, "ekf").sensors
        scen = replace(scen, truth_sensors=replace(
            sensors, gyro=replace(sensors.gyro, noise_density_rad_s_rthz=args.truth_gyro_noise)))
    runs = [run_seed(scen, seed) for seed in range(1, args.seeds + 1)]
    t = runs[0]["t_s"]
    att = np.array([r["nees_att"] for r in runs])
    bias = np.array([r["nees_bias"] for r in runs])
    zb = np.array([r["z_bias"] for r in runs])
    zy = np.array([r["z_yaw"] for r in runs])
    print(f"{args.scenario}, {args.seeds} seeds x {args.duration:g} s at {args.rate:g} Hz: mean NEES "
          f"attitude {att.mean():.2f}, gyro bias {bias.mean():.2f} (3 when consistent)")
    step = max(1, t.shape[0] // 10)
    for j in range(step - 1, t.shape[0], step):
        rms_b = np.sqrt(np.mean(zb[:, j] ** 2, axis=0))
        print(f"  t = {t[j]:6.1f} s: NEES attitude {att[:, j].mean():5.2f}, bias {bias[:, j].mean():5.2f}; "
              f"rms bias error/σ x {rms_b[0]:.2f} y {rms_b[1]:.2f} z {rms_b[2]:.2f}; "
              f"rms yaw error/σ {np.sqrt(np.mean(zy[:, j] ** 2)):.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
