"""What every estimator provides, and the records that flow in and out of one.

The windowing driver (``companion.estimator.driver``) buffers samples, forms the centred ω̇ and
hands complete windows to an ``Estimator``; it never asks which method it is running.  An
estimator owns its state (x, P and the attitude at the end of its last window) and reports the
gyro bias, its covariance and the attitude covariance in the same units whatever its model.
"""

from __future__ import annotations

from typing import ClassVar, NamedTuple, Protocol

import numpy as np
from numpy.typing import NDArray

from companion.estimator.leak_check import LeakCheck
from companion.estimator.methods import Method
from companion.records import record

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]


@record
class GyroNoise:
    """The flight controller's gyro as the filter models it (SI)."""

    density_rad_s_rthz: float  # white noise (angle random walk)
    bias_sigma_rad_s: float  # turn-on (random constant) bias, 1σ
    markov_sigma_rad_s: float  # first-order Gauss–Markov drift, stationary σ
    markov_tau_s: float
    # Priors (1σ) of the gyro error states E (ω = (I − E) ω_g − ε): per-axis scale errors on the
    # diagonal, cross-axis terms (rad) off it.  Both 0: the filter carries no E states.
    scale_factor_sigma: float = 0.0
    misalignment_sigma_rad: float = 0.0


@record
class AccelNoise:
    """Each accelerometer channel as the filter models it (SI)."""

    density_m_s2_rthz: float
    bias_sigma_m_s2: float
    markov_sigma_m_s2: float
    markov_tau_s: float
    # Priors (1σ) of the self-calibration states: each channel's scale error and axis tilt (rad).
    scale_factor_sigma: float = 0.0
    misalignment_sigma_rad: float = 0.0


@record
class FilterSettings:
    """Numbers the estimators need, already in SI (built from the config by companion.ingest.build)."""

    method: Method
    sample_rate_hz: float
    samples_per_window: int
    derivative_half_samples: int
    gyro: GyroNoise
    accel: AccelNoise
    nis_gate_probability: float
    paper_nominal_rate_rad_s: float
    # Where the vehicle is (deg, + north): the strapdown removes Earth rate there.  None: not
    # known, the navigation frame is taken as inertial (an error of up to 7.3e-5 rad/s).
    latitude_deg: float | None = None
    # `ekf`: estimate the array's residual calibration in flight (docs/design.md §4.14).
    self_calibration: bool = False

    @property
    def dt_s(self) -> float:
        return 1.0 / self.sample_rate_hz


class Windows(NamedTuple):
    """Outputs of the windows completed by one push, (W, …) each."""

    end_sample: IntArray  # (W,) index (from the first sample) one past the window's last sample
    q_nb: Array  # (W, 4) attitude at the window's end
    gyro_bias_rad_s: Array  # (W, 3) total gyro bias, body FRD
    gyro_bias_std_rad_s: Array  # (W, 3)
    accel_bias_m_s2: Array  # (W, k) accelerometer bias per force-free row (NaN where not estimated)
    nis: Array  # (W,) NIS per degree of freedom (NaN without a measurement)
    accepted: Array  # (W,) bool: passed the NIS gate
    bias_cov: Array  # (W, 3, 3) covariance of the total gyro bias
    rate_end_rad_s: Array  # (W, 3) corrected rate at the window's last sample (the rate output)
    rate_matrix: Array  # (W, 3, 3) M of the window's rate correction ω = M (ω_g − bias) (I without E)
    clamped: int  # negative radicands clamped to 0 in these windows (paper only; 0 otherwise)


def empty_windows(k: int) -> Windows:
    return Windows(np.empty(0, dtype=np.int64), np.empty((0, 4)), np.empty((0, 3)), np.empty((0, 3)),
                   np.empty((0, k)), np.empty(0), np.empty(0, dtype=bool), np.empty((0, 3, 3)),
                   np.empty((0, 3)), np.empty((0, 3, 3)), 0)


def identity_matrices(n: int) -> Array:
    """(n, 3, 3) identities: the rate matrix of a method without gyro error states."""
    return np.broadcast_to(np.eye(3), (n, 3, 3)).copy()


def concat_windows(parts: list[Windows], k: int) -> Windows:
    """One Windows from consecutive pushes (k: accelerometer rows, for the empty case)."""
    if not parts:
        return empty_windows(k)
    if len(parts) == 1:
        return parts[0]
    arrays = [np.concatenate([getattr(p, f) for p in parts]) for f in Windows._fields[:-1]]
    return Windows._make([*arrays, sum(p.clamped for p in parts)])


class GyroErrors(NamedTuple):
    """The gyro's estimated scale and cross-axis errors: ω_g = (I + K) ω + bias."""

    matrix: Array  # (3, 3) K: scale errors on the diagonal, cross-axis terms (rad) off it
    std: Array  # (3, 3) 1σ of each entry


