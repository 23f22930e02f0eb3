"""`companion calibrate --input cal.npz|--tlog rec.tlog|--link URL --config cfg.yaml --output out.yaml [--json]`.

Three sources of the same pose recording, fitted the same way (``tool.calibrate_recording``): an
.npz of arrays, a tlog of the service (HIGHRES_IMU and ACCEL_ARRAY through its ingest path), or
the link itself, live, guiding the poses by STATUSTEXT.
"""

from __future__ import annotations

import argparse
import json
from typing import Any


def add_parser(sub: Any) -> None:
    c = sub.add_parser("calibrate", help="fit the array's axes, scale factors and offsets from a pose recording")
    source = c.add_mutually_exclusive_group(required=True)
    source.add_argument("--input", help=".npz with t_s, gyro_rad_s, accel_m_s2, fc_accel_m_s2")
    source.add_argument("--tlog", help="a recording of the service (link.tlog): HIGHRES_IMU and ACCEL_ARRAY")
    source.add_argument("--link", help="live: a MAVLink connection string (udpin:0.0.0.0:14550, /dev/ttyAMA0); "
                                       "the poses are guided by STATUSTEXT")
    c.add_argument("--timeout-s", type=float, default=None, help="--link: give up after this long (default 600)")
    c.add_argument("--hold-s", type=float, default=None,
                   help="--link: each pose must be still this long (default 2)")
    c.add_argument("--config", required=True, help="the config whose array is calibrated")
    c.add_argument("--output", help="write the calibrated config here (YAML)")
    c.add_argument("--json", action="store_true", help="print the report as one JSON object")
    c.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from companion.calibration import tool
    from companion.errors import CompanionError

    live_only = [name for name, value in (("--timeout-s", args.timeout_s), ("--hold-s", args.hold_s))
                 if value is not None]
    if live_only and not args.link:
        raise CompanionError(f"{', '.join(live_only)}: only with --link")
    if args.link:
        from companion.calibration.live import DEFAULT_HOLD_S, DEFAULT_TIMEOUT_S, calibrate_live

        report = calibrate_live(args.link, args.config, args.output,
                                timeout_s=DEFAULT_TIMEOUT_S if args.timeout_s is None else args.timeout_s,
                                hold_s=DEFAULT_HOLD_S if args.hold_s is None else args.hold_s)
    elif args.tlog:
        report = tool.calibrate_tlog(args.tlog, args.config, args.output)
    else:
        report = tool.calibrate(args.input, args.config, args.output)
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
        # Written only with --output; without it they are what would be written.
        lines.append(("priors written: " if r["output"] else "priors (not written, no --output): ")
                     + ", ".join(f"sensors.gyro.{k} = {v:.3g}" for k, v in g["priors_written"].items()))
    if g["not_determined"]:
        lines.append("not determined (not written): " + ", ".join(g["not_determined"]))
    lines += [f"warning: {w}" for w in r["warnings"]]
    if r["output"]:
        lines.append(f"wrote {r['output']}")
    return "\n".join(lines)
