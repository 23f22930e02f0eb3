"""The flight controller's gyro sample interval, learnt from its first stamps, under stamp jitter.

HIGHRES_IMU carries no sample interval: the clock model learns it from the first stamps, and the
FC's sample counter then places every stamp by its index on that grid.  A learnt interval a few
per cent off (the median of 16 steps under ±100 µs of jitter was 1025 µs for 1000) put the
counter's grid off faster than its fit could follow: samples were counted missing and duplicated
by the thousand in a 20 s run.  Stamps here jitter as a real flight controller's do (uniform ±J,
or Gaussian), around a clock that drifts, with duplicated and reordered packets at the start.
"""

from __future__ import annotations

import numpy as np
import pytest

from companion.ingest.clocks import ClockModel, StampGate, learnt_interval_us

N = 20_000  # 20 s of a 1 kHz gyro


def _gyro_stamps(rng: np.random.Generator, interval_us: float, jitter: str, size_us: float) -> np.ndarray:
    t = 5e6 + np.arange(N) * interval_us
    noise = rng.uniform(-size_us, size_us, N) if jitter == "uniform" else rng.normal(0.0, size_us, N)
    return np.asarray(t + noise, dtype=np.int64)


@pytest.mark.parametrize(("jitter", "size_us"), [("uniform", 100.0), ("uniform", 300.0), ("gauss", 100.0)])
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_jittered_gyro_stamps_lose_and_duplicate_nothing(jitter: str, size_us: float, seed: int) -> None:
    """20 s of a 1 kHz gyro; while the interval is learnt one packet comes twice, two swap places
    and one is lost: that one is the only sample counted missing."""
    rng = np.random.default_rng(seed)
    interval = 1000.0 * (1 + 80e-6)  # the FC's clock gains 80 ppm on the board's
    t_fc = _gyro_stamps(rng, interval, jitter, size_us)
    order = list(range(N))
    order.insert(10, 9)  # duplicated
    order[20], order[21] = order[21], order[20]  # reordered
    order.remove(40)  # lost
    cm = ClockModel(200, 0.0)
    for k in order:
        local = 1e9 + k * 1000.0 + 400.0 + rng.uniform(0.0, 200.0)  # arrival: link delay and its jitter
        cm.on_gyro(int(t_fc[k]), local)
        if k % 2 == 1:  # an ACCEL_ARRAY of 10 samples every 2 ms, on the board's clock
            cm.on_array_batch(int(1e6 + (k // 2) * 2000), 10, local + 50.0)
    st = cm.fc.counter.stats
    # Gaps: the lost sample, and the reordered pair's skip (filled when the late one came: net
    # missing 1).  The copy is a duplicate, the reordered one late.
    assert (st.missing, st.gaps, st.duplicates, st.late, st.resets) == (1, 2, 1, 1, 0)
    assert cm.gyro_missing == 1
    assert cm.fc.counter.interval_us == pytest.approx(interval, rel=1e-4)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_the_learnt_interval_is_close_enough_for_the_counter(seed: int) -> None:
    """The first 64 stamps, a duplicated and a reordered packet among them: within 1 % under ±30 %
    of jitter, and with two lost under ±10 % (the median step of 16 stamps was up to 8 % off
    under ±30 %); the counter's own fit does the rest."""
    rng = np.random.default_rng(seed)
    for interval in (1000.0, 2500.0, 4000.0):
        for jitter, lost in ((0.3, ()), (0.1, (30, 45))):
            t = list(_gyro_stamps(rng, interval, "uniform", jitter * interval)[:66])
            t.insert(10, t[9])  # duplicated
            t[20], t[21] = t[21], t[20]  # reordered
            for i in lost:
                del t[i]
            assert learnt_interval_us([int(v) for v in t[:64]]) == pytest.approx(interval, rel=1e-2)


def test_stock_hardware_gate_admits_a_jittered_stream() -> None:
    rng = np.random.default_rng(4)
    t = _gyro_stamps(rng, 2500.0, "uniform", 700.0)[:4000]  # a 400 Hz IMU, ±0.7 ms
    gate = StampGate()
    admitted = [gate.admit(int(s), 1e9 + k * 2500.0 + 300.0) for k, s in enumerate(t)]
    assert all(admitted)
    assert gate.source is not None and gate.source.counter.stats.missing == 0
