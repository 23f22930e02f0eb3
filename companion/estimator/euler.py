"""The covariance of the Euler angles from a small-rotation one.

The filter's attitude error is a small rotation δθ_n in NED, q_true = exp(δθ_n) ⊗ q̂ (see
``models.StateLayout.ATT``).  Autopilots take an attitude variance as roll / pitch / yaw
variances of the ZYX (3-2-1) Euler angles (MAVLink ODOMETRY ``pose_covariance`` [15], [18],
[20]).  The two are related by the Jacobian of the Euler angles with respect to a rotation
applied on the NED side at the current attitude:

    δθ_n = E(φ, θ, ψ) δ(φ, θ, ψ),   E = [Rz(ψ) Ry(θ) e_x,  Rz(ψ) e_y,  e_z]

so δ(φ, θ, ψ) = E⁻¹ δθ_n with

    E⁻¹ = [[ cψ/cθ,   sψ/cθ,  0],
           [ −sψ,     cψ,     0],
           [ cψ·tθ,   sψ·tθ,  1]]

and Σ_euler = E⁻¹ Σ_n E⁻ᵀ.  Roll and yaw are undefined at θ = ±90° (gimbal lock): there the
Jacobian is evaluated at a clamped |cos θ|, which gives large but finite variances.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from companion.estimator.quaternion import to_euler

Array = NDArray[np.float64]

# |cos θ| used at most this close to gimbal lock (θ within 0.06 deg of ±90°).
_MIN_COS_PITCH = 1e-3


def euler_from_rotation_jacobian(q_nb: Array) -> Array:
    """(…, 3, 3) E⁻¹: Euler-angle change (roll, pitch, yaw) per small NED rotation at q_nb."""
    rpy = to_euler(np.asarray(q_nb, dtype=float))
    pitch, yaw = rpy[..., 1], rpy[..., 2]
    cp = np.cos(pitch)
    cp = np.where(np.abs(cp) < _MIN_COS_PITCH, np.copysign(_MIN_COS_PITCH, cp), cp)
    sp = np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    J = np.zeros((*rpy.shape[:-1], 3, 3))
    J[..., 0, 0] = cy / cp
    J[..., 0, 1] = sy / cp
    J[..., 1, 0] = -sy
    J[..., 1, 1] = cy
    J[..., 2, 0] = cy * sp / cp
    J[..., 2, 1] = sy * sp / cp
    J[..., 2, 2] = 1.0
    return J


def euler_covariance(q_nb: Array, attitude_cov_n: Array) -> Array:
    """(…, 3, 3) covariance of (roll, pitch, yaw), rad², from the NED small-rotation covariance."""
    J = euler_from_rotation_jacobian(q_nb)
    P = np.asarray(attitude_cov_n, dtype=float)
    out: Array = J @ P @ np.swapaxes(J, -1, -2)
    return 0.5 * (out + np.swapaxes(out, -1, -2))


def euler_covariance_one(q_nb: tuple[float, float, float, float], attitude_cov_n: Array) -> Array:
    """``euler_covariance`` for one attitude in plain floats (~20x faster: the service's per-output path)."""
    w, x, y, z = q_nb
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    sp = max(-1.0, min(1.0, 2.0 * (w * y - z * x)))
    cp = math.sqrt(max(0.0, 1.0 - sp * sp))
    if cp < _MIN_COS_PITCH:
        cp = _MIN_COS_PITCH
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    cy, sy = math.cos(yaw), math.sin(yaw)
    J = np.array(((cy / cp, sy / cp, 0.0), (-sy, cy, 0.0), (cy * sp / cp, sy * sp / cp, 1.0)))
    out: Array = J @ np.asarray(attitude_cov_n, dtype=float) @ J.T
    return 0.5 * (out + out.T)


def wrap_pi(angle_rad: Array) -> Array:
    """Angles wrapped to [-π, π)."""
    a: Array = (np.asarray(angle_rad, dtype=float) + np.pi) % (2.0 * np.pi) - np.pi
    return a
