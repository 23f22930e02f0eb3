"""The compiled per-window loop (_window_loop.c) against the numpy loop of ekf.run_windows.

Both run the same arithmetic in a different order of summation, so they agree to rounding: the
attitude, state, covariance, NIS and gate decision of every window, over chunks in motion, with
windows the NIS gate rejects, with the gyro error and self-calibration states, with Earth rate,
and across a non-finite window.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from companion.config import Config, load_config
from companion.estimator import attitude as att
from companion.estimator import ekf
from companion.estimator.earth import earth_rate_n
from tests.conftest import ROOT
from tests.test_ekf import ekf_of, short_run

pytestmark = pytest.mark.skipif(ekf._window_loop is None, reason="the compiled window loop is not built")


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
                          accel if params.layout.self_calibration else None)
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
    assert ekf._compiled_loop_usable(p)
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
    n, d, nw = 24, 15, 2
    args: list[object] = [np.zeros(n), np.zeros((n, n)), np.array([1.0, 0, 0, 0]), np.ones(n), np.zeros((3, n - 3)),
                          np.zeros((n, n)), np.zeros((d, n)), np.zeros(d), np.zeros((nw, 3)), np.zeros((nw, 9)),
                          np.zeros(3), np.zeros((nw, d, d)), np.zeros((nw, d)), np.zeros(nw), np.zeros(nw),
                          np.zeros((nw, 4)), np.zeros((nw, n)), np.zeros((nw, n, n)), np.zeros((nw, d)),
                          np.zeros((nw, d, d)), np.zeros(nw), np.zeros(nw, dtype=np.uint8)]
    assert ekf._window_loop is not None
    ekf._window_loop.run_windows(n, d, nw, 3, 6, 15, 0, 0, *args)  # the right sizes run
    short = list(args)
    short[11] = np.zeros((nw - 1, d, d))  # Λ of one window too few
    with pytest.raises(ValueError, match="Lam"):
        ekf._window_loop.run_windows(n, d, nw, 3, 6, 15, 0, 0, *short)
    with pytest.raises(ValueError, match="slices"):
        ekf._window_loop.run_windows(n, d, nw, 3, 6, n - 4, 0, 0, *args)
    frozen = list(args)
    x = np.zeros(n)
    x.flags.writeable = False
    frozen[0] = x
    with pytest.raises(TypeError, match="writable"):
        ekf._window_loop.run_windows(n, d, nw, 3, 6, 15, 0, 0, *frozen)
