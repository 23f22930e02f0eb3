"""The array calibration check: innovations tested against the specific force."""

from __future__ import annotations

import contextlib
from dataclasses import replace

import numpy as np
import pytest

from companion.estimator.chi2 import chi2_quantile
from companion.estimator.geometry import quadratic_form
from companion.estimator.leak_check import (
    LeakCheck,
    LeakCheckSettings,
    SpecificForce,
    segment_sums,
    settings_for,
    span_statistic,
)
from companion.replay.scenario import replay_scenario
from companion.service.health import Health, HealthInputs, HealthMonitor, Phase
from companion.sim.run import scenario_config
from companion.sim.scenario import load_scenario

K = 3


def _synthetic(rng: np.random.Generator, nw: int, leak: np.ndarray | None) -> tuple[np.ndarray, ...]:
    """Windows with f̄ varying like a manoeuvring vehicle's and innovations of known covariance."""
    f = np.array([0.0, 0.0, -9.8]) + 4.0 * rng.standard_normal((nw, 3))
    A = rng.standard_normal((nw, K, K)) * 0.3
    cov = 1e-5 * (np.eye(K) + A @ A.transpose(0, 2, 1))
    noise = np.einsum("wjl,wl->wj", np.linalg.cholesky(cov), rng.standard_normal((nw, K)))
    e = noise + 2e-3 if leak is None else noise + f @ leak.T + 2e-3  # + a constant the bias states own
    return e, cov, f, np.ones(nw, dtype=bool)


def test_chi2_is_the_gls_wald_statistic() -> None:
    """One span: the statistic equals L̂ᵀ Cov(L̂)⁻¹ L̂ from the explicit GLS fit with an intercept."""
    rng = np.random.default_rng(1)
    nw = 200
    e, cov, f, ok = _synthetic(rng, nw, 1e-4 * rng.standard_normal((K, 3)))
    check = LeakCheck(K, LeakCheckSettings(block_windows=nw, span_blocks=1, false_alarm_probability=1e-9))
    check.update(e, cov, f, ok)
    assert check.last is not None and check.tests == 1
    # Explicit GLS: e_w = X_w β, X_w = [f_wᵀ ⊗ I, I] (k × 4k), β = [vec(L) column-major, c].
    X = np.stack([np.hstack([np.kron(f[w][None, :], np.eye(K)), np.eye(K)]) for w in range(nw)])
    Si = np.linalg.inv(cov)
    info = np.einsum("wji,wjl,wlm->im", X, Si, X)
    rhs = np.einsum("wji,wjl,wl->i", X, Si, e)
    beta = np.linalg.solve(info, rhs)
    cov_beta = np.linalg.inv(info)
    kk = 3 * K
    wald = beta[:kk] @ np.linalg.solve(cov_beta[:kk, :kk], beta[:kk])
    assert check.last.chi2 == pytest.approx(wald, rel=1e-6)
    assert check.last.dof == kk and check.last.threshold == pytest.approx(chi2_quantile(1 - 1e-9, kk))


def test_consistent_innovations_give_chi2_with_3k_dof_and_no_alarm() -> None:
    rng = np.random.default_rng(2)
    check = LeakCheck(K, LeakCheckSettings(block_windows=20, span_blocks=1, false_alarm_probability=1e-9))
    values = []
    for _ in range(300):
        check.update(*_synthetic(rng, 20, None))
        assert check.last is not None
        values.append(check.last.chi2)
    # Mean 9, variance 18: 300 independent tests put the mean within ±0.75 at 3σ.
    assert np.mean(values) == pytest.approx(3 * K, abs=0.75)
    assert check.first_suspect is None and not check.suspect


