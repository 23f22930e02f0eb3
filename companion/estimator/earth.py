"""Earth rate in the strapdown: the gyro and the array measure inertial rate, q_nb is relative to NED.

    ω_nb^b = ω_ib^b − C_bn Ω_ie^n,    Ω_ie^n = Ω_E (cos φ, 0, −sin φ)   (NED, latitude φ)

(the transport rate v/R, 2e-6 rad/s at 15 m/s, is left out).  With Ω_ie^n constant, the attitude
equation Ċ_nb = C_nb [ω_ib×] − [Ω_ie^n×] C_nb has the exact solution

    C_nb(t + T) = exp(−[Ω_ie^n×] T) · C_nb(t) · exp([φ×])

with φ the body rotation vector of the inertial rates over T: subtracting C_bn Ω_ie^n from the body
rate at every sample is the same as turning q_nb by −Ω_ie^n T about NED once per window, whatever
the body did within it.  This is what the filters do (one quaternion product per window), so the
batched filter keeps its speed.  The latitude only moves Ω_ie^n by Ω_E·Δφ (1.3e-7 rad/s per 0.1
deg), so holding it constant between updates costs nothing measurable.

The gyro-bias state needs no change: the array measures inertial rate too, so ω_g − ε is compared
with ω_ib.  The attitude-error dynamics gain −Ω_ie^n × δθ, 7e-5 rad/s times an error of a few mrad,
far below the gyro noise in Q; the filters leave it out.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from companion import EARTH_RATE_RAD_S
from companion.estimator import quaternion as quat

Array = NDArray[np.float64]


def earth_rate_n(latitude_deg: float | None) -> Array | None:
    """Ω_ie^n (3,) rad/s in NED at `latitude_deg`, or None when the latitude is not known."""
    if latitude_deg is None:
        return None
    lat = float(latitude_deg)
    if not (math.isfinite(lat) and abs(lat) <= 90.0):
        raise ValueError(f"latitude_deg: must be within [-90, 90], got {latitude_deg!r}")
    phi = math.radians(lat)
    return np.array([EARTH_RATE_RAD_S * math.cos(phi), 0.0, -EARTH_RATE_RAD_S * math.sin(phi)])


def earth_rate_b(q_nb: Array, omega_ie_n: Array) -> Array:
    """C_bn Ω_ie^n (3,): the Earth rate in body axes at attitude q_nb (what a still gyro reads)."""
    return np.asarray(quat.to_dcm(q_nb).T @ np.asarray(omega_ie_n, dtype=float), dtype=float)


def nav_turn(omega_ie_n: Array, duration_s: float) -> tuple[float, float, float]:
    """The NED rotation vector −Ω_ie^n T that q_nb takes over `duration_s` (quat.correct_tuple's)."""
    return (-float(omega_ie_n[0]) * duration_s, -float(omega_ie_n[1]) * duration_s,
            -float(omega_ie_n[2]) * duration_s)


def remove_earth_turn(q_nb: Array, omega_ie_n: Array | None, duration_s: float) -> Array:
    """q_nb carried on inertial rates for `duration_s`, turned back by the Earth's rotation."""
    if omega_ie_n is None:
        return np.asarray(q_nb, dtype=float)
    q = (float(q_nb[0]), float(q_nb[1]), float(q_nb[2]), float(q_nb[3]))
    return np.asarray(quat.correct_tuple(q, *nav_turn(omega_ie_n, duration_s)), dtype=float)
