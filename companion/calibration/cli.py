"""`companion calibrate --input cal.npz --config cfg.yaml --output calibrated.yaml [--json]`."""

from __future__ import annotations

import argparse
import json
from typing import Any


def add_parser(sub: Any) -> None:
    c = sub.add_parser("calibrate", help="fit the array's axes, scale factors and offsets from a pose recording")
    c.add_argument("--input", required=True, help=".npz with t_s, gyro_rad_s, accel_m_s2, fc_accel_m_s2")
    c.add_argument("--config", required=True, help="the config whose array is calibrated")
    c.add_argument("--output", help="write the calibrated config here (YAML)")
    c.add_argument("--json", action="store_true", help="print the report as one JSON object")
    c.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from companion.calibration.tool import calibrate

    report = calibrate(args.input, args.config, args.output)
    print(json.dumps(report) if args.json else summary(report))
    return 0


def summary(r: dict[str, Any]) -> str:
    lines = [f"{r['poses']} poses in {r['still_segments']} still segments over {r['duration_s']:.0f} s; "
             f"coverage: smallest singular value {r['coverage']['min_singular_value']:.3f}, "
             f"condition number {r['coverage']['condition_number']:.2f}",
             "channel  axis change  axis 1σ    scale        scale 1σ   bias        residual rms",
             "         (mrad)       (mrad)                  (ppm)      (m/s²)      (m/s²)"]
    for c in r["channels"]:
        lines.append(f"{c['name']:<8} {c['axis_change_mrad']:>10.3f}  {c['axis_sigma_mrad']:>8.4f}  "
                     f"{c['scale']:>11.7f}  {c['scale_sigma_ppm']:>8.0f}  {c['bias_m_s2']:>+10.5f}  "
                     f"{c['residual_rms_m_s2']:>10.2e}")
    g = r["gyro"]
    lines.append(f"gyro ({g['turns']} turns): scale factor errors "
                 + ", ".join(f"{v * 100:+.3f} ± {s * 100:.3f} %" for v, s in
                             zip(g["scale_factor"], g["scale_factor_sigma"], strict=True)))
    if g["priors_written"]:
        lines.append("priors written: " + ", ".join(f"sensors.gyro.{k} = {v:.3g}"
                                                     for k, v in g["priors_written"].items()))
    if g["not_determined"]:
        lines.append("not determined (not written): " + ", ".join(g["not_determined"]))
    lines += [f"warning: {w}" for w in r["warnings"]]
    if r["output"]:
        lines.append(f"wrote {r['output']}")
    return "\n".join(lines)
