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
