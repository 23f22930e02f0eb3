"""The `off` method: the raw gyro integrated, no compensation (the reference every method beats)."""

from __future__ import annotations

from typing import ClassVar

import numpy as np
from numpy.typing import NDArray

from companion.estimator import attitude as att
from companion.estimator.base import FilterSettings, IntArray, Windows, WithoutErrorStates, identity_matrices
from companion.estimator.geometry import ArrayModel
from companion.estimator.methods import Method

Array = NDArray[np.float64]


class GyroOnlyEstimator(WithoutErrorStates):
    """Integrates the raw gyro; its bias is zero with zero covariance (it estimates nothing)."""

    method: ClassVar[Method] = Method.OFF
    estimates_bias: ClassVar[bool] = False
    needs_omega_dot: ClassVar[bool] = False

    def __init__(self, settings: FilterSettings, model: ArrayModel, q0_nb: Array) -> None:
        self.settings = settings
        self._rows = model.rows
        self._q_nb = np.asarray(q0_nb, dtype=float)

    @property
    def rows(self) -> int:
        return self._rows

    @property
    def q_nb(self) -> Array:
        return self._q_nb

    @property
    def gyro_bias_rad_s(self) -> Array:
        return np.zeros(3)

    @property
    def gyro_bias_cov(self) -> Array:
        return np.zeros((3, 3))

    @property
    def accel_bias_m_s2(self) -> Array:
        return np.zeros(self._rows)

    @property
    def last_nis(self) -> float:
        return float("nan")

    @property
    def rejected_total(self) -> int:
        return 0

    @property
    def clamped_total(self) -> int:
        return 0

    def set_latitude(self, latitude_deg: float | None) -> None:
        """The raw gyro is integrated as it is: Earth rate stays in, like every other error."""

    def seed_gyro_bias(self, mean_gyro_rad_s: Array, mean_var: float) -> None:
        """Nothing to seed: the raw gyro is published as it is."""

    def seed_accel_bias(self, mean_rows_m_s2: Array, mean_var: float, force_b_m_s2: Array) -> None:
        """No accelerometer states."""

    def coast(self, duration_s: float, q_nb: Array, gyro_integral_rad: Array) -> None:
        """Nothing to carry: the raw gyro has no covariance."""

    def export_state(self) -> dict[str, Array]:
        return {}

    def import_state(self, state: dict[str, Array], fresh_attitude: bool = False) -> None:
        raise ValueError("the raw-gyro method has no state to resume")

    def filter_windows(self, gyro_rad_s: Array, accel_m_s2: Array, omega_dot_rad_s2: Array | None,
                       ends: IntArray) -> Windows:
        M = self.settings.samples_per_window
        nw = gyro_rad_s.shape[0] // M
        inc = att.window_increments(gyro_rad_s, self.settings.dt_s, M)
        q_out = att.chain(self._q_nb, att.all_window_rotations(inc, np.zeros((nw, 3)), self.settings.dt_s))
        self._q_nb = q_out[-1]
        zeros3 = np.zeros((nw, 3))
        return Windows(ends, q_out, zeros3, zeros3.copy(), np.zeros((nw, self._rows)), np.full(nw, np.nan),
                       np.ones(nw, dtype=bool), np.zeros((nw, 3, 3)), gyro_rad_s[M - 1::M].copy(),
                       identity_matrices(nw), 0)
