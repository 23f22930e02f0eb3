"""Escalation to FAILED on sustained rejection or covariance growth; method off reflected in health."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from companion.ingest.state_file import SavedState
from companion.service.health import (
    Escalation,
    Health,
    HealthInputs,
    HealthMonitor,
    Phase,
    RejectionWindow,
    inflate_covariance,
    inflate_state,
)

T = 0.5


def _inp(now: float, windows: int = 0, rejected: int = 0, in_a_row: int = 0, std: float = 1e-4,
         method: str = "ekf") -> HealthInputs:
    return HealthInputs(now, 0.01, 0.01, 0.01, Phase.RUNNING, True, in_a_row, 0, windows_total=windows,
                        rejected_total=rejected, gyro_bias_std_rad_s=std, method=method)


def _running(escalation: Escalation | None = None) -> HealthMonitor:
    m = HealthMonitor(T, max_rejections=25, recover_s=1.0, escalation=escalation)
    m.state = Health.RUNNING
    return m


def test_alternating_rejections_escalate_to_failed() -> None:
    """Every other window rejected: never 25 in a row (the old rule never fired), yet 50 %."""
    m = _running(Escalation(window_count=100, max_reject_fraction=0.5))
    transitions = []
    for k in range(0, 300):  # one tick per window: accepted, rejected, accepted, ...
        tr = m.update(_inp(k * 0.05, windows=k, rejected=k // 2, in_a_row=k % 2))
        if tr is not None:
            transitions.append(tr)
    assert transitions and transitions[0].new is Health.FAILED
    assert transitions[0].reacquire and "NIS rejected 50% of 100 windows" in transitions[0].reason


def test_rejecting_every_window_fails_not_only_degrades() -> None:
    m = _running()
    states = []
    for k in range(0, 200, 4):  # ticks of 4 windows, all rejected
        tr = m.update(_inp(k * 0.05, windows=k, rejected=k, in_a_row=k))
        if tr is not None:
            states.append(tr.new)
    assert states[:2] == [Health.DEGRADED, Health.FAILED]  # (then re-aligning: the fake phase)


def test_occasional_rejections_do_not_escalate() -> None:
    m = _running()
    for k in range(0, 1000):
        assert m.update(_inp(k * 0.05, windows=k, rejected=k // 10)) is None  # 10 %
    assert m.state is Health.RUNNING


def test_covariance_growth_escalates() -> None:
    m = _running(Escalation(max_bias_std_rad_s=0.01))
    assert m.update(_inp(0.0, std=0.005)) is None
    tr = m.update(_inp(0.1, std=0.02))
    assert tr is not None and tr.new is Health.FAILED and tr.reacquire and "estimate lost" in tr.reason


def test_for_config_limits_bias_sigma_to_twice_the_prior(default_cfg) -> None:  # type: ignore[no-untyped-def]
    g = default_cfg.sensors.gyro
    e = Escalation.for_config(default_cfg)
    assert e.max_bias_std_rad_s == pytest.approx(2 * math.hypot(g.bias_sigma_rad_s, g.markov_sigma_rad_s))


def test_stale_input_failure_is_not_a_reacquire() -> None:
    m = _running()
    tr = m.update(HealthInputs(0.0, 6.0, 0.01, 6.0, Phase.RUNNING, True, 0, 0))
    assert tr is not None and tr.new is Health.FAILED and not tr.reacquire


def test_method_off_keeps_the_service_degraded() -> None:
    m = _running()
    tr = m.update(_inp(0.0, method="off"))
    assert tr is not None and tr.new is Health.DEGRADED and tr.reason == "method off: raw gyro"
    assert m.update(_inp(5.0, method="off")) is None and m.state is Health.DEGRADED
    assert m.update(_inp(5.5, method="ekf")) is None  # recover_s after the last bad tick
    tr = m.update(_inp(6.1, method="ekf"))
    assert tr is not None and tr.new is Health.RUNNING
    assert m.update(_inp(7.0, method="paper")) is None  # an estimator: still RUNNING


@given(st.lists(st.booleans(), min_size=1, max_size=400), st.integers(1, 50), st.integers(1, 7))
def test_rejection_window_matches_the_last_windows(outcomes: list[bool], size: int, chunk: int) -> None:
    """Fed in ticks of `chunk` windows, the fraction is that of the newest ≥ size windows."""
    chunk = min(chunk, size)  # a tick of more than `size` windows is scaled (next test)
    w = RejectionWindow(size)
    w.update(0, 0)
    n = r = 0
    for i in range(0, len(outcomes), chunk):
        part = outcomes[i:i + chunk]
        n += len(part)
        r += sum(part)
        w.update(n, r)
    if n < size:
        assert w.fraction == 0.0
        return
    assert size <= w.windows < size + chunk
    assert w.fraction == pytest.approx(sum(outcomes[n - w.windows:]) / w.windows)


def test_rejection_window_one_big_tick_keeps_its_proportion() -> None:
    w = RejectionWindow(10)
    w.update(0, 0)
    w.update(40, 20)
    assert (w.windows, w.fraction) == (10, 0.5)


def test_inflate_state_widens_uncertainty_only() -> None:
    P = np.array([[4.0, 1.0], [1.0000001, 9.0]])
    out = inflate_covariance(P, 100.0)
    assert np.allclose(out, out.T) and out[0, 0] == pytest.approx(400.0)
    saved = SavedState("ekf", np.array([1.0, 2.0]), P, np.array([0.01, 0.0, 0.0]), np.full(3, 1e-4),
                       np.zeros(2), 0.0)
    inflated = inflate_state(saved, 100.0)
    assert np.array_equal(inflated.x, saved.x) and np.array_equal(inflated.gyro_bias_rad_s, saved.gyro_bias_rad_s)
    assert inflated.gyro_bias_std_rad_s == pytest.approx(np.full(3, 1e-3))
    with pytest.raises(ValueError):
        inflate_covariance(P, 0.5)
