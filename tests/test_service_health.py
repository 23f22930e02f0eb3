"""The health state machine: every documented transition, and the ones that must not happen."""

from __future__ import annotations

import math

import pytest

from companion.mavlink.dialect import companion as dialect
from companion.mavlink.messages import HEALTH_TO_MAV_STATE
from companion.service.health import Health, HealthInputs, HealthMonitor, Phase

T = 0.5  # stale timeout, s


def _inp(now: float = 0.0, gyro: float = 0.01, accel: float = 0.01, phase: Phase = Phase.RUNNING,
         finite: bool = True, rejections: int = 0, dropped: int = 0, grid: float | None = None) -> HealthInputs:
    return HealthInputs(now, gyro, accel, max(gyro, accel) if grid is None else grid, phase, finite,
                        rejections, dropped)


def _monitor(state: Health) -> HealthMonitor:
    m = HealthMonitor(T, max_rejections=25, recover_s=1.0)
    m.state = state
    return m


def test_starts_waiting_and_stays_while_nothing_arrives() -> None:
    m = HealthMonitor(T, 25, 1.0)
    assert m.state is Health.WAITING
    assert m.update(_inp(gyro=math.inf, accel=math.inf, phase=Phase.IDLE)) is None
    # One stream alone is not enough.
    assert m.update(_inp(accel=math.inf, phase=Phase.ALIGNING)) is None


def test_waiting_aligning_running() -> None:
    m = HealthMonitor(T, 25, 1.0)
    tr = m.update(_inp(phase=Phase.ALIGNING))
    assert tr is not None and (tr.old, tr.new) == (Health.WAITING, Health.ALIGNING)
    assert m.update(_inp(phase=Phase.ALIGNING)) is None
    tr = m.update(_inp(phase=Phase.RUNNING))
    assert tr is not None and tr.new is Health.RUNNING and tr.reason == "aligned"


def test_a_stale_stream_while_aligning_goes_back_to_waiting() -> None:
    m = _monitor(Health.ALIGNING)
    tr = m.update(_inp(gyro=0.6, phase=Phase.ALIGNING))
    assert tr is not None and tr.new is Health.WAITING


@pytest.mark.parametrize(("kwargs", "reason"), [
    ({"gyro": 0.6}, "gyro stale"), ({"accel": 0.6}, "accel stale"),
    ({"rejections": 25}, "NIS rejections"), ({"dropped": 3}, "samples dropped"),
    ({"grid": 0.7}, "no aligned sample")])
def test_running_degrades(kwargs: dict[str, float], reason: str) -> None:
    m = _monitor(Health.RUNNING)
    tr = m.update(_inp(**kwargs))  # type: ignore[arg-type]
    assert tr is not None and tr.new is Health.DEGRADED and reason in tr.reason


def test_fewer_rejections_than_the_limit_do_not_degrade() -> None:
    m = _monitor(Health.RUNNING)
    assert m.update(_inp(rejections=24)) is None


def test_degraded_recovers_only_after_recover_s_without_problems() -> None:
    m = _monitor(Health.RUNNING)  # max_dropped_per_s 0: any drop degrades
    m.update(_inp(now=10.0, dropped=1))
    assert m.state is Health.DEGRADED
    assert m.update(_inp(now=10.5)) is None
    m.update(_inp(now=10.8, dropped=1))  # the hold restarts
    # the drop at 10.8 still counts at 11.7 (within DROP_SPAN_S): recover_s (1.0) runs from there
    assert m.update(_inp(now=11.7)) is None
    assert m.update(_inp(now=12.6)) is None
    tr = m.update(_inp(now=12.7))
    assert tr is not None and tr.new is Health.RUNNING and tr.reason == "recovered"


def test_a_few_samples_dropped_a_second_do_not_degrade_many_do() -> None:
    """1 % of a 5 kHz stream lost, a batch of 10 every 0.2 s, is bridged on the grid and costs the
    estimate nothing: it must not keep the service DEGRADED (it did, for the whole flight)."""
    m = HealthMonitor(T, 25, 1.0, max_dropped_per_s=0.05 * 5000)
    m.state = Health.RUNNING
    for k in range(100):  # 20 s at 50 Hz, 10 samples lost every 0.2 s: 50 a second, 1 %
        assert m.update(_inp(now=0.02 * k, dropped=10 if k % 10 == 0 else 0)) is None
    # 300 of the last second's 5000 samples (6 %) lost: degraded
    tr = None
    for k in range(100, 150):
        tr = m.update(_inp(now=0.02 * k, dropped=6)) or tr
    assert tr is not None and tr.new is Health.DEGRADED and "samples dropped in 1 s" in tr.reason


@pytest.mark.parametrize("state", [Health.RUNNING, Health.DEGRADED])
def test_silence_for_ten_timeouts_fails(state: Health) -> None:
    m = _monitor(state)
    assert m.update(_inp(gyro=4.9)) is None or m.state is Health.DEGRADED
    tr = m.update(_inp(gyro=5.1))
    assert tr is not None and tr.new is Health.FAILED and "silent" in tr.reason


@pytest.mark.parametrize("state", list(Health))
def test_a_non_finite_estimate_fails_from_any_state(state: Health) -> None:
    m = _monitor(state)
    tr = m.update(_inp(finite=False))
    if state is Health.FAILED:
        assert tr is None
    else:
        assert tr is not None and tr.new is Health.FAILED


def test_failed_realigns_when_inputs_return() -> None:
    m = _monitor(Health.FAILED)
    assert m.update(_inp(gyro=6.0, phase=Phase.IDLE)) is None
    assert m.update(_inp(phase=Phase.IDLE)) is None  # inputs back, estimator not yet started
    tr = m.update(_inp(phase=Phase.ALIGNING))
    assert tr is not None and tr.new is Health.ALIGNING


def test_an_estimator_restart_while_running_shows_as_aligning() -> None:
    m = _monitor(Health.RUNNING)
    tr = m.update(_inp(phase=Phase.ALIGNING))
    assert tr is not None and tr.new is Health.ALIGNING


def test_codes_and_heartbeat_states() -> None:
    assert [h.code for h in Health] == [1, 1, 0, 2, 3]
    assert HEALTH_TO_MAV_STATE[Health.RUNNING.code] == dialect.MAV_STATE_ACTIVE
    assert HEALTH_TO_MAV_STATE[Health.FAILED.code] == dialect.MAV_STATE_EMERGENCY
    assert Health.FAILED.severity == dialect.MAV_SEVERITY_CRITICAL


def test_inputs_that_never_align_keep_waiting_and_fail_when_running() -> None:
    """Both streams flow but no grid sample comes out (time bases disagree, or a sensor rebooted)."""
    m = _monitor(Health.ALIGNING)
    tr = m.update(_inp(phase=Phase.ALIGNING, grid=0.6))
    assert tr is not None and tr.new is Health.WAITING and tr.reason == "no aligned sample"
    m = _monitor(Health.RUNNING)
    tr = m.update(_inp(grid=5.5))
    assert tr is not None and tr.new is Health.FAILED
