"""Map a source's clock to the local monotonic clock: offset and drift, estimated online.

    local_us ≈ local_c + rate · (source_us − source_c)          rate = 1 + skew

Two kinds of observation, each kept in its own estimator, the TIMESYNC one preferred once it
has data:

* **arrivals** (every source): a sample stamped ``source_us`` arrives at ``local_us``; the
  difference is the clock offset plus a one-way delay that is never negative and has a long
  tail (UDP, scheduling).  The lower envelope is what carries the clock: per window of
  ``window_us`` of source time the arrival with the smallest ``local − source`` is kept, and a
  straight line is fitted through those window minima (least squares, with windows whose
  minimum sits far above the line — a congested second — trimmed).  The map found this way
  includes the minimum one-way delay (transport plus the source's own stamp-to-send latency);
  feed it the stamp of the *newest* sample of a message (the one that was just taken when it
  was sent) and that delay is the link's alone.
* **TIMESYNC round trips** (peers that answer): sent at ``t1``, answered with the peer's
  ``tc1``, received at ``t4``: the peer's clock read ``tc1`` at about ``(t1 + t4) / 2`` within
  ± RTT/2.  Per window the round trip with the smallest RTT is kept and the same line fit is
  made through those midpoints; no one-way delay biases it (if the link is symmetric).

Before a few windows exist, the rate is the prior (1, or the rate kept across a reset: a
rebooted source has the same oscillator) and only the offset is fitted.  ``consistent`` tells
whether a new observation agrees with the map (after a source re-synchronised its counter:
was it a reboot, or only a long gap?).  Everything is O(1) per observation; a fit (at most
``windows`` points) runs once per closed window.
"""

from __future__ import annotations

import enum
from collections import deque
from types import ModuleType
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from companion.records import record
from companion.timing.median import median

_clockfast: ModuleType | None
try:
    from companion.timing import _clockfast
except ImportError:  # built without a C compiler (setup.py: optional)
    _clockfast = None

DEFAULT_WINDOW_US = 500_000
DEFAULT_WINDOWS = 120  # a minute of windows in the fit
DEFAULT_MIN_RATE_WINDOWS = 4  # fewer closed windows: the rate is the prior
DEFAULT_JUMP_US = 50_000  # an observation this far off the map is inconsistent with it
# Robust trim of window minima: drop those more than this many robust σ above the line.
_TRIM_SIGMA = 4.0
# Residual scatter floor (µs): stamps are integer µs, so no fit is better than this.
_SIGMA_FLOOR_US = 0.5


class Source(enum.Enum):
    NONE = "none"
    ARRIVAL = "arrival"
    TIMESYNC = "timesync"


@record
class ClockFit:
    """local_us = local_c_us + rate · (source_us − source_c_us), with its uncertainty."""

    source_c_us: float  # centre of the fitted data (source clock)
    local_c_us: float  # local time at source_c_us
    rate: float  # local µs per source µs
    var_c_us2: float  # variance of local_c_us
    var_rate: float  # variance of rate
    source: Source
    windows: int  # observation windows behind the fit

    @property
    def source_ppm(self) -> float:
        """How fast the source clock runs against the local one, ppm (+150: it gains 150 µs/s)."""
        return (1.0 / self.rate - 1.0) * 1e6

    def to_local_us(self, source_us: float) -> float:
        return self.local_c_us + self.rate * (float(source_us) - self.source_c_us)

    def to_local_array(self, source_us: NDArray[np.float64]) -> NDArray[np.float64]:
        return self.local_c_us + self.rate * (np.asarray(source_us, dtype=float) - self.source_c_us)

    def to_source_us(self, local_us: float) -> float:
        return self.source_c_us + (float(local_us) - self.local_c_us) / self.rate

    def std_us(self, source_us: float) -> float:
        """1σ of the mapped local time at `source_us` (the fit's statistics only)."""
        d = float(source_us) - self.source_c_us
        return float(np.sqrt(self.var_c_us2 + d * d * self.var_rate))


class _LineState:
    """The windowed line's state, as its core holds it (members of the compiled core, slots of
    ``_PyLine``): named here once for the type checker."""

    __slots__ = ()

    envelope: bool
    detrend_rate: float
    prior_rate: float
    window_us: float
    min_rate_windows: int
    _points: deque[tuple[float, float]]
    origin_source: float | None
    origin_local: float
    _win: int
    _best_key: float
    _best: tuple[float, float] | None
    _fit: ClockFit | None
    _dirty: bool
    kind: Source


