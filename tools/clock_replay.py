"""The two-clocks pipeline offline: a scenario's device clocks through the time base, the gyro
interpolated at the array's samples in the flight controller's time base, the filter run on
that, against the same filter on ideal times.

What the service's ingest does per message, without sockets or real time: the simulator's plan
(stamps in each device's clock, sends with the transport delay) is received with a 60 µs +
exponential(150 µs) one-way delay and TIMESYNC with the flight controller every 100 ms
(``companion.sim.reception``); every array sample is mapped into FC time
(``TimeBase.array_to_fc_us``); the 1 kHz gyro (its de-jittered stamps) is interpolated there;
the residual delay is estimated (``estimator.delay``) and the run repeated with it compensated.

    .venv/bin/python tools/clock_replay.py --scenario paper_clocks_delay [--duration 120]
                                           [--seed 1] [--method ekf] [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.config import Config
from companion.estimator.delay import estimate_delay
from companion.estimator.geometry import array_model
from companion.replay.scenario import filter_run, scenario_alignment, score, series
from companion.sim import loopback as lb
from companion.sim.clocks import relative
from companion.sim.reception import receive
from companion.sim.run import SimulatedRun, scenario_config, simulate_scenario
from companion.sim.scenario import load_scenario

Array = NDArray[np.float64]


def _interp(t_us: NDArray[Any], g_t_us: NDArray[Any], gyro: Array) -> Array:
    return np.column_stack([np.interp(t_us, g_t_us, gyro[:, a]) for a in range(3)])


def _final_angle(cfg: Config, run: SimulatedRun, gyro: Array, accel: Array) -> float:
    alignment = scenario_alignment(run, cfg)
    win, _ = filter_run(cfg, alignment, gyro, accel)
    return round(float(score(series(run, alignment, win), win)["attitude_error_deg"]["final"]["angle"]), 4)


def clock_replay(scenario: str, duration_s: float | None, seed: int, method: str | None) -> dict[str, Any]:
    scen = load_scenario(scenario)
    if duration_s is not None:
        scen = replace(scen, duration_s=duration_s)
    cfg = scenario_config(scen, None, method)
    run = simulate_scenario(scen, cfg, seed)
    plan = lb.make_plan(run, 1000.0, 10, fc_clock=scen.fc_clock, array_clock=scen.array_clock, timesync=True,
                        rng=np.random.default_rng((seed, 1)))
    ideal = lb.make_plan(run, 1000.0, 10)
    tb = receive(plan, np.random.default_rng((seed, 2)), timesync=scen.timesync)
    n = plan.n_batches * plan.batch
    accel = run.meas.accel_m_s2[:n]
    grid_us = np.arange(n) * float(plan.dt_us)
    t_fc = tb.array_to_fc_us(np.arange(n))
    rel = tb.relation()
    if t_fc is None or rel is None:
        raise SystemExit("no clock map: the plan delivered nothing")
    if scen.array_clock.reboot_s is not None or scen.fc_clock.reboot_s is not None:
        raise SystemExit("clock_replay maps one epoch: use a scenario without reboots")
    g_t = tb.fc.sample_stamp_us(np.arange(plan.gyro_t_us.size))
    gyro = _interp(t_fc, g_t, plan.gyro_rad_s)
    keep = (t_fc > g_t[0]) & (t_fc < g_t[-1])
    model = array_model(cfg.array.positions_b_m, cfg.array.axes_b)
    est = estimate_delay(gyro[keep], accel[keep], model, plan.dt_us * 1e-6)
    tb.array_delay_us = est.delay_s * 1e6
    t_comp = tb.array_to_fc_us(np.arange(n))
    assert t_comp is not None
    true_offset_us, true_drift_ppm = relative(scen.array_clock, scen.fc_clock)
    return {
        "scenario": scen.name, "duration_s": scen.duration_s, "seed": seed, "method": cfg.filter.method,
        "clock": {"offset_us_at_fc0": round(rel.offset_at_fc_us(0.0), 3), "true_offset_us_at_fc0": true_offset_us,
                  "drift_ppm": round(rel.drift_ppm, 4), "true_drift_ppm": true_drift_ppm,
                  "fc_source": tb.fc.summary()["clock_source"],
                  "max_abs_sample_time_error_us": round(float(np.max(np.abs(t_fc - grid_us))), 3)},
        "array": tb.array.summary(), "flight_controller": tb.fc.summary(),
        "delay_estimate_ms": round(est.delay_s * 1e3, 4), "delay_std_ms": round(est.std_s * 1e3, 4),
        "true_array_delay_ms": scen.array_clock.delay_ms,
        "final_attitude_error_deg": {
            "ideal_times": _final_angle(cfg, run, _interp(grid_us, ideal.gyro_t_us.astype(float), ideal.gyro_rad_s),
                                        accel),
            "clock_maps": _final_angle(cfg, run, gyro, accel),
            "clock_maps_delay_compensated": _final_angle(cfg, run, _interp(t_comp, g_t, plan.gyro_rad_s), accel),
        },
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--scenario", default="paper_clocks_delay")
    p.add_argument("--duration", type=float)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--method", choices=("ekf", "paper", "off"))
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    result = clock_replay(args.scenario, args.duration, args.seed, args.method)
    print(json.dumps(result, indent=None if args.json else 1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
