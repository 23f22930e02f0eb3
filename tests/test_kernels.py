"""The compiled kernels (_kernels.c) against the numpy forms they replace.

The per-window loop of ekf.run_windows and the per-sample pass of ekf.accumulate run the same
arithmetic in another order of summation (the loop's update on the factored information), so
they agree to rounding: the attitude, state, covariance, NIS and gate decision of every window,
over chunks in motion, with windows the NIS gate rejects, with the gyro error and
self-calibration states, with ω̇, with Earth rate, and across a non-finite window.
"""

from __future__ import annotations

import contextlib
import dataclasses

import numpy as np
import pytest

from companion.config import Config, load_config
from companion.estimator import attitude as att
from companion.estimator import ekf, kernels
from companion.estimator.earth import earth_rate_n
from tests.conftest import ROOT
from tests.test_ekf import ekf_of, short_run

pytestmark = pytest.mark.skipif(not kernels.built(), reason="the compiled kernels are not built")


def _config(layout: str, *, gyro_errors: bool = True, self_calibration: bool = False) -> Config:
    cfg = load_config(ROOT / "config" / layout)
    cfg = dataclasses.replace(cfg, filter=dataclasses.replace(cfg.filter, gyro_error_states=gyro_errors,
                                                              self_calibration=self_calibration))
    if self_calibration:
        cfg = dataclasses.replace(cfg, sensors=dataclasses.replace(cfg.sensors, accel=dataclasses.replace(
            cfg.sensors.accel, misalignment_sigma_rad=1e-3, scale_factor_sigma=1e-3)))
    return cfg


def _both(params: ekf.EkfParams, state: ekf.EkfState, gyro: np.ndarray, accel: np.ndarray,
          omega_n: np.ndarray | None) -> tuple[tuple[ekf.EkfState, ekf.WindowOutputs], ...]:
    M = params.samples_per_window
    z0 = params.T @ state.x
    info = ekf.accumulate(params, z0, gyro, accel @ params.model.P.T, None,
                          accel if params.layout.self_calibration else None, compiled=False)
    inc = att.window_increments(gyro, params.dt_s, M)
    return tuple(ekf.run_windows(params, state, info, inc, omega_n, compiled=c) for c in (True, False))


def _assert_same(a: tuple[ekf.EkfState, ekf.WindowOutputs], b: tuple[ekf.EkfState, ekf.WindowOutputs]) -> None:
    (sa, oa), (sb, ob) = a, b
    for name in ("x", "P", "q_nb"):
        np.testing.assert_allclose(getattr(sa, name), getattr(sb, name), rtol=1e-9, atol=1e-15, err_msg=name)
    for name in oa._fields:
        u, v = getattr(oa, name), getattr(ob, name)
        if u.dtype == bool:
            np.testing.assert_array_equal(u, v, err_msg=name)
        else:
            np.testing.assert_allclose(u, v, rtol=1e-9, atol=1e-13, err_msg=name)


@pytest.mark.parametrize(("layout", "gyro_errors", "self_calibration", "latitude"), [
    ("default.yaml", False, False, None),
    ("default.yaml", True, False, 47.4),
    ("layouts/misaligned.yaml", True, False, None),
    ("layouts/misaligned.yaml", True, True, -33.0),
])
def test_compiled_loop_equals_the_numpy_loop(layout: str, gyro_errors: bool, self_calibration: bool,
                                             latitude: float | None) -> None:
    cfg = _config(layout, gyro_errors=gyro_errors, self_calibration=self_calibration)
    flt, gyro, accel, _ = short_run(cfg, 1000.0, 9.0, seed=5, real_gyro=True)
    est = ekf_of(flt)
    p = est.params
    assert p.phi_block_form
    flt.push(gyro[:6000], accel[:6000])  # a running filter: nonzero cross-covariances, moving bias
    state = est.state
    M = p.samples_per_window
    g, a = gyro[6000:6000 + 40 * M].copy(), accel[6000:6000 + 40 * M]
    g[10 * M:11 * M] += np.array([0.03, 0.0, 0.0])  # a window the compressed gate rejects
    compiled, plain = _both(p, state, g, a, earth_rate_n(latitude))
    assert not plain[1].accepted[10] and plain[1].accepted[:10].all()
    _assert_same(compiled, plain)


