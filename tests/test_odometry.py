"""ODOMETRY against ArduPilot's acceptance conditions, on the packets a live run really sends.

`companion run` (default config: ODOMETRY on, ``outputs.autopilot: ardupilot``) against
`companion sim` over loopback UDP for 10 s; the companion records everything it sends
(``link.tlog``) and the ODOMETRY packets are decoded from those wire bytes with pymavlink.  Each
test checks one condition of ArduPilot's handlers and cites the line (docs/design.md, "Autopilot
integration (ODOMETRY)", quotes them):

* libraries/GCS_MAVLink/GCS_Common.cpp ``GCS_MAVLINK::handle_odometry`` (:4011),
* libraries/AP_VisualOdom/AP_VisualOdom_MAV.cpp ``AP_VisualOdom_MAV::handle_pose_estimate`` (:28),
* libraries/AP_NavEKF3/AP_NavEKF3_Measurements.cpp ``NavEKF3_core::writeExtNavData`` (:1072).

``file:N`` is line N of the file at ArduPilot commit 2a929aeaf47cc8eec8ed4e9af2c57a3b0d5ffb0d
(2025-10-26; docs/design.md says where it was read).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from companion.estimator import quaternion as quat
from companion.estimator.euler import wrap_pi
from companion.mavlink.dialect import companion as dialect
from companion.mavlink.tlog import read_tlog
from companion.sim.run import scenario_config, simulate_scenario
from companion.sim.scenario import load_scenario
from tests.test_service_live import free_udp_ports, run_sim, start_service, write_config

DURATION_S = 10.0
SEED = 1
# ArduPilot parameters as the integration guide sets them.
VISO_YAW_M_NSE_RAD = math.radians(5.0)
VISO_QUAL_MIN = 20
EXT_NAV_INTERVAL_MIN_MS = 20  # AP_NavEKF3.h extNavIntervalMin_ms


@dataclass
class Live:
    odometry: list[Any]  # pymavlink ODOMETRY messages decoded from the sent bytes
    fc_imu_t_us: list[int]  # HIGHRES_IMU time_usec received from the flight controller
    score: dict[str, Any]
    truth_q_nb: np.ndarray
    dt_us: int


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Live]:
    tmp = tmp_path_factory.mktemp("odometry")
    tlog = tmp / "run.tlog"
    cfg = write_config(tmp / "companion.yaml", link={"tlog": str(tlog)})
    (port,) = free_udp_ports()
    service = start_service(cfg, f"udpin:127.0.0.1:{port}")
    try:
        score = run_sim(f"udpout:127.0.0.1:{port}", DURATION_S, tmp / "score.json", "--seed", str(SEED))
    finally:
        service.stop()
    odometry, fc_imu = [], []
    for _, msg in read_tlog(tlog):
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if msg.get_type() == "ODOMETRY" and src == (1, 191):
            odometry.append(msg)
        elif msg.get_type() == "HIGHRES_IMU" and src == (1, 1):
            fc_imu.append(int(msg.time_usec))
    # The simulator's truth (the same scenario, duration and seed it played).
    scen = replace(load_scenario("paper"), duration_s=DURATION_S)
    run = simulate_scenario(scen, scenario_config(scen, None, None), SEED)
    yield Live(odometry, fc_imu, score, run.truth.q_nb, round(1e6 / run.truth.sample_rate_hz))


def _pose_cov(msg: Any) -> list[float]:
    return [float(v) for v in msg.pose_covariance]


def _ardupilot_ang_err(msg: Any) -> float:
    """GCS_Common.cpp:4033: angErr = cbrtf(sq(cov[15]) + sq(cov[18]) + sq(cov[20]))."""
    c = _pose_cov(msg)
    return float(np.cbrt(c[15] ** 2 + c[18] ** 2 + c[20] ** 2))


def test_odometry_is_sent_at_its_rate(live: Live) -> None:
    """25 Hz (outputs.odometry_rate_hz) in the sensor time of its stamps, from the end of the
    alignment (2 s) to the end of the run: enough samples to judge the other conditions."""
    t = np.asarray([int(m.time_usec) for m in live.odometry]) * 1e-6
    assert t[0] == pytest.approx(2.0, abs=0.1) and len(t) > 150
    assert (len(t) - 1) / (t[-1] - t[0]) == pytest.approx(25.0, rel=0.1)


def test_mavlink2_packets(live: Live) -> None:
    """ODOMETRY (id 331) exists only in MAVLink 2: ArduPilot's parser needs the v2 frame (0xFD)."""
    assert all(m.get_msgbuf()[0] == 0xFD for m in live.odometry)


