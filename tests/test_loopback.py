"""The loopback simulator's plan (what is sent when) and its scoring, without sockets."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from companion.errors import ConfigError
from companion.sim import loopback as lb
from companion.sim.run import SimulatedRun, scenario_config, simulate_scenario
from companion.sim.scenario import load_scenario


@pytest.fixture(scope="module")
def run() -> SimulatedRun:
    scen = replace(load_scenario("paper"), duration_s=3.0)
    cfg = scenario_config(scen, None, None)
    return simulate_scenario(scen, cfg, 4)


def test_gyro_is_boxcar_averaged_and_stamped_at_the_period_centre(run: SimulatedRun) -> None:
    plan = lb.make_plan(run, 1000.0, 10)
    assert plan.decimation == 5 and plan.dt_us == 200
    np.testing.assert_array_equal(plan.gyro_t_us[:3], [400, 1400, 2400])
    np.testing.assert_allclose(plan.gyro_rad_s[1], run.meas.gyro_rad_s[5:10].mean(axis=0))
    np.testing.assert_allclose(plan.fc_accel_m_s2[2], run.meas.fc_accel_m_s2[10:15].mean(axis=0))
    # Sent when the last sample of the period is taken.
    np.testing.assert_allclose(plan.gyro_send_s[:2], [0.0008, 0.0018])
    assert plan.gyro_t_us.size == 3000


def test_accel_batches_carry_the_time_of_their_first_sample(run: SimulatedRun) -> None:
    plan = lb.make_plan(run, 1000.0, 10)
    np.testing.assert_array_equal(plan.accel_t_us[:3], [0, 2000, 4000])
    np.testing.assert_allclose(plan.accel_send_s[:2], [0.0018, 0.0038])
    assert plan.accel_t_us.size == 1500
    # ATTITUDE at the start and at 1 Hz, at truth samples.
    np.testing.assert_array_equal(plan.attitude_index, [0, 5000, 10000])


def test_boxcar_keeps_the_noise_density(run: SimulatedRun) -> None:
    """White noise averaged over D samples has variance σ²/D: the density at 1 kHz is the same."""
    plan = lb.make_plan(run, 500.0, 10)
    noise = run.meas.gyro_rad_s - run.truth.omega_b_rad_s - run.meas.sensor_truth.gyro_bias_rad_s
    D = plan.decimation
    averaged = noise[:noise.shape[0] // D * D].reshape(-1, D, 3).mean(axis=1)
    ratio = np.var(averaged, axis=0) / np.var(noise, axis=0)
    np.testing.assert_allclose(ratio, 1 / D, rtol=0.15)


@pytest.mark.parametrize(("rate", "batch"), [(3000.0, 10), (1000.0, 11), (1000.0, 0), (0.0, 10)])
def test_bad_rates_and_batches_are_config_errors(run: SimulatedRun, rate: float, batch: int) -> None:
    with pytest.raises(ConfigError):
        lb.make_plan(run, rate, batch)


def test_perfect_outputs_score_zero(run: SimulatedRun) -> None:
    """A companion echoing the truth: zero attitude and bias error, latency = the fake delay."""
    from companion.mavlink import messages as mm

    plan = lb.make_plan(run, 1000.0, 10)

    class _Player:
        pass

    player = _Player()
    player.rx = lb.Received()  # type: ignore[attr-defined]
    player.accel_sent_s = plan.accel_send_s.copy()  # type: ignore[attr-defined]
    player.send_lag_s = [0.0]  # type: ignore[attr-defined]
    player.sent = {}  # type: ignore[attr-defined]
    rx = player.rx  # type: ignore[attr-defined]
    bias = run.meas.sensor_truth.gyro_bias_rad_s
    for b in range(100, 1400, 10):
        k = b * 10 + 9  # the newest sample of batch b
        arrival = float(plan.accel_send_s[b]) + 0.002
        rx.att_t_us.append(k * 200)
        rx.att_q.append(tuple(run.truth.q_nb[k]))
        rx.att_arrival.append(arrival)
        rx.att_paired.append(True)
        rx.imu_t_us.append(k * 200)
        rx.imu_arrival.append(arrival)
        rx.arrivals["ATTITUDE_QUATERNION"].append(arrival)
        rx.drift.append(mm.DriftEstimate(k * 200, 1, 191, tuple(bias[k]), (1e-4,) * 3, (0.0,) * 3, 1.0, 0, 0))
        rx.drift_arrival.append(arrival)
    out = lb.score(plan, player)  # type: ignore[arg-type]
    assert out["attitude_error_deg"]["final"]["angle"] == pytest.approx(0.0, abs=1e-6)
    assert out["attitude_error_deg"]["absolute_final_angle"] == pytest.approx(0.0, abs=1e-6)
    assert out["bias_error_deg_s"]["final_norm"] == pytest.approx(0.0, abs=1e-9)
    lat = out["latency_ms"]["all"]
    assert lat["p50"] == pytest.approx(2.0) and lat["max"] == pytest.approx(2.0)
    assert out["output_rate_hz"]["ATTITUDE_QUATERNION"] == pytest.approx(1 / 0.02, rel=1e-6)
    # The raw gyro drifts by the bias (here z), the compensated heading does not.
    assert abs(out["heading_error_deg"]["raw_final"]) > 0.1


def test_no_companion_on_the_link_is_a_link_error(monkeypatch: pytest.MonkeyPatch) -> None:
    import socket

    from companion.errors import LinkError

    monkeypatch.setattr(lb, "_HANDSHAKE_TIMEOUT_S", 0.5)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))  # something listens, nobody answers
        port = s.getsockname()[1]
        with pytest.raises(LinkError, match="no answer from a companion"):
            lb.run_loopback("paper", link_url=f"udpout:127.0.0.1:{port}", duration_s=0.5)
