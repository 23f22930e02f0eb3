"""How an estimate starts: at rest, in flight from the flight controller's attitude, or from gravity.

Used by every path that starts a filter (offline replay, tlog replay, the live service), so the
three start the same way on the same samples (docs/design.md §4.6).

* **At rest** (``is_still``): the gyro bias is seeded from the mean gyro over the alignment span,
  with the variance that mean really has (white noise averaged down, plus the Gauss–Markov drift
  moving while we average); roll and pitch from gravity (``attitude.gravity_alignment``), yaw 0,
  unless the flight controller's attitude is known.
* **In flight**: the attitude comes from the flight controller (carried from its time stamp to
  the first filtered sample on the gyro); the bias must come from the array.

Each start says how well its attitude is known (``Alignment.attitude_sigma_rad``, 1σ of the
small NED rotation error, north / east / down): roll and pitch from gravity to the accelerometer
bias over g (≈ 5 mrad at 5 mg), the heading then not at all (yaw 0 is a convention, σ = π/√3, a
uniform heading); the flight controller's attitude to the figures the config gives it
(``navigation.reference_*_sigma_deg``); an attitude given with the data (a replay's recorded
start) to ``GIVEN_ATTITUDE_SIGMA_RAD``.  The filter starts its attitude covariance there, so
ODOMETRY's yaw variance and quality tell the autopilot the truth about a heading from gravity.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from companion import STANDARD_GRAVITY_M_S2
from companion.estimator import attitude as att
from companion.estimator.base import GyroNoise
from companion.estimator.earth import earth_rate_b, remove_earth_turn
from companion.estimator.geometry import ArrayModel
from companion.records import record

Array = NDArray[np.float64]

# Rest detection.  Rate spread allowed above the white noise (vibration of a parked vehicle).
REST_RATE_ALLOWANCE_RAD_S = 0.005
# | |f| - g | allowed at rest (m/s²), and the accelerometer spread (m/s², per axis).
REST_ACCEL_TOLERANCE_M_S2 = 0.3
REST_ACCEL_SPREAD_M_S2 = 0.5

# 1σ of a heading nobody measured: uniform over the circle.
UNKNOWN_YAW_SIGMA_RAD = math.pi / math.sqrt(3.0)
# An attitude that comes with the data (a replay file's q0_nb, the simulator's truth).
GIVEN_ATTITUDE_SIGMA_RAD = 1e-4


def gravity_attitude_sigma(force_sigma_m_s2: float) -> Array:
    """(3,) NED 1σ of an attitude from gravity alone: tilt = the force's error / g, yaw unknown."""
    tilt = float(force_sigma_m_s2) / STANDARD_GRAVITY_M_S2
    return np.array([tilt, tilt, UNKNOWN_YAW_SIGMA_RAD])


def reference_attitude_sigma(tilt_sigma_rad: float, yaw_sigma_rad: float) -> Array:
    """(3,) NED 1σ of a reference attitude known to a tilt and a heading σ."""
    return np.array([tilt_sigma_rad, tilt_sigma_rad, yaw_sigma_rad], dtype=float)


def given_attitude_sigma() -> Array:
    return np.full(3, GIVEN_ATTITUDE_SIGMA_RAD)


@record
class Alignment:
    """Where and how a filter starts."""

    q0_nb: Array  # attitude at the start of the first filtered sample
    start_sample: int  # first sample the filter sees (after the alignment span at rest)
    bias_seed: Array | None  # mean gyro at rest (rad/s), or None when starting in flight
    bias_seed_var: float  # its variance per axis, (rad/s)²
    # At rest y = P a = ∇ (ω = 0, P cancels f): the mean force-free rows seed the accelerometer
    # bias states (m/s², k rows), with their variance per row and the specific force there.
    accel_rows_seed: Array | None = None
    accel_rows_seed_var: float = 0.0
    rest_force_b_m_s2: Array | None = None
    # 1σ (rad, NED north / east / down) of q0_nb's error as a small rotation (module docstring).
    attitude_sigma_rad: Array | None = None


