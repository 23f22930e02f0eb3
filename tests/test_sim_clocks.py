"""The simulator's device clocks: stamps from truth time, reboots, delays; plan, scoring, TIMESYNC."""

from __future__ import annotations

import argparse
from dataclasses import replace
from typing import Any

import numpy as np
import pytest

from companion.errors import ConfigError
from companion.mavlink import messages as mm
from companion.mavlink.dialect import companion as dialect
from companion.sim import loopback as lb
from companion.sim.clock_cli import add_clock_options, clock_overrides
from companion.sim.clocks import IDEAL_CLOCK, DeviceClock, parse_clock
from companion.sim.run import SimulatedRun, scenario_config, simulate_scenario
from companion.sim.scenario import load_scenario

FS = 5000.0


@pytest.fixture(scope="module")
def run() -> SimulatedRun:
    scen = replace(load_scenario("paper"), duration_s=3.0)
    return simulate_scenario(scen, scenario_config(scen, None, None), 4)


def test_ideal_clock_is_the_grid() -> None:
    t = np.arange(50_000) / FS
    np.testing.assert_array_equal(IDEAL_CLOCK.stamps_us(t), np.arange(50_000) * 200)
    np.testing.assert_allclose(IDEAL_CLOCK.to_truth_s(np.arange(10) * 200.0), t[:10])
    assert IDEAL_CLOCK.ideal and not DeviceClock(offset_s=1.0).ideal


def test_floor_truncates_like_firmware() -> None:
    k = np.arange(100_000)
    clock = DeviceClock(offset_s=2.0, rounding="floor")
    stamps = clock.stamps_us(k / FS)
    exact = 2_000_000 + k * 200
    below = stamps - exact
    # int() of a float: now and then 1 µs below the grid, never above, never more.
    assert set(np.unique(below)) == {-1, 0}
    assert 0.001 < np.mean(below == -1) < 0.5
    np.testing.assert_array_equal(stamps, [int((2.0 + float(x)) * 1e6) for x in k / FS])


def test_drift_and_jitter() -> None:
    rng = np.random.default_rng(1)
    t = np.arange(0, 100.0, 0.002)
    clean = DeviceClock(offset_s=2.0, drift_ppm=150.0).stamps_us(t)
    slope = np.polyfit(t, clean.astype(float), 1)[0]
    assert slope == pytest.approx(1e6 * (1 + 150e-6), rel=1e-9)
    uni = DeviceClock(offset_s=2.0, drift_ppm=150.0, jitter_us=40.0).stamps_us(t, rng) - clean
    assert uni.min() >= -41 and uni.max() <= 41 and uni.std() == pytest.approx(40 / np.sqrt(3), rel=0.05)
    gauss = DeviceClock(jitter_us=20.0, jitter="gauss").stamps_us(t, rng) - IDEAL_CLOCK.stamps_us(t)
    assert gauss.std() == pytest.approx(20.0, rel=0.05)
    with pytest.raises(ValueError, match="random generator"):
        DeviceClock(jitter_us=1.0).stamps_us(t)


@pytest.mark.parametrize("jitter", ["uniform", "gauss"])
def test_a_jittered_clock_never_stamps_before_its_zero(jitter: str) -> None:
    """A device's counter starts at 0 (at boot, and again after a reboot): jitter around its first
    samples must not give a negative stamp, which no MAVLink time field carries (`companion sim
    --fc-jitter-us 30` stopped with "time must be a uint64 of µs, got -8")."""
    rng = np.random.default_rng(1)
    t = np.arange(0.0, 2.0, 0.001)
    for clock in (DeviceClock(jitter_us=30.0, jitter=jitter), DeviceClock(jitter_us=30.0, jitter=jitter, reboot_s=1.0)):
        stamps = clock.stamps_us(t, rng)
        assert int(stamps.min()) >= 0
        assert int(np.max(np.abs(stamps[10:900] - np.rint(clock.clock_s(t[10:900]) * 1e6)))) > 0  # still jittered


