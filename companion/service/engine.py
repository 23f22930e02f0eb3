"""The estimator side of the service: alignment, the running filter, rebuilds across changes.

``Engine.feed`` takes the aligner's grid blocks (plus the flight controller's accelerometer and
attitude messages) and moves through three phases (``health.Phase``):

IDLE → ALIGNING
    on the first grid sample after a (re)start.
ALIGNING → RUNNING
    once ``filter.align_s`` of grid samples are buffered.  If the vehicle was still (gyro spread
    near its white noise, mean gyro within the bias prior, |f| ≈ g from the flight controller's
    accelerometer) the bias is seeded from the mean gyro (``pipeline.align_at_rest``) and the
    filter starts after the buffer; the attitude is the flight controller's ATTITUDE /
    ATTITUDE_QUATERNION when one was heard (propagated over the gyro to the start), otherwise
    roll/pitch from gravity and yaw 0.  Otherwise the vehicle is flying: the filter starts at the
    newest flight-controller attitude inside the buffer (``pipeline.in_flight``) and the buffered
    samples after it are filtered at once, so the initial attitude is not propagated on an
    uncorrected gyro; without an attitude message it falls back to gravity (a warning).
RUNNING
    every grid block is pushed to the DriftFilter.  A gap bridged by the aligner longer than
    ``service.max_gap_fill_s`` is not shown to the filter (its accelerometer values are made up):
    the attitude is carried across it on the gyro minus the bias and the filter is rebuilt from
    there keeping its state.  A discontinuity (``GridBlock.restart``) restarts the alignment,
    keeping the estimate for resumption.

A saved estimate (``state_file.SavedState``) is resumed at the end of the alignment: the whole
state when the method matches, else the gyro bias alone; an alignment at rest then re-seeds the
gyro bias from the fresh mean.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, fields

import numpy as np
from numpy.typing import NDArray

from companion import STANDARD_GRAVITY_M_S2
from companion.config import Config
from companion.estimator import attitude as att
from companion.estimator.stream import METHOD_CODES, DriftFilter, Windows
from companion.mavlink.messages import AttitudeSample
from companion.pipeline import align_at_rest, array_specific_force, build_filter, in_flight, layout_model, start_filter
from companion.service.aligner import GridBlock
from companion.service.health import Phase
from companion.service.state_file import SavedState, now_unix_s

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

GRAVITY_M_S2 = STANDARD_GRAVITY_M_S2
# Rest detection.  Rate spread allowed above the white noise (vibration of a parked vehicle).
_REST_RATE_ALLOWANCE_RAD_S = 0.005
# | |f| - g | allowed at rest (m/s²), and the accelerometer spread (m/s², per axis).
_REST_ACCEL_TOLERANCE_M_S2 = 0.3
_REST_ACCEL_SPREAD_M_S2 = 0.5
# A flight-controller attitude this far (µs) outside the alignment buffer is not used.
_ATTITUDE_REACH_US = 1_000_000
# Floor of a transferred bias variance ((rad/s)²) so a seeded covariance is never singular.
_MIN_BIAS_VAR = 1e-12


@dataclass(frozen=True, slots=True)
class EstimateView:
    """What GYRO_DRIFT_ESTIMATE reports."""

    gyro_bias_rad_s: Array  # (3,)
    gyro_bias_std_rad_s: Array  # (3,)
    accel_bias: Array  # (3,) the first three accelerometer drift terms
    nis: float
    method_code: int


@dataclass(frozen=True, slots=True)
class StartReport:
    t_us: int
    at_rest: bool
    attitude_from: str  # "flight controller" | "gravity"
    resumed: bool

    def text(self) -> str:
        how = "at rest" if self.at_rest else "in flight"
        src = "FC att" if self.attitude_from == "flight controller" else "gravity att"
        return f"aligned {how}, {src}" + (", resumed" if self.resumed else "")


@dataclass(slots=True)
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


def propagate_rates(q_nb: Array, omega_rad_s: Array, bias_rad_s: Array, dt_s: float, window: int) -> Array:
    """Carry q over the rates minus the bias, one rotation vector per `window` samples."""
    q = np.asarray(q_nb, dtype=float)
    g = np.asarray(omega_rad_s, dtype=float).reshape(-1, 3)
    n_win = g.shape[0] // window
    if n_win:
        inc = att.window_increments(g[:n_win * window], dt_s, window)
        phi = att.all_window_rotations(inc, np.broadcast_to(bias_rad_s, (n_win, 3)), dt_s)
        for i in range(n_win):
            q = att.propagate(q, phi[i])
    rest = g[n_win * window:]
    if rest.shape[0]:
        inc = att.window_increments(rest, dt_s, rest.shape[0])
        q = att.propagate(q, att.window_rotation(inc, 0, bias_rad_s, dt_s))
    return q


def _transfer(flt: DriftFilter, method: str, x: Array | None, P: Array | None, bias: Array,
              bias_var: float) -> bool:
    """Give a new filter a previous estimate: the whole state when it fits, else the gyro bias."""
    if flt.method == "off" or method == "off":
        return False
    if method == flt.method and x is not None and P is not None:
        try:
            flt.import_state(x, P)
            return True
        except ValueError:
            pass  # another layout: fall back to the bias, which always fits
    flt.seed_gyro_bias(bias, max(bias_var, _MIN_BIAS_VAR))
    return True


class Engine:
    def __init__(self, cfg: Config, resume: SavedState | None = None, record: bool = False) -> None:
        self.cfg = cfg
        self.phase = Phase.IDLE
        self.counters = EngineCounters()
        self.record = record
        self.recorded: list[tuple[IntArray, Windows]] = []  # (window end times, windows) when recording
        self.notices: list[str] = []  # things worth a STATUSTEXT (the service drains it)
        self.last_start: StartReport | None = None
        self.newest_t_us: int | None = None
        self.newest_gyro_rad_s = np.zeros(3)
        self.newest_fc_accel_m_s2 = np.full(3, np.nan)
        self.rejections_in_a_row = 0
        self.finite = True
        self._resume = resume
        self._flt: DriftFilter | None = None
        self._filter_t0_us = 0
        self._filter_samples = 0
        self._attitudes: deque[AttitudeSample] = deque(maxlen=32)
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
    def filter(self) -> DriftFilter | None:
        return self._flt

    def reconfigure(self, cfg: Config) -> None:
        """New settings; a running filter is rebuilt keeping its estimate."""
        self.cfg = cfg
        if self._flt is not None:
            self._rebuild(self._flt.head_attitude(), self._next_t_us())
            self.counters.rebuilds += 1

    def reset(self, keep_state: bool) -> None:
        """Back to IDLE (re-align on the next sample), remembering the estimate if asked."""
        if keep_state:
            saved = self.export()
            if saved is not None:
                self._resume = saved
        else:
            self._resume = None
        self._flt = None
        self.phase = Phase.IDLE
        self.finite = True
        self.rejections_in_a_row = 0
        self._clear_alignment()

    def _clear_alignment(self) -> None:
        self._al_t: list[IntArray] = []
        self._al_g: list[Array] = []
        self._al_a: list[Array] = []
        self._al_f: list[BoolArray] = []
        self._al_n = 0
        self._fc_t: list[IntArray] = []
        self._fc_f: list[Array] = []

    # -----------------------------------------------------------------------------------------
    # Input

    def feed(self, blocks: list[GridBlock], fc_t_us: IntArray, fc_accel_m_s2: Array,
             attitudes: list[AttitudeSample]) -> None:
        self._attitudes.extend(attitudes)
        if fc_t_us.size:
            self.newest_fc_accel_m_s2 = fc_accel_m_s2[-1].copy()
            if self.phase is not Phase.RUNNING:
                self._fc_t.append(fc_t_us)
                self._fc_f.append(fc_accel_m_s2)
        for block in blocks:
            if block.restart and self.phase is not Phase.IDLE:
                self.counters.restarts += 1
                self.notices.append("input time jumped: re-aligning")
                self.reset(keep_state=True)
            self.newest_t_us = int(block.t_us[-1])
            self.newest_gyro_rad_s = block.gyro_rad_s[-1].copy()
            if self.phase is Phase.IDLE:
                self.phase = Phase.ALIGNING
            if self.phase is Phase.ALIGNING:
                self._al_t.append(block.t_us)
                self._al_g.append(block.gyro_rad_s)
                self._al_a.append(block.accel_m_s2)
                self._al_f.append(block.filled)
                self._al_n += block.t_us.shape[0]
                if self._al_n >= max(1, round(self.cfg.filter.align_s * self.cfg.filter.sample_rate_hz)):
                    self._start()
            else:
                self._run(block.t_us, block.gyro_rad_s, block.accel_m_s2, block.filled)
            if not self.finite:
                return

    # -----------------------------------------------------------------------------------------
    # Alignment

    def _start(self) -> None:
        cfg = self.cfg
        t = np.concatenate(self._al_t)
        g = np.concatenate(self._al_g)
        a = np.concatenate(self._al_a)
        filled = np.concatenate(self._al_f)
        fc_t = np.concatenate(self._fc_t) if self._fc_t else np.empty(0, dtype=np.int64)
        fc_f = np.concatenate(self._fc_f) if self._fc_f else np.empty((0, 3))
        in_span = (fc_t >= t[0]) & (fc_t <= t[-1])
        f_b = fc_f[in_span] if np.any(in_span) else array_specific_force(layout_model(cfg), a)[None, :]
        self._clear_alignment()
        resume = self._resume
        still = self._is_still(g, f_b, fc_measured=bool(np.any(in_span)))
        attitude = self._attitude_near(int(t[0]), int(t[-1]))
        dt = self.dt_s
        if still:
            mean = np.mean(g, axis=0)
            q_ref = None
            if attitude is not None:
                after = t > attitude.t_us
                q_ref = propagate_rates(np.asarray(attitude.q_nb), g[after], mean, dt, self._window())
            alignment = align_at_rest(cfg, g, f_b, q_ref)
            flt = start_filter(cfg, alignment)
            resumed = resume is not None and _transfer(
                flt, resume.method, resume.x, resume.P, resume.gyro_bias_rad_s,
                float(np.mean(resume.gyro_bias_std_rad_s ** 2)))
            if resumed and alignment.bias_seed is not None and flt.method != "off":
                flt.seed_gyro_bias(alignment.bias_seed, alignment.bias_seed_var)  # fresher than the file
            first = t.shape[0]  # the filter starts after the alignment samples
        else:
            bias0 = resume.gyro_bias_rad_s if resume is not None else np.zeros(3)
            if attitude is not None:
                first = min(int(np.searchsorted(t, attitude.t_us, side="left")), t.shape[0] - 1)
                # q0 is the attitude at the start of sample `first`'s interval (t - dt/2).
                lead_s = (t[first] - self.interval_us / 2 - attitude.t_us) * 1e-6
                q0 = att.propagate(np.asarray(attitude.q_nb), (g[first] - bias0) * lead_s)
            else:
                first = 0
                q0 = att.gravity_alignment(f_b)
                self.notices.append("no FC attitude: roll/pitch from accel")
            flt = start_filter(cfg, in_flight(q0))
            resumed = resume is not None and _transfer(
                flt, resume.method, resume.x, resume.P, resume.gyro_bias_rad_s,
                float(np.mean(resume.gyro_bias_std_rad_s ** 2)))
        self._flt = flt
        self._filter_t0_us = int(t[first]) if first < t.shape[0] else round(float(t[-1]) + self.interval_us)
        self._filter_samples = 0
        self._resume = None
        self.phase = Phase.RUNNING
        self.counters.alignments += 1
        self.last_start = StartReport(int(t[-1]), still,
                                      "flight controller" if attitude is not None else "gravity", resumed)
        if first < t.shape[0]:
            self._run(t[first:], g[first:], a[first:], filled[first:])

    def _window(self) -> int:
        return max(1, round(self.cfg.filter.window_s * self.cfg.filter.sample_rate_hz))

    def _is_still(self, g: Array, f_b: Array, fc_measured: bool) -> bool:
        s = self.cfg.sensors
        fs = self.cfg.filter.sample_rate_hz
        sigma = s.gyro.noise_density_rad_s_rthz * np.sqrt(fs)
        if np.any(np.std(g, axis=0) > 3 * sigma + _REST_RATE_ALLOWANCE_RAD_S):
            return False
        bias_bound = 4 * np.hypot(s.gyro.bias_sigma_rad_s, s.gyro.markov_sigma_rad_s) + 3 * sigma / np.sqrt(len(g))
        if np.any(np.abs(np.mean(g, axis=0)) > bias_bound):
            return False
        f_mean = np.mean(f_b, axis=0)
        if abs(float(np.linalg.norm(f_mean)) - GRAVITY_M_S2) > _REST_ACCEL_TOLERANCE_M_S2:
            return False
        return not (fc_measured and f_b.shape[0] > 1 and np.any(np.std(f_b, axis=0) > _REST_ACCEL_SPREAD_M_S2))

    def _attitude_near(self, t0_us: int, t1_us: int) -> AttitudeSample | None:
        """The newest flight-controller attitude at or before t1 that is not far before t0."""
        best: AttitudeSample | None = None
        for sample in self._attitudes:
            if t0_us - _ATTITUDE_REACH_US <= sample.t_us <= t1_us and (best is None or sample.t_us > best.t_us):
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
            self._push(g, a)
            return
        # Runs of filled samples: [start, stop) pairs.
        edges = np.diff(np.concatenate(([0], filled.astype(np.int8), [0])))
        starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
        i = 0
        for s0, s1 in zip(starts, stops, strict=True):
            if s1 - s0 <= limit:
                continue  # short: the filter may see the bridged values
            if s0 > i:
                self._push(g[i:s0], a[i:s0], filled[i:s0])
            self._bridge(t[s0:s1], g[s0:s1])
            i = int(s1)
        if i < t.shape[0]:
            self._push(g[i:], a[i:], filled[i:])

    def _push(self, g: Array, a: Array, filled: BoolArray | None = None) -> None:
        flt = self._flt
        assert flt is not None
        if filled is not None:
            self.counters.filled_samples_filtered += int(np.count_nonzero(filled))
        w = flt.push(g, a)
        self._filter_samples += g.shape[0]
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
                ends = np.round(self._filter_t0_us + (w.end_sample - 1) * self.interval_us).astype(np.int64)
                self.recorded.append((ends, w))
            if not (np.all(np.isfinite(w.gyro_bias_rad_s[-1])) and np.all(np.isfinite(w.q_nb[-1]))):
                self._fail()

    def _fail(self) -> None:
        self.finite = False
        self.notices.append("estimate not finite: discarded")
        self._flt = None
        self._resume = None
        self.phase = Phase.IDLE
        self._clear_alignment()

    def _bridge(self, t: IntArray, g: Array) -> None:
        """Carry the attitude over a long gap on the gyro alone; restart the filter after it."""
        flt = self._flt
        assert flt is not None
        q = propagate_rates(flt.head_attitude(), g, flt.gyro_bias_rad_s, self.dt_s, self._window())
        self._rebuild(q, round(float(t[-1]) + self.interval_us))
        self.counters.bridges += 1

    def _rebuild(self, q_nb: Array, t0_us: int) -> None:
        old = self._flt
        assert old is not None
        state = old.export_state()
        flt = build_filter(self.cfg, q_nb)
        cov = old.gyro_bias_cov
        _transfer(flt, old.method, state.get("x"), state.get("P"), old.gyro_bias_rad_s,
                  float(np.mean(np.diag(cov))))
        self._flt = flt
        self._filter_t0_us = t0_us
        self._filter_samples = 0

    # -----------------------------------------------------------------------------------------
    # Output

    def head_attitude(self) -> Array | None:
        """q_nb at the newest grid sample, or None before the filter runs."""
        flt = self._flt
        if flt is None:
            return None
        q = flt.head_attitude()
        return q if bool(np.all(np.isfinite(q))) else None

    def corrected_rate(self) -> Array:
        bias = self._flt.gyro_bias_rad_s if self._flt is not None else np.zeros(3)
        return np.asarray(self.newest_gyro_rad_s - bias, dtype=float)

    def estimate(self) -> EstimateView:
        flt = self._flt
        if flt is not None:
            std = np.sqrt(np.clip(np.diag(flt.gyro_bias_cov), 0.0, None))
            accel = np.zeros(3)
            ab = flt.accel_bias[:3]
            accel[:ab.shape[0]] = ab
            return EstimateView(flt.gyro_bias_rad_s, std, accel, float(flt.last_nis), METHOD_CODES[flt.method])
        method = self.cfg.filter.method
        code = METHOD_CODES[method]
        if method == "off":
            return EstimateView(np.zeros(3), np.zeros(3), np.zeros(3), float("nan"), code)
        if self._resume is not None:
            r = self._resume
            accel = np.zeros(3)
            accel[:min(3, r.accel_bias.shape[0])] = r.accel_bias[:3]
            return EstimateView(r.gyro_bias_rad_s.copy(), r.gyro_bias_std_rad_s.copy(), accel, float("nan"), code)
        g = self.cfg.sensors.gyro
        prior = float(np.hypot(g.bias_sigma_rad_s, g.markov_sigma_rad_s))
        return EstimateView(np.zeros(3), np.full(3, prior), np.zeros(3), float("nan"), code)

    def export(self) -> SavedState | None:
        """The estimate to save (None when there is nothing finite to save)."""
        flt = self._flt
        if flt is None or flt.method == "off" or not self.finite:
            return None
        state = flt.export_state()
        est = self.estimate()
        if not (np.all(np.isfinite(state["x"])) and np.all(np.isfinite(state["P"]))):
            return None
        return SavedState(flt.method, state["x"], state["P"], est.gyro_bias_rad_s, est.gyro_bias_std_rad_s,
                          np.asarray(flt.accel_bias, dtype=float), now_unix_s())