def array_specific_force(model: ArrayModel, accel_m_s2: Array) -> Array:
    """Least-squares specific force at O from the array at rest (rotation terms are zero)."""
    f, *_ = np.linalg.lstsq(model.axes_b, np.mean(np.atleast_2d(accel_m_s2), axis=0), rcond=None)
    return np.asarray(f, dtype=float)


def mean_gyro_variance(gyro: GyroNoise, span_s: float) -> float:
    """Variance per axis of the mean gyro over `span_s` as an estimate of the bias at its end.

    White noise averages down as density²/T; the Gauss–Markov drift keeps moving while we average,
    and the mean stands for the bias T/2 before the end: a random walk's mean over T differs from
    its end value by variance q·T/3 (q = 2σ²/τ).
    """
    return float(gyro.density_rad_s_rthz**2 / span_s
                 + 2.0 * gyro.markov_sigma_rad_s**2 / gyro.markov_tau_s * span_s / 3.0)


def align_at_rest(gyro: GyroNoise, sample_rate_hz: float, gyro_rad_s: Array, specific_force_b_m_s2: Array,
                  q_nb_reference: Array | None = None, earth_rate_n_rad_s: Array | None = None, *,
                  force_sigma_m_s2: float = 0.0, reference_sigma_rad: Array | None = None) -> Alignment:
    """Alignment while still: bias from the mean gyro, roll/pitch from gravity (yaw 0) unless the
    flight controller's attitude is known.  The filter starts after these samples.

    A still gyro reads its bias plus the Earth rate C_bn Ω_ie^n; with `earth_rate_n_rad_s` given
    that is taken off the mean at q0.  Its vertical part (Ω_E sin φ) needs only roll and pitch;
    the horizontal part (Ω_E cos φ, up to 7.3e-5 rad/s) needs the heading, so with yaw 0 from
    gravity alone it is removed about the wrong axis by the heading error (the MEMS bias, ~100×
    the Earth rate, rules out finding north from the gyro).

    The attitude's σ: `reference_sigma_rad` with a reference attitude (given: 1e-4 rad), from
    gravity the tilt `force_sigma_m_s2` / g (the force's bias and its mean's noise) and yaw unknown.
    """
    n = gyro_rad_s.shape[0]
    mean = np.mean(gyro_rad_s, axis=0)
    var = mean_gyro_variance(gyro, n / sample_rate_hz)
    if q_nb_reference is not None:
        q0 = q_nb_reference
        sigma = given_attitude_sigma() if reference_sigma_rad is None else np.asarray(reference_sigma_rad, dtype=float)
    else:
        q0 = att.gravity_alignment(specific_force_b_m_s2)
        sigma = gravity_attitude_sigma(force_sigma_m_s2)
    if earth_rate_n_rad_s is not None:
        mean = mean - earth_rate_b(np.asarray(q0, dtype=float), earth_rate_n_rad_s)
    return Alignment(np.asarray(q0, dtype=float), n, mean, var, attitude_sigma_rad=sigma)


def in_flight(q0_nb: Array, start_sample: int = 0, attitude_sigma_rad: Array | None = None) -> Alignment:
    """Start in flight from a known attitude: the bias must come from the array.  Its σ (NED,
    rad): as given, else GIVEN_ATTITUDE_SIGMA_RAD (an attitude that comes with the data)."""
    sigma = given_attitude_sigma() if attitude_sigma_rad is None else np.asarray(attitude_sigma_rad, dtype=float)
    return Alignment(np.asarray(q0_nb, dtype=float), start_sample, None, 0.0, attitude_sigma_rad=sigma)


