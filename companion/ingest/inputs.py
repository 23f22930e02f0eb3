"""Pick the configured input streams out of the decoded messages and batch them per tick.

``InputRouter.route`` takes one decoded message (cheap: it appends to lists); ``collect`` turns
everything routed since the last call into numpy arrays, so the resampler and the filter see one
batch per tick instead of one call per sample.

Sources (``inputs`` section of the config):

* gyro: one standard IMU message type, from one system/component, one IMU instance;
* accelerometers: ACCEL_ARRAY from one system (optionally one component), or, for stock
  hardware, one axis of a standard IMU message per channel (``inputs.accel.channels``); the
  channels of one sample must carry the same time stamp, and a sample is complete when every
  channel has arrived;
* the flight controller's attitude (ATTITUDE / ATTITUDE_QUATERNION) from the gyro's
  system/component, for the initial alignment.
"""

from __future__ import annotations

from dataclasses import field
from types import ModuleType
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from companion.config import Config
from companion.ingest.clocks import ClockModel, StampGate
from companion.mavlink.messages import (
    AccelArrayBatch,
    AccelArrayFlat,
    AttitudeSample,
    Decoded,
    ImuSample,
    PositionFix,
)
from companion.records import mutable_record, record
from companion.timing.counter import Kind

_clockfast: ModuleType | None
try:
    from companion.timing import _clockfast
except ImportError:  # built without a C compiler (setup.py: optional)
    _clockfast = None

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]

# ACCEL_ARRAY.sample_interval_us may differ from 1e6/filter.sample_rate_hz by its rounding to µs.
_INTERVAL_TOLERANCE_US = 0.5
# Stock-hardware channels: incomplete samples older than this behind the newest complete one
# are given up (µs); they become a gap on the grid.
_CHANNEL_HORIZON_US = 50_000
# At most this many incomplete stock-hardware samples are kept (oldest given up first): a
# channel that never arrives must not make memory and CPU grow (~0.2 s of samples at 5 kHz).
_CHANNEL_MAX_PENDING = 1024
# Distinct rejection reasons announced at most (a sender varying its numbers cannot flood).
_MAX_ANNOUNCED = 16
_FIELDS = {"xacc": 0, "yacc": 1, "zacc": 2}


@record
class TickInputs:
    """What arrived during one tick, as arrays in SI units."""

    gyro_t_us: IntArray  # (n,)
    gyro_rad_s: Array  # (n, 3)
    fc_accel_m_s2: Array  # (n, 3) the gyro message's own accelerometer (NaN rows: not measured)
    accel_t_us: IntArray  # (k,)
    accel_m_s2: Array  # (k, m)
    attitudes: list[AttitudeSample]
    gyro_grid_t_us: IntArray  # (n,) the gyro's times on the grid (= gyro_t_us with one clock; −1: unmapped)

    def fc_accel(self) -> tuple[IntArray, Array]:
        """(times, specific force) of the gyro samples whose accelerometer was measured.

        HIGHRES_IMU without the accel bits in fields_updated (or NaN values) gives NaN rows in
        ``fc_accel_m_s2``; a NaN there would make every comparison of the stillness test false.
        """
        if bool(np.isfinite(self.fc_accel_m_s2).all()):
            return self.gyro_t_us, self.fc_accel_m_s2
        ok = np.all(np.isfinite(self.fc_accel_m_s2), axis=1)
        return self.gyro_t_us[ok], self.fc_accel_m_s2[ok]


@mutable_record
class RouterCounters:
    gyro_messages: int = 0
    accel_messages: int = 0
    attitude_messages: int = 0
    rejected_batches: int = 0  # ACCEL_ARRAY whose channel count or sample interval is wrong
    rejected_reasons: list[str] = field(default_factory=list)  # first few, for STATUSTEXT
    implausible: int = 0  # stock hardware: IMU messages whose stamp their stream refuses (dropped)