def test_a_leak_of_one_mrad_is_raised_and_a_sliding_span_clears() -> None:
    rng = np.random.default_rng(3)
    s = LeakCheckSettings(block_windows=20, span_blocks=5, false_alarm_probability=1e-9)
    check = LeakCheck(K, s)
    leak = np.zeros((K, 3))
    leak[1, 0] = 1e-3  # 1 mrad of one row into f_x
    for _ in range(5):
        check.update(*_synthetic(rng, 20, leak))
    assert check.tests == 1 and check.suspect and check.first_suspect is not None
    assert check.first_suspect.window == 100  # the first full span
    for _ in range(5):  # fixed: once the leak has left the span the check passes again
        check.update(*_synthetic(rng, 20, None))
    assert not check.suspect and check.first_suspect.window == 100
    # Chunks of any length give the same tests (snapshots at block ends, not at chunk ends).
    rng_a, rng_b = np.random.default_rng(9), np.random.default_rng(9)
    data = [_synthetic(rng_a, 37, leak) for _ in range(6)]
    one, parts = LeakCheck(K, s), LeakCheck(K, s)
    one.update(*(np.concatenate(x) for x in zip(*data, strict=True)))
    for d in [_synthetic(rng_b, 37, leak) for _ in range(6)]:
        for lo in range(0, 37, 10):
            parts.update(*(x[lo:lo + 10] for x in d))
    assert one.tests == parts.tests == 222 // 20 - 4 and one.last is not None and parts.last is not None
    assert parts.last.chi2 == pytest.approx(one.last.chi2, rel=1e-9)


@pytest.mark.parametrize("bounds", [[0, 1], [0, 57], [0, 20, 40, 57], [0, 1, 2, 3, 57], [0, 56, 57]])
def test_compiled_segment_sums_equal_the_numpy_form(bounds: list[int]) -> None:
    """Σ (x xᵀ) ⊗ S⁻¹ and Σ x ⊗ u over each segment: the compiled sums (no per-window terms kept)
    are the numpy form's to rounding, for k = 3 and 6, one window or many per segment."""
    pytest.importorskip("companion.estimator._kernels")
    rng = np.random.default_rng(12)
    for k in (3, 6):
        nw = bounds[-1]
        x = np.column_stack((rng.standard_normal((nw, 3)) * 5.0, np.ones(nw)))
        S = rng.standard_normal((nw, k, k)) * 1e4
        if nw > 3:
            S[3] = 0.0  # a rejected window contributes nothing
        u = rng.standard_normal((nw, k)) * 10.0
        b = np.array(bounds[:1] + [min(v, nw) for v in bounds[1:]], dtype=np.int64)
        fast = segment_sums(x, S, u, b, compiled=True)
        ref = segment_sums(x, S, u, b, compiled=False)
        for got, want in zip(fast, ref, strict=True):
            assert got.shape == want.shape == (len(bounds) - 1, *want.shape[1:])
            scale = np.max(np.abs(want))
            np.testing.assert_allclose(got / scale, want / scale, rtol=0, atol=1e-14)


def test_segment_sums_refuse_bounds_that_do_not_cover_the_windows() -> None:
    k_mod = pytest.importorskip("companion.estimator._kernels")
    x, S, u = np.ones((4, 4)), np.ones((4, 3, 3)), np.ones((4, 3))
    A, b = np.empty((2, 12, 12)), np.empty((2, 12))
    for bad in ([0, 3, 2], [1, 2, 4], [0, 2, 5]):
        with pytest.raises(ValueError, match="bounds"):
            k_mod.leak_sums(4, 3, 2, x, S, u, np.array(bad, dtype=np.int64), A, b)
    with pytest.raises(ValueError, match="out_A"):
        k_mod.leak_sums(4, 3, 2, x, S, u, np.array([0, 2, 4], dtype=np.int64), A[:1], b)


def test_the_check_is_the_same_on_the_numpy_form() -> None:
    """The same chunks through the compiled sums and the numpy form: the same tests, χ² to rounding."""
    pytest.importorskip("companion.estimator._kernels")
    from companion.estimator import kernels

    s = LeakCheckSettings(block_windows=20, span_blocks=3, false_alarm_probability=1e-9)
    leak = np.zeros((K, 3))
    leak[0, 1] = 5e-4
    checks = []
    for numpy_forms in (False, True):
        rng = np.random.default_rng(21)
        check = LeakCheck(K, s)
        with kernels.numpy_forms() if numpy_forms else contextlib.nullcontext():
            for n in (7, 20, 33, 1, 60, 19):
                check.update(*_synthetic(rng, n, leak))
        checks.append(check)
    fast, ref = checks
    assert fast.tests == ref.tests == 140 // 20 - 2 and fast.last is not None and ref.last is not None
    assert (fast.last.window, fast.last.dof) == (ref.last.window, ref.last.dof)
    assert fast.last.chi2 == pytest.approx(ref.last.chi2, rel=1e-9)