class _PyLine(_LineState):
    """The windowed line's per-observation step: what ``_clockfast.LineCore`` does compiled, here
    operation for operation in the same order (the tests run both)."""

    __slots__ = (
        "_best",
        "_best_key",
        "_dirty",
        "_fit",
        "_points",
        "_win",
        "detrend_rate",
        "envelope",
        "kind",
        "min_rate_windows",
        "origin_local",
        "origin_source",
        "prior_rate",
        "window_us",
    )

    def fit(self) -> ClockFit | None:
        raise NotImplementedError  # _WindowedLine's

    def add(self, source_us: float, local_us: float, key: float = 0.0) -> None:
        if self.origin_source is None:
            self.origin_source = float(source_us)
            self.origin_local = float(local_us)
        s = float(source_us) - self.origin_source
        loc = float(local_us) - self.origin_local
        if self.envelope:
            key = loc - self.detrend_rate * s
        win = int(s // self.window_us)
        if win != self._win:
            if self._best is not None and win > self._win:
                self._points.append(self._best)
                self._dirty = True
                self.fit()  # once per window: keeps the detrending rate current
            elif self._best is not None and win < self._win:
                return  # an observation for a window already closed: too old to matter
            self._win = win
            self._best_key = np.inf
            self._best = None
        if key < self._best_key:
            self._best_key = key
            self._best = (s, loc)
            # The open window's best enters the fit only during the fast start (see fit), so later
            # the map changes only when a window closes: the same arrivals give the same map at any
            # moment it is read (the live loop and a replay read it at different moments).
            if len(self._points) < self.min_rate_windows:
                self._dirty = True


if TYPE_CHECKING or _clockfast is None:  # noqa: SIM108  (an alias mypy can take as a base class)
    _LineCore = _PyLine
else:
    _LineCore = _clockfast.LineCore


class _Line(_LineState):
    """Best observation per source-time window, and a line through the windows' best; ``add`` is
    its core's (``_PyLine`` or the compiled one)."""

    def __init__(self, window_us: int, windows: int, min_rate_windows: int, envelope: bool) -> None:
        # envelope: the key is the local − source difference, detrended by the current rate (a
        # 150 ppm drift moves it 75 µs over a 0.5 s window, which would bias every minimum
        # towards the window's end); otherwise the key is given (the round-trip time).
        self.envelope = envelope
        self.detrend_rate = 1.0
        self.prior_rate = 1.0
        self.window_us = window_us
        self.min_rate_windows = min_rate_windows
        self._points = deque(maxlen=windows)  # (source, local) rel.
        self.origin_source = None
        self.origin_local = 0.0
        self._win = -1
        self._best_key = np.inf
        self._best = None
        self._fit = None
        self._dirty = False
        self.kind = Source.NONE

    def reset(self) -> None:
        self._points.clear()
        self.origin_source = None
        self._win = -1
        self._best_key = np.inf
        self._best = None
        self._fit = None
        self._dirty = False
        self.detrend_rate = self.prior_rate

    if TYPE_CHECKING:
        def add(self, source_us: float, local_us: float, key: float = 0.0) -> None: ...

    def fit(self) -> ClockFit | None:
        if not self._dirty:
            return self._fit
        self._dirty = False
        pts = list(self._points)
        if self._best is not None and len(pts) < self.min_rate_windows:
            # The open window's best so far, for a fast start only: once there are closed windows
            # enough, a window whose minimum is not yet found would pull the map at every window
            # boundary (a step of the arrival's delay in the FC time of the outputs).
            pts.append(self._best)
        if not pts or self.origin_source is None:
            self._fit = None
            return None
        xy = np.asarray(pts, dtype=float)
        x, y = xy[:, 0], xy[:, 1]
        closed = len(self._points)
        keep = np.ones(x.shape[0], dtype=bool)
        for _ in range(2):
            rate, xc, yc, var_c, var_rate = _line(x[keep], y[keep], self.prior_rate, closed >= self.min_rate_windows)
            res = y - (yc + rate * (x - xc))
            med = median(res[keep])
            scale = max(1.4826 * median(np.abs(res[keep] - med)), _SIGMA_FLOOR_US)
            new_keep = res <= med + _TRIM_SIGMA * scale
            if np.array_equal(new_keep, keep) or np.count_nonzero(new_keep) < 2:
                break
            keep = new_keep
        self.detrend_rate = rate
        self._fit = ClockFit(self.origin_source + xc, self.origin_local + yc, rate, var_c, var_rate,
                             self.kind, closed)
        return self._fit


class _PyWindowedLine(_Line, _PyLine):
    """The windowed line on the Python core (the reference the compiled one is tested against)."""


class _WindowedLine(_Line, _LineCore):
    """The windowed line on the compiled core where it was built."""


def _line(x: np.ndarray, y: np.ndarray, prior_rate: float, with_rate: bool
          ) -> tuple[float, float, float, float, float]:
    """Least-squares line (rate, x̄, ȳ, var ȳ, var rate); offset only when not `with_rate`."""
    n = x.shape[0]
    xc, yc0 = float(np.mean(x)), float(np.mean(y))
    dx = x - xc
    sxx = float(np.dot(dx, dx))
    if with_rate and n >= 3 and sxx > 0:
        rate = float(np.dot(dx, y - yc0)) / sxx
        dof = n - 2
    else:
        rate = prior_rate
        dof = max(n - 1, 1)
    res = y - (yc0 + rate * dx)
    sigma2 = max(float(np.dot(res, res)) / dof, _SIGMA_FLOOR_US**2)
    var_rate = sigma2 / sxx if (with_rate and sxx > 0) else 0.0
    return rate, xc, yc0, sigma2 / n, var_rate


class ClockMap:
    """A source clock → local monotonic clock (see the module docstring)."""

    def __init__(self, *, window_us: int = DEFAULT_WINDOW_US, windows: int = DEFAULT_WINDOWS,
                 min_rate_windows: int = DEFAULT_MIN_RATE_WINDOWS, jump_us: int = DEFAULT_JUMP_US,
                 compiled: bool = True) -> None:
        # compiled=False: the lines on the Python core (what runs where _clockfast was not built).
        line = _WindowedLine if compiled else _PyWindowedLine
        self._arrival: _Line = line(window_us, windows, min_rate_windows, envelope=True)
        self._arrival.kind = Source.ARRIVAL
        self._timesync: _Line = line(window_us, windows, min_rate_windows, envelope=False)
        self._timesync.kind = Source.TIMESYNC
        self.jump_us = jump_us
        self.prior_rate = 1.0
        self.resets = 0
        self.arrivals = 0
        self.round_trips = 0

    def add_arrival(self, source_us: float, local_us: float) -> None:
        """A message whose newest sample is stamped `source_us` arrived at `local_us`."""
        self.arrivals += 1
        self._arrival.add(source_us, local_us)

    def add_round_trip(self, local_send_us: float, peer_us: float, local_receive_us: float) -> None:
        """A TIMESYNC request sent at `local_send_us`, answered `peer_us`, back at `local_receive_us`."""
        rtt = float(local_receive_us) - float(local_send_us)
        if rtt < 0:
            return
        self.round_trips += 1
        self._timesync.add(float(peer_us), 0.5 * (float(local_send_us) + float(local_receive_us)), rtt)

    def arrival_fit(self) -> ClockFit | None:
        return self._arrival.fit()

    def timesync_fit(self) -> ClockFit | None:
        return self._timesync.fit()

    def fit(self) -> ClockFit | None:
        """The best map available: TIMESYNC when the peer answers, else arrivals, else None."""
        # timesync_fit() or arrival_fit(), without their calls while neither has changed (this
        # runs several times per received message).
        ts = self._timesync
        f = ts.fit() if ts._dirty else ts._fit
        if f is not None:
            return f
        arrival = self._arrival
        return arrival.fit() if arrival._dirty else arrival._fit

    def fitted(self) -> ClockFit | None:
        """``fit`` as it was last computed, without refitting: a read that cannot change the map
        (a refit moves the arrival estimator's detrending, and so which arrival wins a window)."""
        return self._timesync._fit or self._arrival._fit

    def one_way_delay_us(self) -> float | None:
        """Minimum one-way delay: how far the arrival envelope sits above the TIMESYNC map."""
        ts, arr = self.timesync_fit(), self.arrival_fit()
        if ts is None or arr is None:
            return None
        return arr.local_c_us - ts.to_local_us(arr.source_c_us)

    def consistent(self, source_us: float, local_us: float) -> bool:
        """Does an arrival (`source_us` at `local_us`) agree with the map within jump_us?"""
        f = self.arrival_fit()
        if f is None:
            return False
        return abs(float(local_us) - f.to_local_us(source_us)) <= self.jump_us

    def reset(self, *, keep_rate: bool = True) -> None:
        """Forget the observations (the source's clock jumped); keep its rate as the prior."""
        if keep_rate:
            f = self.fit()
            if f is not None and f.windows >= self._arrival.min_rate_windows:
                self.prior_rate = f.rate
        else:
            self.prior_rate = 1.0
        self._arrival.prior_rate = self._timesync.prior_rate = self.prior_rate
        self._arrival.reset()
        self._timesync.reset()
        self.resets += 1