class ChannelCombiner:
    """Stock hardware: assemble samples from one axis of one IMU message per channel."""

    def __init__(self, channels: int) -> None:
        self.channels = channels
        self._rows: dict[int, Array] = {}
        self._have: dict[int, int] = {}
        self._newest_complete: int | None = None
        self.incomplete_dropped = 0

    def add(self, channel: int, t_us: int, value: float) -> None:
        if self._newest_complete is not None and t_us <= self._newest_complete:
            return  # late for a sample already completed or given up
        row = self._rows.get(t_us)
        if row is None:
            if len(self._rows) >= _CHANNEL_MAX_PENDING:
                oldest = min(self._rows)  # dicts keep arrival order, not time order
                del self._rows[oldest], self._have[oldest]
                self.incomplete_dropped += 1
            row = np.full(self.channels, np.nan)
            self._rows[t_us] = row
            self._have[t_us] = 0
        if np.isnan(row[channel]):
            self._have[t_us] += 1
        row[channel] = value

    def take(self) -> tuple[IntArray, Array]:
        complete = sorted(t for t, n in self._have.items() if n == self.channels)
        if complete:
            self._newest_complete = complete[-1]
        horizon = None if self._newest_complete is None else self._newest_complete - _CHANNEL_HORIZON_US
        for t in [t for t in self._rows if horizon is not None and t < horizon and self._have[t] < self.channels]:
            del self._rows[t], self._have[t]
            self.incomplete_dropped += 1
        rows = [self._rows.pop(t) for t in complete]
        for t in complete:
            del self._have[t]
        if not rows:
            return np.empty(0, dtype=np.int64), np.empty((0, self.channels))
        return np.asarray(complete, dtype=np.int64), np.vstack(rows)


class _PyRouter:
    """The router's per-message entry: what ``_clockfast.RouterCore`` does compiled for the two
    streams of a board of its own, here the Python form for every message."""

    __slots__ = ("_accel_component", "_accel_system", "_b_dt", "_b_n", "_b_t0", "_b_vals", "_fast", "_g_f",
                 "_g_grid", "_g_t", "_g_w", "_gyro_component", "_gyro_imu", "_gyro_message", "_gyro_system",
                 "_n_accel", "_n_gyro", "channels", "clock", "interval_us", "last_accel_s", "last_gyro_s")

    def _route(self, item: Decoded | AccelArrayFlat, now_s: float, arrival_us: int | None = None) -> None:
        raise NotImplementedError  # InputRouter's

    def route(self, item: Decoded | AccelArrayFlat, now_s: float, arrival_us: int | None = None) -> None:
        """File one decoded message under its stream (or ignore it); `arrival_us` feeds the clock
        maps (default: `now_s`)."""
        self._route(item, now_s, arrival_us)

    def _arrays(self, empty: object, int64: object
                ) -> tuple[IntArray, Array, Array, IntArray | None, Array, IntArray] | None:
        """The compiled core makes collect's arrays of the routed lists; here ``collect`` does."""
        return None


if TYPE_CHECKING or _clockfast is None:
    _RouterCore = _PyRouter
else:
    _clockfast.bind_router(ImuSample, AccelArrayFlat)
    _RouterCore = _clockfast.RouterCore