def test_reboot_restarts_the_clock_and_silences_the_device() -> None:
    clock = DeviceClock(offset_s=5.0, drift_ppm=-50.0, reboot_s=10.0, reboot_outage_s=0.5)
    t = np.array([9.999, 10.2, 10.5, 12.0])
    c = clock.clock_s(t)
    assert c[0] == pytest.approx(5.0 + 9.999 * (1 - 50e-6))
    np.testing.assert_allclose(c[1:], (t[1:] - 10.0) * (1 - 50e-6))
    np.testing.assert_array_equal(clock.silent(t), [False, True, False, False])
    stamps = clock.stamps_us(t)
    # Read back on the right side of the reboot, by when the stamps were seen.
    back = clock.to_truth_s(stamps.astype(float), t + 0.01)
    np.testing.assert_allclose(back, t, atol=1e-6)


def test_parse_clock_and_errors() -> None:
    c = parse_clock({"offset_s": 2, "drift_ppm": 150, "jitter_us": 40, "rounding": "floor", "reboot_s": 60},
                    "clocks.array")
    assert c == DeviceClock(offset_s=2.0, drift_ppm=150.0, jitter_us=40.0, rounding="floor", reboot_s=60.0)
    assert parse_clock({"delay_ms": 3}, "x", base=c).delay_ms == 3.0 and parse_clock(None, "x") == IDEAL_CLOCK
    for bad, where in (({"skew": 1}, "x.skew"), ({"jitter_us": -1}, "x.jitter_us"),
                       ({"rounding": "up"}, "x.rounding"), ({"reboot_s": 0}, "x.reboot_s"),
                       ({"drift_ppm": "fast"}, "x.drift_ppm")):
        with pytest.raises(ConfigError, match=where.replace(".", r"\.")):
            parse_clock(bad, "x")


def test_shipped_clock_scenarios() -> None:
    s = load_scenario("paper_clocks")
    assert s.array_clock == DeviceClock(offset_s=2.0, drift_ppm=150.0, jitter_us=40.0, rounding="floor")
    assert s.fc_clock == DeviceClock(rounding="floor") and s.timesync
    assert load_scenario("paper_clocks_reboot").array_clock.reboot_s == 60.0
    assert load_scenario("paper_clocks_delay").array_clock.delay_ms == 3.0
    assert load_scenario("paper").array_clock == IDEAL_CLOCK and not load_scenario("paper").timesync


def test_plan_with_clocks(run: SimulatedRun) -> None:
    fc = DeviceClock(offset_s=0.5, drift_ppm=-30.0, rounding="floor")
    board = DeviceClock(offset_s=2.0, drift_ppm=150.0, jitter_us=40.0, rounding="floor", reboot_s=1.0,
                        reboot_outage_s=0.2, delay_ms=3.0)
    plan = lb.make_plan(run, 1000.0, 10, fc_clock=fc, array_clock=board, rng=np.random.default_rng(2))
    ideal = lb.make_plan(run, 1000.0, 10)
    # The flight controller's stamps: its clock at the gyro periods' centres.
    np.testing.assert_array_equal(plan.gyro_t_us, fc.stamps_us(ideal.gyro_t_us * 1e-6))
    # The board: 100 batches (0.2 s) missing while it reboots, stamps restarting near 0.
    assert plan.accel_t_us.size == ideal.accel_t_us.size - 100 and plan.n_batches == ideal.accel_t_us.size
    first_after = int(np.searchsorted(plan.accel_batch, 600))
    assert plan.accel_batch[first_after] == 600 and 199_900 < plan.accel_t_us[first_after] < 200_100
    assert plan.accel_t_us[first_after - 1] > 2_990_000
    # Sent 3 ms late.
    np.testing.assert_allclose(plan.accel_send_s[:5], ideal.accel_send_s[:5] + 3e-3)
    # The scorer reads FC stamps back to truth samples.
    k = np.arange(0, 15_000, 7)
    stamps = fc.stamps_us(k / FS)
    np.testing.assert_array_equal(lb.truth_index(plan, stamps, k / FS + 0.01), k)