def test_a_non_finite_window_is_rejected_by_both_loops() -> None:
    cfg = _config("layouts/misaligned.yaml")
    flt, gyro, accel, _ = short_run(cfg, 1000.0, 3.0, seed=7, real_gyro=True)
    est = ekf_of(flt)
    p = est.params
    flt.push(gyro[:1000], accel[:1000])
    M = p.samples_per_window
    a = accel[1000:1000 + 6 * M].copy()
    a[2 * M + 3, 0] = np.nan
    compiled, plain = _both(p, est.state, gyro[1000:1000 + 6 * M], a, None)
    assert not compiled[1].accepted[2] and not plain[1].accepted[2]
    np.testing.assert_array_equal(compiled[1].accepted, plain[1].accepted)
    assert np.isnan(compiled[1].nis[2]) and np.isnan(plain[1].nis[2])
    np.testing.assert_allclose(compiled[0].P, plain[0].P, rtol=1e-9, atol=1e-15)


def test_buffers_of_the_wrong_size_are_refused_not_overrun() -> None:
    n, k, d, nw, M = 24, 3, 15, 2, 4
    p = d - 3 - k
    R = np.broadcast_to(np.eye(k), (nw, k, k)).copy()
    args: list[object] = [np.zeros(n), np.eye(n), np.array([1.0, 0, 0, 0]), np.ones(n), np.zeros((3, n - 3)),
                          np.zeros((n, n)), np.zeros((d, n)), np.zeros(d), np.zeros((nw, 3)), np.zeros((nw, 9)),
                          np.zeros(3), R, np.zeros((nw, 3)), np.zeros((nw, 3)), np.zeros((nw, k, p)),
                          np.zeros((nw, k)), np.zeros((nw, k)), np.zeros((k, 9)), np.zeros(nw), np.zeros(nw),
                          np.zeros((nw, 4)), np.zeros((nw, n)), np.zeros((nw, n, n)), np.zeros((nw, d)),
                          np.zeros((nw, d, d)), np.zeros(nw), np.zeros(nw, dtype=np.uint8)]
    loop = kernels.require()
    loop.run_windows(n, d, nw, k, M, 3, 6, 15, 0, 0, *args)  # the right sizes run
    short = list(args)
    short[11] = R[:1]  # R of one window too few
    with pytest.raises(ValueError, match="R: "):
        loop.run_windows(n, d, nw, k, M, 3, 6, 15, 0, 0, *short)
    with pytest.raises(ValueError, match="slices"):
        loop.run_windows(n, d, nw, k, M, 3, 6, n - 4, 0, 0, *args)
    frozen = list(args)
    x = np.zeros(n)
    x.flags.writeable = False
    frozen[0] = x
    with pytest.raises(TypeError, match="writable"):
        loop.run_windows(n, d, nw, k, M, 3, 6, 15, 0, 0, *frozen)


def _running(layout: str, self_calibration: bool, seconds: float = 6.0
             ) -> tuple[ekf.EkfParams, ekf.EkfState, np.ndarray, np.ndarray, np.ndarray]:
    """A filter 3 s into a run (state off zero: bias, E and the array errors moved), and 2 s more
    of its data with the centred slope ω̇ of the gyro."""
    from companion.estimator.derivative import centred_slope

    cfg = _config(layout, gyro_errors=True, self_calibration=self_calibration)
    flt, gyro, accel, _ = short_run(cfg, 1000.0, seconds, seed=11, real_gyro=True)
    est = ekf_of(flt)
    flt.push(gyro[:3000], accel[:3000])
    K = 25
    wdot = centred_slope(gyro[3000 - K:5000 + K], K, est.params.dt_s)
    return est.params, est.state, gyro[3000:5000], accel[3000:5000], wdot


@pytest.mark.parametrize(("layout", "self_calibration", "with_wdot"), [
    ("default.yaml", False, False), ("layouts/misaligned.yaml", False, True), ("layouts/misaligned.yaml", True, True)])
def test_compiled_moments_equal_the_numpy_pass(layout: str, self_calibration: bool, with_wdot: bool) -> None:
    p, state, g, a, wdot = _running(layout, self_calibration)
    z0 = p.T @ state.x
    assert np.any(z0[p.z_gyro_error] != 0.0)  # (I − E) ≠ I: the correction is exercised
    args = (p, z0, g, a @ p.model.P.T, wdot if with_wdot else None, a if self_calibration else None)
    fast, ref = ekf.accumulate(*args, compiled=True), ekf.accumulate(*args, compiled=False)
    for name in ref._fields:
        np.testing.assert_allclose(getattr(fast, name), getattr(ref, name), rtol=1e-10, atol=1e-12, err_msg=name)


