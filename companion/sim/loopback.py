"""`companion sim`: play the flight controller and the accelerometer board in real time, score
the companion's outputs against the simulated truth.

Roles on the link (all from system 1):

* flight controller (component 1): HIGHRES_IMU (id 0) at ``--gyro-rate`` with gyro and
  accelerometer, each the boxcar average of the 5 kHz simulated samples over one gyro period
  (that keeps the white-noise density right) stamped at the period's centre and sent when the
  period ends; ATTITUDE (the truth, as a flight controller's own estimate would be) at the start
  and at 1 Hz; HEARTBEAT at 1 Hz, and GLOBAL_POSITION_INT with it when the scenario gives the
  filter its latitude (``latitude_given``: the companion then removes the Earth rate there);
* accelerometer board (component 158, MAV_COMP_ID_PERIPHERAL): ACCEL_ARRAY batches of
  ``--accel-batch`` samples of every channel, time_usec = the first sample, sent when the last
  sample of the batch is taken (``--no-accel-board``: not played, another program plays it);
* optionally (``--sim-state-rate``) SIM_STATE from the flight controller, as ArduPilot's SITL
  sends it: the true attitude (q1..q4 and Euler), the true body rates (rad/s) and the specific
  force at the reference point (body FRD, m/s²); position and velocity are not simulated (0);
  the flight controller then also answers PARAM_SET / PARAM_REQUEST_READ addressed to it from a
  small parameter store (PARAM_VALUE back), so a tool that configures an autopilot can run
  against the simulator.

Each device stamps with its own clock (``companion.sim.clocks.DeviceClock``, from the scenario's
``clocks`` section and the ``--fc-*``/``--array-*`` options): offset, drift, jitter, µs
rounding, a reboot, a transport delay.  By default both clocks are ideal and identical: µs since
the start of the simulation (like a flight controller's boot time).  With ``--timesync`` the
flight controller answers the companion's TIMESYNC requests in its own clock (at once, without
its transport delay; not while rebooting or before its clock reads 0).  All data are generated
before playing; sending follows a schedule on
the monotonic clock (late sends are caught up, never skipped, and the lag is reported).  Before
playing, the simulator pings the companion (PARAM_REQUEST_READ of CMP_METHOD) until it answers,
so the companion is known to be listening and to route its replies back.

Scores (returned and written to ``--score`` as JSON):

* attitude error over time and at the end: each ATTITUDE_QUATERNION is matched to the truth
  sample at its stamp, read on the flight controller's clock (its ms stamp is refined with the µs
  stamp of the HIGHRES_IMU the companion sends just before it in the same tick), then
  ``sim.scores.attitude_errors`` aligned at the first output (as the replay scores do);
* heading (yaw) error of the compensated attitude, and of the raw gyro integrated without
  correction from the true initial attitude, for comparison;
* bias error: GYRO_DRIFT_ESTIMATE (once running) minus the simulated total gyro bias;
* output rates per message type, measured on arrival: (n - 1) / (last - first), over the whole
  run and over its last 5 s;
* latency: arrival time of an output minus the send time of the ACCEL_ARRAY carrying the sample
  it is stamped with (the newest sample it includes), p50/p95/p99/max in ms;
* ODOMETRY age: its arrival time minus the instant of the sample it is stamped with (what an
  autopilot's VISO_DELAY_MS / EKF2_EV_DELAY should be, plus the autopilot link's own transit);
* what the companion reports: samples dropped, late, tick overruns (SYS_STATUS errors_count1..3),
  the worst drop rate, its STATUSTEXTs; and the sample counts sent and received.
"""

from __future__ import annotations

import json
import sys
import time
from collections import Counter, defaultdict
from collections.abc import Mapping
from dataclasses import asdict, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.config import signing_key
from companion.errors import ConfigError, InputDataError, LinkError
from companion.estimator import attitude as att
from companion.estimator import quaternion as quat
from companion.estimator.methods import Method
from companion.mavlink import messages as mm
from companion.mavlink.link import Link, open_link
from companion.records import mutable_record, record
from companion.sim.clocks import IDEAL_CLOCK, DeviceClock, parse_clock, relative
from companion.sim.run import SimulatedRun, scenario_config, simulate_scenario
from companion.sim.scenario import load_scenario
from companion.sim.scores import attitude_errors

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]

SYSTEM_ID = 1
FC_COMPONENT = 1
ARRAY_COMPONENT = 158  # MAV_COMP_ID_PERIPHERAL
COMPANION_COMPONENT = 191
FC_IMU_ID = 0