def _perfect_player(run: SimulatedRun, plan: lb.Plan, fc: DeviceClock) -> Any:
    class _Player:
        pass

    player: Any = _Player()
    player.rx = lb.Received()
    player.accel_sent_s = np.full(plan.n_batches, np.nan)
    player.accel_sent_s[plan.accel_batch] = plan.accel_send_s
    player.send_lag_s = [0.0]
    player.sent = {}
    rx = player.rx
    bias = run.meas.sensor_truth.gyro_bias_rad_s
    for b in range(100, 1400, 10):
        k = b * 10 + 9  # the newest sample of batch b, stamped in the flight controller's clock
        t_us = int(fc.stamps_us(np.array([k / FS]))[0])
        arrival = float(player.accel_sent_s[b]) + 0.002
        rx.att_t_us.append(t_us)
        rx.att_q.append(tuple(run.truth.q_nb[k]))
        rx.att_arrival.append(arrival)
        rx.att_paired.append(True)
        rx.imu_t_us.append(t_us)
        rx.imu_arrival.append(arrival)
        rx.arrivals["ATTITUDE_QUATERNION"].append(arrival)
        rx.drift.append(mm.DriftEstimate(t_us, 1, 191, tuple(bias[k]), (1e-4,) * 3, (0.0,) * 3, 1.0, 0, 0))
        rx.drift_arrival.append(arrival)
    return player


def test_perfect_outputs_in_the_fc_time_base_score_zero(run: SimulatedRun) -> None:
    fc = DeviceClock(offset_s=3.0, drift_ppm=-100.0, rounding="floor")
    board = DeviceClock(offset_s=2.0, drift_ppm=150.0, jitter_us=40.0, rounding="floor", delay_ms=1.0)
    plan = lb.make_plan(run, 1000.0, 10, fc_clock=fc, array_clock=board, rng=np.random.default_rng(3))
    out = lb.score(plan, _perfect_player(run, plan, fc))
    assert out["attitude_error_deg"]["absolute_final_angle"] == pytest.approx(0.0, abs=1e-6)
    assert out["bias_error_deg_s"]["final_norm"] == pytest.approx(0.0, abs=1e-9)
    lat = out["latency_ms"]["all"]
    assert lat["p50"] == pytest.approx(2.0) and lat["max"] == pytest.approx(2.0)


class _Link:
    """Records what the player sends (its `mav` is the flight controller's)."""

    def __init__(self) -> None:
        self.mav = dialect.MAVLink(None, srcSystem=1, srcComponent=1)
        self.sent: list[Any] = []

    def send(self, msg: Any) -> None:
        self.sent.append(msg)


def _request(ts1_ns: int) -> Any:
    tx = dialect.MAVLink(None, srcSystem=1, srcComponent=191)
    parsed = dialect.MAVLink(None).parse_buffer(mm.encode_timesync(tx, 0, ts1_ns).pack(tx))
    assert parsed is not None
    return parsed[0]


def test_the_simulated_flight_controller_answers_timesync(run: SimulatedRun) -> None:
    fc = DeviceClock(offset_s=7.0, drift_ppm=200.0)
    plan = lb.make_plan(run, 1000.0, 10, fc_clock=fc, timesync=True)
    link = _Link()
    player = lb.Player(plan, link, progress=False)  # type: ignore[arg-type]
    player._timesync(_request(123_000_191))
    assert link.sent == []  # not playing yet: its clock does not run
    player.playing = True
    player.t0 -= 1.0  # one second into the run
    player._timesync(_request(123_000_191))
    (reply,) = link.sent
    assert reply.get_type() == "TIMESYNC" and reply.ts1 == 123_000_191
    expected_ns = (7.0 + 1.0 * (1 + 200e-6)) * 1e9
    assert abs(reply.tc1 - expected_ns) < 50e6  # its clock, ~1 s into the run (scheduling slack)
    player._timesync(_request(5))  # answered again; a response (tc1 != 0) would not be
    assert len(link.sent) == 2
    off = lb.Player(lb.make_plan(run, 1000.0, 10), _Link(), progress=False)  # type: ignore[arg-type]
    off.playing = True
    off._timesync(_request(5))
    assert off.link.sent == []  # type: ignore[attr-defined]


