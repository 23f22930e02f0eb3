"""The windowing driver runs any object with the Estimator protocol, and never asks which."""

from __future__ import annotations

import json
from typing import ClassVar

import numpy as np
from numpy.typing import NDArray

from companion.estimator.base import Estimator, IntArray, Windows
from companion.estimator.driver import WindowDriver
from companion.estimator.methods import Method
from tests.conftest import ROOT

Array = NDArray[np.float64]


class MeanGyroEstimator:
    """Test-only: its 'bias' is the running mean of the gyro; it records what the driver hands it."""

    method: ClassVar[Method] = Method.OFF
    estimates_bias: ClassVar[bool] = True
    rows = 2
    attitude_cov = None
    clamped_total = 0
    rejected_total = 0

    def __init__(self, needs_omega_dot: bool, samples_per_window: int) -> None:
        self.needs_omega_dot = needs_omega_dot
        self.M = samples_per_window
        self.q_nb = np.array([1.0, 0.0, 0.0, 0.0])
        self.calls: list[tuple[Array, Array, Array | None, IntArray]] = []
        self._sum = np.zeros(3)
        self._n = 0
        self.last_nis = float("nan")

    @property
    def gyro_bias_rad_s(self) -> Array:
        return self._sum / max(self._n, 1)

    gyro_bias_cov = np.eye(3)
    gyro_rate_matrix = np.eye(3)
    gyro_errors = None
    array_errors = None
    accel_bias_m_s2 = np.zeros(2)

    def filter_windows(self, gyro_rad_s: Array, accel_m_s2: Array, omega_dot_rad_s2: Array | None,
                       ends: IntArray) -> Windows:
        self.calls.append((gyro_rad_s.copy(), accel_m_s2.copy(), None if omega_dot_rad_s2 is None
                           else omega_dot_rad_s2.copy(), ends.copy()))
        nw = ends.shape[0]
        means = gyro_rad_s.reshape(nw, self.M, 3).mean(axis=1)
        self._sum += gyro_rad_s.sum(axis=0)
        self._n += gyro_rad_s.shape[0]
        zeros = np.zeros((nw, 3))
        return Windows(ends, np.tile(self.q_nb, (nw, 1)), means, zeros, np.zeros((nw, 2)), np.full(nw, np.nan),
                       np.ones(nw, dtype=bool), np.zeros((nw, 3, 3)), gyro_rad_s[self.M - 1::self.M] - means,
                       np.broadcast_to(np.eye(3), (nw, 3, 3)).copy(), 0)

    def seed_gyro_bias(self, mean_gyro_rad_s: Array, mean_var: float) -> None:
        pass

    def coast(self, duration_s: float, q_nb: Array, gyro_integral_rad: Array) -> None:
        pass

    def seed_accel_bias(self, mean_rows_m_s2: Array, mean_var: float, force_b_m_s2: Array) -> None:
        pass

    def export_state(self) -> dict[str, Array]:
        return {}

    def import_state(self, state: dict[str, Array], fresh_attitude: bool = False) -> None:
        raise ValueError("nothing to import")


def _typed(e: MeanGyroEstimator) -> Estimator:
    return e  # mypy checks that the test estimator satisfies the protocol


def test_driver_hands_complete_windows_in_order_whatever_the_chunking() -> None:
    M, n = 4, 37
    est = MeanGyroEstimator(needs_omega_dot=False, samples_per_window=M)
    drv = WindowDriver(_typed(est), samples_per_window=M, derivative_half_samples=3, dt_s=0.001)
    gyro = np.arange(n * 3, dtype=float).reshape(n, 3)
    accel = np.arange(n * 2, dtype=float).reshape(n, 2)
    out = [drv.push(gyro[i:i + 5], accel[i:i + 5]) for i in range(0, n, 5)]
    ends = np.concatenate([w.end_sample for w in out])
    np.testing.assert_array_equal(ends, M * np.arange(1, n // M + 1))
    seen_g = np.concatenate([c[0] for c in est.calls])
    seen_a = np.concatenate([c[1] for c in est.calls])
    np.testing.assert_array_equal(seen_g, gyro[:n // M * M])  # each sample exactly once, in order
    np.testing.assert_array_equal(seen_a, accel[:n // M * M])
    assert all(c[2] is None for c in est.calls)
    means = np.concatenate([w.gyro_bias_rad_s for w in out])
    np.testing.assert_allclose(means[0], gyro[:M].mean(axis=0))
    # Pending samples are the unfiltered tail; the head attitude integrates them with the bias.
    assert drv.pending_gyro().shape[0] == n - n // M * M


def test_driver_lags_and_supplies_a_centred_slope_when_asked() -> None:
    M, K, n, dt = 5, 3, 40, 0.01
    est = MeanGyroEstimator(needs_omega_dot=True, samples_per_window=M)
    drv = WindowDriver(_typed(est), samples_per_window=M, derivative_half_samples=K, dt_s=dt)
    t = np.arange(n) * dt
    gyro = np.column_stack((2.0 * t, -t, 0.5 * t))  # constant ω̇ = (2, −1, 0.5)
    drv.push(gyro, np.zeros((n, 2)))
    # The driver holds K samples back so every slope is centred.
    filtered = sum(c[0].shape[0] for c in est.calls)
    assert filtered == (n - K) // M * M
    wdot = np.concatenate([c[2] for c in est.calls if c[2] is not None])
    # Away from the padded start the centred slope of a ramp is exact.
    np.testing.assert_allclose(wdot[K:], np.tile([2.0, -1.0, 0.5], (wdot.shape[0] - K, 1)), atol=1e-9)


def test_method_list_is_the_enum() -> None:
    """Config choices, CLI choices, wire codes and the parameter table all derive from Method."""
    from companion.cli import build_parser
    from companion.service.params import PARAMS

    assert [m.code for m in Method] == [0, 1, 2]
    assert Method.from_code(1) is Method.PAPER and Method.parse("off") is Method.OFF
    method_param = next(p for p in PARAMS if p.name == "CMP_METHOD")
    assert method_param.hi == len(Method) - 1
    replay = build_parser()._subparsers._group_actions[0].choices["replay"]  # type: ignore[union-attr]
    choices = next(a.choices for a in replay._actions if a.dest == "method")
    assert tuple(choices) == tuple(m.value for m in Method)
    assert json.dumps({"m": Method.EKF}) == '{"m": "ekf"}'


def test_no_module_outside_the_estimator_branches_on_a_method_name() -> None:
    """`== "off"`, `== "paper"` … belong to companion/estimator/ only."""
    offenders = []
    for path in (ROOT / "companion").rglob("*.py"):
        rel = path.relative_to(ROOT / "companion").as_posix()
        if rel.startswith(("estimator/", "mavlink/dialect/")):
            continue
        text = path.read_text(encoding="utf-8")
        for name in ("ekf", "paper", "off"):
            for op in ("==", "!="):
                if f'{op} "{name}"' in text or f"{op} '{name}'" in text:
                    offenders.append(f"{rel}: {op} {name!r}")
    assert not offenders


def test_registry_gives_every_method_its_own_estimator() -> None:
    """The registry names each method's class by module and name (imported on first use): every
    method has one, and the class says it is that method's."""
    from companion.estimator import registry

    for method in Method:
        cls = registry.estimator_class(method)
        assert cls.method is method
        assert registry.estimates_bias(method) is cls.estimates_bias
        assert isinstance(cls.estimates_bias, bool)
    assert registry.estimates_bias(Method.EKF) and not registry.estimates_bias(Method.OFF)
