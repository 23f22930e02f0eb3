"""`companion sim` options for the devices' clocks (no heavy imports: the parser is built at
every start of the command line)."""

from __future__ import annotations

import argparse
from typing import Any

# (option suffix, DeviceClock key, type, help)
_OPTIONS: tuple[tuple[str, str, Any, str], ...] = (
    ("offset", "offset_s", float, "clock offset from the simulation's time, s"),
    ("drift-ppm", "drift_ppm", float, "clock drift, ppm (+: the clock gains)"),
    ("jitter-us", "jitter_us", float, "stamp jitter, µs (uniform ±, or σ with --*-jitter gauss)"),
    ("jitter", "jitter", str, "jitter distribution: uniform | gauss"),
    ("rounding", "rounding", str, "µs stamps: nearest | floor (int() of a float, as firmware does)"),
    ("reboot", "reboot_s", float, "reboot at this simulation time, s (the clock restarts at 0)"),
    ("reboot-outage", "reboot_outage_s", float, "silence while rebooting, s"),
    ("delay-ms", "delay_ms", float, "transport delay of every message, ms"),
)
DEVICES = (("fc", "flight_controller", "flight controller"), ("array", "array", "accelerometer board"))


def add_clock_options(parser: argparse.ArgumentParser) -> None:
    """--fc-* and --array-* clock options (each overrides the scenario's clocks section)."""
    for prefix, _, label in DEVICES:
        group = parser.add_argument_group(f"{label} clock")
        for suffix, key, kind, text in _OPTIONS:
            group.add_argument(f"--{prefix}-{suffix}", dest=f"clock_{prefix}_{key}", type=kind, default=None,
                               help=text)
    parser.add_argument("--timesync", action=argparse.BooleanOptionalAction, default=None,
                        help="the flight controller answers TIMESYNC in its own clock (default: the scenario's)")


def clock_overrides(args: argparse.Namespace) -> dict[str, dict[str, Any]]:
    """The clock options given, as {device: {DeviceClock key: value}}."""
    out: dict[str, dict[str, Any]] = {}
    for prefix, device, _ in DEVICES:
        values = {key: getattr(args, f"clock_{prefix}_{key}") for _, key, _, _ in _OPTIONS
                  if getattr(args, f"clock_{prefix}_{key}", None) is not None}
        if values:
            out[device] = values
    return out