def test_clock_options() -> None:
    p = argparse.ArgumentParser()
    add_clock_options(p)
    args = p.parse_args(["--array-offset", "2", "--array-drift-ppm", "150", "--fc-rounding", "floor",
                         "--array-delay-ms", "3", "--timesync"])
    assert clock_overrides(args) == {"array": {"offset_s": 2.0, "drift_ppm": 150.0, "delay_ms": 3.0},
                                     "flight_controller": {"rounding": "floor"}}
    assert args.timesync is True
    assert clock_overrides(p.parse_args([])) == {} and p.parse_args(["--no-timesync"]).timesync is False


def test_relative_clock_truth() -> None:
    from companion.sim.clocks import relative

    off, ppm = relative(DeviceClock(offset_s=2.0, drift_ppm=150.0), DeviceClock(offset_s=0.5, drift_ppm=-50.0))
    # At FC clock 0 the truth time is −0.5/(1 − 50e-6) s; the array then reads 2 − 0.5·(1+150e-6)/(1−50e-6).
    assert off == pytest.approx((2.0 - 0.5 * (1 + 150e-6) / (1 - 50e-6)) * 1e6, abs=1e-3)
    assert ppm == pytest.approx(((1 + 150e-6) / (1 - 50e-6) - 1) * 1e6, abs=1e-6)
    assert relative(IDEAL_CLOCK, IDEAL_CLOCK) == (0.0, 0.0)


def test_timesync_round_trip_over_udp(run: SimulatedRun) -> None:
    """A companion-side requester asks over a real UDP link; the simulated FC answers in its clock."""
    import time

    from companion.mavlink.link import open_link
    from companion.timing.timesync import TimesyncRequester
    from tests.test_link import free_port

    port = free_port()
    fc = DeviceClock(offset_s=7.0, drift_ppm=200.0)
    plan = lb.make_plan(run, 1000.0, 10, fc_clock=fc, timesync=True)
    with open_link(f"udpin:127.0.0.1:{port}", baud=57600, system_id=1, component_id=191) as companion, \
            open_link(f"udpout:127.0.0.1:{port}", baud=57600, system_id=1, component_id=1, input=False) as sim:
        player = lb.Player(plan, sim, progress=False)
        player.playing = True
        sim.send(mm.encode_heartbeat(sim.mav, mm.HEALTH_CODES["ok"]))  # udpin learns where the FC is
        assert companion.wait_readable(2.0)
        companion.recv_all(10)
        req = TimesyncRequester(tag=191, max_rtt_ns=500_000_000)  # a loaded test machine: slow answers count
        trips = []
        for _ in range(5):
            tc1, ts1 = req.request(time.monotonic_ns())
            companion.send(mm.encode_timesync(companion.mav, tc1, ts1))
            deadline = time.monotonic() + 2.0
            while not player.sent["TIMESYNC"] > len(trips) and time.monotonic() < deadline:
                if sim.wait_readable(0.05):
                    player.receive()
            while time.monotonic() < deadline:
                if companion.wait_readable(0.05):
                    answers = [m for m in companion.recv_all(10) if m.get_type() == "TIMESYNC"]
                    if answers:
                        ts = mm.decode_control(answers[0])
                        assert isinstance(ts, mm.Timesync) and ts.component_id == 1
                        rt = req.on_response(ts.tc1_ns, ts.ts1_ns, time.monotonic_ns())
                        assert rt is not None
                        trips.append(rt)
                        break
    assert len(trips) == 5
    for rt in trips:
        assert 0 < rt.rtt_ns < 1e9
        now_s = (0.5 * (rt.local_send_ns + rt.local_receive_ns) * 1e-9) - player.t0  # truth time
        assert rt.peer_ns * 1e-9 == pytest.approx(fc.clock_now_s(now_s), abs=0.05)