_KIND_ATTITUDE, _KIND_GYRO, _KIND_ACCEL, _KIND_HEARTBEAT, _KIND_SIM_STATE = 0, 1, 2, 3, 4
_HANDSHAKE_TIMEOUT_S = 20.0
_HANDSHAKE_PERIOD_S = 0.25
_LINGER_S = 0.5  # keep listening after the last send, for the outputs still on their way
_LEAD_S = 0.05  # schedule starts this long after the handshake
_DRAIN_EVERY = 32  # drain the link at least every this many sends (when running late)
_RAW_WINDOW = 10  # gyro samples per rotation vector when integrating the raw gyro
_TAIL_S = 5.0  # the final stretch over which output_rate_hz_last_5s is measured
CLOCK_SEED = 0xC10C  # the clocks' jitter draws from its own generator: the sensors' stay as replay's


@record
class Plan:
    """Everything to send, generated up front, and when (s from the start of playing)."""

    run: SimulatedRun
    fs_hz: float
    dt_us: int
    decimation: int  # simulated samples per gyro message
    batch: int
    gyro_t_us: IntArray  # flight controller's stamps
    gyro_rad_s: Array
    fc_accel_m_s2: Array
    gyro_send_s: Array
    accel_t_us: IntArray  # board's stamp of the first sample of each batch sent
    accel_send_s: Array
    attitude_index: IntArray  # truth sample of each ATTITUDE
    attitude_send_s: Array
    heartbeat_send_s: Array
    accel_batch: IntArray = field(default_factory=lambda: np.empty(0, dtype=np.int64))  # batch number
    attitude_t_us: IntArray = field(default_factory=lambda: np.empty(0, dtype=np.int64))  # FC stamps
    n_batches: int = 0  # batches in the run (sent or not)
    fc_clock: DeviceClock = IDEAL_CLOCK
    array_clock: DeviceClock = IDEAL_CLOCK
    timesync: bool = False
    sim_state_index: IntArray = field(default_factory=lambda: np.empty(0, dtype=np.int64))
    sim_state_send_s: Array = field(default_factory=lambda: np.empty(0))
    accel_board: bool = True  # play the accelerometer board (ACCEL_ARRAY)


@mutable_record
class Received:
    """The companion's outputs as they arrived (times in s since the start of playing)."""

    counts: Counter[str] = field(default_factory=Counter)
    arrivals: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    att_t_us: list[int] = field(default_factory=list)
    att_q: list[tuple[float, float, float, float]] = field(default_factory=list)
    att_arrival: list[float] = field(default_factory=list)
    att_paired: list[bool] = field(default_factory=list)
    imu_t_us: list[int] = field(default_factory=list)
    imu_arrival: list[float] = field(default_factory=list)
    drift: list[mm.DriftEstimate] = field(default_factory=list)
    drift_arrival: list[float] = field(default_factory=list)
    status: list[mm.SysStatus] = field(default_factory=list)
    texts: list[tuple[float, str]] = field(default_factory=list)
    params: dict[str, float] = field(default_factory=dict)
    last_imu_t_us: int | None = None
    odom_t_us: list[int] = field(default_factory=list)
    odom_arrival: list[float] = field(default_factory=list)


def _integer_ratio(a: float, b: float, what: str) -> int:
    r = a / b
    n = round(r)
    if n < 1 or abs(r - n) > 1e-9 * max(1.0, r):
        raise ConfigError(f"{what}: {b:g} does not divide {a:g} (need a whole number of samples)")
    return n


