"""Residual array-to-gyro delay: simulated delays on the seed and misaligned layouts (paper)."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from companion.config import Config, load_config
from companion.estimator.delay import DelayTracker, estimate_delay
from companion.estimator.geometry import ArrayModel, array_model
from companion.sim.sensors import Measurements, simulate
from companion.sim.truth import make_truth

ROOT = Path(__file__).resolve().parents[1]
FS = 5000.0
DT = 1.0 / FS


def _layout(name: str) -> tuple[Config, ArrayModel]:
    cfg = load_config(ROOT / "config" / "layouts" / f"{name}.yaml")
    return cfg, array_model(cfg.array.positions_b_m, cfg.array.axes_b)


def _measure(cfg: Config, seed: int, duration_s: float = 30.0) -> Measurements:
    """An ideal gyro (no scale or cross-axis error, whatever the config's priors): the delay
    estimator takes the gyro's rates as they are, and a 1 % / 2 mrad gyro moves its estimate on
    the misaligned layout by about 0.8 ms (docs/design.md §7.5)."""
    rng = np.random.default_rng(seed)
    truth = make_truth("paper", duration_s, FS, rng)
    gyro = dataclasses.replace(cfg.sensors.gyro, scale_factor_sigma=0.0, misalignment_sigma_rad=0.0)
    return simulate(truth, cfg.array.positions_b_m, cfg.array.axes_b, gyro, cfg.sensors.accel, rng)


def _delayed(meas: Measurements, samples: int) -> tuple[np.ndarray, np.ndarray]:
    """Gyro and array on one grid, the array's sample stamped t taken at t − samples·dt."""
    g, a = meas.gyro_rad_s, meas.accel_m_s2
    if samples > 0:
        return g[samples:], a[:-samples]
    if samples < 0:
        return g[:samples], a[-samples:]
    return g, a


@pytest.mark.parametrize(("layout", "seed"), [("seed", 21), ("misaligned", 22)])
def test_three_ms_delay_within_half_a_ms(layout: str, seed: int) -> None:
    cfg, model = _layout(layout)
    g, a = _delayed(_measure(cfg, seed), 15)  # 3 ms
    est = estimate_delay(g, a, model, DT)
    assert est.delay_s == pytest.approx(3e-3, abs=0.5e-3)
    assert not est.at_limit and 0 < est.std_s < 0.5e-3


def test_negative_delay_and_none() -> None:
    cfg, model = _layout("misaligned")
    meas = _measure(cfg, 23)
    early = estimate_delay(*_delayed(meas, -10), model, DT)  # the array 2 ms early
    assert early.delay_s == pytest.approx(-2e-3, abs=0.5e-3)
    none = estimate_delay(*_delayed(meas, 0), model, DT)
    assert none.delay_s == pytest.approx(0.0, abs=0.5e-3)
    # The cost curve has its minimum there and rises on both sides.
    best = int(np.argmin(none.cost))
    assert none.cost[0] > none.cost[best] < none.cost[-1]


def test_delay_outside_the_range_is_flagged() -> None:
    cfg, model = _layout("seed")
    g, a = _delayed(_measure(cfg, 24, 20.0), 40)  # 8 ms against a ±5 ms search
    est = estimate_delay(g, a, model, DT, max_delay_s=5e-3)
    assert est.at_limit and est.delay_s == pytest.approx(5e-3, abs=0.3e-3)


def test_bad_shapes() -> None:
    _, model = _layout("seed")
    with pytest.raises(ValueError):
        estimate_delay(np.zeros((100, 3)), np.zeros((100, 5)), model, DT)
    with pytest.raises(ValueError):
        estimate_delay(np.zeros((100, 3)), np.zeros((100, 6)), model, DT)  # too short


@pytest.mark.parametrize("seed", range(6))
def test_a_stuck_stream_gives_no_delay_and_no_error(seed: int) -> None:
    """Constant gyro and array readings (a stuck sensor, a noise-free still simulator): every shift
    fits alike up to rounding, and a cost a hair below zero once took the service down
    (math domain error in the σ).  Now: no estimate worth the name, σ infinite."""
    _, model = _layout("misaligned")
    rng = np.random.default_rng(seed)
    n = 20_000
    est = estimate_delay(np.tile(0.3 * rng.normal(size=3), (n, 1)), np.tile(rng.normal(size=6), (n, 1)), model, DT)
    assert est.std_s == math.inf


def test_a_noise_free_moving_stream_still_finds_its_delay() -> None:
    """The same guard keeps a real, noise-free estimate: the simulator's truth without sensor noise."""
    cfg, model = _layout("misaligned")
    quiet = dataclasses.replace(cfg.sensors.accel, noise_density_m_s2_rthz=0.0, bias_sigma_m_s2=0.0,
                                markov_sigma_m_s2=0.0)
    gyro = dataclasses.replace(cfg.sensors.gyro, noise_density_rad_s_rthz=0.0, bias_sigma_rad_s=0.0,
                               markov_sigma_rad_s=0.0, scale_factor_sigma=0.0, misalignment_sigma_rad=0.0)
    rng = np.random.default_rng(3)
    truth = make_truth("paper", 10.0, FS, rng)
    meas = simulate(truth, cfg.array.positions_b_m, cfg.array.axes_b, gyro, quiet, rng)
    est = estimate_delay(*_delayed(meas, 10), model, DT)
    assert est.delay_s == pytest.approx(10 * DT, abs=0.2e-3) and math.isfinite(est.std_s)


def test_online_tracker_equals_the_batch_estimate() -> None:
    cfg, model = _layout("misaligned")
    g, a = _delayed(_measure(cfg, 25, 20.0), 15)
    batch = estimate_delay(g, a, model, DT)
    tracker = DelayTracker(model, DT)
    assert tracker.estimate() is None
    rng = np.random.default_rng(0)
    i = 0
    while i < g.shape[0]:  # chunks as a live loop's ticks deliver them
        n = int(rng.integers(1, 400))
        tracker.push(g[i:i + n], a[i:i + n])
        i += n
    online = tracker.estimate()
    assert online is not None
    assert online.delay_s == pytest.approx(batch.delay_s, abs=1e-9)
    np.testing.assert_allclose(online.cost, batch.cost, rtol=1e-9)


def test_forgetting_follows_a_changed_delay() -> None:
    cfg, model = _layout("seed")
    meas = _measure(cfg, 26, 60.0)
    g, a = meas.gyro_rad_s, meas.accel_m_s2
    half = g.shape[0] // 2
    tracker = DelayTracker(model, DT, memory_s=8.0)
    tracker.push(g[:half], a[:half])  # no delay for 30 s
    first = tracker.estimate()
    assert first is not None and first.delay_s == pytest.approx(0.0, abs=0.5e-3)
    # From here on the array is 3 ms late (one 3 ms splice in the gyro; the forgetting, 8 s, lets
    # the old 30 s fade to e^(-30/8) = 2 %).
    tracker.push(g[half + 15:], a[half:-15])
    second = tracker.estimate()
    assert second is not None and second.delay_s == pytest.approx(3e-3, abs=0.6e-3)


@pytest.mark.parametrize("layout", ["seed", "misaligned"])
def test_tracker_sums_are_the_weighted_normal_equations_of_each_shift(layout: str) -> None:
    """The batched sums against their definition, box by box and shift by shift in plain loops:
    per shift s, with G_n = −2 S ω̄_n and r_n = ȳ_n − ω̄_nᵀ S ω̄_n (− c·ω̇̄_n) for the box's gyro
    mean ω̄_n taken s samples earlier, A_bb = Σ λ^age G_nᵀG_n, A_bc = Σ λ^age G_nᵀ,
    rhs_b = Σ λ^age G_nᵀ r_n, rhs_c = Σ λ^age r_n, rr = Σ λ^age |r_n|²."""
    _, model = _layout(layout)
    rng = np.random.default_rng(3)
    n = 900
    g = 0.5 * rng.standard_normal((n, 3))
    a = rng.standard_normal((n, model.P.shape[1]))
    tr = DelayTracker(model, 1e-3, max_delay_s=3e-3, average_s=10e-3, memory_s=0.2)
    for lo in range(0, n, 137):  # pieces that do not align with the boxes
        tr.push(g[lo:lo + 137], a[lo:lo + 137])
    M, L, k = tr.M, tr.L, model.rows
    y = a @ model.P.T
    first = L + M
    boxes = [first + M * i for i in range(tr.boxes)]
    assert tr.boxes > 20
    for si, s in enumerate(range(-L, L + 1)):
        A_bb, A_bc, rhs_b, rhs_c, rr = np.zeros((3, 3)), np.zeros((3, k)), np.zeros(3), np.zeros(k), 0.0
        for i, b in enumerate(boxes):
            weight = tr.lam ** (len(boxes) - 1 - i)
            w = g[b - s:b - s + M].mean(axis=0)
            r = y[b:b + M].mean(axis=0) - np.array([w @ model.S[j] @ w for j in range(k)])
            if tr.leaks:
                wdot = (g[b - s + M:b - s + 2 * M].mean(axis=0) - g[b - s - M:b - s].mean(axis=0)) / (2 * M * 1e-3)
                r = r - model.c @ wdot
            G = -2.0 * np.array([model.S[j] @ w for j in range(k)])  # (k, 3)
            A_bb += weight * G.T @ G
            A_bc += weight * G.T
            rhs_b += weight * G.T @ r
            rhs_c += weight * r
            rr += weight * float(r @ r)
        assert tr._A_bb[si] == pytest.approx(A_bb, rel=1e-9, abs=1e-12)
        assert tr._A_bc[si] == pytest.approx(A_bc, rel=1e-9, abs=1e-12)
        assert tr._rhs_b[si] == pytest.approx(rhs_b, rel=1e-9, abs=1e-12)
        assert tr._rhs_c[si] == pytest.approx(rhs_c, rel=1e-9, abs=1e-12)
        assert tr._rr[si] == pytest.approx(rr, rel=1e-9)


@pytest.mark.skipif(not __import__("companion.estimator.kernels", fromlist=["built"]).built(),
                    reason="the compiled kernels were not built")
@pytest.mark.parametrize("layout", ["seed", "misaligned"])
def test_compiled_sums_equal_the_numpy_form(layout: str) -> None:
    """_kernels.delay_accumulate against the numpy form, pushed in uneven pieces with forgetting:
    the sums to ~1e-12 of themselves, and so the estimate."""
    cfg, model = _layout(layout)
    g, a = _delayed(_measure(cfg, 31, 12.0), 15)
    fast = DelayTracker(model, DT, memory_s=3.0)
    ref = DelayTracker(model, DT, memory_s=3.0, compiled=False)
    for lo in range(0, g.shape[0], 1237):
        for tr in (fast, ref):
            tr.push(g[lo:lo + 1237], a[lo:lo + 1237])
    for name in ("_A_bb", "_A_bc", "_rhs_b", "_rhs_c", "_rr"):
        x, y = getattr(fast, name), getattr(ref, name)
        np.testing.assert_allclose(x, y, rtol=1e-11, atol=1e-12 * float(np.max(np.abs(y))), err_msg=name)
    assert fast.boxes == ref.boxes and fast._wsum == pytest.approx(ref._wsum, rel=1e-14)
    ef, er = fast.estimate(), ref.estimate()
    assert ef is not None and er is not None
    assert ef.delay_s == pytest.approx(er.delay_s, rel=1e-9, abs=1e-12)
    assert ef.delay_s == pytest.approx(3e-3, abs=0.6e-3)
