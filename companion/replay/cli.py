"""`companion replay`: dispatch to the scenario, .npz or .tlog replay."""

from __future__ import annotations

import argparse
import dataclasses
from typing import Any

import numpy as np

from companion.errors import ConfigError
from companion.progress import Progress


def main(args: argparse.Namespace, progress: Progress | None) -> dict[str, Any]:
    if args.scenario:
        return _scenario(args, progress)
    if args.input:
        from companion.replay.npz import replay_npz

        return replay_npz(args.input, args.config, args.method, args.output, args.rest, progress)
    from companion.replay.tlog import replay_tlog

    return replay_tlog(args.tlog, args.config, args.method, args.output, progress,
                       check_live=bool(getattr(args, "check_live", False)))


# Rejected by the NIS gate on at least this fraction of the filter windows: the samples do not fit
# the config at all (units, layout, rate), which the summary alone would not say.
MOSTLY_REJECTED = 0.5


def fit_warning(summary: dict[str, Any]) -> str | None:
    """A line for stderr when most filter windows were rejected (None: nothing to say)."""
    windows, rejected = summary.get("windows"), summary.get("rejected_windows")
    if not isinstance(windows, int) or not isinstance(rejected, int) or windows <= 0:
        return None
    if rejected < MOSTLY_REJECTED * windows:
        return None
    return (f"{rejected} of {windows} filter windows were rejected by the NIS gate: the samples do not fit "
            "the config (rad/s and m/s²? the array's layout and axes? filter.sample_rate_hz?)")


def _scenario(args: argparse.Namespace, progress: Progress | None) -> dict[str, Any]:
    from companion.replay.output import write_estimate
    from companion.replay.scenario import replay_scenario
    from companion.sim.run import scenario_config
    from companion.sim.scenario import load_scenario

    scenario = load_scenario(args.scenario)
    if args.duration is not None:
        if not args.duration > scenario.rest_s:
            raise ConfigError(f"--duration: must be longer than the scenario's rest ({scenario.rest_s:g} s)")
        scenario = dataclasses.replace(scenario, duration_s=float(args.duration))
    cfg = scenario_config(scenario, args.config, args.method)
    summary, run, win, alignment = replay_scenario(scenario, cfg, args.seed, progress)
    if args.output:
        idx = np.minimum(alignment.start_sample + win.end_sample, run.truth.t_s.shape[0] - 1)
        write_estimate(args.output, run.truth.t_s[idx], win)
        summary["output"] = args.output
    return summary
