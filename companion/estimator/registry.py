"""Method → estimator class: the one place a new method is registered.

Each class is imported when its method is first asked for: a service or replay running ``ekf``
does not pay for importing the others (the ``paper`` filter's module is ~4 ms of start-up)."""

from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from companion.estimator.base import Estimator, FilterSettings
from companion.estimator.geometry import ArrayModel
from companion.estimator.methods import Method

if TYPE_CHECKING:
    from companion.estimator.ekf import EkfEstimator
    from companion.estimator.gyro_only import GyroOnlyEstimator
    from companion.estimator.paper import PaperEstimator

    EstimatorClass = type[EkfEstimator] | type[PaperEstimator] | type[GyroOnlyEstimator]

# Method → (module, class) of its estimator; each class's own `method` must be its key (a test).
_ESTIMATORS: dict[Method, tuple[str, str]] = {
    Method.EKF: ("companion.estimator.ekf", "EkfEstimator"),
    Method.PAPER: ("companion.estimator.paper", "PaperEstimator"),
    Method.OFF: ("companion.estimator.gyro_only", "GyroOnlyEstimator"),
}


def estimator_class(method: Method) -> EstimatorClass:
    """The estimator class of `method`, imported on first use."""
    module, name = _ESTIMATORS[method]
    cls: EstimatorClass = getattr(import_module(module), name)
    return cls


def make_estimator(settings: FilterSettings, model: ArrayModel, q0_nb: NDArray[np.float64]) -> Estimator:
    """A new estimator of `settings.method` for the layout `model`, starting at attitude q0_nb."""
    estimator: Estimator = estimator_class(settings.method)(settings, model, q0_nb)
    return estimator


def estimates_bias(method: Method) -> bool:
    """Whether `method` estimates a gyro bias at all (False for the raw gyro)."""
    return estimator_class(method).estimates_bias