def test_information_factor_reproduces_the_window_information() -> None:
    """Λ = UᵀU and η = Uᵀv with U of 2k rows (the compiled loop's form of each window's information)."""
    p, state, g, a, wdot = _running("layouts/misaligned.yaml", True)
    info = ekf.accumulate(p, p.T @ state.x, g, a @ p.model.P.T, wdot, a, compiled=False)
    U, v = ekf.information_factor(p, info)
    assert U.shape == (info.Lam.shape[0], 2 * p.model.rows, info.Lam.shape[1])
    scale = np.max(np.abs(info.Lam), axis=(1, 2))[:, None, None]
    np.testing.assert_allclose(np.einsum("wqd,wqe->wde", U, U) / scale, info.Lam / scale, atol=1e-13)
    np.testing.assert_allclose(np.einsum("wqd,wq->wd", U, v), info.eta, rtol=1e-10,
                               atol=1e-13 * float(np.max(np.abs(info.eta))))


def test_the_filter_end_to_end_is_the_same_on_the_numpy_forms() -> None:
    """Every kernel at once (moments, slope, increments, loop) through the driver, in the pieces a
    live push makes, against the same pushes inside kernels.numpy_forms()."""
    cfg = _config("layouts/misaligned.yaml", gyro_errors=True, self_calibration=True)
    results = []
    for numpy_forms in (False, True):
        flt, gyro, accel, _ = short_run(cfg, 1000.0, 8.0, seed=13, real_gyro=True)
        parts = []
        with kernels.numpy_forms() if numpy_forms else contextlib.nullcontext():
            for i in range(0, gyro.shape[0], 137):
                parts.append(flt.push(gyro[i:i + 137], accel[i:i + 137]))
        results.append((ekf_of(flt).state, parts))
    (s_c, w_c), (s_n, w_n) = results
    assert sum(w.nis.size for w in w_c) > 100
    for a, b in zip(w_c, w_n, strict=True):
        for name in ("q_nb", "gyro_bias_rad_s", "gyro_bias_std_rad_s", "accel_bias_m_s2", "nis", "rate_end_rad_s"):
            np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=1e-8, atol=1e-12, err_msg=name)
        np.testing.assert_array_equal(a.accepted, b.accepted)
    np.testing.assert_allclose(s_c.P, s_n.P, rtol=1e-8, atol=1e-15)


def test_a_chunk_without_windows_gives_empty_outputs() -> None:
    p, state, g, a, _ = _running("default.yaml", False)
    info = ekf.accumulate(p, p.T @ state.x, g[:0], (a @ p.model.P.T)[:0], None)
    inc = att.window_increments(g[:0], p.dt_s, p.samples_per_window)
    new_state, out = ekf.run_windows(p, state, info, inc)
    assert out.q_nb.shape == (0, 4) and out.nis.shape == (0,)
    np.testing.assert_array_equal(new_state.x, state.x)


@pytest.mark.parametrize("pushed", [1, 2, 37, 249, 250, 251, 613])
def test_compiled_head_attitude_equals_the_numpy_form(pushed: int) -> None:
    """The attitude carried over the pending samples (the service's per-output path) by the
    compiled kernel and by window_increments + window_rotation + propagate, with a bias and a
    rate matrix off identity (the gyro error states moved), over pending runs of every length."""
    cfg = _config("layouts/misaligned.yaml", gyro_errors=True)
    flt, gyro, accel, _ = short_run(cfg, 1000.0, 6.0, seed=17, real_gyro=True)
    flt.push(gyro[:4000], accel[:4000])
    est = ekf_of(flt)
    assert np.any(est.gyro_rate_matrix != np.eye(3)) and np.any(est.gyro_bias_rad_s != 0.0)
    flt.push(gyro[4000:4000 + pushed], accel[4000:4000 + pushed])
    assert flt.pending_gyro().shape[0] > 0
    fast, ref = flt.head_attitude(compiled=True), flt.head_attitude(compiled=False)
    np.testing.assert_allclose(fast, ref, rtol=0, atol=1e-15)
    assert abs(float(fast @ fast) - 1.0) < 1e-15


def test_head_attitude_buffers_of_the_wrong_size_are_refused() -> None:
    k = kernels.require()
    q, om, b, rm, out = np.array([1.0, 0, 0, 0]), np.zeros((5, 3)), np.zeros(3), np.eye(3), np.empty(4)
    k.head_attitude(1e-3, q, om, b, rm, out)  # the right sizes run
    np.testing.assert_array_equal(out, q)
    with pytest.raises(ValueError, match="omega"):
        k.head_attitude(1e-3, q, om[:0], b, rm, out)
    with pytest.raises(ValueError, match="rate_matrix"):
        k.head_attitude(1e-3, q, om, b, np.eye(2), out)
    frozen = np.empty(4)
    frozen.flags.writeable = False
    with pytest.raises(TypeError, match="writable"):
        k.head_attitude(1e-3, q, om, b, rm, frozen)
