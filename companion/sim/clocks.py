"""How the simulator's devices stamp their samples: one clock model per device.

The sensors sample on the simulation grid (truth time t, s from the start of the run).  Each
device stamps those samples with its own clock, which reads

    clock(t) = offset_s + t · (1 + drift_ppm·1e-6)                 before a reboot
    clock(t) = (t − reboot_s) · (1 + drift_ppm·1e-6)               after it (restarts at 0)

plus stamp jitter (``jitter_us``: uniform ±jitter_us, or Gaussian σ = jitter_us; never below the
counter's 0), converted to
integer µs as firmware does: ``int()`` of the float seconds times 1e6 (``rounding: floor``; the
float arithmetic included, which puts 1 µs below the grid now and then), or rounded to the
nearest µs (``nearest``, the default: with every other imperfection zero that is exactly the
ideal grid).  A rebooting device is silent for ``reboot_outage_s`` after ``reboot_s``, and
every message it sends leaves ``delay_ms`` late (transport or processing delay).

``to_truth_s`` inverts a stamp (without its jitter) to truth time, choosing the segment before
or after the reboot by the time the stamp was seen: what the scorer needs to put the
companion's outputs, stamped in the flight controller's time base, against the truth.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.config import _mapping, _number, _unknown_keys
from companion.errors import ConfigError
from companion.records import record

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

JITTER_KINDS = ("uniform", "gauss")
ROUNDINGS = ("nearest", "floor")
DEFAULT_REBOOT_OUTAGE_S = 0.5


@record
class DeviceClock:
    offset_s: float = 0.0
    drift_ppm: float = 0.0
    jitter_us: float = 0.0
    jitter: str = "uniform"  # uniform (±jitter_us) | gauss (σ = jitter_us)
    rounding: str = "nearest"  # nearest | floor (int() of a float, as firmware does)
    reboot_s: float | None = None  # truth time of a reboot (None: never)
    reboot_outage_s: float = DEFAULT_REBOOT_OUTAGE_S
    delay_ms: float = 0.0  # every message sent this much later

    def __post_init__(self) -> None:
        for name in ("offset_s", "drift_ppm", "jitter_us", "reboot_outage_s", "delay_ms"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be finite")
        if self.jitter not in JITTER_KINDS:
            raise ValueError(f"jitter must be one of {', '.join(JITTER_KINDS)}, got {self.jitter!r}")
        if self.rounding not in ROUNDINGS:
            raise ValueError(f"rounding must be one of {', '.join(ROUNDINGS)}, got {self.rounding!r}")
        if self.jitter_us < 0 or self.reboot_outage_s < 0 or self.delay_ms < 0:
            raise ValueError("jitter_us, reboot_outage_s and delay_ms must be >= 0")
        if abs(self.drift_ppm) >= 1e5:
            raise ValueError(f"drift_ppm must be within ±1e5, got {self.drift_ppm}")
        if self.reboot_s is not None and not (math.isfinite(self.reboot_s) and self.reboot_s > 0):
            raise ValueError(f"reboot_s must be > 0, got {self.reboot_s}")

    @property
    def rate(self) -> float:
        """Device seconds per truth second."""
        return 1.0 + self.drift_ppm * 1e-6

    @property
    def delay_s(self) -> float:
        return self.delay_ms * 1e-3

    def clock_s(self, t_s: Array) -> Array:
        """The device's clock (s, no jitter) at truth times `t_s`."""
        t = np.asarray(t_s, dtype=float)
        out = self.offset_s + t * self.rate
        if self.reboot_s is not None:
            after = t >= self.reboot_s
            out = np.where(after, (t - self.reboot_s) * self.rate, out)
        return np.asarray(out, dtype=float)

    def clock_now_s(self, t_s: float) -> float:
        return float(self.clock_s(np.array([t_s]))[0])

    def stamps_us(self, t_s: Array, rng: np.random.Generator | None = None) -> IntArray:
        """Integer µs stamps of samples taken at truth times `t_s`, jittered and rounded."""
        c = self.clock_s(t_s)
        if self.jitter_us > 0:
            if rng is None:
                raise ValueError("a jittered clock needs a random generator")
            if self.jitter == "uniform":
                c = c + rng.uniform(-self.jitter_us, self.jitter_us, c.shape) * 1e-6
            else:
                c = c + rng.normal(0.0, self.jitter_us, c.shape) * 1e-6
        us = c * 1e6
        if self.jitter_us > 0:
            # A counter starts at 0 (boot, a reboot): jitter around its first samples cannot read
            # before it (nor can a MAVLink time field carry a negative stamp).
            us = np.maximum(us, 0.0)
        return (np.floor(us) if self.rounding == "floor" else np.rint(us)).astype(np.int64)

    def silent(self, t_s: Array) -> BoolArray:
        """True where the device is rebooting (nothing is sampled or sent)."""
        t = np.asarray(t_s, dtype=float)
        if self.reboot_s is None:
            return np.zeros(t.shape, dtype=bool)
        return np.asarray((t >= self.reboot_s) & (t < self.reboot_s + self.reboot_outage_s), dtype=bool)

    def to_truth_s(self, stamp_us: Array, seen_s: Array | None = None) -> Array:
        """Truth time of stamps (µs, jitter ignored).  With a reboot a stamp may read on either
        clock: one seen (`seen_s`, truth time of arrival) after the reboot that is not in the
        future on the new clock is read on it; without `seen_s`, a stamp that fits before the
        reboot is read so."""
        c = np.asarray(stamp_us, dtype=float) * 1e-6
        before = (c - self.offset_s) / self.rate
        if self.reboot_s is None:
            return np.asarray(before, dtype=float)
        after = c / self.rate + self.reboot_s
        if seen_s is None:
            use_after = before >= self.reboot_s
        else:
            # Seen after the reboot, and no later than it was seen when read on the new clock
            # (a message from before the reboot still in flight reads far in the future there).
            seen = np.asarray(seen_s, dtype=float)
            use_after = (seen >= self.reboot_s) & (after <= seen + 1e-6)
        return np.asarray(np.where(use_after, after, before), dtype=float)

    @property
    def ideal(self) -> bool:
        return self == IDEAL_CLOCK