def make_plan(run: SimulatedRun, gyro_rate_hz: float, accel_batch: int, *, fc_clock: DeviceClock = IDEAL_CLOCK,
              array_clock: DeviceClock = IDEAL_CLOCK, timesync: bool = False,
              rng: np.random.Generator | None = None, sim_state_hz: float = 0.0, accel_board: bool = True) -> Plan:
    fs = run.truth.sample_rate_hz
    dt_us_f = 1e6 / fs
    dt_us = round(dt_us_f)
    if abs(dt_us - dt_us_f) > 1e-6:
        raise ConfigError(f"sample_rate_hz: {fs:g} Hz is not a whole number of µs per sample")
    if not gyro_rate_hz > 0:
        raise ConfigError(f"--gyro-rate: must be > 0, got {gyro_rate_hz:g}")
    D = _integer_ratio(fs, gyro_rate_hz, "--gyro-rate")
    m = run.meas.accel_m_s2.shape[1]
    if not 1 <= accel_batch <= mm.ACCEL_ARRAY_CAPACITY // m:
        raise ConfigError(f"--accel-batch: must be 1..{mm.ACCEL_ARRAY_CAPACITY // m} for {m} channels, "
                          f"got {accel_batch}")
    n = run.truth.t_s.shape[0]
    dt = 1.0 / fs
    n_g = n // D
    gyro = run.meas.gyro_rad_s[:n_g * D].reshape(n_g, D, 3).mean(axis=1)
    fc = run.meas.fc_accel_m_s2[:n_g * D].reshape(n_g, D, 3).mean(axis=1)
    j = np.arange(n_g, dtype=np.int64)
    gyro_truth_s = (j * D + (D - 1) / 2.0) * dt
    gyro_send = (j * D + D - 1) * dt
    n_b = n // accel_batch
    b = np.arange(n_b, dtype=np.int64)
    accel_send = (b * accel_batch + accel_batch - 1) * dt
    n_att = int((n - 1) * dt) + 1
    k = np.arange(n_att, dtype=np.int64)
    att_index = np.minimum(np.round(k * fs).astype(np.int64), n - 1)
    heartbeat_send = k.astype(float) + 0.5
    rng_fc, rng_array = (rng if rng is not None else np.random.default_rng(CLOCK_SEED)).spawn(2)
    if fc_clock.ideal:
        gyro_t = np.round((j * D + (D - 1) / 2.0) * dt_us).astype(np.int64)
        att_t = att_index * dt_us
    else:
        gyro_t = fc_clock.stamps_us(gyro_truth_s, rng_fc)
        att_t = fc_clock.stamps_us(att_index * dt, rng_fc)
    accel_first_s = b * accel_batch * dt
    accel_t = b * accel_batch * dt_us if array_clock.ideal else array_clock.stamps_us(accel_first_s, rng_array)
    # A rebooting device samples and sends nothing; every message leaves `delay` late.
    g_on = ~fc_clock.silent(gyro_send)
    a_on = ~array_clock.silent(accel_send)
    att_on = ~fc_clock.silent(att_index * dt)
    hb_on = ~fc_clock.silent(heartbeat_send)
    if sim_state_hz < 0:
        raise ConfigError(f"--sim-state-rate: must be >= 0, got {sim_state_hz:g}")
    if sim_state_hz > 0:
        S = _integer_ratio(fs, sim_state_hz, "--sim-state-rate")
        ss_index = np.arange(0, n, S, dtype=np.int64)
    else:
        ss_index = np.empty(0, dtype=np.int64)
    return Plan(run, fs, dt_us, D, accel_batch, gyro_t[g_on], gyro[g_on], fc[g_on],
                gyro_send[g_on] + fc_clock.delay_s, accel_t[a_on], accel_send[a_on] + array_clock.delay_s,
                att_index[att_on], att_index[att_on] * dt + fc_clock.delay_s,
                heartbeat_send[hb_on] + fc_clock.delay_s, b[a_on], att_t[att_on], n_b, fc_clock, array_clock,
                timesync, ss_index, ss_index.astype(float) * dt, accel_board)


def schedule(p: Plan) -> tuple[Array, IntArray, IntArray, IntArray]:
    """Every message of the plan: (send times, kinds, index within the kind, order to send them)."""
    accel_send = p.accel_send_s if p.accel_board else np.empty(0)
    streams = (p.attitude_send_s, p.gyro_send_s, accel_send, p.heartbeat_send_s, p.sim_state_send_s)
    times = np.concatenate(streams)
    kinds = np.concatenate([np.full(a.shape[0], kind) for a, kind in zip(
        streams, (_KIND_ATTITUDE, _KIND_GYRO, _KIND_ACCEL, _KIND_HEARTBEAT, _KIND_SIM_STATE), strict=True)])
    index = np.concatenate([np.arange(a.shape[0]) for a in streams])
    return times, kinds, index, np.lexsort((kinds, times))


