"""The service's estimator side: alignment at rest and in flight, gaps, restarts, resume."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from companion.config import Config
from companion.estimator import quaternion as quat
from companion.ingest.engine import Engine
from companion.ingest.grid import GridBlock
from companion.ingest.phase import Phase
from companion.mavlink.messages import AttitudeSample
from companion.sim.run import SimulatedRun, scenario_config, simulate_scenario
from companion.sim.scenario import load_scenario

DT_US = 200


def _run(name: str, duration_s: float, rest_s: float | None = None) -> tuple[Config, SimulatedRun]:
    scen = replace(load_scenario(name), duration_s=duration_s)
    if rest_s is not None:
        scen = replace(scen, rest_s=rest_s)
    cfg = scenario_config(scen, None, None)
    return cfg, simulate_scenario(scen, cfg, 7)


def _feed(eng: Engine, run: SimulatedRun, i0: int, i1: int, *, chunk: int = 250,
          attitudes: dict[int, AttitudeSample] | None = None, restart_first: bool = False) -> None:
    m = run.meas
    for k in range(i0, i1, chunk):
        sl = slice(k, min(k + chunk, i1))
        t = (np.arange(sl.start, sl.stop) * DT_US).astype(np.int64)
        atts = [a for idx, a in (attitudes or {}).items() if sl.start <= idx < sl.stop]
        block = GridBlock(t, m.gyro_rad_s[sl], m.accel_m_s2[sl], np.zeros(t.size, dtype=bool),
                          restart_first and k == i0)
        eng.feed([block], t[::5], m.fc_accel_m_s2[sl][::5], atts)


def _attitude_error_deg(eng: Engine, run: SimulatedRun, index: int) -> float:
    q = eng.head_attitude()
    assert q is not None
    return float(np.rad2deg(quat.error_angle_rad(run.truth.q_nb[index], q)))


def test_alignment_at_rest_seeds_the_bias_from_the_mean_gyro() -> None:
    cfg, run = _run("paper_rest", 6.0, rest_s=4.0)
    eng = Engine(cfg)
    n = int(2.5 * cfg.filter.sample_rate_hz)
    _feed(eng, run, 0, n)
    assert eng.phase is Phase.RUNNING
    assert eng.last_start is not None and eng.last_start.at_rest
    assert eng.last_start.attitude_from == "gravity"
    true_bias = run.meas.sensor_truth.gyro_bias_rad_s[n - 1]
    np.testing.assert_allclose(eng.estimate().gyro_bias_rad_s, true_bias, atol=5e-4)
    # What the health monitor watches each tick: the largest σ of the estimate, to the bit.
    assert eng.gyro_bias_std_max_rad_s() == float(np.max(eng.estimate().gyro_bias_std_rad_s)) > 0.0
    # Roll and pitch from gravity; the scenario's yaw is not observable and not compared.
    q = eng.head_attitude()
    assert q is not None
    np.testing.assert_allclose(quat.to_euler(q)[:2], quat.to_euler(run.truth.q_nb[n - 1])[:2], atol=np.deg2rad(0.5))


def test_alignment_in_flight_starts_at_the_flight_controller_attitude() -> None:
    cfg, run = _run("paper", 5.0)
    fs = cfg.filter.sample_rate_hz
    k_att = int(1.0 * fs)
    att = AttitudeSample(k_att * DT_US, tuple(run.truth.q_nb[k_att]), 1, 1)
    eng = Engine(cfg)
    n = int(5.0 * fs)
    _feed(eng, run, 0, n, attitudes={k_att: att})
    assert eng.last_start is not None and not eng.last_start.at_rest
    assert eng.last_start.attitude_from == "flight controller"
    assert _attitude_error_deg(eng, run, n - 1) < 0.5
    assert eng.counters.windows > 0


def test_in_flight_without_an_attitude_message_warns_and_uses_gravity() -> None:
    cfg, run = _run("paper", 3.0)
    eng = Engine(cfg)
    _feed(eng, run, 0, int(2.5 * cfg.filter.sample_rate_hz))
    assert eng.phase is Phase.RUNNING
    assert eng.last_start is not None and eng.last_start.attitude_from == "gravity"
    assert any("no FC attitude" in n for n in eng.notices)


@pytest.mark.parametrize("scenario", ["paper", "paper_rest"])
def test_attitudes_on_another_clock_than_the_gyro_are_said_not_silently_unused(scenario: str) -> None:
    """A flight controller whose HIGHRES_IMU carries UNIX µs while ATTITUDE carries its boot ms:
    no attitude ever falls in the alignment's span, so the heading cannot come from it; the
    service says why (a STATUSTEXT), at rest as in flight."""
    cfg, run = _run(scenario, 3.0, rest_s=3.0 if scenario == "paper_rest" else None)
    fs = cfg.filter.sample_rate_hz
    unix_us = 1_760_000_000_000_000  # the gyro's stamps: UNIX time
    eng = Engine(cfg)
    m = run.meas
    for k in range(0, int(2.5 * fs), 250):
        sl = slice(k, k + 250)
        t = unix_us + (np.arange(sl.start, sl.stop) * DT_US).astype(np.int64)
        att = [AttitudeSample(int(k * DT_US) // 1000 * 1000, tuple(run.truth.q_nb[k]), 1, 1)]  # boot ms
        eng.feed([GridBlock(t, m.gyro_rad_s[sl], m.accel_m_s2[sl], np.zeros(t.size, dtype=bool), False)],
                 t[::5], m.fc_accel_m_s2[sl][::5], att)
    assert eng.phase is Phase.RUNNING
    assert eng.last_start is not None and eng.last_start.attitude_from == "gravity"
    said = [n for n in eng.notices if "ATTITUDE" in n]
    assert len(said) == 1 and len(f"CMP: {said[0]}") <= 50, said


def _running(cfg: Config, run: SimulatedRun, seconds: float) -> Engine:
    fs = cfg.filter.sample_rate_hz
    att = {0: AttitudeSample(0, tuple(run.truth.q_nb[0]), 1, 1)}
    eng = Engine(cfg)
    _feed(eng, run, 0, int(seconds * fs), attitudes=att)
    assert eng.phase is Phase.RUNNING
    return eng


@pytest.mark.parametrize(("gap_s", "bridged"), [(0.01, False), (0.2, True)])
def test_gaps_longer_than_the_fill_limit_are_crossed_on_the_gyro(gap_s: float, bridged: bool) -> None:
    cfg, run = _run("paper", 6.0)
    fs = cfg.filter.sample_rate_hz
    eng = _running(cfg, run, 3.0)
    i0, n_gap, i1 = int(3.0 * fs), int(gap_s * fs), int(5.0 * fs)
    t = (np.arange(i0, i1) * DT_US).astype(np.int64)
    filled = np.zeros(t.size, dtype=bool)
    filled[100:100 + n_gap] = True
    accel = run.meas.accel_m_s2[i0:i1].copy()
    accel[filled] = 0.0  # made-up values the filter must not see when the gap is long
    eng.feed([GridBlock(t, run.meas.gyro_rad_s[i0:i1], accel, filled, False)], t[:0], np.empty((0, 3)), [])
    assert eng.counters.bridges == int(bridged)
    assert eng.counters.filled_samples_filtered == (0 if bridged else n_gap)
    assert _attitude_error_deg(eng, run, i1 - 1) < 0.5


def test_a_restart_block_realigns_and_keeps_the_estimate() -> None:
    cfg, run = _run("paper", 6.0)
    eng = _running(cfg, run, 3.0)
    bias = eng.estimate().gyro_bias_rad_s.copy()
    fs = cfg.filter.sample_rate_hz
    _feed(eng, run, int(3.0 * fs), int(3.5 * fs), restart_first=True)
    assert eng.phase is Phase.ALIGNING and eng.counters.restarts == 1
    np.testing.assert_allclose(eng.estimate().gyro_bias_rad_s, bias)  # reported while aligning


def test_a_non_finite_estimate_fails_and_reset_recovers() -> None:
    cfg, run = _run("paper", 4.0)
    eng = _running(cfg, run, 3.0)
    n = 2000
    t = (np.arange(15_000, 15_000 + n) * DT_US).astype(np.int64)
    g = np.full((n, 3), np.nan)
    eng.feed([GridBlock(t, g, run.meas.accel_m_s2[:n], np.zeros(n, dtype=bool), False)], t[:0],
             np.empty((0, 3)), [])
    assert not eng.finite and eng.phase is Phase.IDLE and eng.head_attitude() is None
    eng.reset(keep_state=False)
    assert eng.finite and eng.export() is None


def test_resume_carries_the_saved_estimate() -> None:
    cfg, run = _run("paper", 6.0)
    first = _running(cfg, run, 4.0)
    saved = first.export()
    assert saved is not None and saved.method == "ekf"
    eng = Engine(cfg, resume=saved)
    np.testing.assert_array_equal(eng.estimate().gyro_bias_rad_s, saved.gyro_bias_rad_s)  # while aligning
    fs = cfg.filter.sample_rate_hz
    att = {int(4.0 * fs): AttitudeSample(int(4.0 * fs) * DT_US, tuple(run.truth.q_nb[int(4.0 * fs)]), 1, 1)}
    _feed(eng, run, int(4.0 * fs), int(6.0 * fs), attitudes=att)
    assert eng.last_start is not None and eng.last_start.resumed
    # The resumed filter goes on from the saved estimate: 2 s later it has moved within the saved
    # σ (the z bias is still being learned at 4 s), and it is where an uninterrupted run is.
    moved = (eng.estimate().gyro_bias_rad_s - saved.gyro_bias_rad_s) / saved.gyro_bias_std_rad_s
    assert np.max(np.abs(moved)) < 3.0
    uninterrupted = _running(cfg, run, 6.0).estimate()
    np.testing.assert_allclose(eng.estimate().gyro_bias_rad_s, uninterrupted.gyro_bias_rad_s,
                               atol=0.1 * float(np.min(uninterrupted.gyro_bias_std_rad_s)))


def test_a_bridged_gap_grows_the_attitude_covariance_as_the_prediction_would() -> None:
    """Across a bridge the attitude is carried on the gyro alone; its covariance must grow by the
    gyro noise and the bias uncertainty over the gap, not restart or stand still."""
    cfg, run = _run("paper", 6.0)
    fs = cfg.filter.sample_rate_hz
    eng = _running(cfg, run, 3.0)
    before = eng.attitude_cov()
    assert before is not None
    i0, n_gap = int(3.0 * fs), int(1.0 * fs)
    t = (np.arange(i0, i0 + n_gap) * DT_US).astype(np.int64)
    filled = np.ones(t.size, dtype=bool)
    eng.feed([GridBlock(t, run.meas.gyro_rad_s[i0:i0 + n_gap], np.zeros((n_gap, 6)), filled, False)], t[:0],
             np.empty((0, 3)), [])
    assert eng.counters.bridges == 1
    after = eng.attitude_cov()
    assert after is not None
    drv = eng.driver
    assert drv is not None
    bias_var = float(np.max(np.diag(drv.estimator.gyro_bias_cov)))
    grew = float(np.trace(after) - np.trace(before))
    # at least the bias term over the 1 s gap (bias σ² T² per axis, three axes, minus rounding)
    assert grew > 0.5 * 3 * bias_var * 1.0**2


def test_window_due_forecasts_exactly_the_push_that_completes_a_window() -> None:
    """The loop's early advance runs when `window_due(n)` says n more samples complete a window
    (or the alignment): at every sample count it says so exactly when pushing them does."""
    cfg, run = _run("paper", 3.2)
    fs = cfg.filter.sample_rate_hz
    eng = Engine(cfg)
    align = round(cfg.filter.align_s * fs)
    assert eng.phase is Phase.IDLE and not eng.window_due(align)  # no sample yet: nothing to forecast
    _feed(eng, run, 0, 10, chunk=10)
    assert eng.phase is Phase.ALIGNING
    assert not eng.window_due(align - 11) and eng.window_due(align - 10)
    _feed(eng, run, 10, align, chunk=align - 10)
    assert eng.phase is Phase.RUNNING
    drv = eng.driver
    assert drv is not None
    i = align
    for n in (37, 1, 99, 180, 13, 250, 7, 60):
        before = drv.windows_total
        due = eng.window_due(n)
        _feed(eng, run, i, i + n, chunk=n)
        i += n
        assert due == (drv.windows_total > before), (i, n)
