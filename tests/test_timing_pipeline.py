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
from companion.replay import scenario_config, simulate_scenario
from companion.sim import loopback as lb
from companion.sim.scenario import load_scenario
from companion.timing.timebase import SourceClock, TimeBase
from companion.timing.timesync import TimesyncRequester, answer

LOCAL0_US = 3.0e9  # the service's monotonic clock at the start of playing


def _receive(plan: lb.Plan, rng: np.random.Generator) -> TimeBase:
    """Deliver the plan's HIGHRES_IMU and ACCEL_ARRAY with a 60 µs + exponential delay, and
    TIMESYNC round trips with the flight controller every 100 ms."""
    tb = TimeBase(SourceClock(1e6 / (plan.fs_hz / plan.decimation)), SourceClock(float(plan.dt_us)))
    g_arr = LOCAL0_US + plan.gyro_send_s * 1e6 + 60.0 + rng.exponential(150.0, plan.gyro_send_s.size)
    a_arr = LOCAL0_US + plan.accel_send_s * 1e6 + 60.0 + rng.exponential(150.0, plan.accel_send_s.size)
    events = sorted([(float(t), 0, i) for i, t in enumerate(a_arr)] + [(float(t), 1, i) for i, t in enumerate(g_arr)])
    req = TimesyncRequester(tag=191)
    next_sync = LOCAL0_US
    for local_us, kind, i in events:
        if kind == 0:
            tb.array.on_batch(int(plan.accel_t_us[i]), plan.batch, local_us)
        else:
            tb.fc.on_batch(int(plan.gyro_t_us[i]), 1, local_us)
        if local_us >= next_sync:
            next_sync += 100_000.0
            tc1, ts1 = req.request(round(local_us * 1e3))
            up, down = 60.0 + rng.exponential(150.0, 2)
            fc_us = round(plan.fc_clock.clock_now_s((local_us + up - LOCAL0_US) * 1e-6) * 1e6)
            reply = answer(tc1, ts1, fc_us * 1000)
            assert reply is not None
            rt = req.on_response(reply[0], reply[1], round((local_us + up + down) * 1e3))
            if rt is not None:
                tb.fc.on_round_trip(rt)
    return tb


@pytest.mark.parametrize(("scenario", "duration_s"), [("paper_clocks", 20.0), ("paper_clocks_delay", 30.0)])
def test_sim_clocks_through_the_time_base(scenario: str, duration_s: float) -> None:
    scen = replace(load_scenario(scenario), duration_s=duration_s)
    cfg = scenario_config(scen, None, None)
    run = simulate_scenario(scen, cfg, 5)
    plan = lb.make_plan(run, 1000.0, 10, fc_clock=scen.fc_clock, array_clock=scen.array_clock,
                        timesync=True, rng=np.random.default_rng(6))
    tb = _receive(plan, np.random.default_rng(7))
    assert tb.array.counter.stats.resets == 0 and tb.array.counter.stats.missing == 0
    assert tb.fc.counter.stats.resets == 0 and tb.fc.counter.stats.missing == 0
    rel = tb.relation()
    assert rel is not None
    delay_s = scen.array_clock.delay_ms * 1e-3
    # The array's clock against the FC's: 2 s ahead, +150 ppm; the map carries the transport
    # delay and the 60 µs link floor (the delay estimator's part).
    assert rel.offset_at_fc_us(0.0) == pytest.approx(2.0e6 - delay_s * 1e6 - 60.0, abs=200.0)
    assert rel.drift_ppm == pytest.approx(150.0, abs=5.0)
    # Every array sample in FC time, the gyro interpolated there, as the service's grid does.
    n = plan.n_batches * plan.batch
    t_fc = tb.array_to_fc_us(np.arange(n))
    assert t_fc is not None
    truth_us = np.arange(n) * float(plan.dt_us)
    assert np.max(np.abs(t_fc - (truth_us + delay_s * 1e6 + 60.0))) < 200.0
    g_t = tb.fc.sample_stamp_us(np.arange(plan.gyro_t_us.size))
    gyro = np.column_stack([np.interp(t_fc, g_t, plan.gyro_rad_s[:, a]) for a in range(3)])
    keep = (t_fc > g_t[0]) & (t_fc < g_t[-1])
    model = array_model(cfg.array.positions_b_m, cfg.array.axes_b)
    est = estimate_delay(gyro[keep], run.meas.accel_m_s2[:n][keep], model, plan.dt_us * 1e-6)
    assert est.delay_s == pytest.approx(delay_s + 60e-6, abs=0.5e-3)