def event_messages(p: Plan, mav: Any, kind: int, i: int, target_s: float) -> list[tuple[Any, str, int]]:
    """The messages (message, name, sending component) of event `i` of `kind`, due at `target_s`."""
    truth, run = p.run.truth, p.run
    if kind == _KIND_GYRO:
        return [(mm.encode_highres_imu(mav, int(p.gyro_t_us[i]), p.gyro_rad_s[i].tolist(),
                                       p.fc_accel_m_s2[i].tolist(), FC_IMU_ID), "HIGHRES_IMU", FC_COMPONENT)]
    if kind == _KIND_ACCEL:
        B = p.batch
        nb = int(p.accel_batch[i]) if p.accel_batch.size else i
        samples = run.meas.accel_m_s2[nb * B:(nb + 1) * B].tolist()
        return [(mm.encode_accel_array(mav, int(p.accel_t_us[i]), p.dt_us, samples), "ACCEL_ARRAY", ARRAY_COMPONENT)]
    if kind == _KIND_ATTITUDE:
        k = int(p.attitude_index[i])
        t_att = int(p.attitude_t_us[i]) if p.attitude_t_us.size else k * p.dt_us
        return [(mm.encode_attitude(mav, t_att, truth.q_nb[k].tolist(), truth.omega_b_rad_s[k].tolist()),
                 "ATTITUDE", FC_COMPONENT)]
    if kind == _KIND_SIM_STATE:
        k = int(p.sim_state_index[i])
        return [(mm.encode_sim_state(mav, truth.q_nb[k].tolist(), truth.omega_b_rad_s[k].tolist(),
                                     truth.f_b_m_s2[k].tolist()), "SIM_STATE", FC_COMPONENT)]
    out = [(mm.encode_heartbeat(mav, mm.HEALTH_CODES["ok"]), "HEARTBEAT", FC_COMPONENT)]
    lat = run.scenario.latitude_deg
    if run.scenario.latitude_given and lat is not None:  # the autopilot's position, 1 Hz
        out.append((mm.encode_global_position_int(mav, round(target_s * 1e6), lat), "GLOBAL_POSITION_INT",
                    FC_COMPONENT))
    return out


