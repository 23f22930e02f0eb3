"""The estimator side of the live service and the tlog replay: start-up, the running filter, rebuilds.

``Engine.feed`` takes the resampler's grid blocks (plus the flight controller's accelerometer and
attitude messages) and moves through three phases (``ingest.phase.Phase``):

IDLE → ALIGNING
    on the first grid sample after a (re)start.
ALIGNING → RUNNING
    once ``filter.align_s`` of grid samples are buffered.  If the vehicle was still (gyro spread
    near its white noise, mean gyro within the bias prior, |f| ≈ g from the flight controller's
    accelerometer) the bias is seeded from the mean gyro (``estimator.startup``) and the
    filter starts after the buffer; the attitude is the flight controller's ATTITUDE /
    ATTITUDE_QUATERNION when one was heard (propagated over the gyro to the start), otherwise
    roll/pitch from gravity and yaw 0.  Otherwise the vehicle is flying: the filter starts at the
    newest flight-controller attitude inside the buffer (``estimator.startup.in_flight``) and the buffered
    samples after it are filtered at once, so the initial attitude is not propagated on an
    uncorrected gyro; without an attitude message it falls back to gravity (a warning).
RUNNING
    every grid block is pushed to the windowing driver.  A gap bridged by the grid resampler longer than
    ``service.max_gap_fill_s`` is not shown to the filter (its accelerometer values are made up):
    the attitude is carried across it on the gyro minus the bias and the filter is rebuilt from
    there keeping its state.  A discontinuity (``GridBlock.restart``) restarts the alignment,
    keeping the estimate for resumption.

Earth rate: the strapdown removes it at the latitude of the newest GPS fix from the flight
controller (``set_fix_latitude``), else at ``navigation.latitude_deg``; with neither it says so
once ("no latitude: Earth rate not removed").  The filter's calibration check
(``estimator.leak_check``) is watched here: ``calibration_suspect`` follows its newest test, and
its rise is said ("array calibration suspect").

A saved estimate (``state_file.SavedState``) is resumed at the end of the alignment: the whole
state when the method matches, else the gyro bias alone; an alignment at rest then re-seeds the
gyro bias from the fresh mean.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import fields, replace

import numpy as np
from numpy.typing import NDArray

from companion import STANDARD_GRAVITY_M_S2
from companion.config import Config
from companion.estimator import attitude as att
from companion.estimator import startup
from companion.estimator.base import Windows
from companion.estimator.driver import WindowDriver
from companion.estimator.earth import earth_rate_n
from companion.estimator.registry import estimates_bias
from companion.ingest.build import (
    align_at_rest_cfg,
    build_driver,
    calibrated_accel,
    gyro_noise,
    layout_model,
    reference_sigma,
    start_driver,
)
from companion.ingest.grid import GridBlock
from companion.ingest.gyro_report import GyroErrorReporter
from companion.ingest.phase import Phase
from companion.ingest.state_file import SavedState, now_unix_s
from companion.mavlink.messages import AttitudeSample
from companion.records import mutable_record, record

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

# A flight-controller attitude this far (µs) outside the alignment buffer is not used.
_ATTITUDE_REACH_US = 1_000_000
# Attitudes stamped this close (µs) to the end of the alignment are not used (see _attitude_near).
_ATTITUDE_SETTLE_US = 250_000
# Attitudes this far from the gyro's time (µs) are on another clock: a flight controller stamping
# HIGHRES_IMU in UNIX µs and ATTITUDE in its boot ms; their heading cannot be carried to the gyro.
_ATTITUDE_OTHER_CLOCK_US = 60_000_000
# Floor of a transferred bias variance ((rad/s)²) so a seeded covariance is never singular.
_MIN_BIAS_VAR = 1e-12
# A GPS latitude is taken when it moves by more than this (deg): the Earth rate moves by Ω_E·Δφ,
# 1.3e-7 rad/s per 0.1 deg, and the filter is not touched at every fix.
_LATITUDE_STEP_DEG = 0.1


@record
class EstimateView:
    """What GYRO_DRIFT_ESTIMATE reports."""

    gyro_bias_rad_s: Array  # (3,)
    gyro_bias_std_rad_s: Array  # (3,)
    accel_bias: Array  # (3,) the first three accelerometer drift terms
    nis: float
    method_code: int
    attitude_cov: Array | None = None  # (3, 3) rad², NED small-rotation error of q_nb, when estimated


@record
class StartReport:
    t_us: int
    at_rest: bool
    attitude_from: str  # "flight controller" | "gravity"
    resumed: bool

    def text(self) -> str:
        how = "at rest" if self.at_rest else "in flight"
        src = "FC att" if self.attitude_from == "flight controller" else "gravity att"
        return f"aligned {how}, {src}" + (", resumed" if self.resumed else "")


@mutable_record
class EngineCounters:
    alignments: int = 0
    restarts: int = 0  # alignments restarted by an input discontinuity
    bridges: int = 0  # long gaps crossed on the gyro alone
    rebuilds: int = 0  # filter rebuilt for a parameter change
    windows: int = 0
    rejected_windows: int = 0
    filled_samples_filtered: int = 0  # bridged accelerometer samples the filter did see

    def as_dict(self) -> dict[str, int]:
        return {f.name: int(getattr(self, f.name)) for f in fields(self)}


def _transfer(drv: WindowDriver, method: str, state: dict[str, Array], bias: Array, bias_var: float,
              fresh_attitude: bool) -> bool:
    """Give a new estimator a previous estimate: the whole state when it fits, else the gyro bias
    (`fresh_attitude`: from a state file, whose attitude error does not apply to this start)."""
    est = drv.estimator
    if not est.estimates_bias or not estimates_bias(est.method.parse(method)):
        return False
    if method == est.method and state:
        try:
            est.import_state(state, fresh_attitude=fresh_attitude)
            return True
        except ValueError:
            pass  # another layout: fall back to the bias, which always fits
    est.seed_gyro_bias(bias, max(bias_var, _MIN_BIAS_VAR))
    return True


class Engine:
    def __init__(self, cfg: Config, resume: SavedState | None = None, record: bool = False) -> None:
        self.cfg = cfg
        self.phase = Phase.IDLE
        self._std_key: tuple[WindowDriver, int] | None = None  # gyro_bias_std_max_rad_s's cache
        self._std_max = math.nan
        self.counters = EngineCounters()
        self.record = record
        self.recorded: list[tuple[IntArray, Windows]] = []  # (window end times, windows) when recording
        self.notices: list[str] = []  # things worth a STATUSTEXT (the service drains it)
        self.info: list[str] = []  # the same at INFO severity (the gyro error estimate)
        self._gyro_report = GyroErrorReporter()
        self.last_start: StartReport | None = None
        self.newest_t_us: int | None = None
        self.newest_gyro_rad_s = np.zeros(3)
        self.newest_fc_accel_m_s2 = np.full(3, np.nan)
        self.rejections_in_a_row = 0
        self.finite = True
        self._resume = resume
        self._drv: WindowDriver | None = None
        self._filter_t0_us = 0
        self._filter_samples = 0
        self._times = np.empty(0, dtype=np.int64)
        self._times_start = 0  # driver sample index of _times[0]
        self._attitudes: deque[AttitudeSample] = deque(maxlen=32)
        self._fix_latitude_deg: float | None = None  # from the flight controller's GPS fix
        self._latitude_said = False
        self._attitude_clock_said = False
        self.calibration_suspect = False  # the running filter's calibration check fails now
        self.calibration_suspect_count = 0  # times it started to fail
        self._clear_alignment()

    # -----------------------------------------------------------------------------------------
    # Configuration

    @property
    def interval_us(self) -> float:
        return 1e6 / self.cfg.filter.sample_rate_hz

    @property
    def dt_s(self) -> float:
        return 1.0 / self.cfg.filter.sample_rate_hz

    @property
    def driver(self) -> WindowDriver | None:
        return self._drv

    @property
    def latitude_deg(self) -> float | None:
        """Where the Earth rate is removed: the GPS fix, else navigation.latitude_deg (None: not known)."""
        return self._fix_latitude_deg if self._fix_latitude_deg is not None else self.cfg.navigation.latitude_deg

    def set_fix_latitude(self, latitude_deg: float) -> None:
        """The latitude of a GPS fix: used from now on when it moved by more than _LATITUDE_STEP_DEG."""
        old = self._fix_latitude_deg
        if old is not None and abs(latitude_deg - old) <= _LATITUDE_STEP_DEG:
            return
        self._fix_latitude_deg = float(latitude_deg)
        if old is None:
            self.notices.append(f"latitude {latitude_deg:.1f} from GPS: Earth rate removed")
        if self._drv is not None:
            self._drv.estimator.set_latitude(self._fix_latitude_deg)

    def _filter_cfg(self) -> Config:
        """The config filters are built from: the GPS latitude, when known, in place of the configured."""
        if self._fix_latitude_deg is None:
            return self.cfg
        return replace(self.cfg, navigation=replace(self.cfg.navigation, latitude_deg=self._fix_latitude_deg))

    @property
    def resume(self) -> SavedState | None:
        """The estimate the next alignment resumes (None: a fresh start)."""
        return self._resume

    @resume.setter
    def resume(self, saved: SavedState | None) -> None:
        self._resume = saved

    def reconfigure(self, cfg: Config) -> None:
        """New settings; a running filter is rebuilt keeping its estimate."""
        self.cfg = cfg
        if self._drv is not None:
            self._rebuild(self._drv.head_attitude(), self._next_t_us())
            self.counters.rebuilds += 1

    def reset(self, keep_state: bool) -> None:
        """Back to IDLE (re-align on the next sample), remembering the estimate if asked."""
        if keep_state:
            saved = self.export()
            if saved is not None:
                self._resume = saved
        else:
            self._resume = None
        self._drv = None
        self.phase = Phase.IDLE
        self.finite = True
        self.rejections_in_a_row = 0
        self._clear_alignment()

    def _clear_alignment(self) -> None:
        # Samples collected while aligning: grid times, gyro, accelerometers, bridged flags.
        self._align_t_us: list[IntArray] = []
        self._align_gyro: list[Array] = []
        self._align_accel: list[Array] = []
        self._align_filled: list[BoolArray] = []
        self._align_samples = 0
        # The flight controller's accelerometer meanwhile (specific force for rest detection).
        self._fc_t_us: list[IntArray] = []
        self._fc_force: list[Array] = []

    # -----------------------------------------------------------------------------------------
    # Input

    def _align_needed(self) -> int:
        """Grid samples still wanted by the alignment (``filter.align_s`` of them in all)."""
        return max(1, round(self.cfg.filter.align_s * self.cfg.filter.sample_rate_hz)) - self._align_samples

    def window_due(self, new_samples: int) -> bool:
        """Would `new_samples` more grid samples complete a filter window (or the alignment)?"""
        drv = self._drv
        if self.phase is Phase.RUNNING and drv is not None:
            waiting = drv.samples_seen - drv.lag_samples - drv.samples_filtered
            return waiting + new_samples >= drv.samples_per_window
        if self.phase is Phase.ALIGNING:
            return new_samples >= self._align_needed()
        return False

    def feed(self, blocks: list[GridBlock], fc_t_us: IntArray, fc_accel_m_s2: Array,
             attitudes: list[AttitudeSample]) -> None:
        self._attitudes.extend(attitudes)
        if fc_t_us.size:
            self.newest_fc_accel_m_s2 = fc_accel_m_s2[-1].copy()
            if self.phase is not Phase.RUNNING:
                self._fc_t_us.append(fc_t_us)
                self._fc_force.append(fc_accel_m_s2)
        for block in blocks:
            if block.restart and self.phase is not Phase.IDLE:
                self.counters.restarts += 1
                self.notices.append("input time jumped: re-aligning")
                self.reset(keep_state=True)
            self.newest_t_us = int(block.t_us[-1])
            self.newest_gyro_rad_s = block.gyro_rad_s[-1].copy()
            if self.phase is Phase.IDLE:
                self.phase = Phase.ALIGNING
            rest = 0  # first sample of the block not used by the alignment
            if self.phase is Phase.ALIGNING:
                # Exactly `align_s` of samples, whatever the blocks' lengths: the start is the same
                # however the input was chunked (the live loop and the tlog replay chunk differently).
                need = self._align_needed()
                rest = min(need, block.t_us.shape[0])
                self._align_t_us.append(block.t_us[:rest])
                self._align_gyro.append(block.gyro_rad_s[:rest])
                self._align_accel.append(block.accel_m_s2[:rest])
                self._align_filled.append(block.filled[:rest])
                self._align_samples += rest
                if rest == need:
                    self._start()
            if self.phase is Phase.RUNNING and rest < block.t_us.shape[0]:
                self._run(block.t_us[rest:], block.gyro_rad_s[rest:], block.accel_m_s2[rest:], block.filled[rest:])
            if not self.finite:
                return

    # -----------------------------------------------------------------------------------------
    # Alignment

    def _start(self) -> None:
        cfg = self._filter_cfg()
        t = np.concatenate(self._align_t_us)
        g = np.concatenate(self._align_gyro)
        a = np.concatenate(self._align_accel)
        filled = np.concatenate(self._align_filled)
        fc_t = np.concatenate(self._fc_t_us) if self._fc_t_us else np.empty(0, dtype=np.int64)
        fc_f = np.concatenate(self._fc_force) if self._fc_force else np.empty((0, 3))
        in_span = (fc_t >= t[0]) & (fc_t <= t[-1])
        measured = bool(np.any(in_span))
        f_b = fc_f[in_span] if measured else startup.array_specific_force(layout_model(cfg),
                                                                                  calibrated_accel(cfg, a))[None, :]
        self._clear_alignment()
        resume = self._resume
        still = startup.is_still(gyro_noise(cfg), cfg.filter.sample_rate_hz, g, f_b, force_measured=measured)
        attitude = self._attitude_near(int(t[0]), int(t[-1]))
        if attitude is None and self._attitudes and not self._attitude_clock_said:
            newest = max(a.t_us for a in self._attitudes)
            if abs(newest - int(t[-1])) > _ATTITUDE_OTHER_CLOCK_US:
                self._attitude_clock_said = True
                self.notices.append("FC ATTITUDE time is not the gyro's: unused")
        dt = self.dt_s
        if still:
            mean = np.mean(g, axis=0)
            q_ref = None
            if attitude is not None:
                after = t > attitude.t_us
                q_ref = startup.propagate_rates(np.asarray(attitude.q_nb), g[after], mean, dt, self._window())
            alignment = align_at_rest_cfg(cfg, g, f_b, q_ref, accel_m_s2=a[~filled])  # measured samples only
            drv = start_driver(cfg, alignment)
            resumed = resume is not None and self._resume_into(drv, resume)
            if resumed and alignment.bias_seed is not None and drv.estimator.estimates_bias:
                drv.estimator.seed_gyro_bias(alignment.bias_seed, alignment.bias_seed_var)  # fresher than the file
                if alignment.accel_rows_seed is not None and alignment.rest_force_b_m_s2 is not None:
                    drv.estimator.seed_accel_bias(alignment.accel_rows_seed, alignment.accel_rows_seed_var,
                                                  alignment.rest_force_b_m_s2)
            first = t.shape[0]  # the filter starts after the alignment samples
        else:
            bias0 = resume.gyro_bias_rad_s if resume is not None else np.zeros(3)
            if attitude is not None:
                first, q0 = startup.in_flight_from_attitude(t, g, attitude.t_us, np.asarray(attitude.q_nb), bias0,
                                                            self.interval_us)
                sigma = reference_sigma(cfg)
            else:
                first = 0
                q0 = att.gravity_alignment(f_b)
                # In flight the force is not gravity alone: its magnitude's mismatch counts too.
                f_mean = np.mean(np.atleast_2d(f_b), axis=0)
                mismatch = abs(float(np.linalg.norm(f_mean)) - STANDARD_GRAVITY_M_S2)
                sigma = startup.gravity_attitude_sigma(float(np.hypot(cfg.sensors.accel.bias_sigma_m_s2, mismatch)))
                self.notices.append("no FC attitude: roll/pitch from accel, heading unknown")
            drv = start_driver(cfg, startup.in_flight(q0, attitude_sigma_rad=sigma))
            resumed = resume is not None and self._resume_into(drv, resume)
        self._drv = drv
        self._filter_t0_us = int(t[first]) if first < t.shape[0] else round(float(t[-1]) + self.interval_us)
        self._filter_samples = 0
        self._times = np.empty(0, dtype=np.int64)
        self._times_start = 0  # driver sample index of _times[0]
        self._resume = None
        self.phase = Phase.RUNNING
        self.counters.alignments += 1
        self.last_start = StartReport(int(t[-1]), still,
                                      "flight controller" if attitude is not None else "gravity", resumed)
        if self.latitude_deg is None and not self._latitude_said:
            self._latitude_said = True
            self.notices.append("no latitude: Earth rate not removed")
        if first < t.shape[0]:
            self._run(t[first:], g[first:], a[first:], filled[first:])

    @staticmethod
    def _resume_into(drv: WindowDriver, saved: SavedState) -> bool:
        state = {"x": saved.x, "P": saved.P} if saved.x is not None and saved.P is not None else {}
        return _transfer(drv, saved.method, state, saved.gyro_bias_rad_s,
                         float(np.mean(saved.gyro_bias_std_rad_s ** 2)), fresh_attitude=True)

    def _window(self) -> int:
        return max(1, round(self.cfg.filter.window_s * self.cfg.filter.sample_rate_hz))

    def _attitude_near(self, t0_us: int, t1_us: int) -> AttitudeSample | None:
        """The newest flight-controller attitude at least _ATTITUDE_SETTLE_US before t1 that is not
        far before t0.  An attitude stamped later may or may not have arrived yet when the
        alignment completes (a race with the grid); one that much older always has, so the start
        does not depend on when the input was processed.  Starting earlier costs nothing: the
        buffered samples after it are filtered."""
        best: AttitudeSample | None = None
        latest = t1_us - _ATTITUDE_SETTLE_US
        for sample in self._attitudes:
            if t0_us - _ATTITUDE_REACH_US <= sample.t_us <= latest and (best is None or sample.t_us > best.t_us):
                best = sample
        if best is not None and best.t_us < t0_us:
            return None  # older than the buffer: no gyro to carry it forward
        return best

    # -----------------------------------------------------------------------------------------
    # Running

    def _next_t_us(self) -> int:
        return round(self._filter_t0_us + self._filter_samples * self.interval_us)

    def _run(self, t: IntArray, g: Array, a: Array, filled: BoolArray) -> None:
        limit = max(0, round(self.cfg.service.max_gap_fill_s * self.cfg.filter.sample_rate_hz))
        if not filled.any():
            self._push(t, g, a)
            return
        # Runs of filled samples: [start, stop) pairs.
        edges = np.diff(np.concatenate(([0], filled.astype(np.int8), [0])))
        starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
        i = 0
        for s0, s1 in zip(starts, stops, strict=True):
            if s1 - s0 <= limit:
                continue  # short: the filter may see the bridged values
            if s0 > i:
                self._push(t[i:s0], g[i:s0], a[i:s0], filled[i:s0])
            self._bridge(t[s0:s1], g[s0:s1])
            i = int(s1)
        if i < t.shape[0]:
            self._push(t[i:], g[i:], a[i:], filled[i:])

    def _push(self, t: IntArray, g: Array, a: Array, filled: BoolArray | None = None) -> None:
        drv = self._drv
        assert drv is not None
        if filled is not None:
            self.counters.filled_samples_filtered += int(np.count_nonzero(filled))
        w = drv.push(g, a)
        self._filter_samples += g.shape[0]
        # The time stamp of each pushed sample, until its windows are done (window end times).
        self._times = np.concatenate((self._times, np.asarray(t, dtype=np.int64)))
        n = int(w.end_sample.shape[0])
        if n:
            self.counters.windows += n
            accepted = np.asarray(w.accepted, dtype=bool)
            rejected = int(n - np.count_nonzero(accepted))
            self.counters.rejected_windows += rejected
            if rejected == 0:
                self.rejections_in_a_row = 0
            else:
                ok = np.flatnonzero(accepted)
                self.rejections_in_a_row = (n - 1 - int(ok[-1])) if ok.size else self.rejections_in_a_row + n
            if self.record:
                ends = self._times[w.end_sample - 1 - self._times_start]
                self.recorded.append((ends, w))
            if not (np.all(np.isfinite(w.gyro_bias_rad_s[-1])) and np.all(np.isfinite(w.q_nb[-1]))):
                self._fail()
            else:
                self._watch_calibration(drv)
                est = drv.estimator
                self.info.extend(self._gyro_report.update(lambda: est.gyro_errors, self.counters.windows))
        # Later windows end after the samples filtered so far: forget the older times.
        drop = drv.samples_filtered - self._times_start
        if drop > 0:
            self._times = self._times[drop:]
            self._times_start += drop

    def _watch_calibration(self, drv: WindowDriver) -> None:
        check = drv.estimator.calibration_check
        suspect = check is not None and check.suspect
        if suspect and not self.calibration_suspect:
            self.calibration_suspect_count += 1
            self.notices.append("array calibration suspect")
        self.calibration_suspect = suspect

    def _fail(self) -> None:
        self.finite = False
        self.notices.append("estimate not finite: discarded")
        self._drv = None
        self._resume = None
        self.phase = Phase.IDLE
        self._clear_alignment()

    def _bridge(self, t: IntArray, g: Array) -> None:
        """Carry the attitude over a long gap on the gyro alone; restart the filter after it."""
        drv = self._drv
        assert drv is not None
        q = startup.propagate_rates(drv.head_attitude(), g, drv.estimator.gyro_bias_rad_s, self.dt_s,
                                    self._window(), earth_rate_n(self.latitude_deg), drv.estimator.gyro_rate_matrix)
        # The covariance grows over the bridge as the attitude did (pending samples included).
        gap = drv.pending_gyro()
        rates = np.vstack((gap, g)) if gap.shape[0] else np.asarray(g, dtype=float)
        drv.estimator.coast(rates.shape[0] * self.dt_s, q, rates.sum(axis=0) * self.dt_s)
        self._rebuild(q, round(float(t[-1]) + self.interval_us))
        self.counters.bridges += 1

    def _rebuild(self, q_nb: Array, t0_us: int) -> None:
        old = self._drv
        assert old is not None
        est = old.estimator
        drv = build_driver(self._filter_cfg(), q_nb)
        _transfer(drv, est.method, est.export_state(), est.gyro_bias_rad_s,
                  float(np.mean(np.diag(est.gyro_bias_cov))), fresh_attitude=False)
        self._drv = drv
        self._filter_t0_us = t0_us
        self._filter_samples = 0
        self._times = np.empty(0, dtype=np.int64)
        self._times_start = 0  # driver sample index of _times[0]

    # -----------------------------------------------------------------------------------------
    # Output

    def head_attitude(self) -> Array | None:
        """q_nb at the newest grid sample, or None before the filter runs."""
        drv = self._drv
        if drv is None:
            return None
        q = drv.head_attitude()
        return q if bool(np.isfinite(q).all()) else None

    def attitude_cov(self) -> Array | None:
        """(3, 3) rad² covariance of head_attitude's error (NED small rotation), when estimated."""
        return None if self._drv is None else self._drv.head_attitude_cov()

    def start_attitude_var(self) -> Array | None:
        """(3,) rad² NED variance of the attitude the filter started from (None before)."""
        if self._drv is None or self._drv.start_attitude_sigma_rad is None:
            return None
        return np.asarray(self._drv.start_attitude_sigma_rad, dtype=float) ** 2

    def corrected_rate(self) -> Array:
        if self._drv is None:
            return np.asarray(self.newest_gyro_rad_s, dtype=float).copy()
        est = self._drv.estimator
        return np.asarray(est.gyro_rate_matrix @ (self.newest_gyro_rad_s - est.gyro_bias_rad_s), dtype=float)

    def gyro_bias_std_max_rad_s(self) -> float:
        """The largest 1σ of the gyro bias (what the health monitor watches on every tick).

        Cached while the filter has not moved (same driver, same windows filtered), so a tick
        with no new window costs no covariance reduction."""
        drv = self._drv
        key = None if drv is None else (drv, drv.windows_total)
        if key is None or self._std_key is None or key[0] is not self._std_key[0] or key[1] != self._std_key[1]:
            if drv is None:
                self._std_max = float(np.max(self.estimate().gyro_bias_std_rad_s))
            else:
                # estimate()'s σ = √max(diag, 0), the largest of them taken first (√ is monotonic;
                # a NaN stays NaN): without building the whole estimate.
                self._std_max = float(np.sqrt(np.clip(np.max(np.diag(drv.estimator.gyro_bias_cov)), 0.0, None)))
            self._std_key = key
        return self._std_max

    def estimate(self) -> EstimateView:
        drv = self._drv
        if drv is not None:
            est = drv.estimator
            std = np.sqrt(np.clip(np.diag(est.gyro_bias_cov), 0.0, None))
            return EstimateView(est.gyro_bias_rad_s, std, _first3(est.accel_bias_m_s2), float(est.last_nis),
                                est.method.code, est.attitude_cov)
        method = self.cfg.filter.method
        if not estimates_bias(method):
            return EstimateView(np.zeros(3), np.zeros(3), np.zeros(3), float("nan"), method.code, None)
        if self._resume is not None:
            r = self._resume
            return EstimateView(r.gyro_bias_rad_s.copy(), r.gyro_bias_std_rad_s.copy(), _first3(r.accel_bias),
                                float("nan"), method.code, None)
        g = self.cfg.sensors.gyro
        prior = float(np.hypot(g.bias_sigma_rad_s, g.markov_sigma_rad_s))
        return EstimateView(np.zeros(3), np.full(3, prior), np.zeros(3), float("nan"), method.code, None)

    def export(self) -> SavedState | None:
        """The estimate to save (None when there is nothing finite to save)."""
        drv = self._drv
        if drv is None or not drv.estimator.estimates_bias or not self.finite:
            return None
        est = drv.estimator
        state = est.export_state()
        view = self.estimate()
        if not (np.all(np.isfinite(state["x"])) and np.all(np.isfinite(state["P"]))):
            return None
        return SavedState(est.method.value, state["x"], state["P"], view.gyro_bias_rad_s, view.gyro_bias_std_rad_s,
                          np.asarray(est.accel_bias_m_s2, dtype=float), now_unix_s())


def _first3(values: Array) -> Array:
    """The first three accelerometer-bias terms, zero-padded (what GYRO_DRIFT_ESTIMATE carries)."""
    out = np.zeros(3)
    v = np.asarray(values, dtype=float)[:3]
    out[:v.shape[0]] = v
    return out
