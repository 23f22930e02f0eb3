"""The service loop in-process: a fake link, a fake clock, messages from the simulator's plan.

Covers what the live tests cannot force cheaply: the state sequence and what is published in
each state, stamping, stale inputs through DEGRADED to FAILED and back, dropped batches, the
optional ODOMETRY, the periodic state file and the tick accounting of ``Service.run``.
"""

from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from companion.config import Config
from companion.mavlink import messages as mm
from companion.mavlink.dialect import companion as dialect
from companion.service.health import Health
from companion.service.loop import Service
from companion.sim.loopback import Plan, make_plan
from companion.sim.run import scenario_config, simulate_scenario
from companion.sim.scenario import load_scenario
from tests.test_service_params import FakeLink, wire

TICK_S = 0.005


@pytest.fixture(scope="module")
def plan() -> Plan:
    scen = replace(load_scenario("paper"), duration_s=12.0)
    cfg = scenario_config(scen, None, None)
    return make_plan(simulate_scenario(scen, cfg, 2), 1000.0, 10)


def _events(plan: Plan) -> list[tuple[float, Any]]:
    tx = dialect.MAVLink(None, srcSystem=1, srcComponent=1)
    run = plan.run
    ev: list[tuple[float, Any]] = []
    for i in range(plan.gyro_t_us.size):
        ev.append((float(plan.gyro_send_s[i]), mm.encode_highres_imu(
            tx, int(plan.gyro_t_us[i]), plan.gyro_rad_s[i].tolist(), plan.fc_accel_m_s2[i].tolist(), 0)))
    for i in range(plan.accel_t_us.size):
        ev.append((float(plan.accel_send_s[i]), mm.encode_accel_array(
            tx, int(plan.accel_t_us[i]), plan.dt_us, run.meas.accel_m_s2[i * 10:(i + 1) * 10].tolist())))
    for i in range(plan.attitude_index.size):
        k = int(plan.attitude_index[i])
        ev.append((float(plan.attitude_send_s[i]), mm.encode_attitude(
            tx, k * plan.dt_us, run.truth.q_nb[k].tolist(), [0.0, 0.0, 0.0])))
    ev.sort(key=lambda e: e[0])
    return ev


class Harness:
    """Ticks the service on a fake clock, delivering the plan's messages when they are due."""

    def __init__(self, cfg: Config, plan: Plan, skip: set[int] | None = None) -> None:
        self.link = FakeLink()
        self.now = 0.0
        self.svc = Service(cfg, self.link, clock=lambda: self.now, log=lambda text: None)  # type: ignore[arg-type]
        self.events = _events(plan)
        self.skip = skip or set()  # indices of events never delivered (lost packets)
        self.i = 0
        self.sent: list[Any] = []
        self.tick_sent: list[Any] = []

    def run_until(self, t_s: float, deliver: bool = True) -> None:
        while self.now < t_s - 1e-9:
            self.now += TICK_S
            while self.i < len(self.events) and self.events[self.i][0] <= self.now:
                if deliver and self.i not in self.skip:
                    self.link.inbox.append(wire(self.events[self.i][1], 1, 1))
                self.i += 1
            self.svc._drain(self.now)
            self.svc._tick(self.now)
            self.tick_sent = list(self.link.outbox)  # the last tick's
            self.sent.extend(self.link.outbox)
            self.link.outbox.clear()

    def of(self, name: str) -> list[Any]:
        return [m for m in self.sent if m.get_type() == name]

    def state(self) -> Health:
        return self.svc.health

    def texts(self) -> list[str]:
        return [m.text for m in self.of("STATUSTEXT")]