class Player:
    """Sends the plan on schedule over one Link and records what comes back."""

    def __init__(self, plan: Plan, link: Link, progress: bool) -> None:
        self.plan = plan
        self.link = link
        self.progress = progress
        self.rx = Received()
        self.t0 = time.monotonic()
        self.accel_sent_s = np.full(max(plan.n_batches, plan.accel_t_us.shape[0]), np.nan)  # per batch number
        self.send_lag_s: list[float] = []
        self.sent: Counter[str] = Counter()
        self.playing = False  # TIMESYNC is answered only once the clocks run (during play)
        self.fc_params: dict[str, float] = {}

    def _now(self) -> float:
        return time.monotonic() - self.t0

    # -----------------------------------------------------------------------------------------

    def _send(self, msg: Any, name: str, component: int = FC_COMPONENT) -> None:
        mav = self.link.mav
        if component != FC_COMPONENT:
            # The accelerometer board is another component of the vehicle, on the same link.
            mav.srcComponent = component
            try:
                self.link.send(msg)
            finally:
                mav.srcComponent = FC_COMPONENT
        else:
            self.link.send(msg)
        self.sent[name] += 1

    def receive(self) -> None:
        now = self._now()
        rx = self.rx
        for msg in self.link.recv_all(10_000):
            system, component = mm.message_source(msg)
            if self.plan.sim_state_index.size and mm.message_name(msg) in ("PARAM_SET", "PARAM_REQUEST_READ"):
                self._fc_param(msg)
            if system != SYSTEM_ID or component != COMPANION_COMPONENT:
                continue
            name = mm.message_name(msg)
            if name == "ODOMETRY":
                rx.odom_t_us.append(mm.odometry_time_usec(msg))
                rx.odom_arrival.append(now)
            rx.counts[name] += 1
            if name == "TIMESYNC":
                self._timesync(msg)
                continue
            rx.arrivals[name].append(now)
            try:
                item = mm.decode(msg)
                ctl = None if item is not None else mm.decode_control(msg)
            except mm.MessageError:
                rx.counts["MALFORMED"] += 1
                continue
            if isinstance(item, mm.ImuSample):
                rx.last_imu_t_us = item.t_us
                rx.imu_t_us.append(item.t_us)
                rx.imu_arrival.append(now)
            elif isinstance(item, mm.AttitudeSample) and name == "ATTITUDE_QUATERNION":
                t_us = item.t_us
                paired = rx.last_imu_t_us is not None and rx.last_imu_t_us // 1000 == t_us // 1000
                rx.att_t_us.append(rx.last_imu_t_us if paired and rx.last_imu_t_us is not None else t_us)
                rx.att_paired.append(paired)
                rx.att_q.append(item.q_nb)
                rx.att_arrival.append(now)
            elif isinstance(item, mm.DriftEstimate):
                rx.drift.append(item)
                rx.drift_arrival.append(now)
            elif isinstance(ctl, mm.SysStatus):
                rx.status.append(ctl)
            elif isinstance(ctl, mm.StatusText):
                rx.texts.append((round(now, 3), ctl.text))
            elif isinstance(ctl, mm.ParamValue):
                rx.params[ctl.name] = ctl.value

    def _timesync(self, msg: Any) -> None:
        """Answer a TIMESYNC request as the flight controller would: its clock, in ns."""
        if not (self.plan.timesync and self.playing):
            return
        try:
            ts = mm.decode_control(msg)
        except mm.MessageError:
            self.rx.counts["MALFORMED"] += 1
            return
        if not isinstance(ts, mm.Timesync) or not ts.is_request:
            return
        now = self._now()
        clock = self.plan.fc_clock
        if bool(clock.silent(np.array([now]))[0]):
            return
        fc_us = round(clock.clock_now_s(now) * 1e6)  # µs resolution, as micros64()·1000
        if fc_us <= 0:
            return  # not booted yet: its clock does not run
        self._send(mm.encode_timesync(self.link.mav, fc_us * 1000, ts.ts1_ns), "TIMESYNC")

    def _fc_param(self, msg: Any) -> None:
        """The flight controller's parameter store: PARAM_SET / PARAM_REQUEST_READ addressed to it."""
        try:
            ctl = mm.decode_control(msg)
        except mm.MessageError:
            return
        if not isinstance(ctl, mm.ParamSet | mm.ParamRequestRead):
            return
        if ctl.target_system != SYSTEM_ID or ctl.target_component != FC_COMPONENT or not ctl.name:
            return
        if isinstance(ctl, mm.ParamSet):
            self.fc_params[ctl.name] = ctl.value
        if ctl.name in self.fc_params:
            names = sorted(self.fc_params)
            self._send(mm.encode_param_value(self.link.mav, ctl.name, self.fc_params[ctl.name],
                                             names.index(ctl.name), len(names)), "PARAM_VALUE")

    def handshake(self) -> None:
        """Ping the companion until it answers (it then knows where to send its outputs)."""
        deadline = time.monotonic() + _HANDSHAKE_TIMEOUT_S
        mav = self.link.mav
        while time.monotonic() < deadline:
            self._send(mm.encode_heartbeat(mav, mm.HEALTH_CODES["ok"]), "HEARTBEAT")
            self._send(mm.encode_param_request_read(mav, SYSTEM_ID, COMPANION_COMPONENT, "CMP_METHOD"),
                       "PARAM_REQUEST_READ")
            until = time.monotonic() + _HANDSHAKE_PERIOD_S
            while (remaining := until - time.monotonic()) > 0:
                if self.link.wait_readable(remaining):
                    self.receive()
                    if "CMP_METHOD" in self.rx.params:
                        return
        raise LinkError(f"{self.link.url}: no answer from a companion (system {SYSTEM_ID} component "
                        f"{COMPANION_COMPONENT}) within {_HANDSHAKE_TIMEOUT_S:g} s")

    def play(self) -> None:
        p = self.plan
        times, kinds, index, order = schedule(p)
        mav = self.link.mav
        self.rx = Received()  # the handshake's replies are not outputs
        self.t0 = time.monotonic() + _LEAD_S
        self.playing = True
        next_progress = 1.0
        since_drain = 0
        for e in order:
            target = float(times[e])
            while (remaining := target - self._now()) > 0:
                if self.link.wait_readable(remaining):
                    self.receive()
                    since_drain = 0
            kind, i = int(kinds[e]), int(index[e])
            for msg, name, component in event_messages(p, mav, kind, i, target):
                self._send(msg, name, component)
                if kind == _KIND_ACCEL:
                    self.accel_sent_s[int(p.accel_batch[i]) if p.accel_batch.size else i] = self._now()
            self.send_lag_s.append(self._now() - target)
            since_drain += 1
            if since_drain >= _DRAIN_EVERY:
                self.receive()
                since_drain = 0
            if self.progress and target >= next_progress:
                sys.stderr.write(f"\rsim: {target:6.1f} / {times[order[-1]]:.1f} s")
                sys.stderr.flush()
                next_progress += 1.0
        end = self._now() + _LINGER_S
        while (remaining := end - self._now()) > 0:
            if self.link.wait_readable(remaining):
                self.receive()
        if self.progress:
            sys.stderr.write("\n")


# A recorded packet's arrival stamp: its send time plus this (µs), as a link would record it.
_RECORD_LATENCY_US = 300
_TLOG_LINK_BITS = 3  # the two low bits of a tlog stamp are mavutil's link number: 0