def test_frames_are_local_frd_and_body_frd(live: Live) -> None:
    """GCS_Common.cpp:4021–4025: ``if (m.frame_id !=
    MAV_FRAME_LOCAL_FRD || m.child_frame_id != MAV_FRAME_BODY_FRD) { return; }`` — anything else
    is dropped before it reaches the visual-odometry library."""
    assert {(m.frame_id, m.child_frame_id) for m in live.odometry} == {
        (dialect.MAV_FRAME_LOCAL_FRD, dialect.MAV_FRAME_BODY_FRD)}


def test_covariance_is_read_because_its_first_element_is_not_nan(live: Live) -> None:
    """GCS_Common.cpp:4031–4034: ``if (!isnan(m.pose_covariance[0])) { posErr = …;
    angErr = cbrtf(sq(m.pose_covariance[15])+sq(m.pose_covariance[18])+sq(m.pose_covariance[20])); }``
    — with [0] NaN both errors stay 0 and our variances are ignored."""
    for m in live.odometry:
        c = _pose_cov(m)
        assert all(math.isfinite(v) for v in c)
        assert c[0] > 0 and all(c[i] > 0 for i in (15, 18, 20))
        assert math.isfinite(_ardupilot_ang_err(m))


def test_position_is_finite_so_the_sample_is_not_dropped(live: Live) -> None:
    """AP_NavEKF3_Measurements.cpp:1076–1078: ``if (pos.is_nan() || isnan(posErr))
    { return; }`` — a NaN position drops the whole sample, yaw included.  posErr = cbrtf of the
    squared position variances (finite), constrained to [VISO_POS_M_NSE, 100] by
    AP_VisualOdom_MAV.cpp:42."""
    for m in live.odometry:
        assert all(math.isfinite(v) for v in (m.x, m.y, m.z))
        c = _pose_cov(m)
        assert math.isfinite(float(np.cbrt(c[0] ** 2 + c[6] ** 2 + c[11] ** 2)))


def test_quaternion_and_angle_error_are_not_nan_so_yaw_is_fused(live: Live) -> None:
    """AP_NavEKF3_Measurements.cpp:1112: ``if (!quat.is_nan() && !isnan(angErr))``
    the yaw of ``quat.to_euler`` (:1115) is stored with ``yawAngErr = MAX(angErr, radians(5.0f))`` (:1118).
    The quaternion is a unit q_nb (body FRD → NED), scalar first, as MAVLink defines ODOMETRY.q."""
    for m in live.odometry:
        q = np.asarray(m.q, dtype=float)
        assert np.all(np.isfinite(q)) and abs(float(np.linalg.norm(q)) - 1.0) < 1e-5