def test_states_and_what_each_publishes(default_cfg: Config, plan: Plan) -> None:
    h = Harness(default_cfg, plan)
    h.run_until(0.5, deliver=False)
    assert h.state() is Health.WAITING
    assert h.of("HEARTBEAT") and not h.of("GYRO_DRIFT_ESTIMATE") and not h.of("ATTITUDE")
    assert h.of("HEARTBEAT")[-1].system_status == dialect.MAV_STATE_CALIBRATING
    assert h.of("HEARTBEAT")[-1].type == dialect.MAV_TYPE_ONBOARD_CONTROLLER
    assert h.of("HEARTBEAT")[-1].autopilot == dialect.MAV_AUTOPILOT_INVALID
    h = Harness(default_cfg, plan)  # now with the inputs
    h.run_until(1.5)
    assert h.state() is Health.ALIGNING
    drift = h.of("GYRO_DRIFT_ESTIMATE")
    assert drift and {m.health for m in drift} == {1}
    assert not h.of("ATTITUDE_QUATERNION") and not h.of("HIGHRES_IMU")
    h.run_until(4.0)
    assert h.state() is Health.RUNNING
    assert "CMP: ALIGNING (inputs flowing)" in h.texts()
    assert any(t.startswith("CMP: RUNNING (aligned in flight, FC att") for t in h.texts())
    assert h.of("HEARTBEAT")[-1].system_status == dialect.MAV_STATE_ACTIVE
    assert h.of("GYRO_DRIFT_ESTIMATE")[-1].health == 0
    # Every output from 1/191, stamped with the newest grid sample's sensor time.
    imu, attq, att = h.of("HIGHRES_IMU"), h.of("ATTITUDE_QUATERNION"), h.of("ATTITUDE")
    assert len(imu) == len(attq) == len(att) > 50
    assert all(m.get_srcSystem() == 1 and m.get_srcComponent() == 191 for m in h.sent)
    assert {m.id for m in imu} == {default_cfg.outputs.highres_imu_id}
    # In the flight controller's time base (the array's samples mapped through the two clocks;
    # with these ideal clocks that is within a few µs of the 200 µs grid).
    assert all(abs((m.time_usec + 100) % 200 - 100) <= 50 for m in imu)
    assert [m.time_usec // 1000 for m in imu] == [m.time_boot_ms for m in attq]
    newest = h.svc.engine.newest_t_us
    assert newest is not None and 0 <= newest - imu[-1].time_usec <= 20_000
    # Corrected rate = gyro − bias; the bias is the published one.
    b = h.of("GYRO_DRIFT_ESTIMATE")[-1]
    assert np.all(np.isfinite(b.gyro_bias)) and np.all(np.asarray(b.gyro_bias_std) > 0)
    assert not any(m.quality < 0 for m in h.of("ODOMETRY"))  # never "failed" while running


def test_stale_inputs_degrade_then_fail_and_the_service_realigns(default_cfg: Config, plan: Plan) -> None:
    h = Harness(default_cfg, plan)
    h.run_until(3.0)
    assert h.state() is Health.RUNNING
    h.run_until(3.6, deliver=False)  # both streams silent > 0.5 s
    assert h.state() is Health.DEGRADED
    assert any("DEGRADED" in t and "stale" in t for t in h.texts())
    n_att = len(h.of("ATTITUDE_QUATERNION"))
    h.run_until(8.2, deliver=False)  # > 10 x 0.5 s
    assert h.state() is Health.FAILED
    assert any(t.startswith("CMP: FAILED") for t in h.texts())
    assert len(h.of("ATTITUDE_QUATERNION")) == n_att  # nothing stale was published meanwhile
    assert h.of("HEARTBEAT")[-1].system_status == dialect.MAV_STATE_EMERGENCY
    h.run_until(11.5)  # inputs back: a discontinuity, re-alignment, running again
    assert h.state() is Health.RUNNING
    assert h.svc.engine.counters.alignments == 2
    assert any("re-aligning" in t for t in h.texts())
    # ODOMETRY: the last before the failure with counter 0, -1 on failing, then counter 1.
    odo = h.of("ODOMETRY")
    assert [m.quality for m in odo].count(-1) == 1
    assert odo[0].reset_counter == 0 and odo[-1].reset_counter == 1


@pytest.mark.parametrize("max_drop_fraction", [0.05, 1e-6])
def test_a_lost_batch_is_counted_and_said_and_degrades_only_past_the_drop_fraction(
        default_cfg: Config, plan: Plan, max_drop_fraction: float) -> None:
    cfg = replace(default_cfg, service=replace(default_cfg.service, max_drop_fraction=max_drop_fraction))
    h0 = Harness(cfg, plan)
    lost = next(i for i, (t, m) in enumerate(h0.events) if t > 3.0 and m.get_type() == "ACCEL_ARRAY")
    h = Harness(cfg, plan, skip={lost})
    h.run_until(3.1)
    assert h.svc.pipe.grid.counters.accel_dropped == 10
    # 10 of the last second's 5000 samples: bridged, not degraded by default; degraded for a while
    # when any drop is to degrade
    assert h.state() is (Health.RUNNING if max_drop_fraction == 0.05 else Health.DEGRADED)
    h.run_until(5.5)
    assert h.state() is Health.RUNNING  # the drop out of the span, then service.recover_s
    status = h.of("SYS_STATUS")[-1]
    assert status.errors_count1 == 10 and status.errors_count2 == 0
    assert any("10 samples dropped" in t for t in h.texts())
    assert max(m.drop_rate_comm for m in h.of("SYS_STATUS")) > 0


def test_odometry_by_default_and_off_with_autopilot_none(default_cfg: Config, plan: Plan) -> None:
    h = Harness(replace(default_cfg, outputs=replace(default_cfg.outputs, attitude=False)), plan)
    h.run_until(4.0)
    odo, imu = h.of("ODOMETRY"), h.of("HIGHRES_IMU")
    assert odo and not h.of("ATTITUDE")
    # 25 Hz from the start of running at 2 s (the outputs run at 50 Hz): every other output tick.
    assert 0.4 * len(imu) < len(odo) < 0.6 * len(imu)
    assert np.all(np.diff([m.time_usec for m in odo]) >= 21_000)
    assert odo[-1].frame_id == dialect.MAV_FRAME_LOCAL_FRD and odo[-1].child_frame_id == dialect.MAV_FRAME_BODY_FRD
    assert 1 <= odo[-1].quality <= 100 and all(m.time_usec % 200 == 0 for m in odo)  # grid stamps
    q = np.asarray(odo[-1].q)
    assert abs(np.linalg.norm(q) - 1) < 1e-6 and np.isfinite(odo[-1].x)
    h = Harness(replace(default_cfg, outputs=replace(default_cfg.outputs, autopilot="none")), plan)
    h.run_until(3.0)
    assert h.of("HIGHRES_IMU") and not h.of("ODOMETRY")


def test_odometry_leaves_after_the_rates_and_the_attitude_of_its_tick(default_cfg: Config, plan: Plan) -> None:
    """On an ODOMETRY tick the latency-critical outputs are released (``Link.send_held``) before
    ODOMETRY is built: it is the last of them, and a release comes between."""
    h = Harness(default_cfg, plan)
    h.run_until(2.5)
    odometry_ticks = 0
    for _ in range(40):
        h.link.released_at.clear()
        h.run_until(h.now + TICK_S)
        tick = [m.get_type() for m in h.tick_sent]
        if "ODOMETRY" not in tick:
            continue
        odometry_ticks += 1
        i = tick.index("ODOMETRY")
        assert {"HIGHRES_IMU", "ATTITUDE_QUATERNION", "ATTITUDE"} <= set(tick[:i]), tick
        assert any(r <= i for r in h.link.released_at) and h.link.released_at, (tick, h.link.released_at)
    assert odometry_ticks >= 5


def test_odometry_for_px4(default_cfg: Config, plan: Plan) -> None:
    h = Harness(replace(default_cfg, outputs=replace(default_cfg.outputs, autopilot="px4")), plan)
    h.run_until(3.0)
    odo = h.of("ODOMETRY")[-1]
    assert (odo.frame_id, odo.child_frame_id) == (dialect.MAV_FRAME_LOCAL_NED, dialect.MAV_FRAME_BODY_FRD)
    assert odo.estimator_type == dialect.MAV_ESTIMATOR_TYPE_VISION and np.isfinite(odo.x)
    # 1 s after aligning to the flight controller's attitude: its heading σ (3 deg by default) and
    # little growth since.
    yaw_sigma = np.radians(default_cfg.navigation.reference_yaw_sigma_deg)
    assert yaw_sigma ** 2 <= odo.pose_covariance[20] < (yaw_sigma + np.radians(0.1)) ** 2


def test_odometry_after_a_failure_says_failed(default_cfg: Config, plan: Plan) -> None:
    h = Harness(default_cfg, plan)
    h.run_until(3.0)
    h.svc.engine._fail()  # a non-finite estimate: the filter is discarded
    n = len(h.of("ODOMETRY"))
    h.run_until(3.2)
    assert any(t.startswith("CMP: FAILED") for t in h.texts())
    after = h.of("ODOMETRY")[n:]
    assert after and after[0].quality == -1  # then nothing until it has re-aligned
    assert h.state() is Health.ALIGNING and len(after) == 1


def test_the_state_file_is_written_periodically(default_cfg: Config, plan: Plan, tmp_path: Path) -> None:
    path = tmp_path / "state.json"
    cfg = replace(default_cfg, service=replace(default_cfg.service, state_file=str(path),
                                               state_save_interval_s=1.0))
    h = Harness(cfg, plan)
    h.run_until(1.9)
    assert not path.exists()  # nothing to save before the filter runs (it starts at 2 s)
    h.run_until(4.1)
    saved = json.loads(path.read_text())
    assert saved["method"] == "ekf"
    np.testing.assert_allclose(saved["gyro_bias_rad_s"], h.svc.engine.estimate().gyro_bias_rad_s, atol=5e-3)
    h.svc._final_save()  # what the service does when it stops
    saved = json.loads(path.read_text())
    np.testing.assert_array_equal(saved["gyro_bias_rad_s"], h.svc.engine.estimate().gyro_bias_rad_s)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["state.json"]


def test_run_ticks_on_monotonic_deadlines_and_stops_on_request(default_cfg: Config) -> None:
    link = FakeLink()
    svc = Service(default_cfg, link, log=lambda text: None)  # type: ignore[arg-type]
    t0 = time.monotonic()
    stats = svc.run(0.5)
    wall = time.monotonic() - t0
    assert 0.5 <= wall < 0.7
    # 100 deadlines in 0.5 s; with nothing to publish most are idle and slept through.
    assert stats["ticks"] + stats["idle_ticks"] + stats["skipped_ticks"] == pytest.approx(100, abs=3)
    assert 25 <= stats["ticks"] < 60
    cfg = replace(default_cfg, service=replace(default_cfg.service, skip_idle_ticks=False))
    every = Service(cfg, FakeLink(), log=lambda text: None).run(0.5)  # type: ignore[arg-type]
    assert every["ticks"] + every["skipped_ticks"] == pytest.approx(100, abs=3) and every["idle_ticks"] == 0
    assert stats["outputs"]["HEARTBEAT"] >= 1
    svc2 = Service(default_cfg, link, log=lambda text: None)  # type: ignore[arg-type]
    svc2.request_stop()
    assert svc2.run(10.0)["ticks"] == 0


def test_rate_timers_keep_their_common_phase_through_a_stall() -> None:
    """Timers started together stay on one grid after a stall (each skips whole periods): the
    25 Hz ODOMETRY then rides every other 50 Hz output tick instead of waking the loop itself.
    Re-phased to `now + period` each, they parted after one long tick (an alignment) and the
    loop woke 25 times a second more."""
    from companion.service.publisher import RateTimer

    fast, slow = RateTimer(50.0, 0.0), RateTimer(25.0, 0.0)
    assert fast.due(0.0) and slow.due(0.0)
    stall = 0.075  # one long tick
    assert fast.due(stall) and slow.due(stall)
    assert fast.next_s == pytest.approx(0.08) and slow.next_s == pytest.approx(0.08)
    for now in np.arange(0.08, 1.0, 0.02):
        fast_due, slow_due = fast.due(now + 1e-4), slow.due(now + 1e-4)
        assert fast_due
        assert not slow_due or fast_due
    assert slow.next_s == pytest.approx(fast.next_s) or slow.next_s == pytest.approx(fast.next_s + 0.02)


def test_the_collector_paused_for_start_up_runs_again_once_the_service_is_ready(default_cfg: Config) -> None:
    """`companion run` pauses the cyclic collector over its imports and start-up (``pause_gc``);
    the Service resumes it once it is built, so the loop collects as any process does.  A
    collector disabled by someone else stays disabled."""
    import gc

    from companion.process import pause_gc, resume_gc

    assert gc.isenabled()
    try:
        pause_gc()
        assert not gc.isenabled()
        Service(default_cfg, FakeLink(), log=lambda text: None)  # type: ignore[arg-type]
        assert gc.isenabled()
        resume_gc()  # nothing paused any more: no effect
        assert gc.isenabled()
        gc.disable()
        pause_gc()
        Service(default_cfg, FakeLink(), log=lambda text: None)  # type: ignore[arg-type]
        assert not gc.isenabled()  # not ours to enable
    finally:
        gc.enable()


def test_cli_gives_the_collector_back_to_every_command() -> None:
    """Every command but `run` starts with the collector on; a bad command line leaves it on."""
    import gc

    from companion import cli

    seen: list[bool] = []

    def check(args: Any) -> int:
        seen.append(gc.isenabled())
        return 0

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(cli, "cmd_check", check)  # build_parser takes the handler then
        assert cli.main(["check", "--config", "config/default.yaml"]) == 0
    assert seen == [True] and gc.isenabled()
    with pytest.raises(SystemExit):
        cli.main(["no-such-command"])
    assert gc.isenabled()