class ArrayErrors(NamedTuple):
    """Each channel's estimated error row D_i = δs_i n_i + δn_i (self-calibration, §4.14)."""

    rows: Array  # (m, 3) D
    cov: Array  # (3m, 3m) its covariance, row-major


class Estimator(Protocol):
    """One method's filter over complete windows of samples on the filter grid."""

    method: ClassVar[Method]
    # Whether the method estimates anything (False for the raw gyro): a state to save, resume or
    # seed exists only when it does.
    estimates_bias: ClassVar[bool]

    @property
    def rows(self) -> int:
        """Number of accelerometer-bias terms reported (columns of Windows.accel_bias_m_s2)."""

    @property
    def needs_omega_dot(self) -> bool:
        """True when the layout lets ω̇ into the measurement (the driver then supplies it)."""

    @property
    def q_nb(self) -> Array:
        """Attitude at the end of the last filtered window."""

    @property
    def gyro_bias_rad_s(self) -> Array:
        """(3,) total gyro bias, body FRD."""

    @property
    def gyro_bias_cov(self) -> Array:
        """(3, 3) its covariance."""

    @property
    def gyro_errors(self) -> GyroErrors | None:
        """The gyro's scale and cross-axis errors, when the method estimates them."""

    @property
    def array_errors(self) -> ArrayErrors | None:
        """The array's in-flight calibration, when the method estimates it."""

    @property
    def gyro_rate_matrix(self) -> Array:
        """(3, 3) M of the rate correction ω = M (ω_g − bias): I − E with gyro error states, else I."""

    @property
    def accel_bias_m_s2(self) -> Array:
        """(rows,) accelerometer bias per force-free row (NaN where the model has none)."""

    @property
    def attitude_cov(self) -> Array | None:
        """(3, 3) rad²: covariance of the attitude error as a small rotation in NED, or None."""

    @property
    def last_nis(self) -> float:
        """NIS per degree of freedom of the last window (NaN before the first or without one)."""

    @property
    def rejected_total(self) -> int:
        """Windows rejected by the NIS gate so far."""

    @property
    def clamped_total(self) -> int:
        """Negative radicands clamped so far (the paper method; 0 for the others)."""

    def filter_windows(self, gyro_rad_s: Array, accel_m_s2: Array, omega_dot_rad_s2: Array | None,
                       ends: IntArray) -> Windows:
        """Filter W complete windows: gyro (W·M, 3), accel (W·M, m), ω̇ (W·M, 3) or None, ends (W,)."""

    @property
    def calibration_check(self) -> LeakCheck | None:
        """The test of the innovations against the specific force (is the array as configured?,
        companion.estimator.leak_check), or None for a method without one."""

    def set_latitude(self, latitude_deg: float | None) -> None:
        """Remove Earth rate at this latitude from now on (None: treat NED as inertial)."""

    def set_attitude_sigma(self, sigma_n_rad: Array) -> None:
        """The start attitude's 1σ (3,) as a small NED rotation (north, east, down), independent of
        everything else (startup.Alignment.attitude_sigma_rad); no-op without an attitude state."""

    def seed_gyro_bias(self, mean_gyro_rad_s: Array, mean_var: float) -> None:
        """Alignment at rest: the gyro bias is the mean gyro, known to `mean_var` per axis."""

    def seed_accel_bias(self, mean_rows_m_s2: Array, mean_var: float, force_b_m_s2: Array) -> None:
        """Alignment at rest: the accelerometer bias rows are the mean force-free rows (ω = 0),
        known to `mean_var` per row; `force_b_m_s2` the specific force there."""

    def coast(self, duration_s: float, q_nb: Array, gyro_integral_rad: Array) -> None:
        """Carry the covariance over a gap the attitude was bridged on the gyro alone (no array
        data): the prediction step over `duration_s` at attitude q_nb, ∫ω_g dt over the gap given."""

    def export_state(self) -> dict[str, Array]:
        """Arrays that resume the estimate after a restart ({} when there is nothing to keep)."""

    def import_state(self, state: dict[str, Array], fresh_attitude: bool = False) -> None:
        """Resume an exported estimate; ValueError when it does not fit this estimator.

        `fresh_attitude`: the estimate comes from another run (a state file), whose attitude error
        and its cross-covariance do not apply to this start's attitude: those start afresh."""


class WithoutErrorStates:
    """What a method with none of the ekf's error states (gyro scale and cross-axis, array
    calibration, attitude error) reports for them: `paper` and `off` inherit these."""

    @property
    def gyro_rate_matrix(self) -> Array:
        return np.eye(3)

    @property
    def gyro_errors(self) -> None:
        return None

    @property
    def array_errors(self) -> None:
        return None

    @property
    def attitude_cov(self) -> None:
        return None

    @property
    def calibration_check(self) -> None:
        return None  # no calibration check

    def set_attitude_sigma(self, sigma_n_rad: Array) -> None:
        """No attitude covariance: ODOMETRY bounds it (service.odometry), from the start's σ too."""
