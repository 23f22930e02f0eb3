"""The simulator's clocks through the time base and the delay estimator, offline.

The plan `companion sim` plays (stamps in each device's clock, send times with the transport
delay) is received with a UDP-like delay, counted and mapped by the timing package, the array's
samples put in the flight controller's time base and the gyro interpolated there — the ingest
path the service follows — and the residual delay estimated from the result.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from companion.estimator.delay import estimate_delay
from companion.estimator.geometry import array_model
from companion.sim import loopback as lb
from companion.sim.reception import receive
from companion.sim.run import scenario_config, simulate_scenario
from companion.sim.scenario import load_scenario


@pytest.mark.parametrize(("scenario", "duration_s"), [("paper_clocks", 20.0), ("paper_clocks_delay", 30.0)])
def test_sim_clocks_through_the_time_base(scenario: str, duration_s: float) -> None:
    scen = replace(load_scenario(scenario), duration_s=duration_s)
    cfg = scenario_config(scen, None, None)
    run = simulate_scenario(scen, cfg, 5)
    plan = lb.make_plan(run, 1000.0, 10, fc_clock=scen.fc_clock, array_clock=scen.array_clock,
                        timesync=True, rng=np.random.default_rng(6))
    tb = receive(plan, np.random.default_rng(7))
    assert tb.array.counter.stats.resets == 0 and tb.array.counter.stats.missing == 0
    assert tb.fc.counter.stats.resets == 0 and tb.fc.counter.stats.missing == 0
    rel = tb.relation()
    assert rel is not None
    delay_s = scen.array_clock.delay_ms * 1e-3
    # The array's clock against the FC's: 2 s ahead, +150 ppm.  The FC answers TIMESYNC (its map
    # has no delay, not the 400 µs between a gyro sample's stamped centre and its sending); the
    # board does not, so the relation carries its link's 60 µs floor and the transport delay (the
    # delay estimator's part).
    assert rel.offset_at_fc_us(0.0) == pytest.approx(2.0e6 - delay_s * 1e6 - 60.0, abs=60.0)
    assert rel.drift_ppm == pytest.approx(150.0, abs=5.0)
    # Every array sample in FC time, the gyro interpolated there, as the service's grid does.
    n = plan.n_batches * plan.batch
    t_fc = tb.array_to_fc_us(np.arange(n))
    assert t_fc is not None
    truth_us = np.arange(n) * float(plan.dt_us)
    assert np.max(np.abs(t_fc - (truth_us + delay_s * 1e6 + 60.0))) < 60.0
    g_t = tb.fc.sample_stamp_us(np.arange(plan.gyro_t_us.size))
    gyro = np.column_stack([np.interp(t_fc, g_t, plan.gyro_rad_s[:, a]) for a in range(3)])
    keep = (t_fc > g_t[0]) & (t_fc < g_t[-1])
    model = array_model(cfg.array.positions_b_m, cfg.array.axes_b)
    est = estimate_delay(gyro[keep], run.meas.accel_m_s2[:n][keep], model, plan.dt_us * 1e-6)
    # What the delay estimator finds is what the time base left: the transport delay and the
    # board link's floor (compensated by the service once known).
    assert est.delay_s == pytest.approx(delay_s + 60.0e-6, abs=0.3e-3)
