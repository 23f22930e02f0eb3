"""Run `companion bench` and write BENCHMARKS.md from its measurements.

    python tools/write_benchmarks.py [--quick]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from companion.bench import run_bench

ROOT = Path(__file__).resolve().parents[1]


def render(r: dict[str, Any], quick: bool) -> str:
    m, rep, base, bat = r["machine"], r["replay"], r["filterpy_baseline"], r["batched_filter"]
    sp, mem = r["speedup_vs_filterpy"], r["memory"]
    lines = [
        "# Benchmarks",
        "",
        "Measured by `companion bench --json` (this file is written by `python tools/write_benchmarks.py`"
        + (" --quick: shortened runs" if quick else "") + ").",
        "",
        f"Machine: {m['cpu']}, {m['cores']} cores, Python {m['python']}, numpy {m['numpy']}, {m['platform']}.",
        "One process, one core (numpy single-threaded for these small matrices). A Raspberry Pi 4 core is",
        "about 3× slower.",
        "",
        "## Replay",
        "",
        "| figure | target | measured |",
        "|---|---|---:|",
        f"| `{rep['command']}` on {rep['samples'] / 5000:g} s of 5 kHz data ({rep['samples']:,} samples), "
        f"whole process start to exit | ≥ 1,000,000 samples/s | {rep['samples_per_s']:,.0f} samples/s "
        f"({rep['wall_s']:.2f} s, {rep['realtime_factor']:.0f}× real time) |",
        f"| of which the filter itself | | {rep['filter_wall_s']:.2f} s |",
        f"| batched filter in process, per sample | | {bat['per_sample_us']:.3f} µs |",
        f"| filterpy `ExtendedKalmanFilter`, per sample, same model ({base['note']}) | | "
        f"{base['per_sample_us']:.1f} µs |",
        f"| speed-up over filterpy, filter only | ≥ 50× | {sp['filter_only']:.0f}× |",
        f"| speed-up over filterpy, end to end (our whole process vs. their loop alone) | | "
        f"{sp['end_to_end']:.0f}× |",
        f"| peak RSS of the replay process, {rep['samples'] / 5000:g} s | | {rep['peak_rss_mb']:.0f} MB |",
        f"| peak RSS, {mem['hours']:g} h at 5 kHz ({mem['samples']:,} samples; {mem['note']}) | ≤ 300 MB | "
        f"{mem['peak_rss_mb']:.0f} MB ({mem['samples_per_s']:,.0f} samples/s) |",
    ]
    live = r.get("live")
    if live:
        lines += ["", "## Live loop", "", live["description"], "", "| figure | target | measured |",
                  "|---|---|---:|"]
        lines += [f"| {row['figure']} | {row['target']} | {row['measured']} |" for row in live["rows"]]
    lines += [
        "",
        "## How",
        "",
        "* Per sample, only vectorised numpy: the residual and the moment sums Σ[ω̂; r][ω̂; r]ᵀ of each",
        "  50 ms window (one batched matmul), from which Λ, η and Σ rᵀR⁻¹r follow exactly; the",
        "  coning-corrected rotation-vector sums of each window split into bias-free parts computed for",
        "  all windows at once and a cheap bias-dependent part.",
        "* Per window, one Python iteration on 15×15 matrices with the structure of Φ and Q_d written",
        "  out (only the attitude rows change with attitude), LAPACK `dgesv` directly, quaternions as",
        "  plain floats. A chunk of windows shares one linearisation while the bias moves less than",
        "  1e-4 rad/s within it (the residuals move exactly with the state, r(ẑ) = r(ẑ₀) − H (ẑ − ẑ₀)).",
        "* Start-up: filterpy (which imports scipy.stats, 0.45 s) is imported only by the `paper` method",
        "  and the per-sample reference; the batched path uses scipy's `expm` for Van Loan directly.",
        "* Live loop: the link is drained once per tick (200 Hz deadline grid) rather than on every",
        "  datagram, the estimator advances on ticks where an output is due (at least once per filter",
        "  window), and ticks with nothing due are slept through: each wake-up costs CPU, and outputs",
        "  only leave on ticks anyway. `service.drain_on_arrival: true` and `service.skip_idle_ticks:",
        "  false` restore the wake-on-every-datagram loop (more CPU, same outputs).",
        "* The .npz is read in 50,000-row chunks straight from the zip member, so memory does not grow",
        "  with the recording's length. No compiled kernel was needed.",
        "",
        "Raw output:",
        "",
        "```json",
        json.dumps(r, indent=1),
        "```",
        "",
    ]
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--no-live", action="store_true")
    args = ap.parse_args()
    r = run_bench(quick=args.quick, live=not args.no_live, progress=True)
    (ROOT / "BENCHMARKS.md").write_text(render(r, args.quick), encoding="utf-8")
    print(json.dumps(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
