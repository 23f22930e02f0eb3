"""`companion sim-record --scenario NAME --output FILE`: a simulated recording as an .npz or .tlog.

An .npz holds `t_s`, `gyro_rad_s`, `accel_m_s2`, `fc_accel_m_s2` and `q0_nb` — what `companion
calibrate --input` (for a `calibration_poses` scenario) and `companion replay --input` read.  A
.tlog holds what the service's `link.tlog` would record of `companion sim` playing the scenario
(HIGHRES_IMU, ACCEL_ARRAY, ATTITUDE, HEARTBEAT, each device stamping in the scenario's clocks),
written without playing it in real time: what `calibrate --tlog` and `replay --tlog` read.
`--truth FILE.json` also writes what the sensors really were, to judge a calibration by.
"""

from __future__ import annotations

import argparse
import json
from typing import Any


def add_parser(sub: Any) -> None:
    r = sub.add_parser("sim-record", help="simulate a scenario and write its sensor samples to an .npz")
    r.add_argument("--scenario", required=True, help="scenario name (config/scenarios/) or path")
    r.add_argument("--output", required=True, help=".npz (or .tlog: the messages companion sim would send) to write")
    r.add_argument("--gyro-rate", type=float, default=1000.0, help=".tlog: HIGHRES_IMU rate (Hz)")
    r.add_argument("--accel-batch", type=int, default=10, help=".tlog: samples per ACCEL_ARRAY")
    r.add_argument("--config", help="config for the layout and sensors the truth defaults to "
                                    "(default: the scenario's, else config/default.yaml)")
    r.add_argument("--seed", type=int, default=1)
    r.add_argument("--duration", type=float, help="shorten the scenario to this many seconds")
    r.add_argument("--truth", help="also write the sensors' truth (axes, gains, offsets, gyro K and G) as JSON")
    r.add_argument("--json", action="store_true")
    r.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    result = record(args.scenario, args.output, config_path=args.config, seed=args.seed,
                    duration_s=args.duration, truth_path=args.truth, gyro_rate_hz=args.gyro_rate,
                    accel_batch=args.accel_batch)
    print(json.dumps(result) if args.json else "\n".join(f"{k}: {v}" for k, v in result.items()))
    return 0


def record(scenario_name: str, output: str, *, config_path: str | None = None, seed: int = 1,
           duration_s: float | None = None, truth_path: str | None = None, gyro_rate_hz: float = 1000.0,
           accel_batch: int = 10) -> dict[str, Any]:
    import dataclasses
    from pathlib import Path

    import numpy as np

    from companion.config import default_config_path, load_config
    from companion.errors import ConfigError, InputDataError
    from companion.sim.run import play
    from companion.sim.scenario import load_scenario

    scenario = load_scenario(scenario_name)
    if duration_s is not None:
        if not duration_s > scenario.rest_s:
            raise ConfigError(f"--duration: must be longer than the scenario's rest ({scenario.rest_s:g} s)")
        scenario = dataclasses.replace(scenario, duration_s=float(duration_s))
    cfg = load_config(config_path or scenario.config_path or default_config_path())
    truth, meas = play(scenario, cfg.array, cfg.sensors, seed)
    extra: dict[str, Any] = {}
    if output.endswith(".tlog"):
        import time

        from companion.errors import LinkError
        from companion.sim.loopback import CLOCK_SEED, make_plan, write_tlog
        from companion.sim.run import SimulatedRun

        plan = make_plan(SimulatedRun(scenario, truth, meas), gyro_rate_hz, accel_batch,
                         fc_clock=scenario.fc_clock, array_clock=scenario.array_clock, timesync=False,
                         rng=np.random.default_rng((seed, CLOCK_SEED)))
        try:
            Path(output).unlink(missing_ok=True)  # a new recording (the writer appends)
            extra["records"] = write_tlog(plan, output, time.time_ns() // 1000)
        except (OSError, LinkError) as exc:
            raise InputDataError(f"{output}: cannot write ({exc})") from None
    else:
        try:
            np.savez(output, t_s=meas.t_s, gyro_rad_s=meas.gyro_rad_s, accel_m_s2=meas.accel_m_s2,
                     fc_accel_m_s2=meas.fc_accel_m_s2, q0_nb=truth.q_nb[0])
        except OSError as exc:
            raise InputDataError(f"{output}: cannot write ({exc.strerror})") from None
    if truth_path:
        st = meas.sensor_truth
        doc = {"scenario": scenario.name, "seed": seed, "latitude_deg": scenario.latitude_deg,
               "axes_true_b": st.axes_true_b.tolist(), "accel_gain": st.accel_gain.tolist(),
               "accel_bias_const_m_s2": st.accel_bias_const_m_s2.tolist(),
               "gyro_error_matrix": st.gyro_error_matrix.tolist(),
               "gyro_g_sensitivity_rad_s_per_m_s2": st.gyro_g_sensitivity.tolist(),
               "gyro_bias_const_rad_s": st.gyro_bias_const_rad_s.tolist()}
        try:
            Path(truth_path).write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
        except OSError as exc:
            raise InputDataError(f"{truth_path}: cannot write ({exc.strerror})") from None
    return {"scenario": scenario.name, "seed": seed, "samples": int(meas.t_s.shape[0]),
            "sample_rate_hz": scenario.sample_rate_hz, "output": output, "truth": truth_path, **extra}
