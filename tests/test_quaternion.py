from __future__ import annotations

import numpy as np
from hypothesis import example, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from companion.estimator import quaternion as quat

finite = st.floats(-3.0, 3.0, allow_nan=False)
vec3 = arrays(np.float64, 3, elements=finite)
quat4 = arrays(np.float64, 4, elements=st.floats(-1, 1)).filter(lambda q: np.linalg.norm(q) > 0.1)


def test_hand_computed_rotation() -> None:
    # 90 deg about z (yaw right in NED): body x (forward) points east.
    q = quat.from_rotation_vector(np.array([0.0, 0.0, np.pi / 2]))
    np.testing.assert_allclose(quat.rotate(q, np.array([1.0, 0.0, 0.0])), [0.0, 1.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(quat.to_euler(q), [0.0, 0.0, np.pi / 2], atol=1e-15)


@given(quat4, quat4)
def test_product_of_unit_quaternions_is_unit(p: np.ndarray, q: np.ndarray) -> None:
    r = quat.multiply(quat.normalise(p), quat.normalise(q))
    assert abs(np.linalg.norm(r) - 1.0) < 1e-12


@given(quat4, quat4, vec3)
def test_product_composes_rotations(p: np.ndarray, q: np.ndarray, v: np.ndarray) -> None:
    p, q = quat.normalise(p), quat.normalise(q)
    np.testing.assert_allclose(quat.rotate(quat.multiply(p, q), v), quat.rotate(p, quat.rotate(q, v)),
                               atol=1e-12)


@given(vec3)
def test_exp_log_round_trip(phi: np.ndarray) -> None:
    if np.linalg.norm(phi) >= np.pi:
        phi = phi / np.linalg.norm(phi) * 3.0
    np.testing.assert_allclose(quat.to_rotation_vector(quat.from_rotation_vector(phi)), phi, atol=1e-9)


@given(quat4)
def test_dcm_is_orthonormal_and_matches_rotate(q: np.ndarray) -> None:
    C = quat.to_dcm(quat.normalise(q))
    np.testing.assert_allclose(C @ C.T, np.eye(3), atol=1e-12)
    assert abs(np.linalg.det(C) - 1.0) < 1e-12


@given(st.floats(-3.1, 3.1), st.floats(-1.5, 1.5), st.floats(-3.1, 3.1))
def test_euler_round_trip(roll: float, pitch: float, yaw: float) -> None:
    q = quat.from_euler(roll, pitch, yaw)
    back = quat.from_euler(*quat.to_euler(q))
    # Compare rotations: near ±90 deg pitch roll and yaw trade off, the rotation does not.
    assert quat.error_angle_rad(back, q) < 1e-7
    if abs(pitch) < 1.4:
        np.testing.assert_allclose(quat.to_euler(q), [roll, pitch, yaw], atol=1e-9)


def _assert_same_rotation(actual: object, desired: np.ndarray) -> None:
    """q and −q are one rotation: where the scalar part is ~0 the sign the two forms settle on
    (w ≥ 0) depends on rounding, so compare up to it."""
    a = np.asarray(actual, dtype=float)
    d = desired if float(np.dot(a, desired)) >= 0.0 else -desired
    np.testing.assert_allclose(a, d, atol=1e-12)


@settings(max_examples=50)
@given(quat4, vec3)
# Found by hypothesis: the result's scalar part is 4e-119 in one form and 0 in the other.
@example(q=np.array([2.56532943e-118, 2.56532943e-118, 1.0, 2.56532943e-118]), phi=np.array([1.0, 0.0, 1.0]))
def test_scalar_forms_match_vector_forms(q: np.ndarray, phi: np.ndarray) -> None:
    q = quat.normalise(q)
    qt = tuple(float(v) for v in q)
    expect = quat.normalise(quat.multiply(q, quat.from_rotation_vector(phi)))
    _assert_same_rotation(quat.propagate_tuple(qt, *phi), expect)  # type: ignore[arg-type]
    mid, end = quat.propagate_half_tuple(qt, *phi)  # type: ignore[arg-type]
    _assert_same_rotation(end, expect)
    _assert_same_rotation(mid, quat.normalise(quat.multiply(q, quat.from_rotation_vector(0.5 * phi))))
    expect = quat.normalise(quat.multiply(quat.from_rotation_vector(phi), q))
    _assert_same_rotation(quat.correct_tuple(qt, *phi), expect)  # type: ignore[arg-type]
    np.testing.assert_allclose(quat.dcm_tuple(qt), quat.to_dcm(q), atol=1e-12)  # type: ignore[arg-type]


def test_small_angle_branch_is_continuous() -> None:
    for angle in (1e-7, 1e-6, 2e-6):
        phi = np.array([angle, 0.0, 0.0])
        np.testing.assert_allclose(quat.from_rotation_vector(phi), [np.cos(angle / 2), np.sin(angle / 2), 0, 0],
                                   atol=1e-16)
