"""The per-sample EKF with the same model as `ekf`: the obvious implementation, kept as the
reference the batched filter is tested against (and the baseline of the speed benchmark).

Every sample: strapdown step, Φ/Q_d over one sample, linearise h at the current estimate,
Joseph-form update (filterpy), reset δθ.  Slow by design — one Python iteration per sample.
As in `ekf`, J is evaluated at the filter window's straight line through the rates
(`ekf.jacobian_rates`), h at the sample's own rate.  With gyro error states (a state of the
size StateLayout gives them) ω̂ = (I − E) ω_g − ε and ∂h/∂E_ab = −J_a ω_g,b at each sample.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from companion.estimator import quaternion as quat
from companion.estimator.ekf import EkfState, jacobian_rates, offset_and_cov
from companion.estimator.geometry import ArrayModel
from companion.estimator.kalman import correct, predict
from companion.estimator.models import StateLayout, ekf_discrete, rotate_model

Array = NDArray[np.float64]


class ReferenceOutputs(NamedTuple):
    gyro_bias_rad_s: Array  # (n, 3) after each sample's update
    gyro_bias_std_rad_s: Array  # (n, 3)
    q_nb: Array  # (n, 4)


def measurement(model: ArrayModel, layout: StateLayout, x: Array, gyro_rad_s: Array,
                omega_dot_rad_s2: Array | None, gyro_var: float,
                jacobian_gyro_rad_s: Array | None = None) -> tuple[Array, Array]:
    """h(x) (k,) and H (k, n) for one sample; J at `jacobian_gyro_rad_s` minus the bias (default:
    the sample's own rate)."""
    k = model.rows
    b = x[layout.GYRO_BIAS_CONST] + x[layout.GYRO_BIAS_MARKOV]
    corr = np.eye(3) - x[layout.GYRO_ERROR].reshape(3, 3) if layout.gyro_errors else np.eye(3)
    w = corr @ gyro_rad_s - b
    h = model.predict(w) - np.trace(model.S, axis1=1, axis2=2) * gyro_var
    if omega_dot_rad_s2 is not None:
        h = h + model.c @ (corr @ omega_dot_rad_s2)
    h = h + x[layout.ACCEL_BIAS_CONST] + x[layout.ACCEL_BIAS_MARKOV]
    J = model.jacobian(w if jacobian_gyro_rad_s is None else corr @ jacobian_gyro_rad_s - b)
    H = np.zeros((k, layout.size))
    H[:, layout.GYRO_BIAS_CONST] = -J
    H[:, layout.GYRO_BIAS_MARKOV] = -J
    H[:, layout.ACCEL_BIAS_CONST] = np.eye(k)
    H[:, layout.ACCEL_BIAS_MARKOV] = np.eye(k)
    if layout.gyro_errors:
        G = -(J[:, :, None] * gyro_rad_s[None, None, :])
        if omega_dot_rad_s2 is not None:
            G -= model.c[:, :, None] * omega_dot_rad_s2[None, None, :]
        H[:, layout.GYRO_ERROR] = G.reshape(k, 9)
    return h, H


def run_per_sample(model: ArrayModel, state: EkfState, gyro_rad_s: Array, accel_m_s2: Array,
                   omega_dot_rad_s2: Array | None, *, sample_rate_hz: float, gyro_density: float,
                   gyro_markov_sigma: float, gyro_tau_s: float, accel_density: float,
                   accel_markov_sigma: float, accel_tau_s: float, omega_dot_var: float = 0.0,
                   earth_rate_n_rad_s: Array | None = None, samples_per_window: int = 1) -> ReferenceOutputs:
    """The filter sample by sample over gyro (n, 3) and accel (n, m); J at each
    `samples_per_window` window's line through the rates (1: at the sample itself).  With
    `earth_rate_n_rad_s` (Ω_ie^n) the Earth rate in body axes, C_bn Ω_ie^n at the current
    attitude, is subtracted from each sample's corrected rate."""
    layout = StateLayout(model.rows, gyro_errors=state.x.size > StateLayout(model.rows).size)
    dt = 1.0 / sample_rate_hz
    Phi0, Qd0 = ekf_discrete(layout, dt, gyro_density=gyro_density, gyro_markov_sigma=gyro_markov_sigma,
                             gyro_tau_s=gyro_tau_s, accel_markov_sigma=accel_markov_sigma,
                             accel_tau_s=accel_tau_s)
    gyro_var = gyro_density**2 * sample_rate_hz
    accel_var = accel_density**2 * sample_rate_hz
    y_all = accel_m_s2 @ model.P.T
    n = gyro_rad_s.shape[0]
    M = max(1, samples_per_window)
    line = np.vstack((jacobian_rates(gyro_rad_s[:n - n % M], M), gyro_rad_s[n - n % M:]))
    out_b = np.empty((n, 3))
    out_s = np.empty((n, 3))
    out_q = np.empty((n, 4))
    x, P, q = state.x.copy(), state.P.copy(), state.q_nb.copy()
    Tb = layout.gyro_bias_total()
    k = model.rows
    decay = np.diag(Phi0).copy()
    ge = layout.GYRO_ERROR
    for i in range(n):
        b = Tb @ x
        corr = np.eye(3) - x[ge].reshape(3, 3) if layout.gyro_errors else np.eye(3)
        w_nb = corr @ gyro_rad_s[i] - b
        if earth_rate_n_rad_s is not None:
            w_nb = w_nb - quat.to_dcm(q).T @ earth_rate_n_rad_s
        q = quat.normalise(quat.multiply(q, quat.from_rotation_vector(w_nb * dt)))
        C = quat.to_dcm(q)
        Phi, Qd = rotate_model(layout, Phi0, Qd0, C)
        if layout.gyro_errors:
            Phi[layout.ATT, ge] = (-C[:, :, None] * (gyro_rad_s[i] * dt)[None, None, :]).reshape(3, 9)
        # The nominal attitude already used the estimated bias, so δθ's mean stays 0: only the
        # Gauss–Markov means decay (Φ's off-diagonal attitude rows act on the error, not the mean).
        _, P = predict(x, P, Phi, Qd)
        x = decay * x
        wdot = None if omega_dot_rad_s2 is None else omega_dot_rad_s2[i]
        h, H = measurement(model, layout, x, gyro_rad_s[i], wdot, gyro_var, line[i])
        J = -H[:, layout.GYRO_BIAS_CONST]
        R = accel_var * np.eye(k) + gyro_var * (J @ J.T)
        if omega_dot_rad_s2 is not None:
            R = R + omega_dot_var * (model.c @ model.c.T)
        # filterpy forms z − H x; pass z so that the residual is the nonlinear y − h(x).
        upd = correct(x, P, y_all[i] - h + H @ x, H, R)
        x, P = upd.x, upd.P
        q = quat.normalise(quat.multiply(quat.from_rotation_vector(x[layout.ATT]), q))
        x[layout.ATT] = 0.0
        if layout.gyro_errors:
            # the reported bias is the offset (I − E)⁻¹ ε and its covariance (ekf.offset_and_cov)
            o, cov = offset_and_cov((Tb @ x)[None], x[ge][None], (Tb @ P @ Tb.T)[None], (Tb @ P[:, ge])[None],
                                    P[ge, ge][None], compiled=False)  # the numpy form: the reference
            out_b[i], out_s[i] = o[0], np.sqrt(np.diag(cov[0]))
        else:
            out_b[i] = Tb @ x
            out_s[i] = np.sqrt(np.diag(Tb @ P @ Tb.T))
        out_q[i] = q
    return ReferenceOutputs(out_b, out_s, out_q)
