"""SampleCounter: sample indices from jittered, rounded, drifting stamps; gaps, late batches, resets."""

from __future__ import annotations

import numpy as np
import pytest

from companion.timing.counter import Kind, PySampleCounter, SampleCounter
from companion.timing.counter import compiled as counter_compiled

FS = 5000.0
BATCH = 10


def _board_stamps(n_batches: int, rng: np.random.Generator, *, offset_s: float = 2.0, ppm: float = 150.0,
                  jitter_us: float = 40.0) -> np.ndarray:
    """First-sample stamps as firmware makes them: int() of a float, jittered, drifting."""
    t_s = np.arange(n_batches) * BATCH / FS
    jitter_s = rng.uniform(-jitter_us, jitter_us, n_batches) * 1e-6
    return np.floor((offset_s + t_s * (1 + ppm * 1e-6) + jitter_s) * 1e6).astype(np.int64)


def test_hand_computed_batches() -> None:
    c = SampleCounter(200.0)
    v = c.observe(1_000_000, 10)
    assert (v.kind, v.epoch, v.index) == (Kind.FIRST, 0, 0)
    # 1 µs below and above the grid (rounding), then 60 µs late (jitter): still the next batch.
    for stamp, index in ((1_001_999, 10), (1_004_001, 20), (1_006_060, 30)):
        v = c.observe(stamp, 10)
        assert (v.kind, v.index, v.missing) == (Kind.NEXT, index, 0)
    # Two batches (20 samples) lost: a gap of exactly 20 samples.
    v = c.observe(1_012_000, 10)
    assert (v.kind, v.index, v.missing) == (Kind.GAP, 60, 20)
    # The first batch again: a duplicate; the grid does not move.
    v = c.observe(1_000_000, 10)
    assert v.kind is Kind.DUPLICATE and v.index == 0 and c.next_index == 70
    assert c.stats.gaps == 1 and c.stats.missing == 20 and c.stats.duplicates == 1