def is_still(gyro: GyroNoise, sample_rate_hz: float, gyro_rad_s: Array, specific_force_b_m_s2: Array,
             *, force_measured: bool) -> bool:
    """Was the vehicle at rest over these samples?

    The gyro spread must be near its white noise, the mean gyro within the bias prior, |f| ≈ g,
    and (when `force_measured`, i.e. the flight controller's accelerometer rather than the
    array's estimate) the specific force steady.  Non-finite input is never still.
    """
    g = np.asarray(gyro_rad_s, dtype=float)
    f_b = np.asarray(specific_force_b_m_s2, dtype=float).reshape(-1, 3)
    if g.shape[0] == 0 or f_b.shape[0] == 0 or not (np.all(np.isfinite(g)) and np.all(np.isfinite(f_b))):
        return False
    sigma = gyro.density_rad_s_rthz * np.sqrt(sample_rate_hz)
    if np.any(np.std(g, axis=0) > 3 * sigma + REST_RATE_ALLOWANCE_RAD_S):
        return False
    bias_bound = 4 * np.hypot(gyro.bias_sigma_rad_s, gyro.markov_sigma_rad_s) + 3 * sigma / np.sqrt(len(g))
    if np.any(np.abs(np.mean(g, axis=0)) > bias_bound):
        return False
    f_mean = np.mean(f_b, axis=0)
    if abs(float(np.linalg.norm(f_mean)) - STANDARD_GRAVITY_M_S2) > REST_ACCEL_TOLERANCE_M_S2:
        return False
    return not (force_measured and f_b.shape[0] > 1 and np.any(np.std(f_b, axis=0) > REST_ACCEL_SPREAD_M_S2))


def propagate_rates(q_nb: Array, omega_rad_s: Array, bias_rad_s: Array, dt_s: float, window: int,
                    earth_rate_n_rad_s: Array | None = None, rate_matrix: Array | None = None) -> Array:
    """Carry q over the rates M (ω_g − bias) (M = `rate_matrix`, I when None), one rotation vector
    per `window` samples (and the NED frame's turn under the Earth's rotation taken out, when
    Ω_ie^n is given)."""
    q = np.asarray(q_nb, dtype=float)
    g = np.asarray(omega_rad_s, dtype=float).reshape(-1, 3)
    n_win = g.shape[0] // window
    if n_win:
        inc = att.window_increments(g[:n_win * window], dt_s, window)
        phi = att.all_window_rotations(inc, np.broadcast_to(bias_rad_s, (n_win, 3)), dt_s)
        if rate_matrix is not None:
            phi = phi @ np.asarray(rate_matrix, dtype=float).T
        for i in range(n_win):
            q = att.propagate(q, phi[i])
    rest = g[n_win * window:]
    if rest.shape[0]:
        inc = att.window_increments(rest, dt_s, rest.shape[0])
        phi_rest = att.window_rotation(inc, 0, bias_rad_s, dt_s)
        if rate_matrix is not None:
            phi_rest = np.asarray(rate_matrix, dtype=float) @ phi_rest
        q = att.propagate(q, phi_rest)
    return remove_earth_turn(q, earth_rate_n_rad_s, g.shape[0] * dt_s)


def in_flight_from_attitude(t_us: NDArray[np.int64], gyro_rad_s: Array, attitude_t_us: int, attitude_q_nb: Array,
                            bias_rad_s: Array, interval_us: float) -> tuple[int, Array]:
    """Start in flight at the sample nearest after the flight controller's attitude stamp.

    Returns (first sample, q0 at the start of that sample's interval: its time − dt/2), the
    attitude carried over the short lead on the gyro minus `bias_rad_s`.
    """
    first = min(int(np.searchsorted(t_us, attitude_t_us, side="left")), t_us.shape[0] - 1)
    lead_s = (float(t_us[first]) - interval_us / 2 - attitude_t_us) * 1e-6
    q0 = att.propagate(np.asarray(attitude_q_nb, dtype=float), (gyro_rad_s[first] - bias_rad_s) * lead_s)
    return first, q0