def _span(rng: np.random.Generator, nw: int, excited: int = 3) -> tuple[np.ndarray, ...]:
    """The cumulative sums (A, b) at the two ends of a span of nw synthetic windows, with f̄
    varying in its first `excited` directions only."""
    e, cov, f, _ = _synthetic(rng, nw, 3e-4 * rng.standard_normal((K, 3)))
    f[:, excited:] = -9.8
    S_inv = np.linalg.inv(cov)
    x = np.column_stack((f, np.ones(nw)))
    u = np.einsum("wjl,wl->wj", S_inv, e)
    A, b = segment_sums(x, S_inv, u, np.array([0, nw], dtype=np.int64), compiled=False)
    A0 = rng.standard_normal((4 * K, 4 * K))
    A0 = A0 @ A0.T
    b0 = rng.standard_normal(4 * K)
    return A0, A0 + A[0], b0, b0 + b[0]


def test_compiled_span_statistic_equals_the_numpy_form() -> None:
    """χ² and dof of a span: the compiled test (Cholesky, Jacobi) against numpy's solve and eigh,
    all directions excited or some not; nothing to test gives None on both."""
    pytest.importorskip("companion.estimator._kernels")
    rng = np.random.default_rng(31)
    for trial in range(60):
        A0, A1, b0, b1 = _span(rng, int(rng.integers(8, 200)), excited=3 - trial % 3)
        fast = span_statistic(A0, A1, b0, b1, 3 * K, compiled=True)
        ref = span_statistic(A0, A1, b0, b1, 3 * K, compiled=False)
        assert fast is not None and ref is not None
        assert fast[1] == ref[1] == 3 * K - K * (trial % 3)
        assert fast[0] == pytest.approx(ref[0], rel=1e-9)
    for trial in range(300):  # any number of rows, badly conditioned, a direction barely excited
        k = 1 + trial % 7
        n = 4 * k
        M = rng.standard_normal((n, n + trial % 3)) * 10.0 ** rng.uniform(-3, 3)
        A = M @ M.T
        if trial % 4 == 0:
            j = int(rng.integers(0, 3 * k))
            A[j, :] *= 1e-6
            A[:, j] *= 1e-6
        args = (np.zeros((n, n)), A, np.zeros(n), rng.standard_normal(n))
        fast = span_statistic(*args, 3 * k, compiled=True)
        ref = span_statistic(*args, 3 * k, compiled=False)
        assert fast is not None and ref is not None and fast[1] == ref[1]
        assert fast[0] == pytest.approx(ref[0], rel=1e-7)
    A0, A1, b0, b1 = _span(rng, 50)
    for bad in (A0, A1):  # the span's sums not finite / no accepted window in it
        broken = bad.copy()
        broken[0, 0] = np.nan
        args = (broken, A1, b0, b1) if bad is A0 else (A0, A0.copy(), b0, b0.copy())
        assert span_statistic(*args, 3 * K, compiled=True) is None
        assert span_statistic(*args, 3 * K, compiled=False) is None


def test_span_statistic_leaves_what_it_cannot_factor_to_numpy() -> None:
    """A c block that is not positive definite (no sums of S⁻¹ give one, but the check must not
    trust that): the compiled test declines and the numpy form's answer is returned."""
    k_mod = pytest.importorskip("companion.estimator._kernels")
    n, kk = 4 * K, 3 * K
    A1 = np.eye(n)
    A1[kk, kk] = -0.5  # A_cc = diag(-0.5, 1, 1): trace > 0, not positive definite
    args = (np.zeros((n, n)), A1, np.zeros(n), np.ones(n))
    assert k_mod.leak_statistic(n, kk, 1e-8, *args) is False
    got = span_statistic(*args, kk, compiled=True)
    assert got == span_statistic(*args, kk, compiled=False) and got is not None and got[1] == kk


def test_rejected_windows_and_unexcited_directions_are_left_out() -> None:
    rng = np.random.default_rng(4)
    check = LeakCheck(K, LeakCheckSettings(block_windows=50, span_blocks=1, false_alarm_probability=1e-9))
    e, cov, f, ok = _synthetic(rng, 50, None)
    e[7] += 10.0  # an outlier the NIS gate rejected
    ok[7] = False
    f[:, 2] = -9.8  # f_z does not vary: L's third column cannot be told from the constant
    check.update(e, cov, f, ok)
    assert check.last is not None and check.last.dof == 2 * K and not check.suspect


