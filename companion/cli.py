"""`companion run | sim | replay | bench | check | health | allan | layout | plot | calibrate | sim-record`:
the command line.

User errors (bad config, bad input file, unusable link) print one line to stderr and exit with
status 2; nothing a user can cause ends in a traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from typing import Any

from companion import __version__
from companion.errors import CompanionError
from companion.estimator.methods import labels
from companion.process import pause_gc, resume_gc
from companion.progress import progress_printer

EXIT_USER_ERROR = 2


def cmd_replay(args: argparse.Namespace) -> int:
    from companion.progress import terminal_progress
    from companion.replay import cli as replay_cli

    result = replay_cli.main(args, terminal_progress("replay", args.quiet))
    _emit(result, args.json)
    warning = replay_cli.fit_warning(result)
    if warning:
        print(f"companion: warning: {warning}", file=sys.stderr)
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from companion.service import run_service

    return run_service(args.config, link_url=args.link, duration_s=args.duration, stats_path=args.stats)


def cmd_sim(args: argparse.Namespace) -> int:
    from companion.sim.clock_cli import clock_overrides
    from companion.sim.loopback import run_loopback

    result = run_loopback(args.scenario, link_url=args.link, duration_s=args.duration, seed=args.seed,
                          score_path=args.score, config_path=args.config, gyro_rate_hz=args.gyro_rate,
                          accel_batch=args.accel_batch, clock_overrides=clock_overrides(args),
                          timesync=args.timesync, sim_state_hz=args.sim_state_rate,
                          accel_board=not args.no_accel_board)
    _emit(result, args.json)
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from companion.bench import run_bench

    result = run_bench(quick=args.quick, live=not args.no_live, progress=not args.json)
    _emit(result, args.json)
    return 0


def cmd_check(args: argparse.Namespace) -> int:
    from companion.config import load_config
    from companion.estimator.geometry import check_layout

    cfg = load_config(args.config)
    rep = check_layout(cfg.array.positions_b_m, cfg.array.axes_b, method=cfg.filter.method)
    _emit({"config": args.config, "method": cfg.filter.method, "channels": rep.channels,
           "force_free_rows": rep.rows, "observable_rates": rep.rate_rank,
           "omega_dot_leak_m": rep.omega_dot_leak_m, "ok": True}, args.json)
    return 0


def cmd_allan(args: argparse.Namespace) -> int:
    from companion.analysis import allan_cli

    out, as_json = allan_cli.run(args)
    print(json.dumps(out) if as_json else out)
    return 0


def cmd_layout(args: argparse.Namespace) -> int:
    from companion.analysis import layout_cli

    _emit(layout_cli.run(args), args.json)
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    from companion.analysis import plot

    _emit(plot.run(args.file, args.out, args.config, progress_printer("plot", not args.json)), args.json)
    return 0


def cmd_health(args: argparse.Namespace) -> int:
    from companion import health_cli

    return health_cli.main(args)


def _emit(result: dict[str, Any], as_json: bool) -> None:
    if as_json:
        print(json.dumps(result, indent=None, sort_keys=False))
    else:
        print(_format(result))


def _format(obj: Any, indent: int = 0) -> str:
    pad = "  " * indent
    if isinstance(obj, dict):
        lines = []
        for key, value in obj.items():
            if isinstance(value, dict):
                lines.append(f"{pad}{key}:")
                lines.append(_format(value, indent + 1))
            else:
                lines.append(f"{pad}{key}: {_scalar(value)}")
        return "\n".join(lines)
    return pad + _scalar(obj)


def _scalar(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, list):
        return "[" + ", ".join(_scalar(x) for x in v) + "]"
    return str(v)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="companion", description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--version", action="version", version=f"companion {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("replay", help="run an estimator offline on a simulated scenario or recorded samples")
    src = r.add_mutually_exclusive_group(required=True)
    src.add_argument("--scenario", help="scenario name (config/scenarios/) or path")
    src.add_argument("--input", help=".npz with t_s, gyro_rad_s, accel_m_s2 on one time grid")
    src.add_argument("--tlog", help=".tlog recording of a live run")
    r.add_argument("--config", help="filter config (default: the scenario's, else config/default.yaml)")
    r.add_argument("--method", choices=labels(), help="override filter.method")
    r.add_argument("--seed", type=int, default=1, help="simulation seed (scenario only)")
    r.add_argument("--duration", type=float, help="shorten the scenario to this many seconds")
    r.add_argument("--output", help="write the estimate at each filter update to this .npz")
    r.add_argument("--rest", action="store_true",
                   help="input starts at rest: seed the bias from the mean gyro over filter.align_s")
    r.add_argument("--check-live", action="store_true",
                   help="--tlog: also compare the replayed attitude with the one the service published")
    r.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    r.add_argument("--quiet", action="store_true", help="no progress line")
    r.set_defaults(func=cmd_replay)

    run = sub.add_parser("run", help="run the companion service on a MAVLink link")
    run.add_argument("--config", required=True)
    run.add_argument("--link", help="pymavlink connection string (overrides link.url)")
    run.add_argument("--duration", type=float, help="stop after this many seconds")
    run.add_argument("--stats", help="write the final statistics (JSON) to this file too")
    run.set_defaults(func=cmd_run)

    s = sub.add_parser("sim", help="loopback simulator: play flight controller and accelerometer board")
    s.add_argument("--scenario", required=True)
    s.add_argument("--link", required=True, help="pymavlink connection string to reach the companion")
    s.add_argument("--duration", type=float, help="seconds to play (default: the scenario's)")
    s.add_argument("--seed", type=int, default=1)
    s.add_argument("--score", help="write the score JSON to this file")
    s.add_argument("--config", help="config the companion runs (layout must match; default config)")
    s.add_argument("--gyro-rate", type=float, default=1000.0, help="HIGHRES_IMU rate, Hz")
    s.add_argument("--accel-batch", type=int, default=10, help="samples per ACCEL_ARRAY message")
    s.add_argument("--sim-state-rate", type=float, default=0.0, help="send SIM_STATE (truth) at this rate, Hz")
    s.add_argument("--no-accel-board", action="store_true", help="do not play the accelerometer board")
    s.add_argument("--json", action="store_true")
    from companion.sim.clock_cli import add_clock_options

    add_clock_options(s)
    s.set_defaults(func=cmd_sim)

    b = sub.add_parser("bench", help="measure replay speed, the filterpy baseline and the live loop")
    b.add_argument("--json", action="store_true")
    b.add_argument("--quick", action="store_true", help="shorter runs (for a smoke test)")
    b.add_argument("--no-live", action="store_true", help="skip the live loopback benchmark")
    b.set_defaults(func=cmd_bench)

    from companion.calibration import cli as calibration_cli
    from companion.sim import record

    calibration_cli.add_parser(sub)
    record.add_parser(sub)

    c = sub.add_parser("check", help="validate a config and its accelerometer layout")
    c.add_argument("--config", required=True)
    c.add_argument("--json", action="store_true")
    c.set_defaults(func=cmd_check)

    from companion.analysis import commands

    commands.add_allan(sub, cmd_allan)
    commands.add_layout(sub, cmd_layout)
    commands.add_plot(sub, cmd_plot)

    from companion.health_cli import add_parser as add_health

    add_health(sub).set_defaults(func=cmd_health)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    # `run` keeps the collector paused over its imports and start-up (the Service resumes it
    # once it is ready for the first sample); every other command gets it back before it starts.
    pause_gc()
    try:
        args = build_parser().parse_args(argv)
        if args.func is not cmd_run:
            resume_gc()
        code: int = args.func(args)
        return code
    except CompanionError as exc:
        print(f"companion: error: {exc}", file=sys.stderr)
        return EXIT_USER_ERROR
    except KeyboardInterrupt:
        return 130
    finally:
        resume_gc()


if __name__ == "__main__":
    sys.exit(main())
