"""The O(n) centred slope equals the direct least-squares slope (correlation with the kernel), in
both its forms: prefix sums (numpy) and the compiled running sum (_kernels.c)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.estimator import kernels
from companion.estimator.derivative import centred_slope, slope_kernel

FORMS = [False, pytest.param(True, marks=pytest.mark.skipif(not kernels.built(), reason="the kernels are not built"))]


def _direct(x: np.ndarray, K: int, dt: float) -> np.ndarray:
    w = slope_kernel(K, dt)
    return np.stack([np.correlate(x[:, a], w, mode="valid") for a in range(x.shape[1])], axis=1)


@pytest.mark.parametrize("compiled", FORMS)
@pytest.mark.parametrize("n,K", [(11, 5), (251, 125), (50_125, 125), (10_000, 1), (9001, 4500)])
def test_prefix_sum_slope_matches_the_kernel_within_1e_12(n: int, K: int, compiled: bool) -> None:
    rng = np.random.default_rng(n + K)
    dt = 2e-4
    t = np.arange(n) * dt
    # A gyro-like signal: an offset (bias), manoeuvres, noise.
    x = np.column_stack((0.3 + np.sin(3 * t), -2.0 + 0.5 * np.cos(7 * t), 1e3 * t)) + rng.normal(0, 1e-3, (n, 3))
    got, want = centred_slope(x, K, dt, compiled=compiled), _direct(x, K, dt)
    assert got.shape == (n - 2 * K, 3)
    scale = np.max(np.abs(want), axis=0)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12 * float(np.max(scale)))


@pytest.mark.parametrize("compiled", FORMS)
def test_exact_on_a_ramp_and_zero_on_a_constant(compiled: bool) -> None:
    t = np.arange(1000) * 1e-3
    np.testing.assert_allclose(centred_slope(np.column_stack((5 * t, -t)), 25, 1e-3, compiled=compiled),
                               [[5.0, -1.0]] * 950, rtol=1e-12)
    np.testing.assert_allclose(centred_slope(np.full((100, 2), 7.5), 10, 1e-3, compiled=compiled), 0.0, atol=1e-12)


@pytest.mark.parametrize("compiled", FORMS)
def test_too_short_gives_nothing(compiled: bool) -> None:
    assert centred_slope(np.zeros((4, 3)), 2, 1e-3, compiled=compiled).shape == (0, 3)


@pytest.mark.parametrize("compiled", FORMS)
@settings(max_examples=50, deadline=None)
@given(n=st.integers(3, 400), K=st.integers(1, 60), seed=st.integers(0, 2**31))
def test_property_matches_direct(n: int, K: int, seed: int, compiled: bool) -> None:
    if n < 2 * K + 1:
        n = 2 * K + 1
    x = np.random.default_rng(seed).normal(0, 1, (n, 3))
    np.testing.assert_allclose(centred_slope(x, K, 1e-3, compiled=compiled), _direct(x, K, 1e-3), rtol=1e-10,
                               atol=1e-9)