def write_tlog(plan: Plan, path: str, start_unix_us: int) -> int:
    """Write what a companion's ``link.tlog`` records of `plan` (the flight controller's and the
    board's messages, stamped at their send time plus a fixed latency from `start_unix_us`),
    without playing it in real time; returns the number of records."""
    from companion.mavlink.dialect import companion as dialect
    from companion.mavlink.tlog import TlogWriter

    times, kinds, index, order = schedule(plan)
    mav = dialect.MAVLink(None, srcSystem=SYSTEM_ID, srcComponent=FC_COMPONENT)
    mav.WIRE_PROTOCOL_VERSION = dialect.WIRE_PROTOCOL_VERSION
    records = 0
    with TlogWriter(path) as w:
        for e in order:
            target = float(times[e])
            stamp = (start_unix_us + round(target * 1e6) + _RECORD_LATENCY_US) & ~_TLOG_LINK_BITS
            for msg, _, component in event_messages(plan, mav, int(kinds[e]), int(index[e]), target):
                mav.srcComponent = component
                w.write(stamp, msg.pack(mav))
                mav.seq = (mav.seq + 1) % 256
                records += 1
    return records


# ---------------------------------------------------------------------------------------------
# Scores


def _percentiles_ms(values_s: list[float] | Array) -> dict[str, float | int | None]:
    v = np.asarray(values_s, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"n": 0, "p50": None, "p95": None, "p99": None, "max": None}
    p50, p95, p99 = np.percentile(v, [50, 95, 99]) * 1e3
    return {"n": int(v.size), "p50": round(float(p50), 3), "p95": round(float(p95), 3),
            "p99": round(float(p99), 3), "max": round(float(np.max(v)) * 1e3, 3)}


def _rate_hz(arrivals: list[float]) -> float | None:
    if len(arrivals) < 2 or arrivals[-1] <= arrivals[0]:
        return None
    return round((len(arrivals) - 1) / (arrivals[-1] - arrivals[0]), 3)


