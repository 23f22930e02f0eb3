"""Offline reception of a simulator plan: what the companion's time base makes of the stamps.

Delivers the plan's HIGHRES_IMU and ACCEL_ARRAY with a one-way delay (a floor plus an
exponential body, as on a loaded UDP link; the plan's send times already hold each device's
transport delay) and, optionally, TIMESYNC round trips with the flight controller every 100 ms,
into a ``companion.timing.TimeBase`` — the same calls the service makes per received message,
without sockets or real time.  ``tools/clock_replay.py`` and the timing tests use it.
"""

from __future__ import annotations

import numpy as np

from companion.sim.loopback import Plan
from companion.timing.timebase import SourceClock, TimeBase
from companion.timing.timesync import TimesyncRequester, answer

LOCAL0_US = 3.0e9  # the receiver's monotonic clock when the plan starts playing (arbitrary)
_TIMESYNC_PERIOD_US = 100_000.0


def receive(plan: Plan, rng: np.random.Generator, *, floor_us: float = 60.0, mean_us: float = 150.0,
            timesync: bool = True) -> TimeBase:
    """The time base after receiving the whole plan."""
    tb = TimeBase(SourceClock(1e6 / (plan.fs_hz / plan.decimation)), SourceClock(float(plan.dt_us)))
    g_arr = LOCAL0_US + plan.gyro_send_s * 1e6 + floor_us + rng.exponential(mean_us, plan.gyro_send_s.size)
    a_arr = LOCAL0_US + plan.accel_send_s * 1e6 + floor_us + rng.exponential(mean_us, plan.accel_send_s.size)
    order = np.argsort(np.concatenate((a_arr, g_arr)), kind="stable")
    n_a = a_arr.size
    req = TimesyncRequester(tag=191)
    next_sync = LOCAL0_US
    fc = plan.fc_clock
    for e in order.tolist():
        if e < n_a:
            local_us = float(a_arr[e])
            tb.array.on_batch(int(plan.accel_t_us[e]), plan.batch, local_us)
        else:
            local_us = float(g_arr[e - n_a])
            tb.fc.on_batch(int(plan.gyro_t_us[e - n_a]), 1, local_us)
        if timesync and local_us >= next_sync:
            next_sync += _TIMESYNC_PERIOD_US
            tc1, ts1 = req.request(round(local_us * 1e3))
            up, down = floor_us + rng.exponential(mean_us, 2)
            t_s = (local_us + up - LOCAL0_US) * 1e-6
            if bool(fc.silent(np.array([t_s]))[0]):
                continue
            fc_us = round(fc.clock_now_s(t_s) * 1e6)
            if fc_us <= 0:
                continue
            reply = answer(tc1, ts1, fc_us * 1000)
            if reply is None:
                continue
            rt = req.on_response(reply[0], reply[1], round((local_us + up + down) * 1e3))
            if rt is not None:
                tb.fc.on_round_trip(rt)
    return tb