@pytest.mark.parametrize("ppm", [-200.0, 0.0, 150.0, 200.0])
def test_never_restarts_under_jitter_rounding_and_drift_over_120_s(ppm: float) -> None:
    rng = np.random.default_rng(int(ppm) + 1000)
    n = int(120 * FS / BATCH)
    stamps = _board_stamps(n, rng, ppm=ppm)
    c = SampleCounter(200.0)
    kinds = [c.observe(int(s), BATCH).kind for s in stamps]
    assert kinds[0] is Kind.FIRST and all(k is Kind.NEXT for k in kinds[1:])
    assert c.next_index == n * BATCH
    assert c.rate_ppm == pytest.approx(ppm, abs=1.0)
    assert c.stats.max_abs_deviation_us < 100.0  # less than half an interval
    # The fitted stamps are de-jittered: within a few µs of the noise-free stamps.
    k = np.array([0, n // 2, n - 1]) * BATCH
    clean = (2.0 + k / FS * (1 + ppm * 1e-6)) * 1e6
    fitted = np.array([c.stamp_us(float(i)) for i in k])
    assert np.max(np.abs(fitted - clean)) < 5.0


def test_single_sample_messages_at_1_khz() -> None:
    rng = np.random.default_rng(3)
    t_s = (np.arange(60_000) * 5 + 2) / FS
    stamps = np.floor((t_s * (1 - 120e-6) + rng.uniform(-40e-6, 40e-6, t_s.size)) * 1e6).astype(np.int64)
    c = SampleCounter(1000.0)
    kinds = {c.observe(int(s)).kind for s in stamps}
    assert kinds == {Kind.FIRST, Kind.NEXT}
    assert c.rate_ppm == pytest.approx(-120.0, abs=1.0)


@pytest.mark.parametrize("lost", [1, 7, 250])
def test_genuine_gap_of_k_batches_is_counted(lost: int) -> None:
    rng = np.random.default_rng(lost)
    stamps = _board_stamps(3000, rng)
    keep = np.ones(stamps.size, dtype=bool)
    keep[1000:1000 + lost] = False
    c = SampleCounter(200.0)
    verdicts = [c.observe(int(s), BATCH) for s in stamps[keep]]
    gaps = [v for v in verdicts if v.kind is Kind.GAP]
    assert len(gaps) == 1
    assert gaps[0].missing == lost * BATCH and gaps[0].index == (1000 + lost) * BATCH
    assert c.stats.resets == 0 and c.next_index == 3000 * BATCH


def test_reordered_batches_are_late_not_lost() -> None:
    rng = np.random.default_rng(5)
    stamps = _board_stamps(200, rng)
    order = np.arange(200)
    order[[50, 51]] = order[[51, 50]]
    c = SampleCounter(200.0)
    kinds = [c.observe(int(stamps[i]), BATCH).kind for i in order]
    assert kinds[50] is Kind.GAP and kinds[51] is Kind.LATE
    assert c.stats.missing == 0 and c.stats.late == 1 and c.stats.resets == 0


def test_reboot_resets_and_keeps_the_interval() -> None:
    rng = np.random.default_rng(6)
    before = _board_stamps(3000, rng)  # 6 s
    after = _board_stamps(2000, rng, offset_s=0.35)  # rebooted: the clock restarts near 0
    c = SampleCounter(200.0)
    for s in before:
        c.observe(int(s), BATCH)
    ppm_before = c.rate_ppm
    v = c.observe(int(after[0]), BATCH)
    assert (v.kind, v.epoch, v.index) == (Kind.RESET, 1, 0)
    assert c.rate_ppm == pytest.approx(ppm_before, abs=1e-9)  # same oscillator
    kinds = {c.observe(int(s), BATCH).kind for s in after[1:]}
    assert kinds == {Kind.NEXT} and c.stats.resets == 1


def test_far_ahead_and_small_back_jumps_resync() -> None:
    c = SampleCounter(200.0, max_gap_us=1_000_000, max_back_us=500_000, max_consecutive_late=3)
    for k in range(100):
        c.observe(k * 2000, BATCH)
    assert c.observe(100 * 2000 + 5_000_000, BATCH).kind is Kind.RESET  # 5 s ahead
    base = 100 * 2000 + 5_000_000
    for k in range(1, 50):
        assert c.observe(base + k * 2000, BATCH).kind is Kind.NEXT
    # 0.1 s back (less than max_back_us): behind the grid at first (stamps seen before), then
    # a re-sync after max_consecutive_late such batches.
    back = base + 49 * 2000 - 100_000
    kinds = [c.observe(back + k * 2000, BATCH).kind for k in range(6)]
    assert set(kinds[:3]) <= {Kind.LATE, Kind.DUPLICATE}
    assert kinds[3] is Kind.RESET and kinds[4:] == [Kind.NEXT] * 2
    assert c.epoch == 2


def test_bad_arguments() -> None:
    with pytest.raises(ValueError):
        SampleCounter(0.0)
    with pytest.raises(ValueError):
        SampleCounter(200.0).observe(0, 0)


# ---------------------------------------------------------------------------------------------
# The compiled core (_clockfast.CounterCore) against the Python one (counter._PyCore).

_STATE = ("_interval", "_w", "_mk", "_ms", "_ckk", "_cks", "_lam", "_lam_step", "_last_k", "_next",
          "_origin_us", "_consecutive_late", "_prior_us", "epoch")


def _hostile_stream(rng: np.random.Generator, n: int) -> list[tuple[int, int]]:
    """(stamp, count) batches with everything a link does to them: jitter, drift, losses, reorders,
    duplicates, jumps ahead and back (reboots), stray stamps, other batch sizes."""
    out: list[tuple[int, int]] = []
    t = float(rng.integers(0, 10**12))
    ppm = rng.uniform(-300, 300)
    for _ in range(n):
        count = int(rng.choice([1, 10, 10, 10, 7]))
        t += count * 200.0 * (1 + ppm * 1e-6)
        r = rng.random()
        if r < 0.03:
            t += count * 200.0 * int(rng.integers(1, 40))  # a loss
        elif r < 0.035:
            t += float(rng.choice([-3e6, -2e5, 3e6, 1e9]))  # a jump
        stamp = int(t + rng.uniform(-60, 60))
        if r > 0.98 and out:
            out.append(out[int(rng.integers(max(0, len(out) - 80), len(out)))])  # a duplicate / reorder
        elif 0.97 < r <= 0.98:
            out.append((int(rng.integers(0, 2**53)), count))  # a stray stamp
        out.append((max(0, stamp), count))
    return out


@pytest.mark.skipif(not counter_compiled(), reason="the compiled core was not built")
@pytest.mark.parametrize("seed", range(6))
def test_compiled_core_matches_the_python_core_to_the_bit(seed: int) -> None:
    rng = np.random.default_rng(seed)
    stream = _hostile_stream(rng, 6000)
    kw = {"max_consecutive_late": 3} if seed % 2 else {}
    fast, ref = SampleCounter(200.0, **kw), PySampleCounter(200.0, **kw)
    assert type(fast).__mro__[-2] is not type(ref).__mro__[-2]  # two cores
    for stamp, count in stream:
        assert fast.observe(stamp, count) == ref.observe(stamp, count)
        for name in _STATE:
            assert getattr(fast, name) == getattr(ref, name), name
        assert fast.stamp_us(fast.next_index + 0.5) == ref.stamp_us(ref.next_index + 0.5)
    assert fast.stats == ref.stats
    assert fast.stats.resets > 0 and fast.stats.gaps > 0 and fast.stats.late + fast.stats.duplicates > 0


def test_compiled_core_refuses_what_the_python_core_refuses() -> None:
    for cls in (SampleCounter, PySampleCounter):
        c = cls(200.0)
        c.observe(1000, 10)
        with pytest.raises(ValueError):
            c.observe_deviation(3000, 0, 0.0)
        with pytest.raises(TypeError):
            c.observe_deviation(None, 10, 0.0)  # type: ignore[arg-type]