def test_specific_force_of_a_rotating_array() -> None:
    """The window mean of A⁺(a − S-terms − c·ω̇) is the specific force at O."""
    rng = np.random.default_rng(5)
    r = rng.uniform(-1, 1, (6, 3))
    n = rng.standard_normal((6, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    M, nw = 10, 4
    w = rng.uniform(-1, 1, (nw * M, 3))
    wd = rng.uniform(-2, 2, (nw * M, 3))
    f = rng.uniform(-10, 10, (nw * M, 3))
    S_i = quadratic_form(r, n)
    a = f @ n.T + np.einsum("na,mab,nb->nm", w, S_i, w) + wd @ np.cross(r, n).T
    ww = np.einsum("wka,wkb->wab", w.reshape(nw, M, 3), w.reshape(nw, M, 3))
    got = SpecificForce(r, n).window_means(a, ww, wd, M)
    np.testing.assert_allclose(got, f.reshape(nw, M, 3).mean(axis=1), atol=1e-12)


def test_settings_for_the_default_window() -> None:
    s = settings_for(0.05)
    assert (s.block_windows, s.span_blocks) == (20, 20)


def _replay(name: str, seed: int, duration_s: float) -> dict[str, object]:
    sc = replace(load_scenario(name), duration_s=duration_s)
    return replay_scenario(sc, scenario_config(sc, None, "ekf"), seed).summary


def test_a_miscalibrated_array_is_raised_in_the_first_span_and_an_exact_one_is_not() -> None:
    """Axes 1 mrad, scale 0.1 % off in a fixed wing: raised at the first test (20 s)."""
    bad = _replay("fixed_wing_array_errors", 2, 22.0)
    assert bad["calibration_suspect"] is True
    check = bad["calibration_check"]
    assert isinstance(check, dict) and check["suspect_at_s"] == pytest.approx(20.0)
    good = _replay("aggressive_misaligned", 2, 22.0)
    assert good["calibration_suspect"] is False
    check = good["calibration_check"]
    assert isinstance(check, dict) and check["tests"] == 2 and check["chi2_worst"] < check["threshold"]


def test_paper_method_has_no_check() -> None:
    sc = replace(load_scenario("paper"), duration_s=2.0)
    summary = replay_scenario(sc, scenario_config(sc, None, "paper"), 1).summary
    assert summary["calibration_suspect"] is None


def test_health_is_degraded_while_the_calibration_is_suspect() -> None:
    mon = HealthMonitor(0.5, 25, 1.0)
    base = HealthInputs(now_s=0.0, gyro_age_s=0.0, accel_age_s=0.0, grid_age_s=0.0, phase=Phase.RUNNING,
                        finite=True, rejections_in_a_row=0, dropped=0)
    mon.update(base)
    mon.update(replace(base, now_s=0.1))
    assert mon.state is Health.RUNNING
    tr = mon.update(replace(base, now_s=0.2, calibration_suspect=True))
    assert tr is not None and tr.new is Health.DEGRADED and tr.reason == "array calibration suspect"
    assert mon.update(replace(base, now_s=0.5)) is None  # recover_s not yet over
    tr = mon.update(replace(base, now_s=1.3))
    assert tr is not None and tr.new is Health.RUNNING


def test_the_engine_says_array_calibration_suspect_once_and_keeps_the_flag() -> None:
    from companion.ingest.engine import Engine
    from companion.ingest.grid import GridBlock
    from companion.mavlink.messages import AttitudeSample
    from companion.sim.run import simulate_scenario

    sc = replace(load_scenario("fixed_wing_array_errors"), duration_s=23.0)
    cfg = scenario_config(sc, None, None)
    run = simulate_scenario(sc, cfg, 2)
    eng = Engine(cfg)
    fs = cfg.filter.sample_rate_hz
    n = run.meas.gyro_rad_s.shape[0]
    t = np.round(np.arange(n) * 1e6 / fs).astype(np.int64)
    att = AttitudeSample(int(t[1000]), tuple(run.truth.q_nb[1000]), 1, 1)
    chunk = 5000
    for k in range(0, n, chunk):
        sl = slice(k, min(k + chunk, n))
        eng.feed([GridBlock(t[sl], run.meas.gyro_rad_s[sl], run.meas.accel_m_s2[sl],
                            np.zeros(sl.stop - sl.start, dtype=bool), False)],
                 t[sl][::5], run.meas.fc_accel_m_s2[sl][::5], [att] if k == 0 else [])
    assert eng.calibration_suspect and eng.calibration_suspect_count == 1
    assert eng.notices.count("array calibration suspect") == 1