def truth_index(plan: Plan, t_us: list[int] | IntArray, seen_s: list[float] | Array) -> IntArray:
    """Truth sample of stamps in the flight controller's time base (seen at `seen_s`)."""
    t = np.asarray(t_us, dtype=np.int64)
    if plan.fc_clock.ideal:
        return np.asarray(t // plan.dt_us, dtype=np.int64)
    truth_s = plan.fc_clock.to_truth_s(t.astype(float), np.asarray(seen_s, dtype=float))
    # The nearest sample: a stamp is the sample's clock reading, rounded or truncated to the µs.
    return np.asarray(np.round(truth_s * plan.fs_hz), dtype=np.int64)


def _latencies(plan: Plan, sent_s: Array, t_us: list[int], arrival: list[float]) -> Array:
    if not t_us:
        return np.empty(0)
    k = truth_index(plan, t_us, arrival)
    batch = k // plan.batch
    ok = (batch >= 0) & (batch < sent_s.shape[0])
    out = np.full(k.shape[0], np.nan)
    out[ok] = np.asarray(arrival, dtype=float)[ok] - sent_s[batch[ok]]
    return out


def _raw_heading(plan: Plan, until_index: int) -> tuple[float | None, float | None]:
    """Yaw error of the raw gyro integrated from the true initial attitude, at `until_index`."""
    truth = plan.run.truth
    D, M = plan.decimation, _RAW_WINDOW
    n_w = plan.gyro_rad_s.shape[0] // M
    if n_w == 0:
        return None, None
    q = att.integrate_rates(truth.q_nb[0], plan.gyro_rad_s[:n_w * M], D / plan.fs_hz, M)
    end_index = np.minimum((np.arange(1, n_w + 1) * M * D) - 1, truth.t_s.shape[0] - 1)
    keep = end_index <= until_index
    if not keep.any():
        return None, None
    q_true = np.vstack((truth.q_nb[0][None, :], truth.q_nb[end_index[keep]]))
    errs = attitude_errors(q_true, np.vstack((truth.q_nb[0][None, :], q[keep])), align_index=0)
    yaw = errs.rpy_deg[1:, 2]
    return round(float(yaw[-1]), 4), round(float(np.max(np.abs(yaw))), 4)


def score(plan: Plan, player: Player) -> dict[str, Any]:
    rx, run = player.rx, plan.run
    truth = run.truth
    n = truth.t_s.shape[0]
    out: dict[str, Any] = {}
    if rx.att_q:
        idx = np.clip(truth_index(plan, rx.att_t_us, rx.att_arrival), 0, n - 1)
        q_est = np.asarray(rx.att_q, dtype=float)
        errs = attitude_errors(truth.q_nb[idx], q_est, align_index=0)
        absolute = np.rad2deg(quat.error_angle_rad(truth.q_nb[idx], q_est))
        t_s = truth.t_s[idx]
        step = max(1, round(len(idx) / max(1.0, float(t_s[-1] - t_s[0]))))  # about one point a second
        out["attitude_error_deg"] = {
            "final": {"roll": round(float(errs.rpy_deg[-1, 0]), 4), "pitch": round(float(errs.rpy_deg[-1, 1]), 4),
                      "yaw": round(float(errs.rpy_deg[-1, 2]), 4), "angle": round(float(errs.angle_deg[-1]), 4)},
            "max_angle": round(float(np.max(errs.angle_deg)), 4),
            "rms_angle": round(float(np.sqrt(np.mean(errs.angle_deg ** 2))), 4),
            "absolute_final_angle": round(float(absolute[-1]), 4),
            "first_output_s": round(float(t_s[0]), 3), "last_output_s": round(float(t_s[-1]), 3),
            "paired_stamps": round(float(np.mean(rx.att_paired)), 4),
            "series": [[round(float(t_s[i]), 2), round(float(errs.angle_deg[i]), 4),
                        round(float(errs.rpy_deg[i, 2]), 4)] for i in range(0, len(idx), step)],
        }
        raw_final, raw_max = _raw_heading(plan, int(idx[-1]))
        out["heading_error_deg"] = {
            "compensated_final": round(float(errs.rpy_deg[-1, 2]), 4),
            "compensated_max": round(float(np.max(np.abs(errs.rpy_deg[:, 2]))), 4),
            "raw_final": raw_final, "raw_max": raw_max}
    else:
        out["attitude_error_deg"] = None
        out["heading_error_deg"] = None
    running = [d for d in rx.drift if d.health in (mm.HEALTH_CODES["ok"], mm.HEALTH_CODES["degraded"])]
    if running:
        seen = [a for d, a in zip(rx.drift, rx.drift_arrival, strict=True)
                if d.health in (mm.HEALTH_CODES["ok"], mm.HEALTH_CODES["degraded"])]
        idx = np.clip(truth_index(plan, [d.t_us for d in running], seen), 0, n - 1)
        est = np.asarray([d.gyro_bias_rad_s for d in running], dtype=float)
        err = np.rad2deg(est - run.meas.sensor_truth.gyro_bias_rad_s[idx])
        half = err[len(err) // 2:]
        out["bias_error_deg_s"] = {
            "final": [round(float(v), 5) for v in err[-1]],
            "final_norm": round(float(np.linalg.norm(err[-1])), 5),
            "rms_second_half": round(float(np.sqrt(np.mean(half ** 2))), 5),
            "final_std": [round(float(v), 5) for v in np.rad2deg(running[-1].gyro_bias_std_rad_s)],
            "true_bias_deg_s": [round(float(v), 5) for v in np.rad2deg(run.meas.sensor_truth.gyro_bias_rad_s[idx[-1]])],
        }
    else:
        out["bias_error_deg_s"] = None
    first = rx.drift[0] if rx.drift else None
    out["first_drift_estimate"] = None if first is None else {
        "t_us": first.t_us, "gyro_bias_rad_s": list(first.gyro_bias_rad_s), "health": first.health}
    out["output_rate_hz"] = {name: _rate_hz(times) for name, times in sorted(rx.arrivals.items())}
    # The rates at the end (a parameter change during the run shows here).
    end = max((t[-1] for t in rx.arrivals.values() if t), default=0.0)
    out["output_rate_hz_last_5s"] = {name: _rate_hz([t for t in times if t >= end - _TAIL_S])
                                     for name, times in sorted(rx.arrivals.items())}
    # The longest silence of the attitude outputs once they started (a reboot of a device shows here).
    att_times = np.asarray(rx.arrivals.get("ATTITUDE_QUATERNION", []), dtype=float)
    out["max_attitude_gap_s"] = round(float(np.max(np.diff(att_times))), 4) if att_times.size > 1 else None
    lat_imu = _latencies(plan, player.accel_sent_s, rx.imu_t_us, rx.imu_arrival)
    paired = np.asarray(rx.att_paired, dtype=bool)
    lat_att = _latencies(plan, player.accel_sent_s, rx.att_t_us, rx.att_arrival)[paired] if rx.att_t_us else np.empty(0)
    lat_drift = _latencies(plan, player.accel_sent_s, [d.t_us for d in rx.drift], rx.drift_arrival)
    out["latency_ms"] = {"all": _percentiles_ms(np.concatenate((lat_imu, lat_att, lat_drift))),
                         "HIGHRES_IMU": _percentiles_ms(lat_imu), "ATTITUDE_QUATERNION": _percentiles_ms(lat_att),
                         "GYRO_DRIFT_ESTIMATE": _percentiles_ms(lat_drift)}
    out["odometry_age_ms"] = _percentiles_ms(np.asarray(rx.odom_arrival, dtype=float)
                                             - np.asarray(rx.odom_t_us, dtype=float) * 1e-6)
    last = rx.status[-1] if rx.status else None
    out["companion"] = {
        "samples_dropped": last.errors_count[0] if last else None,
        "late_or_duplicate": last.errors_count[1] if last else None,
        "tick_overruns": last.errors_count[2] if last else None,
        "rejected_windows": last.errors_count[3] if last else None,
        "max_drop_rate": max((s.drop_rate_fraction for s in rx.status), default=None),
        "load": last.load_fraction if last else None,
        "final_health": running[-1].health if running else (rx.drift[-1].health if rx.drift else None),
        "statustext": rx.texts[:50],
    }
    out["sent"] = dict(sorted(player.sent.items())) | {
        "accel_samples": int(np.count_nonzero(np.isfinite(player.accel_sent_s))) * plan.batch}
    out["received"] = dict(sorted(rx.counts.items()))
    out["sim_send_lag_ms"] = _percentiles_ms(player.send_lag_s)
    return out


# ---------------------------------------------------------------------------------------------


def run_loopback(scenario: str, *, link_url: str, duration_s: float | None = None, seed: int = 1,
                 score_path: str | None = None, config_path: str | None = None, gyro_rate_hz: float = 1000.0,
                 accel_batch: int = 10, clock_overrides: Mapping[str, Mapping[str, Any]] | None = None,
                 timesync: bool | None = None, sim_state_hz: float = 0.0,
                 accel_board: bool = True) -> dict[str, Any]:
    """Play `scenario` to a companion on `link_url` in real time and score its outputs.

    `clock_overrides` maps "flight_controller"/"array" to DeviceClock keys over the scenario's
    clocks; `timesync` overrides the scenario's clocks.timesync.
    """
    scen = load_scenario(scenario)
    over = clock_overrides or {}
    fc_clock = parse_clock(over.get("flight_controller"), "--fc", base=scen.fc_clock)
    array_clock = parse_clock(over.get("array"), "--array", base=scen.array_clock)
    answer_timesync = scen.timesync if timesync is None else bool(timesync)
    if duration_s is not None:
        if not duration_s > 0:
            raise ConfigError(f"--duration: must be > 0, got {duration_s:g}")
        if scen.rest_s >= duration_s:
            raise ConfigError(f"--duration: must be longer than the scenario's rest ({scen.rest_s:g} s)")
        scen = replace(scen, duration_s=float(duration_s))
    cfg = scenario_config(scen, config_path, None)
    wall0 = time.perf_counter()
    run = simulate_scenario(scen, cfg, seed)
    plan = make_plan(run, gyro_rate_hz, accel_batch, fc_clock=fc_clock, array_clock=array_clock,
                     timesync=answer_timesync, rng=np.random.default_rng((seed, CLOCK_SEED)),
                     sim_state_hz=sim_state_hz, accel_board=accel_board)
    generate_s = time.perf_counter() - wall0
    key = signing_key(cfg.link)
    link = open_link(link_url, baud=cfg.link.baud, system_id=SYSTEM_ID, component_id=FC_COMPONENT,
                     signing_key=key, input=False)
    try:
        player = Player(plan, link, progress=sys.stderr.isatty())
        player.handshake()
        method = player.rx.params.get("CMP_METHOD")
        player.play()
    finally:
        link.close()
    result: dict[str, Any] = {
        "scenario": scen.name, "seed": seed, "duration_s": scen.duration_s, "link": link_url,
        "gyro_rate_hz": plan.fs_hz / plan.decimation, "accel_rate_hz": plan.fs_hz, "accel_batch": plan.batch,
        "companion_method": None if method is None else Method.from_code(int(method)).value,
        "generate_s": round(generate_s, 3),
        "clocks": {"flight_controller": asdict(fc_clock), "array": asdict(array_clock), "timesync": answer_timesync,
                   # What the companion's clock estimate should find (array against FC).
                   "array_offset_us_at_fc0": round(relative(array_clock, fc_clock)[0], 3),
                   "array_drift_ppm": round(relative(array_clock, fc_clock)[1], 6)},
    }
    result.update(score(plan, player))
    if score_path is not None:
        try:
            Path(score_path).write_text(json.dumps(result, indent=1) + "\n", encoding="utf-8")
        except OSError as exc:
            raise InputDataError(f"{score_path}: cannot write the score ({exc.strerror})") from None
    return result