def test_heading_is_ours_and_within_three_sigma_of_the_truth(live: Live) -> None:
    """The yaw ArduPilot takes (3-2-1 Euler yaw of q, AP_NavEKF3_Measurements.cpp:1115–1119) is the truth's to
    within 3 σ of the variance we put in pose_covariance[20]."""
    ok = 0
    for m in live.odometry:
        k = min(int(m.time_usec) // live.dt_us, live.truth_q_nb.shape[0] - 1)
        yaw = quat.to_euler(np.asarray(m.q, dtype=float))[2]
        err = float(wrap_pi(np.asarray(yaw - quat.to_euler(live.truth_q_nb[k])[2])))
        ok += abs(err) <= 3.0 * math.sqrt(_pose_cov(m)[20])
    assert ok >= 0.99 * len(live.odometry)


def test_quality_passes_viso_qual_min(live: Live) -> None:
    """AP_VisualOdom_MAV.cpp:49: ``bool consume = (_quality >= _frontend.get_quality_min());`` —
    below VISO_QUAL_MIN the sample is logged and not fused.  While running our quality is ≥ 20
    (σ_yaw ≤ 5 deg), the VISO_QUAL_MIN the guide sets; -1 (failed) never appears in a clean run."""
    assert all(VISO_QUAL_MIN <= m.quality <= 100 for m in live.odometry)


def test_angle_error_within_the_range_kept(live: Live) -> None:
    """AP_VisualOdom_MAV.cpp:43: ``angErr = constrain_float(angErr, _frontend.get_yaw_noise(),
    1.5f);`` — our angErr is below 1.5 rad, so what is fused is max(VISO_YAW_M_NSE, 5 deg)
    (AP_NavEKF3_Measurements.cpp:1118), never more than our own σ_yaw would allow."""
    for m in live.odometry:
        ang = _ardupilot_ang_err(m)
        assert ang < 1.5
        used = max(min(max(ang, VISO_YAW_M_NSE_RAD), 1.5), math.radians(5.0))
        assert used >= math.sqrt(_pose_cov(m)[20])


def test_stamps_are_at_least_20_ms_apart(live: Live) -> None:
    """AP_NavEKF3_Measurements.cpp:1082–1083: ``if (((timeStamp_ms - extNavMeasTime_ms) <
    frontend->extNavIntervalMin_ms) || !statesInitialised) { return; }`` with
    extNavIntervalMin_ms = 20 (AP_NavEKF3.h:509): a sample closer than 20 ms to the previous one is dropped."""
    t_ms = np.asarray([int(m.time_usec) for m in live.odometry]) / 1000.0
    assert np.all(np.diff(t_ms) >= EXT_NAV_INTERVAL_MIN_MS + 1)


def test_stamps_are_in_the_flight_controllers_time_base(live: Live) -> None:
    """GCS_Common.cpp:4036: ``correct_offboard_timestamp_usec_to_ms(m.time_usec,
    …)`` maps the sender's clock to ArduPilot's with a jitter filter that expects a steadily
    increasing µs clock; ours is the flight controller's own HIGHRES_IMU time_usec."""
    t = np.asarray([int(m.time_usec) for m in live.odometry])
    assert np.all(np.diff(t) > 0)
    assert live.fc_imu_t_us[0] <= t[0] and t[-1] <= live.fc_imu_t_us[-1] + 2_000


def test_reset_counter_steady_without_realignment(live: Live) -> None:
    """AP_NavEKF3_Measurements.cpp:1090–1091: a new reset time (from
    get_reset_timestamp_ms(reset_counter), AP_VisualOdom_MAV.cpp:51, which takes a new time when the
    counter changes, AP_VisualOdom_Backend.cpp:86–88) marks the sample as a reset;
    the counter changes only on a re-alignment or an attitude jump, none of which happen here."""
    assert {m.reset_counter for m in live.odometry} == {0}


def test_odometry_age_is_what_the_delay_parameter_should_be(live: Live, tmp_path: Path) -> None:
    """VISO_DELAY_MS (AP_VisualOdom_MAV.cpp:51 passes get_delay_ms() to writeExtNavData, which
    subtracts it, AP_NavEKF3_Measurements.cpp:1101): the sample instant to arrival, measured by the
    simulator, is a few ms (median; on a loaded machine the tail grows)."""
    age = live.score["odometry_age_ms"]
    assert age["n"] == len(live.odometry)
    assert 0.0 < age["p50"] < 15.0