IDEAL_CLOCK = DeviceClock()


def relative(array: DeviceClock, fc: DeviceClock) -> tuple[float, float]:
    """(offset µs, drift ppm) of the array's clock against the flight controller's, before any
    reboot: array − FC when the FC clock reads 0, and how fast the array's runs against it."""
    # t = (fc − off_fc)/rate_fc  →  array = off_a + rate_a·t
    offset_s = array.offset_s - array.rate * fc.offset_s / fc.rate
    return offset_s * 1e6, (array.rate / fc.rate - 1.0) * 1e6  # the default: stamps exactly on the simulation's µs grid


CLOCK_KEYS = ("offset_s", "drift_ppm", "jitter_us", "jitter", "rounding", "reboot_s", "reboot_outage_s", "delay_ms")


def parse_clock(raw: Any, key: str, base: DeviceClock | None = None) -> DeviceClock:
    """A DeviceClock from a scenario's mapping (keys as the dataclass), over `base`."""
    section = _mapping(raw, key)
    _unknown_keys(section, key, set(CLOCK_KEYS))
    cur = base or DeviceClock()
    values: dict[str, Any] = {}
    for name in ("offset_s", "drift_ppm"):
        values[name] = _number(section.get(name, getattr(cur, name)), f"{key}.{name}")
    for name in ("jitter_us", "reboot_outage_s", "delay_ms"):
        values[name] = _number(section.get(name, getattr(cur, name)), f"{key}.{name}", minimum=0.0)
    for name, allowed in (("jitter", JITTER_KINDS), ("rounding", ROUNDINGS)):
        v = section.get(name, getattr(cur, name))
        if v not in allowed:
            raise ConfigError(f"{key}.{name}: must be one of {', '.join(allowed)}, got {v!r}")
        values[name] = str(v)
    reboot = section.get("reboot_s", cur.reboot_s)
    values["reboot_s"] = None if reboot is None else _number(reboot, f"{key}.reboot_s", minimum=0.0, strict=True)
    try:
        return DeviceClock(**values)
    except ValueError as exc:
        raise ConfigError(f"{key}: {exc}") from None
