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
)


def measure(name: str, seeds: list[int]) -> dict[str, Any]:
    sc = load_scenario(name)
    angles, yaws, worst_z, first_z, walls = [], [], [], [], []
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
        print(f"{name} seed {seed}: angle {angles[-1]:.2f} deg, max |bias error|/σ {worst_z[-1]:.2f} "
              f"({time.perf_counter() - t0:.1f} s)", file=sys.stderr, flush=True)
    return {"angle": angles, "yaw": yaws, "z": worst_z, "z0": first_z, "duration": sc.duration_s}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="1,2,3,4,5")
    ap.add_argument("--no-readme", action="store_true")
    args = ap.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    rows = [f"`ekf` method, medians over seeds {', '.join(map(str, seeds))} (`python tools/acceptance.py`).",
            "", "| scenario | what it shows | final attitude error (deg) median [min–max] | "
            "final yaw error (deg) | worst bias error over the run (σ) | worst at the first update (σ) |",
            "|---|---|---:|---:|---:|---:|"]
    for name, what in CASES:
        r = measure(name, seeds)
        rows.append(f"| `{name}` | {what} | {np.median(r['angle']):.2f} [{min(r['angle']):.2f}–"
                    f"{max(r['angle']):.2f}] | {np.median(r['yaw']):.2f} | {max(r['z']):.2f} | {max(r['z0']):.2f} |")
    rows += ["", "The bias error is |estimate − truth| / σ per axis, the worst over all windows, axes and seeds. "
             "At the first update it is the prior's own draw (the turn-on bias is drawn from the prior the "
             "filter is given), so it bounds what any later figure can be measured against."]
    md = "\n".join(rows) + "\n"
    (ROOT / "docs").mkdir(exist_ok=True)
    (ROOT / "docs" / "acceptance.md").write_text(md, encoding="utf-8")
    if not args.no_readme:
        splice(ROOT / "README.md", "acceptance", md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
