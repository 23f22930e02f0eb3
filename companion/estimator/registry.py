"""Method → estimator class: the one place a new method is registered."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from companion.estimator.base import Estimator, FilterSettings
from companion.estimator.ekf import EkfEstimator
from companion.estimator.geometry import ArrayModel
from companion.estimator.gyro_only import GyroOnlyEstimator
from companion.estimator.methods import Method
from companion.estimator.paper import PaperEstimator

_ESTIMATORS: dict[Method, type[EkfEstimator] | type[PaperEstimator] | type[GyroOnlyEstimator]] = {
    cls.method: cls for cls in (EkfEstimator, PaperEstimator, GyroOnlyEstimator)
}


def make_estimator(settings: FilterSettings, model: ArrayModel, q0_nb: NDArray[np.float64]) -> Estimator:
    """A new estimator of `settings.method` for the layout `model`, starting at attitude q0_nb."""
    estimator: Estimator = _ESTIMATORS[settings.method](settings, model, q0_nb)
    return estimator


def estimates_bias(method: Method) -> bool:
    """Whether `method` estimates a gyro bias at all (False for the raw gyro)."""
    return _ESTIMATORS[method].estimates_bias
