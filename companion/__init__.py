"""companion: gyro drift compensation from six external accelerometers, as a MAVLink companion.

Conventions (stated once here; every module follows them):

* Body frame FRD: x forward, y right, z down.  Navigation frame NED: x north, y east, z down.
* Quaternions are Hamilton products, scalar first ``(w, x, y, z)``.  ``q_nb`` rotates a body
  vector into NED: ``v_n = q_nb ⊗ v_b ⊗ q_nb*`` (the order of MAVLink ATTITUDE_QUATERNION q1..q4).
* SI units inside the program: rad, rad/s, m/s², s, m.  Conversion to mG, mrad/s, ms or µs happens
  only at the MAVLink boundary (``companion.mavlink.messages``).
* Names carry frame and unit where they matter: ``omega_b_rad_s``, ``position_b_m``, ``q_nb``,
  ``t_us``.
* Noise is given as densities (rad/s/√Hz, m/s²/√Hz); the per-sample standard deviation at sample
  rate ``fs`` is ``density * sqrt(fs)``.
* Specific force ``f`` is what an accelerometer measures: ``f = a - g`` (at rest in NED,
  ``f_n = (0, 0, -9.81)``).
* Gyro and array measure inertial rate ω_ib; q_nb is relative to NED.  The estimator removes the
  Earth rate C_bn Ω_ie^n when the latitude is known (``navigation.latitude_deg`` or a GPS fix;
  ``companion.estimator.earth``) and otherwise treats NED as inertial.  The simulator includes it
  with a scenario's `latitude_deg`.
* The gyro reads ω_g = (I + K) ω + b + noise (K: per-axis scale errors on the diagonal, cross-axis
  terms off it); "the gyro bias" is always b, in the gyro's own frame (what it reads at rest).  An
  accelerometer channel i reads (n_i + D_i)·a_i with n_i its configured unit axis and D_i its
  error row (scale error along n_i plus axis tilt).
"""

import os as _os

__version__ = "0.1.0"

# numpy's OpenBLAS starts a thread per core for the filter's batched moment sums and keeps them
# spinning between calls: on these small products that buys no wall time and takes a second
# core (`companion replay` of the misaligned layout, 300 s: the same 1.8 s wall, 3.4 s of CPU
# against 1.7 s; on a busy 2-core machine the spinning threads made it slower, 4.6–6.3 s against
# 3.0–3.4 s for 600 s of the seed layout).  One thread unless the environment chooses; this must
# run before numpy is first imported, hence here.
if not any(_os.environ.get(name) for name in ("OPENBLAS_NUM_THREADS", "GOTO_NUM_THREADS", "OMP_NUM_THREADS")):
    _os.environ["OPENBLAS_NUM_THREADS"] = "1"

# Standard gravity (m/s²): |g_n|, and the mG of RAW_IMU/SCALED_IMU.
STANDARD_GRAVITY_M_S2 = 9.80665
# The Earth's sidereal rotation rate Ω_E (rad/s, WGS-84).
EARTH_RATE_RAD_S = 7.292115e-5