class _Router:
    """Decoded messages in, per-tick arrays of the configured streams out; ``route`` is its
    core's (``_PyRouter`` or the compiled one)."""

    clock: ClockModel | None
    channels: int
    interval_us: float
    last_gyro_s: float | None
    last_accel_s: float | None
    _g_t: list[int]
    _g_grid: list[int]
    _g_w: list[float]
    _g_f: list[float]
    _b_t0: list[int]
    _b_dt: list[int]
    _b_n: list[int]
    _b_vals: list[float]
    _gyro_message: str
    _gyro_system: int
    _gyro_component: int
    _gyro_imu: int
    _accel_system: int
    _accel_component: int | None
    _n_gyro: int
    _n_accel: int
    _fast: bool

    if TYPE_CHECKING:
        def route(self, item: Decoded | AccelArrayFlat, now_s: float, arrival_us: int | None = None) -> None: ...

        def _arrays(self, empty: object, int64: object
                    ) -> tuple[IntArray, Array, Array, IntArray | None, Array, IntArray] | None: ...

    def __init__(self, cfg: Config, clock: ClockModel | None = None) -> None:
        self.cfg = cfg
        # The two clocks (ACCEL_ARRAY from a board of its own): batches are placed on the
        # board's sample count, not its raw stamps.  None: the streams share the FC's clock.
        self.clock = clock
        gyro = cfg.inputs.gyro
        self._gyro_key = (gyro.message, gyro.system_id, gyro.component_id, gyro.imu_id)
        self._fc = (gyro.system_id, gyro.component_id)
        accel = cfg.inputs.accel
        self._accel_system = accel.system_id
        self._accel_component = accel.component_id
        self.channels = len(cfg.array.accelerometers)
        self.interval_us = 1e6 / cfg.filter.sample_rate_hz
        self._array_mode = accel.message == "ACCEL_ARRAY"
        # (message, imu id) -> [(channel, axis)] for stock-hardware channels.
        self._channel_map: dict[tuple[str, int], list[tuple[int, int]]] = {}
        for i, ch in enumerate(accel.channels):
            self._channel_map.setdefault((ch.message, ch.imu_id), []).append((i, _FIELDS[ch.field]))
        self._combiner = None if self._array_mode else ChannelCombiner(self.channels)
        # Stock hardware (no clock model): a stamp gate per IMU stream used (gyro, channels).
        self._gates: dict[tuple[str, int, int, int], StampGate] = {}
        if self._combiner is not None:
            self._gates[self._gyro_key] = StampGate()
            for message, imu_id in self._channel_map:
                self._gates.setdefault((message, accel.system_id, accel.component_id if accel.component_id
                                        is not None else -1, imu_id), StampGate())
        self._counters = RouterCounters()
        self._n_gyro = self._n_accel = 0
        # The compiled route takes the two streams of a board of its own (and their clock model).
        self._gyro_message = gyro.message
        ids = (gyro.system_id, gyro.component_id, gyro.imu_id)
        self._fast = self._array_mode and clock is not None and not self._gates and None not in ids
        if None not in ids:
            self._gyro_system, self._gyro_component, self._gyro_imu = (int(x) for x in ids)
        self._announced: set[str] = set()
        self._unannounced: list[str] = []
        self.last_gyro_s: float | None = None  # monotonic arrival of the newest gyro sample
        self.last_accel_s: float | None = None
        # Newest latitude (deg) of a valid GLOBAL_POSITION_INT / GPS_RAW_INT from the flight
        # controller, for the Earth rate; None until one is heard.
        self.latitude_deg: float | None = None
        self._clear()

    def _clear(self) -> None:
        self._g_t: list[int] = []
        self._g_grid: list[int] = []  # the gyro's grid time (two clocks), −1 before it is mapped
        self._g_w: list[float] = []  # x, y, z of every sample in turn
        self._g_f: list[float] = []
        self._b_t0: list[int] = []
        self._b_dt: list[int] = []
        self._b_n: list[int] = []
        self._b_vals: list[float] = []  # sample-major values of every batch, in arrival order
        self._att: list[AttitudeSample] = []

    @property
    def counters(self) -> RouterCounters:
        """The counts (those of the routed messages kept by the route as it runs, read now)."""
        c = self._counters
        c.gyro_messages, c.accel_messages = self._n_gyro, self._n_accel
        return c

    def _route(self, item: Decoded | AccelArrayFlat, now_s: float, arrival_us: int | None = None) -> None:
        """``route`` in Python (every message where the compiled core was not built, the unusual
        ones where it was)."""
        local_us = float(round(now_s * 1e6) if arrival_us is None else arrival_us)
        if isinstance(item, ImuSample):
            if self._gates and not self._admit(item, local_us):
                return
            if (item.message, item.system_id, item.component_id, item.imu_id) == self._gyro_key:
                if self.clock is not None:
                    v = self.clock.on_gyro(item.t_us, local_us)
                    if v is not None and v.kind is Kind.IMPLAUSIBLE:
                        return  # a stamp the FC's clock model refuses (counted there)
                    grid_t = self.clock.gyro_grid_us(item.t_us)
                    self._g_grid.append(-1 if grid_t is None else grid_t)
                self._g_t.append(item.t_us)
                self._g_w.extend(item.omega_b_rad_s)
                self._g_f.extend(item.accel_b_m_s2)
                self._n_gyro += 1
                self.last_gyro_s = now_s
            if self._combiner is not None and item.system_id == self._accel_system and (
                    self._accel_component is None or item.component_id == self._accel_component):
                targets = self._channel_map.get((item.message, item.imu_id))
                if targets and item.accel_valid:
                    for channel, axis in targets:
                        self._combiner.add(channel, item.t_us, item.accel_b_m_s2[axis])
                    self._n_accel += 1
                    self.last_accel_s = now_s
        elif isinstance(item, AccelArrayFlat | AccelArrayBatch):
            if not self._array_mode or item.system_id != self._accel_system or (
                    self._accel_component is not None and item.component_id != self._accel_component):
                return
            if item.channels != self.channels:
                self._reject(f"ACCEL_ARRAY has {item.channels} channels, config {self.channels}")
                return
            if abs(item.sample_interval_us - self.interval_us) > _INTERVAL_TOLERANCE_US:
                self._reject(f"ACCEL_ARRAY interval {item.sample_interval_us} us, "
                             f"config {self.interval_us:g} us")
                return
            t0, dt = item.t_us, item.sample_interval_us
            if self.clock is not None:
                grid_t0 = self.clock.on_array_batch(item.t_us, item.count, local_us)
                if grid_t0 is None:
                    return  # a duplicate, an implausible stamp, or before the clocks are mapped (counted there)
                t0, dt = grid_t0, self.clock.array_interval_us
            self._b_t0.append(t0)
            self._b_dt.append(dt)
            self._b_n.append(item.count)
            if isinstance(item, AccelArrayFlat):
                self._b_vals.extend(item.values_m_s2)
            else:
                for row in item.samples_m_s2:
                    self._b_vals.extend(row)
            self._n_accel += 1
            self.last_accel_s = now_s
        elif isinstance(item, AttitudeSample) and (item.system_id, item.component_id) == self._fc:
            self._att.append(item)
            self._counters.attitude_messages += 1
        elif isinstance(item, PositionFix) and item.valid and (item.system_id, item.component_id) == self._fc:
            self.latitude_deg = item.latitude_deg

    def _admit(self, item: ImuSample, local_us: float) -> bool:
        """Stock hardware: is the stamp plausible on its stream (False: dropped, counted)?"""
        gate = self._gates.get((item.message, item.system_id, item.component_id, item.imu_id))
        if gate is None and self._accel_component is None:
            gate = self._gates.get((item.message, item.system_id, -1, item.imu_id))
        if gate is None or gate.admit(item.t_us, local_us):
            return True
        self._counters.implausible += 1
        return False

    def _reject(self, reason: str) -> None:
        self._counters.rejected_batches += 1
        if len(self._counters.rejected_reasons) < 8:
            self._counters.rejected_reasons.append(reason)
        if reason not in self._announced and len(self._announced) < _MAX_ANNOUNCED:
            self._announced.add(reason)
            self._unannounced.append(reason)

    @property
    def accel_samples_routed(self) -> int:
        """Array samples routed since the last ``collect`` (0 for channels combined from IMU messages)."""
        return sum(self._b_n)

    def take_new_reasons(self) -> list[str]:
        """Rejection reasons not reported yet (each distinct one once), to say by STATUSTEXT.

        Without them a wrong channel count leaves the service WAITING with no word why.
        """
        out, self._unannounced = self._unannounced, []
        return out

    def collect(self) -> TickInputs:
        """Everything routed since the last call, as arrays (empty arrays when nothing came)."""
        made = None if self._combiner is not None else self._arrays(np.empty, np.int64)
        if made is not None:
            # The compiled core's arrays of the lists (the same values as below, tested so).
            g_t, g_w, g_f, a_t, a, grid = made
            out = TickInputs(g_t, g_w, g_f, self._batch_times() if a_t is None else a_t, a, self._att,
                             grid if self.clock is not None else g_t)
            self._clear()
            return out
        m = self.channels
        g_t = np.asarray(self._g_t, dtype=np.int64)
        g_w = np.asarray(self._g_w, dtype=float).reshape(-1, 3)
        g_f = np.asarray(self._g_f, dtype=float).reshape(-1, 3)
        if self._combiner is not None:
            a_t, a = self._combiner.take()
        elif self._b_n:
            t0s, dts, ns = self._b_t0, self._b_dt, self._b_n
            total = sum(ns)
            if all(dts[i] == dts[0] and t0s[i + 1] == t0s[i] + ns[i] * dts[i] for i in range(len(ns) - 1)):
                # The usual case: consecutive batches of one interval.
                a_t = t0s[0] + dts[0] * np.arange(total, dtype=np.int64)
            else:
                a_t = self._batch_times()
            a = np.asarray(self._b_vals, dtype=float).reshape(-1, m)
        else:
            a_t, a = np.empty(0, dtype=np.int64), np.empty((0, m))
        grid = np.asarray(self._g_grid, dtype=np.int64) if self.clock is not None else g_t
        out = TickInputs(g_t, g_w, g_f, a_t, a, self._att, grid)
        self._clear()
        return out

    def _batch_times(self) -> IntArray:
        """Sample times of the batches of this tick, in arrival order (the resampler sorts)."""
        counts = np.asarray(self._b_n, dtype=np.int64)
        first = np.repeat(np.asarray(self._b_t0, dtype=np.int64), counts)
        step = np.repeat(np.asarray(self._b_dt, dtype=np.int64), counts)
        offsets = np.repeat(np.cumsum(counts) - counts, counts)
        index = np.arange(int(counts.sum()), dtype=np.int64) - offsets
        out: IntArray = first + index * step
        return out


class PyInputRouter(_Router, _PyRouter):
    """``InputRouter`` on the Python core (the reference the compiled one is tested against; give
    it a ``PyClockModel``)."""


class InputRouter(_Router, _RouterCore):
    """Decoded messages in, per-tick arrays of the configured streams out (see ``_Router``), on the
    compiled core where it was built."""
