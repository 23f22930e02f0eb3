"""The grid resampler's compiled usual case (companion/ingest/_gridfast.c) gives what its numpy
code gives: the same blocks to the bit and the same counters, on streams with every irregularity
the resampler handles (each one takes the numpy path, the samples around it the compiled one)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from companion.ingest import grid
from companion.ingest.grid import GridBlock, GridResampler

gridfast = pytest.importorskip("companion.ingest._gridfast")

CHANNELS = 6
STEP_US = 200  # 5 kHz grid
GYRO_US = 1000  # 1 kHz gyro


def _stream(rng: np.random.Generator, seconds: float, irregular: bool) -> list[tuple[str, Any, Any]]:
    """Calls for a resampler: ("gyro" | "accel", t, values) and ("take", None, None), in chunks of a
    live tick's size; with `irregular`, now and then a lost, late, repeated, reordered, NaN or
    rebooted piece, an accelerometer gap and a gyro stamp with jitter."""
    n_acc = int(seconds * 1e6 / STEP_US)
    t_acc = 1_000_000 + STEP_US * np.arange(n_acc, dtype=np.int64)
    a = rng.standard_normal((n_acc, CHANNELS))
    n_gyro = int(seconds * 1e6 / GYRO_US) + 2
    t_gyro = 1_000_000 - 300 + GYRO_US * np.arange(n_gyro, dtype=np.int64)
    if irregular:
        t_gyro = t_gyro + rng.integers(-40, 41, n_gyro)
    w = rng.standard_normal((n_gyro, 3))
    calls: list[tuple[str, Any, Any]] = []
    ia = ig = 0
    shift = 0  # a reboot moves every later stamp back
    held: list[tuple[str, Any, Any]] = []  # a piece delivered late (after the next one)
    while ia < n_acc:
        na, ng = int(rng.integers(5, 120)), int(rng.integers(1, 25))
        pa = (t_acc[ia:ia + na] - shift, a[ia:ia + na].copy())
        pg = (t_gyro[ig:ig + ng] - shift, w[ig:ig + ng].copy())
        ia, ig = ia + na, ig + ng
        pieces = [("gyro", *pg), ("accel", *pa)]
        if irregular:
            u = rng.random()
            if u < 0.03:
                pieces = pieces[:1]  # an array batch lost (a gap the grid fills or cuts)
            elif u < 0.06:
                pieces.append(pieces[1])  # repeated
            elif u < 0.09 and pa[0].shape[0] > 3:
                pa[1][2, 1] = np.nan  # a NaN sample
            elif u < 0.12:
                held.append(pieces.pop(1))  # late: after the next piece
            elif u < 0.13 and pa[0].shape[0] > 10:
                pieces[1] = ("accel", pa[0][::-1].copy(), pa[1][::-1].copy())  # reversed inside
            elif u < 0.135:
                shift += 30_000_000  # both clocks back 30 s (a reboot)
            elif u < 0.15:
                pieces = pieces[1:]  # a gyro piece lost
        calls.extend(pieces)
        if held and rng.random() < 0.5:
            calls.append(held.pop(0))
        calls.append(("take", None, None))
    return calls


def _run(calls: list[tuple[str, Any, Any]], count_gyro_gaps: bool) -> tuple[list[GridBlock], dict[str, int]]:
    r = GridResampler(CHANNELS, STEP_US, max_gap_us=2_000_000)
    r.count_gyro_gaps = count_gyro_gaps
    blocks: list[GridBlock] = []
    for kind, t, v in calls:
        if kind == "gyro":
            r.add_gyro(t, v)
        elif kind == "accel":
            r.add_accel(t, v)
        else:
            blocks.extend(r.take())
    return blocks, r.counters.as_dict()


@pytest.mark.parametrize("count_gyro_gaps", [False, True])
@pytest.mark.parametrize("irregular", [False, True])
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_compiled_usual_case_gives_the_numpy_blocks_and_counters(
        seed: int, irregular: bool, count_gyro_gaps: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    calls = _stream(np.random.default_rng(seed), 6.0, irregular)
    fast, fast_counts = _run(calls, count_gyro_gaps)
    monkeypatch.setattr(grid, "_fast", None)
    ref, ref_counts = _run(calls, count_gyro_gaps)
    assert fast_counts == ref_counts
    assert len(fast) == len(ref) and sum(b.t_us.shape[0] for b in ref) > 20_000
    for b, c in zip(fast, ref, strict=True):
        assert b.restart == c.restart
        for name in ("t_us", "gyro_rad_s", "accel_m_s2", "filled"):
            got, want = getattr(b, name), getattr(c, name)
            assert got.dtype == want.dtype and np.array_equal(got, want, equal_nan=True), name
    if irregular:  # the stream exercised the numpy paths too
        assert ref_counts["late"] + ref_counts["duplicates"] > 0 and ref_counts["non_finite"] > 0
        assert ref_counts["discontinuities"] > 0 and ref_counts["accel_dropped"] > 0


def test_interp3_is_np_interp_to_the_bit() -> None:
    rng = np.random.default_rng(7)
    for trial in range(500):
        m = int(rng.integers(2, 40))
        gt = (np.cumsum(rng.integers(1, 3000, m)) + int(rng.integers(0, 10**9))).astype(float)
        gw = rng.standard_normal((m, 3)) * float(rng.choice([1e-4, 1.0, 1e4]))
        n = int(rng.integers(0, 300))
        t = rng.integers(int(gt[0]) - 800, int(gt[-1]) + 800, n).astype(np.int64)
        if trial % 2:
            t.sort()  # the grid's order; the other half any order
        t[: min(n, 3)] = gt[rng.integers(0, m, min(n, 3))].astype(np.int64)  # exactly on gyro times
        out = np.empty((n, 3))
        gridfast.interp3(t, gt, gw, out)
        want = np.column_stack([np.interp(t.astype(float), gt, gw[:, a]) for a in range(3)])
        assert np.array_equal(out, want.reshape(n, 3))


def test_checks_by_hand_and_bad_buffers_refused() -> None:
    t = np.array([10, 20, 30], dtype=np.int64)
    v = np.ones((3, 2))
    assert gridfast.clean_after(t, v, 2, None) and gridfast.clean_after(t, v, 2, 9)
    assert not gridfast.clean_after(t, v, 2, 10)  # the first is not after 10
    assert not gridfast.clean_after(t[::-1].copy(), v, 2, None)
    assert not gridfast.clean_after(np.array([10, 10, 30]), v, 2, None)  # a repeat
    v[1, 1] = np.inf
    assert not gridfast.clean_after(t, v, 2, None)
    assert gridfast.regular(t, 0, 10) and not gridfast.regular(t, 1, 10)
    assert gridfast.regular(np.empty(0, dtype=np.int64), 0, 10)
    with pytest.raises(ValueError, match="int64"):
        gridfast.clean_after(t.astype(float), v, 2, None)
    with pytest.raises(ValueError, match="expected 6"):
        gridfast.clean_after(t, np.ones(5), 2, None)
    with pytest.raises(TypeError, match="contiguous"):
        gridfast.regular(np.arange(10)[::2], 0, 2)
    with pytest.raises(ValueError, match="2 gyro times"):
        gridfast.interp3(t, np.array([1.0]), np.ones(3), np.empty((3, 3)))
    with pytest.raises(ValueError, match="out"):
        gridfast.interp3(t, np.array([1.0, 2.0]), np.ones(6), np.empty((2, 3)))


def test_map_pieces_is_the_numpy_map_to_the_bit() -> None:
    """Grid µs to FC µs by the clock map's pieces: the compiled map against clocks.py's numpy form
    (searchsorted, the piece's line, rint), with the unrounded newest conversion."""
    rng = np.random.default_rng(4)
    for trial in range(1000):
        p = int(rng.integers(1, 40))
        g0 = np.sort(rng.integers(0, 10**12, p)).astype(np.int64)
        fc = rng.uniform(0.0, 1e12, p)
        slope = rng.uniform(0.5, 2.0, p) if trial % 5 == 0 else 1.0 + rng.uniform(-2e-4, 2e-4, p)
        n = int(rng.integers(1, 300))
        t = rng.integers(int(g0[0]) - 10**6, int(g0[-1]) + 10**7, n).astype(np.int64)
        out = np.empty(n, dtype=np.int64)
        last = gridfast.map_pieces(t, g0, fc, slope, out)
        i = np.maximum(g0.searchsorted(t, side="right") - 1, 0)
        assert np.array_equal(out, np.rint(fc[i] + (t - g0[i]) * slope[i]).astype(np.int64))
        assert last == float(fc[i][-1] + (t[-1] - g0[i][-1]) * slope[i][-1])
    out = np.empty(1, dtype=np.int64)
    assert gridfast.map_pieces(np.array([5]), np.array([3, 1]), np.ones(2), np.ones(2), out) is None  # not in order
    with pytest.raises(ValueError, match="one length"):
        gridfast.map_pieces(np.array([5]), np.array([1, 3]), np.ones(1), np.ones(2), out)


def test_a_two_clock_replay_is_the_same_without_the_compiled_steps(tmp_path: Any,
                                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """A recording with real clocks (the board 2 s ahead, +150 ppm, ±40 µs of jitter) through the
    service's whole input path and estimator: the same summary to the last bit with and without
    the compiled grid steps and map."""
    from companion.replay.tlog import replay_tlog
    from companion.sim.record import record
    from companion.sim.scenario import load_scenario

    path = tmp_path / "clocks.tlog"
    record("paper_clocks", str(path), seed=5, duration_s=25.0)
    config = str(load_scenario("paper_clocks").config_path or "config/default.yaml")
    volatile = ("wall_s", "peak_rss_mb", "startup_s")
    fast = {k: v for k, v in replay_tlog(str(path), config, None, None, None).items() if k not in volatile}
    monkeypatch.setattr(grid, "_fast", None)
    plain = {k: v for k, v in replay_tlog(str(path), config, None, None, None).items() if k not in volatile}
    assert fast == plain
    assert fast["samples"] > 100_000 and fast["windows"] > 300
