"""Arguments of `companion allan | layout | plot` (no heavy imports: the parser is built on every start)."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import Any

Handler = Callable[[argparse.Namespace], int]


def add_allan(sub: Any, handler: Handler) -> None:
    p = sub.add_parser("allan", help="noise figures for the config from a still recording (Allan deviation)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--input", help=".npz with t_s, gyro_rad_s (n,3), accel_m_s2 (n,channels) on one grid")
    src.add_argument("--tlog", help=".tlog with the gyro (inputs.gyro of --config) and ACCEL_ARRAY")
    p.add_argument("--config", help="for --tlog: which gyro message to read (default config/default.yaml)")
    p.add_argument("--plot", help="save the log-log Allan deviation with the fitted lines to this .png")
    p.add_argument("--json", action="store_true", help='print {"sensors": {...}} with the config\'s keys')
    p.set_defaults(func=handler)


def add_layout(sub: Any, handler: Handler) -> None:
    p = sub.add_parser("layout", help="predicted attitude and bias accuracy of a layout along a motion")
    p.add_argument("--config", help="layout and sensor figures (default config/default.yaml)")
    motion = p.add_mutually_exclusive_group()
    motion.add_argument("--profile", help="simulator profile: paper (default), level, static, aggressive")
    motion.add_argument("--rate-deg-s", help="constant rate: |ω| about the body diagonal, or 'x,y,z' deg/s")
    motion.add_argument("--input", help="recording (.npz with t_s, gyro_rad_s): the motion of a real flight")
    p.add_argument("--seed", type=int, default=1, help="profile seed (the same trajectory as replay --seed)")
    p.add_argument("--duration", type=float, help="seconds (default 600; a recording: all of it)")
    p.add_argument("--plot", help="save the predicted 1σ against time to this .png")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.set_defaults(func=handler)


def add_plot(sub: Any, handler: Handler) -> None:
    p = sub.add_parser("plot", help="picture of a run: drift estimate ±σ, rates, attitude, health")
    p.add_argument("file", help="replay output (.npz from replay --output) or a recording (.tlog)")
    p.add_argument("--out", help="the .png to write (default: FILE with .png)")
    p.add_argument("--config", help="for a .tlog: the service's config (ids of its messages)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.set_defaults(func=handler)
