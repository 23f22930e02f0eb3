"""The aligner: grid = accelerometer times, gyro interpolated, gaps/late/duplicates counted."""

from __future__ import annotations

import numpy as np
import pytest

from companion.ingest.grid import GridBlock, GridResampler, resampler_for


def _accel(t0: int, n: int, step: int = 200, channels: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """n samples from t0; channel c of the sample at time t is c*1000 + t/100 (easy to check)."""
    t = t0 + step * np.arange(n, dtype=np.int64)
    a = np.stack([c * 1000 + t / 100.0 for c in range(channels)], axis=1)
    return t, a


def _gyro(times: list[int], x: list[float]) -> tuple[np.ndarray, np.ndarray]:
    w = np.zeros((len(times), 3))
    w[:, 0] = x
    w[:, 1] = -np.asarray(x)
    return np.asarray(times, dtype=np.int64), w


def _one(blocks: list[GridBlock]) -> GridBlock:
    assert len(blocks) == 1
    return blocks[0]


def test_gyro_is_interpolated_to_the_accelerometer_times_by_hand() -> None:
    al = GridResampler(2, 200, max_gap_us=1_000_000)
    al.add_gyro(*_gyro([0, 1000, 2000], [0.0, 1.0, 3.0]))
    al.add_accel(*_accel(0, 10))
    b = _one(al.take())
    assert b.restart  # the first block starts the grid
    np.testing.assert_array_equal(b.t_us, [0, 200, 400, 600, 800, 1000, 1200, 1400, 1600, 1800])
    # x: 0 → 1 over 0..1000 µs, then 1 → 3 over 1000..2000 µs.
    np.testing.assert_allclose(b.gyro_rad_s[:, 0], [0, 0.2, 0.4, 0.6, 0.8, 1.0, 1.4, 1.8, 2.2, 2.6])
    np.testing.assert_allclose(b.gyro_rad_s[:, 1], -b.gyro_rad_s[:, 0])
    np.testing.assert_allclose(b.accel_m_s2[3], [6.0, 1006.0])
    assert not b.filled.any()


def test_a_sample_waits_until_the_gyro_brackets_it() -> None:
    al = GridResampler(2, 200, max_gap_us=1_000_000)
    al.add_gyro(*_gyro([0, 1000, 2000], [0.0, 1.0, 3.0]))
    al.add_accel(*_accel(0, 20))  # up to 3800 µs, gyro only to 2000
    assert _one(al.take()).t_us[-1] == 2000
    assert al.pending_accel == 9
    assert al.take() == []
    al.add_gyro(*_gyro([3000], [5.0]))
    b = _one(al.take())
    assert not b.restart
    np.testing.assert_array_equal(b.t_us, [2200, 2400, 2600, 2800, 3000])
    np.testing.assert_allclose(b.gyro_rad_s[:, 0], [3.4, 3.8, 4.2, 4.6, 5.0])
    assert al.counters.grid_samples == 16


def test_accelerometer_samples_before_the_first_gyro_are_skipped() -> None:
    al = GridResampler(2, 200, max_gap_us=1_000_000)
    al.add_accel(*_accel(0, 10))
    al.add_gyro(*_gyro([1000, 2000], [1.0, 1.0]))
    b = _one(al.take())
    assert b.t_us[0] == 1000
    assert al.counters.skipped == 5
    assert al.counters.accel_dropped == 0


def test_a_short_gap_is_filled_on_the_grid_and_counted() -> None:
    al = GridResampler(2, 200, max_gap_us=1_000_000)
    al.add_gyro(*_gyro(list(range(0, 7000, 1000)), [1.0] * 7))
    al.add_accel(*_accel(0, 10))
    al.add_accel(*_accel(4000, 10))  # 2000..3800 lost: one batch of 10
    b = _one(al.take())
    np.testing.assert_array_equal(b.t_us, 200 * np.arange(30))
    np.testing.assert_array_equal(np.flatnonzero(b.filled), np.arange(10, 20))
    # Bridged linearly between the neighbours (18 at 1800 µs, 40 at 4000 µs for channel 0).
    np.testing.assert_allclose(b.accel_m_s2[10, 0], 18 + (40 - 18) / 11)
    np.testing.assert_allclose(b.accel_m_s2[10:20, 0], b.t_us[10:20] / 100.0)
    assert al.counters.accel_dropped == 10
    assert al.counters.discontinuities == 0


def test_a_gap_across_two_takes_is_filled_too() -> None:
    al = GridResampler(2, 200, max_gap_us=1_000_000)
    al.add_gyro(*_gyro([0, 1000, 2000, 3000], [0.0] * 4))
    al.add_accel(*_accel(0, 10))
    assert _one(al.take()).t_us[-1] == 1800
    al.add_accel(*_accel(2400, 3))  # 2000 and 2200 lost
    b = _one(al.take())
    np.testing.assert_array_equal(b.t_us, [2000, 2200, 2400, 2600, 2800])
    np.testing.assert_array_equal(b.filled, [True, True, False, False, False])
    assert not b.restart
    assert al.counters.accel_dropped == 2


def test_a_long_gap_or_an_off_grid_time_is_a_discontinuity() -> None:
    al = GridResampler(2, 200, max_gap_us=5_000)
    al.add_gyro(*_gyro(list(range(0, 30_001, 1000)), [0.0] * 31))
    al.add_accel(*_accel(0, 10))
    al.add_accel(*_accel(12_000, 10))  # 10 ms gap > 5 ms
    al.add_accel(*_accel(14_100, 10))  # off the 200 µs grid
    blocks = al.take()
    assert [b.restart for b in blocks] == [True, True, True]
    assert [int(b.t_us[0]) for b in blocks] == [0, 12_000, 14_100]
    assert al.counters.discontinuities == 2
    assert not any(b.filled.any() for b in blocks)


def test_out_of_order_batches_are_sorted_while_they_wait() -> None:
    al = GridResampler(2, 200, max_gap_us=1_000_000)
    al.add_accel(*_accel(2000, 10))  # the second batch arrives first
    al.add_accel(*_accel(0, 10))
    al.add_gyro(*_gyro([0, 1000, 2000, 3000, 4000], [0.0] * 5))
    b = _one(al.take())
    np.testing.assert_array_equal(b.t_us, 200 * np.arange(20))
    np.testing.assert_allclose(b.accel_m_s2[:, 0], b.t_us / 100.0)
    c = al.counters
    assert (c.accel_dropped, c.late, c.duplicates) == (0, 0, 0)


def test_duplicates_and_late_samples_are_dropped_and_counted() -> None:
    al = GridResampler(2, 200, max_gap_us=1_000_000)
    al.add_gyro(*_gyro([0, 1000, 2000, 3000, 4000], [0.0] * 5))
    al.add_accel(*_accel(0, 10))
    al.add_accel(*_accel(0, 10))  # the same batch twice before the take
    assert _one(al.take()).t_us.size == 10
    assert al.counters.duplicates == 10
    al.add_accel(*_accel(1000, 5))  # already emitted, on the grid: duplicates
    al.add_accel(*_accel(1100, 2))  # already emitted time span, off the grid: late
    assert al.take() == []
    assert (al.counters.duplicates, al.counters.late) == (15, 2)
    # Gyro: a repeated sample and an old one.
    al.add_gyro(*_gyro([4000, 3500, 5000], [0.0, 0.0, 0.0]))
    assert (al.counters.duplicates, al.counters.late) == (16, 3)


def test_a_batch_arriving_after_its_gap_was_bridged_is_late_not_a_duplicate() -> None:
    """A lost-then-late ACCEL_ARRAY (its gap already bridged on the grid) was counted as a
    duplicate, so the statistics showed duplicates on a link that never sent one twice."""
    al = GridResampler(2, 200, max_gap_us=1_000_000)
    al.add_gyro(*_gyro([0, 1000, 2000, 3000, 4000, 5000], [0.0] * 6))
    al.add_accel(*_accel(0, 10))
    al.add_accel(*_accel(4000, 10))  # 2000–3800 missing: bridged when the grid moves on
    blocks = al.take()
    assert sum(int(b.filled.sum()) for b in blocks) == 10
    al.add_accel(*_accel(2000, 10))  # the missing batch, late
    assert al.take() == []
    assert (al.counters.late, al.counters.duplicates) == (10, 0)
    al.add_accel(*_accel(0, 10))  # a real repeat of a batch that was on the grid
    assert (al.counters.late, al.counters.duplicates) == (10, 10)


def test_missing_gyro_samples_are_counted() -> None:
    al = GridResampler(2, 200, max_gap_us=1_000_000)
    al.add_gyro(*_gyro([400, 1400, 2400, 3400], [0.0] * 4))  # learns the 1 ms period
    al.add_gyro(*_gyro([4400, 7400, 8400], [0.0] * 3))  # 5400 and 6400 missing
    assert al.counters.gyro_dropped == 2
    al.add_gyro(*_gyro([9400, 10_400, 11_400, 12_400], [0.0] * 4))
    assert al.counters.gyro_dropped == 2


def test_reset_starts_a_new_grid() -> None:
    al = GridResampler(2, 200, max_gap_us=1_000_000)
    al.add_gyro(*_gyro([0, 1000, 2000], [0.0] * 3))
    al.add_accel(*_accel(0, 5))
    al.take()
    al.reset()
    al.add_gyro(*_gyro([10_000, 11_000], [0.0] * 2))
    al.add_accel(*_accel(10_100, 5))  # a new phase is fine after a reset
    b = _one(al.take())
    assert b.restart and b.t_us[0] == 10_100


def test_chunking_does_not_change_the_grid(default_cfg: object) -> None:
    rng = np.random.default_rng(3)
    t_g = np.arange(400, 200_000, 1000, dtype=np.int64)
    w = rng.normal(size=(t_g.size, 3))
    t_a = np.arange(0, 200_000, 200, dtype=np.int64)
    a = rng.normal(size=(t_a.size, 6))
    whole = resampler_for(default_cfg)  # type: ignore[arg-type]
    whole.add_gyro(t_g, w)
    whole.add_accel(t_a, a)
    ref = whole.take()
    pieces = resampler_for(default_cfg)  # type: ignore[arg-type]
    out: list[GridBlock] = []
    gi = ai = 0
    while gi < t_g.size or ai < t_a.size:
        ng, na = int(rng.integers(1, 9)), int(rng.integers(1, 40))
        pieces.add_gyro(t_g[gi:gi + ng], w[gi:gi + ng])
        pieces.add_accel(t_a[ai:ai + na], a[ai:ai + na])
        gi, ai = gi + ng, ai + na
        out.extend(pieces.take())
    got_t = np.concatenate([b.t_us for b in out])
    ref_t = np.concatenate([b.t_us for b in ref])
    np.testing.assert_array_equal(got_t, ref_t)
    np.testing.assert_allclose(np.concatenate([b.gyro_rad_s for b in out]),
                               np.concatenate([b.gyro_rad_s for b in ref]), rtol=0, atol=1e-12)
    assert [b.restart for b in out].count(True) == 1


@pytest.mark.parametrize("interval", [0, -200])
def test_bad_interval_is_refused(interval: int) -> None:
    with pytest.raises(ValueError):
        GridResampler(2, interval, max_gap_us=1000)


def test_a_sensor_reboot_restarts_the_grid() -> None:
    al = GridResampler(2, 200, max_gap_us=5_000)
    al.add_gyro(*_gyro(list(range(1_000_000, 1_010_001, 1000)), [0.0] * 11))
    al.add_accel(*_accel(1_000_000, 20))
    assert _one(al.take()).restart
    # Both clocks restart from 0 (the flight controller and the board rebooted).
    al.add_gyro(*_gyro([0, 1000, 2000, 3000], [1.0] * 4))
    al.add_accel(*_accel(0, 10))
    b = _one(al.take())
    assert b.restart and b.t_us[0] == 0
    assert al.counters.discontinuities == 2 and al.counters.late == 0


def test_non_finite_samples_are_dropped_on_arrival() -> None:
    al = GridResampler(2, 200, max_gap_us=1_000_000)
    t, w = _gyro([0, 1000, 2000, 3000], [0.0, 1.0, 2.0, 3.0])
    w[1, 2] = np.nan
    al.add_gyro(t, w)
    t, a = _accel(0, 10)
    a[3, 1] = np.inf
    al.add_accel(t, a)
    b = _one(al.take())
    assert al.counters.non_finite == 2
    assert np.all(np.isfinite(b.gyro_rad_s)) and np.all(np.isfinite(b.accel_m_s2))
    assert b.filled[3]  # the dropped accelerometer sample is a one-sample gap
    np.testing.assert_allclose(b.gyro_rad_s[5, 0], 1.0)  # interpolated between 0 and 2000 µs
