"""Reproduce the seed's Fig. 3: the 600 s, 5 kHz Z-gyro case, raw vs compensated, three methods.

    python tools/reproduce_paper.py [--seeds 1,2,3,4,5] [--duration 600]

Writes docs/paper_fig3.png and docs/paper_table.md and copies both into README.md between the
`paper-figure` markers.  Every number comes from `companion.replay` on simulated data.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from companion.replay.scenario import replay_scenario, series
from companion.sim.run import scenario_config
from companion.sim.scenario import Scenario, load_scenario

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
METHODS = ("off", "paper", "ekf")


def unbiased_accelerometers(duration_s: float) -> Scenario:
    """The paper scenario with accelerometers free of turn-on bias: the seed's implicit assumption."""
    sc = dataclasses.replace(load_scenario("paper"), duration_s=duration_s)
    assert sc.truth_sensors is not None
    accel = dataclasses.replace(sc.truth_sensors.accel, bias_sigma_m_s2=0.0)
    return dataclasses.replace(sc, truth_sensors=dataclasses.replace(sc.truth_sensors, accel=accel))


def run_without_accel_bias(seeds: list[int], duration_s: float) -> dict[str, list[dict[str, Any]]]:
    sc = unbiased_accelerometers(duration_s)
    out: dict[str, list[dict[str, Any]]] = {"off": [], "paper": []}
    for seed in seeds:
        sim = None
        for method in out:
            summary, sim, _, _ = replay_scenario(sc, scenario_config(sc, None, method), seed, run=sim)
            out[method].append(summary)
            print(f"seed {seed} {method:5s} (no accelerometer turn-on bias) yaw "
                  f"{summary['attitude_error_deg']['final']['yaw']:9.2f} deg", file=sys.stderr, flush=True)
    return out


def run(seeds: list[int], duration_s: float) -> tuple[dict[str, list[dict[str, Any]]], dict[str, Any]]:
    sc = dataclasses.replace(load_scenario("paper"), duration_s=duration_s)
    results: dict[str, list[dict[str, Any]]] = {m: [] for m in METHODS}
    plot: dict[str, Any] = {}
    for seed in seeds:
        sim = None
        for method in METHODS:
            t0 = time.perf_counter()
            cfg = scenario_config(sc, None, method)
            summary, sim, win, alignment = replay_scenario(sc, cfg, seed, run=sim)
            results[method].append(summary)
            print(f"seed {seed} {method:5s} angle {summary['attitude_error_deg']['final']['angle']:8.2f} deg "
                  f"yaw {summary['attitude_error_deg']['final']['yaw']:9.2f} deg  ({time.perf_counter() - t0:.1f} s)",
                  file=sys.stderr, flush=True)
            if seed == seeds[0]:
                plot[method] = series(sim, alignment, win)
                plot[method]["rate_end"] = win.rate_end_rad_s
                idx = np.minimum(win.end_sample, sim.truth.t_s.shape[0] - 1)
                plot[method]["omega_true"] = sim.truth.omega_b_rad_s[idx - 1]
    return results, plot


def _yaw(r: dict[str, Any]) -> float:
    return abs(float(r["attitude_error_deg"]["final"]["yaw"]))


