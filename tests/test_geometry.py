from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from companion.errors import LayoutError
from companion.estimator.geometry import (
    angular_acceleration_gain,
    array_model,
    check_layout,
    quadratic_form,
    radial_pairs,
    specific_force_free_rows,
)

vec3 = arrays(np.float64, 3, elements=st.floats(-2.0, 2.0, allow_nan=False))
unit = vec3.filter(lambda v: np.linalg.norm(v) > 0.1).map(lambda v: v / np.linalg.norm(v))


def accel_reading(r: np.ndarray, n: np.ndarray, f: np.ndarray, w: np.ndarray, wd: np.ndarray) -> float:
    """The physics, written out: nᵀ(f + ω×(ω×r) + ω̇×r)."""
    return float(n @ (f + np.cross(w, np.cross(w, r)) + np.cross(wd, r)))


@given(vec3, unit, vec3)
def test_centripetal_identity(r: np.ndarray, n: np.ndarray, w: np.ndarray) -> None:
    S = quadratic_form(r, n)
    assert abs(n @ np.cross(w, np.cross(w, r)) - w @ S @ w) < 1e-9
    np.testing.assert_allclose(S, S.T)


@given(vec3, unit, vec3)
def test_tangential_identity(r: np.ndarray, n: np.ndarray, wd: np.ndarray) -> None:
    assert abs(n @ np.cross(wd, r) - angular_acceleration_gain(r, n) @ wd) < 1e-9


def test_radial_pair_hand_case(default_cfg) -> None:  # type: ignore[no-untyped-def]
    # Pair on the wings (±1 m on y, sensing y): Δa = 2L(ω_y² − |ω|²) = −2(ω_x² + ω_z²).
    w = np.array([0.3, -0.2, 0.5])
    r_a, r_b, n = np.array([0, 1.0, 0]), np.array([0, -1.0, 0]), np.array([0, 1.0, 0])
    f = np.array([1.0, -2.0, -9.8])
    delta = accel_reading(r_a, n, f, w, np.zeros(3)) - accel_reading(r_b, n, f, w, np.zeros(3))
    assert delta == pytest.approx(-2.0 * (0.3**2 + 0.5**2))


def test_force_free_rows_are_orthonormal_null_space(default_cfg) -> None:  # type: ignore[no-untyped-def]
    P = specific_force_free_rows(default_cfg.array.axes_b)
    assert P.shape == (3, 6)
    np.testing.assert_allclose(P @ default_cfg.array.axes_b, 0.0, atol=1e-12)
    np.testing.assert_allclose(P @ P.T, np.eye(3), atol=1e-12)


@given(vec3, vec3, vec3, vec3)
def test_model_predicts_physics_for_any_layout_and_reference_point(f: np.ndarray, w: np.ndarray,
                                                                   wd: np.ndarray, o: np.ndarray) -> None:
    rng = np.random.default_rng(0)
    r = rng.normal(size=(7, 3)) + o  # reference point anywhere: f cancels whatever O is
    n = rng.normal(size=(7, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    model = array_model(r, n)
    a = np.array([accel_reading(r[i], n[i], f, w, wd) for i in range(7)])
    np.testing.assert_allclose(model.P @ a, model.predict(w, wd), atol=1e-8)
    # and the Jacobian is the derivative of the prediction
    eps = 1e-6
    num = np.stack([(model.predict(w + eps * e) - model.predict(w - eps * e)) / (2 * eps) for e in np.eye(3)],
                   axis=1)
    np.testing.assert_allclose(model.jacobian(w), num, atol=1e-6)


def test_seed_layout_has_no_omega_dot_leak(default_cfg) -> None:  # type: ignore[no-untyped-def]
    model = array_model(default_cfg.array.positions_b_m, default_cfg.array.axes_b)
    assert model.omega_dot_leak < 1e-12
    rep = check_layout(default_cfg.array.positions_b_m, default_cfg.array.axes_b, method="paper")
    assert rep.rate_rank == 3 and rep.rows == 3


def test_radial_pairs_of_seed_layout(default_cfg) -> None:  # type: ignore[no-untyped-def]
    px, py, pz = radial_pairs(default_cfg.array.positions_b_m, default_cfg.array.axes_b)
    assert (px.axis, py.axis, pz.axis) == (0, 1, 2)
    assert (px.half_baseline_m, py.half_baseline_m, pz.half_baseline_m) == (0.5, 1.0, 0.15)
    names = default_cfg.array.names
    assert (names[py.plus], names[py.minus]) == ("A", "B")
    assert (names[px.plus], names[px.minus]) == ("C", "D")
    assert (names[pz.plus], names[pz.minus]) == ("E", "F")


def test_degenerate_layouts_are_refused() -> None:
    r = np.array([[0, 1, 0], [0, -1, 0], [0.5, 0, 0], [-0.5, 0, 0], [0, 0, 0.2], [0, 0, -0.2]], dtype=float)
    parallel = np.tile([1.0, 0, 0], (6, 1))
    with pytest.raises(LayoutError, match="span only 1"):
        check_layout(r, parallel)
    with pytest.raises(LayoutError, match="at least 6"):
        check_layout(r[:5], np.eye(3)[[1, 1, 0, 0, 2]])


def test_seed_text_layout_is_unobservable() -> None:
    # The seed's text puts A, B on the wings sensing z and E, F on the yaw axis sensing y: both pairs
    # then measure ω_y ω_z (plus ω̇), and nothing sees ω_x.  Refused by every method.
    r = np.array([[0, 1, 0], [0, -1, 0], [0.5, 0, 0], [-0.5, 0, 0], [0, 0, 0.2], [0, 0, -0.2]], dtype=float)
    n = np.eye(3)[[2, 2, 0, 0, 1, 1]]
    with pytest.raises(LayoutError, match="observe only 2"):
        check_layout(r, n, method="ekf")


def test_paper_method_needs_radial_pairs() -> None:
    rng = np.random.default_rng(4)
    r = rng.normal(size=(6, 3))
    n = rng.normal(size=(6, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    check_layout(r, n, method="ekf")  # a general layout is fine for the ekf
    with pytest.raises(LayoutError, match="three opposite pairs"):
        check_layout(r, n, method="paper")
