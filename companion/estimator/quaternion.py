"""Quaternion and rotation helpers, vectorised over leading axes.

Hamilton product, scalar first ``(w, x, y, z)``.  ``q_nb`` rotates body vectors into NED.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

# Below this rotation angle (rad) the series forms of sin(x)/x are used: they are exact to
# double precision there and avoid 0/0.
SMALL_ANGLE_RAD = 1e-6


def multiply(p: Array, q: Array) -> Array:
    """Hamilton product p ⊗ q (..., 4)."""
    pw, px, py, pz = np.moveaxis(np.asarray(p, dtype=float), -1, 0)
    qw, qx, qy, qz = np.moveaxis(np.asarray(q, dtype=float), -1, 0)
    return np.stack(
        (
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ),
        axis=-1,
    )


def conjugate(q: Array) -> Array:
    out = np.array(q, dtype=float, copy=True)
    out[..., 1:] *= -1.0
    return out


def normalise(q: Array) -> Array:
    """Unit quaternion with non-negative scalar part (q and -q are the same rotation)."""
    q = np.asarray(q, dtype=float)
    out = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.asarray(np.where(out[..., :1] < 0.0, -out, out), dtype=float)


def from_rotation_vector(phi: Array) -> Array:
    """exp map: rotation vector φ (rad, axis·angle) → unit quaternion."""
    phi = np.asarray(phi, dtype=float)
    angle = np.linalg.norm(phi, axis=-1, keepdims=True)
    half = 0.5 * angle
    small = angle < SMALL_ANGLE_RAD
    # sin(θ/2)/θ with its Taylor series 1/2 - θ²/48 near zero.
    safe = np.where(small, 1.0, angle)
    k = np.where(small, 0.5 - angle**2 / 48.0, np.sin(half) / safe)
    return np.concatenate((np.cos(half), k * phi), axis=-1)


def to_rotation_vector(q: Array) -> Array:
    """log map: unit quaternion → rotation vector (rad), angle in [0, π]."""
    q = normalise(q)
    w = np.clip(q[..., :1], -1.0, 1.0)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, w)
    small = s < SMALL_ANGLE_RAD
    safe = np.where(small, 1.0, s)
    k = np.where(small, 2.0 / np.maximum(w, 1e-300), angle / safe)
    return np.asarray(k * v, dtype=float)


def to_dcm(q: Array) -> Array:
    """Direction cosine matrix C (…, 3, 3) with v_n = C v_b for q = q_nb."""
    q = np.asarray(q, dtype=float)
    if q.shape == (4,):
        # One attitude (the service's outputs): the same products in plain floats, without
        # numpy's per-operation cost on scalars.
        w, x, y, z = q.tolist()
        return np.array(((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
                         (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
                         (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y))))
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        (
            np.stack((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)), axis=-1),
            np.stack((2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)), axis=-1),
            np.stack((2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)), axis=-1),
        ),
        axis=-2,
    )


def rotate(q: Array, v: Array) -> Array:
    """Rotate body vector(s) v into NED by q_nb."""
    return np.asarray(np.einsum("...ij,...j->...i", to_dcm(q), np.asarray(v, dtype=float)), dtype=float)


def from_euler(roll_rad: Array | float, pitch_rad: Array | float, yaw_rad: Array | float) -> Array:
    """q_nb from ZYX (yaw, pitch, roll) Euler angles, the aerospace convention MAVLink uses."""
    cr, sr = np.cos(np.multiply(0.5, roll_rad)), np.sin(np.multiply(0.5, roll_rad))
    cp, sp = np.cos(np.multiply(0.5, pitch_rad)), np.sin(np.multiply(0.5, pitch_rad))
    cy, sy = np.cos(np.multiply(0.5, yaw_rad)), np.sin(np.multiply(0.5, yaw_rad))
    return np.stack(
        (
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ),
        axis=-1,
    )


def to_euler(q: Array) -> Array:
    """ZYX Euler angles (…, 3) = (roll, pitch, yaw) in rad from q_nb."""
    w, x, y, z = np.moveaxis(normalise(q), -1, 0)
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    # atan2 keeps full precision near ±90 deg, where arcsin loses half the digits.
    s = np.clip(2 * (w * y - z * x), -1.0, 1.0)
    pitch = np.arctan2(s, np.sqrt(np.maximum(0.0, 1.0 - s * s)))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.stack((roll, pitch, yaw), axis=-1)


def skew(v: Array) -> Array:
    """[v×] so that skew(v) @ u == cross(v, u)."""
    x, y, z = np.moveaxis(np.asarray(v, dtype=float), -1, 0)
    zero = np.zeros_like(x)
    return np.stack(
        (np.stack((zero, -z, y), -1), np.stack((z, zero, -x), -1), np.stack((-y, x, zero), -1)), axis=-2
    )


def error_angle_rad(q_a: Array, q_b: Array) -> Array:
    """Angle (rad) of the rotation taking q_b to q_a."""
    d = multiply(q_a, conjugate(q_b))
    return np.asarray(np.linalg.norm(to_rotation_vector(d), axis=-1), dtype=float)


# --------------------------------------------------------------------------------------------
# Scalar forms for the per-window loop: plain floats avoid numpy's per-call overhead (~1 µs
# instead of ~20 µs per operation).  Tests check them against the vectorised forms.

Quat = tuple[float, float, float, float]


def _mul_tuple(p: Quat, q: Quat) -> Quat:
    pw, px, py, pz = p
    qw, qx, qy, qz = q
    return (pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw)


def _exp_tuple(x: float, y: float, z: float) -> Quat:
    angle = math.sqrt(x * x + y * y + z * z)
    if angle < SMALL_ANGLE_RAD:
        k = 0.5 - angle * angle / 48.0
        return (math.cos(0.5 * angle), k * x, k * y, k * z)
    k = math.sin(0.5 * angle) / angle
    return (math.cos(0.5 * angle), k * x, k * y, k * z)


def _unit_tuple(q: Quat) -> Quat:
    w, x, y, z = q
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if w < 0.0:
        n = -n
    return (w / n, x / n, y / n, z / n)


def propagate_tuple(q: Quat, x: float, y: float, z: float) -> Quat:
    """q ⊗ exp(φ) for a body rotation vector φ = (x, y, z), renormalised."""
    return _unit_tuple(_mul_tuple(q, _exp_tuple(float(x), float(y), float(z))))


def propagate_half_tuple(q: Quat, x: float, y: float, z: float) -> tuple[Quat, Quat]:
    """(q ⊗ exp(φ/2), q ⊗ exp(φ)) for a body rotation vector φ: the window's middle and end,
    one exponential for both (exp(φ) = exp(φ/2)²), each renormalised.  Written out (it runs once
    per filter window): the same products as _mul_tuple and _unit_tuple."""
    hw, hx, hy, hz = _exp_tuple(0.5 * x, 0.5 * y, 0.5 * z)
    pw, px, py, pz = q
    mw = pw * hw - px * hx - py * hy - pz * hz
    mx = pw * hx + px * hw + py * hz - pz * hy
    my = pw * hy - px * hz + py * hw + pz * hx
    mz = pw * hz + px * hy - py * hx + pz * hw
    n = math.sqrt(mw * mw + mx * mx + my * my + mz * mz)
    if mw < 0.0:
        n = -n
    mw, mx, my, mz = mw / n, mx / n, my / n, mz / n
    ew = mw * hw - mx * hx - my * hy - mz * hz
    ex = mw * hx + mx * hw + my * hz - mz * hy
    ey = mw * hy - mx * hz + my * hw + mz * hx
    ez = mw * hz + mx * hy - my * hx + mz * hw
    n = math.sqrt(ew * ew + ex * ex + ey * ey + ez * ez)
    if ew < 0.0:
        n = -n
    return (mw, mx, my, mz), (ew / n, ex / n, ey / n, ez / n)


def correct_tuple(q: Quat, x: float, y: float, z: float) -> Quat:
    """exp(δθ_n) ⊗ q for a NED rotation vector δθ_n = (x, y, z), renormalised."""
    return _unit_tuple(_mul_tuple(_exp_tuple(float(x), float(y), float(z)), q))


def dcm_tuple(q: Quat) -> Array:
    """C_nb (3, 3) of a scalar quaternion."""
    w, x, y, z = q
    return np.array(((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
                     (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
                     (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y))))