def table(results: dict[str, list[dict[str, Any]]], unbiased: dict[str, list[dict[str, Any]]], seeds: list[int],
          duration_s: float) -> str:
    def med(method: str, f: Any) -> float:
        return float(np.median([f(r) for r in results[method]]))

    rows = [
        f"Paper scenario, {duration_s:g} s at 5 kHz, starting in flight; medians over seeds "
        f"{', '.join(map(str, seeds))} (`python tools/reproduce_paper.py`).",
        "",
        "| method | final attitude error (deg) | final yaw error (deg) | max attitude error (deg) | "
        "final Z bias error (deg/s) | mean NIS/dof |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for m in METHODS:
        nis = [r["nis_mean"] for r in results[m] if r["nis_mean"] is not None]
        rows.append(
            f"| `{m}` | {med(m, lambda r: r['attitude_error_deg']['final']['angle']):.2f} "
            f"| {med(m, lambda r: abs(r['attitude_error_deg']['final']['yaw'])):.2f} "
            f"| {med(m, lambda r: r['attitude_error_deg']['max_angle']):.2f} "
            f"| {med(m, lambda r: abs(np.rad2deg(r['bias_error_rad_s']['final'][2]))):.4f} "
            f"| {np.median(nis) if nis else float('nan'):.2f} |")
    ratio = [_yaw(o) / max(_yaw(e), 1e-9) for o, e in zip(results["off"], results["ekf"], strict=True)]
    better = sum(_yaw(p) < _yaw(o) for p, o in zip(results["paper"], results["off"], strict=True))
    better_u = sum(_yaw(p) < _yaw(o) for p, o in zip(unbiased["paper"], unbiased["off"], strict=True))
    rows += [
        "",
        f"* Yaw error `off` / `ekf`: median {np.median(ratio):.0f}×, smallest {min(ratio):.0f}× over the seeds.",
        f"* `paper` ends with a smaller yaw error than `off` for {better} of {len(seeds)} seeds (median "
        f"{np.median([_yaw(r) for r in results['paper']]):.1f} deg against "
        f"{np.median([_yaw(r) for r in results['off']]):.1f} deg raw).",
        f"* With accelerometers free of turn-on bias (otherwise the same seeds), `paper` beats `off` in yaw "
        f"for {better_u} of {len(seeds)} seeds: median final yaw error "
        f"{np.median([_yaw(r) for r in unbiased['paper']]):.1f} deg against "
        f"{np.median([_yaw(r) for r in unbiased['off']]):.1f} deg raw.",
    ]
    rows += ["", "Per seed (final attitude error / final yaw error, deg):", "",
             "| seed | " + " | ".join(f"`{m}`" for m in METHODS) + " |",
             "|---|" + "---:|" * len(METHODS)]
    for i, seed in enumerate(seeds):
        cells = [f"{results[m][i]['attitude_error_deg']['final']['angle']:.2f} / "
                 f"{results[m][i]['attitude_error_deg']['final']['yaw']:.1f}" for m in METHODS]
        rows.append(f"| {seed} | " + " | ".join(cells) + " |")
    return "\n".join(rows) + "\n"


def figure(plot: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    off = plot["off"]
    # Z drift the output still carries: raw = the gyro's whole drift; compensated = truth − estimate.
    ax1.plot(off["t_s"], np.rad2deg(off["bias_true_rad_s"][:, 2]), color="0.4", lw=1.5, ls="--",
             label="raw Z gyro drift (off)")
    for method, colour in (("paper", "tab:orange"), ("ekf", "tab:blue")):
        p = plot[method]
        residual = p["bias_true_rad_s"][:, 2] - p["bias_rad_s"][:, 2]
        ax1.plot(p["t_s"], np.rad2deg(residual), color=colour, lw=1.0, label=f"drift left after {method}")
    ax1.axhline(0.0, color="k", lw=0.5)
    ax1.set_ylabel("Z rate drift (deg/s)")
    ax1.legend(loc="upper right", fontsize=8)
    ax1.set_title("Z gyro, 5 kHz, 600 s: raw vs compensated drift (cf. the seed's Fig. 3)")
    for method, colour, style, width in (("off", "0.4", "--", 2.5), ("paper", "tab:orange", "-", 1.2),
                                         ("ekf", "tab:blue", "-", 1.2)):
        ax2.plot(plot[method]["t_s"], plot[method]["rpy_deg"][:, 2], color=colour, ls=style, lw=width,
                 label=method)
    ax2.set_yscale("symlog", linthresh=1.0)
    ax2.set_ylabel("heading error (deg, symlog)")
    ax2.set_xlabel("time (s)")
    ax2.legend(loc="lower left", fontsize=8)
    ax2.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def splice(readme: Path, marker: str, body: str) -> None:
    text = readme.read_text(encoding="utf-8")
    start, end = f"<!-- {marker}:start -->", f"<!-- {marker}:end -->"
    if start not in text or end not in text:
        raise SystemExit(f"{readme}: markers {start} … {end} not found")
    head, rest = text.split(start, 1)
    _, tail = rest.split(end, 1)
    readme.write_text(f"{head}{start}\n{body}{end}{tail}", encoding="utf-8")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="1,2,3,4,5")
    ap.add_argument("--duration", type=float, default=600.0)
    ap.add_argument("--no-readme", action="store_true", help="do not update README.md")
    args = ap.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    results, plot = run(seeds, args.duration)
    unbiased = run_without_accel_bias(seeds, args.duration)
    DOCS.mkdir(exist_ok=True)
    md = table(results, unbiased, seeds, args.duration)
    (DOCS / "paper_table.md").write_text(md, encoding="utf-8")
    figure(plot, DOCS / "paper_fig3.png")
    if not args.no_readme:
        splice(ROOT / "README.md", "paper-figure", "![Seed Fig. 3 reproduced](docs/paper_fig3.png)\n\n" + md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
