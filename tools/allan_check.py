"""`companion allan` against the simulator: a long still recording, the fit, recovered vs true.

    python tools/allan_check.py [--duration 3600] [--rate 5000] [--seeds 1,2,3] [--plot docs/allan.png]

The recording is made in chunks of 60 s so memory stays small for an hour at 5 kHz: the truth is
the simulator's `static` profile (constant attitude, ω = 0), `companion.sim.sensors.simulate`
adds the white noise of every sensor chunk by chunk, the turn-on biases are drawn once and the
Gauss–Markov drifts continue from chunk to chunk (`sensors.gauss_markov(previous=…)`), so the
recording is statistically the one `simulate` would make in one piece.  The chunks go straight
into the same block averagers `companion allan --input` uses.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time

import numpy as np

from companion.analysis import allan
from companion.analysis.allan_cli import AllanResult, StillRecording, analyse, save_plot
from companion.config import default_config_path, load_config
from companion.progress import progress_printer
from companion.sim.sensors import gauss_markov, simulate
from companion.sim.truth import Truth, make_truth

CHUNK_S = 60.0


def record(duration_s: float, rate_hz: float, seed: int) -> tuple[StillRecording, dict[str, float]]:
    cfg = load_config(default_config_path())
    g_true, a_true = cfg.sensors.gyro, cfg.sensors.accel
    if a_true.misalignment_sigma_rad or a_true.scale_factor_sigma:
        raise SystemExit("the check assumes a config without simulated misalignment or scale factor")
    positions, axes = cfg.array.positions_b_m, cfg.array.axes_b
    m = positions.shape[0]
    rng = np.random.default_rng(seed)
    rng_truth, rng_bias, rng_gm_g, rng_gm_a, rng_white = rng.spawn(5)
    still = make_truth("static", 1.0, rate_hz, rng_truth)
    # White noise only from simulate(); the biases are added below so they persist across chunks.
    g_white = dataclasses.replace(g_true, bias_sigma_rad_s=0.0, markov_sigma_rad_s=0.0)
    a_white = dataclasses.replace(a_true, bias_sigma_m_s2=0.0, markov_sigma_m_s2=0.0)
    g_const = g_true.bias_sigma_rad_s * rng_bias.standard_normal(3)
    a_const = a_true.bias_sigma_m_s2 * rng_bias.standard_normal(m)
    block = allan.base_block(rate_hz)
    g_avg, a_avg = allan.BlockAverager(block, 3), allan.BlockAverager(block, m)
    n_total = round(duration_s * rate_hz)
    n_chunk = round(CHUNK_S * rate_hz)
    g_prev: np.ndarray | None = None
    a_prev: np.ndarray | None = None
    progress = progress_printer("simulate", True)
    for k0 in range(0, n_total, n_chunk):
        n = min(n_chunk, n_total - k0)
        truth = Truth(np.arange(k0, k0 + n) / rate_hz, np.zeros((n, 3)), np.zeros((n, 3)),
                      np.repeat(still.q_nb[:1], n, axis=0), np.repeat(still.f_b_m_s2[:1], n, axis=0), rate_hz)
        meas = simulate(truth, positions, axes, g_white, a_white, rng_white.spawn(1)[0])
        g_gm = gauss_markov(n, 3, g_true.markov_sigma_rad_s, g_true.markov_tau_s, rate_hz, rng_gm_g, g_prev)
        a_gm = gauss_markov(n, m, a_true.markov_sigma_m_s2, a_true.markov_tau_s, rate_hz, rng_gm_a, a_prev)
        g_prev, a_prev = g_gm[-1].copy(), a_gm[-1].copy()
        g_avg.push(meas.gyro_rad_s + g_const + g_gm)
        a_avg.push(meas.accel_m_s2 + a_const + a_gm)
        if progress is not None:
            progress((k0 + n) / n_total)
    true = {"gyro_density": g_true.noise_density_rad_s_rthz, "gyro_sigma": g_true.markov_sigma_rad_s,
            "gyro_tau": g_true.markov_tau_s, "accel_density": a_true.noise_density_m_s2_rthz,
            "accel_sigma": a_true.markov_sigma_m_s2, "accel_tau": a_true.markov_tau_s}
    rec = StillRecording(f"simulated {duration_s:.0f} s still, seed {seed}", g_avg.means(), rate_hz / block,
                         rate_hz, a_avg.means(), rate_hz / block, rate_hz)
    return rec, true


ROWS = (("gyro noise density (rad/s/√Hz)", "gyro", "density", "gyro_density"),
        ("gyro Gauss–Markov σ (rad/s)", "gyro", "markov_sigma", "gyro_sigma"),
        ("gyro Gauss–Markov τ (s)", "gyro", "markov_tau_s", "gyro_tau"),
        ("accelerometer noise density (m/s²/√Hz)", "accel", "density", "accel_density"),
        ("accelerometer Gauss–Markov σ (m/s²)", "accel", "markov_sigma", "accel_sigma"),
        ("accelerometer Gauss–Markov τ (s)", "accel", "markov_tau_s", "accel_tau"))


def table(results: list[tuple[int, AllanResult]], true: dict[str, float]) -> str:
    """Recovered figure and its error against the truth, one column per seed."""
    head = "| figure (median over axes / channels) | true | " + " | ".join(f"seed {s}" for s, _ in results) + " |"
    out = [head, "|---|---:|" + "---:|" * len(results)]
    for name, sensor, attr, key in ROWS:
        cells = []
        for _, res in results:
            got = float(getattr(getattr(res, sensor), attr))
            cells.append(f"{got:.4g} ({100 * (got / true[key] - 1):+.1f} %)")
        out.append(f"| {name} | {true[key]:.4g} | " + " | ".join(cells) + " |")
    return "\n".join(out)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    ap.add_argument("--duration", type=float, default=3600.0)
    ap.add_argument("--rate", type=float, default=5000.0)
    ap.add_argument("--seeds", default="1,2,3")
    ap.add_argument("--plot", help="save the Allan deviation plot of the first seed here")
    args = ap.parse_args()
    seeds = [int(v) for v in args.seeds.split(",")]
    t0 = time.perf_counter()
    results: list[tuple[int, AllanResult]] = []
    true: dict[str, float] = {}
    for seed in seeds:
        rec, true = record(args.duration, args.rate, seed)
        results.append((seed, analyse(rec)))
        if args.plot and seed == seeds[0]:
            save_plot(results[-1][1], args.plot)
    print(f"{args.duration:.0f} s still at {args.rate:.0f} Hz (`python tools/allan_check.py --duration "
          f"{args.duration:.0f} --rate {args.rate:.0f} --seeds {args.seeds}`, {time.perf_counter() - t0:.0f} s); "
          "recovered (error):\n")
    print(table(results, true))
    return 0


if __name__ == "__main__":
    sys.exit(main())
