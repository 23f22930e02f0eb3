"""A gyro sample reordered across ticks (it arrives after its successor was already put on the
grid) cannot be used: the grid has moved past it.  With two clocks the flight controller's
counter takes it as LATE and so as filling the gap its successor had opened; the loss must still
be counted as a dropped gyro sample (it was silent: samples_dropped stayed 0).  A reorder within
one tick is sorted and used, and a duplicate is no loss: neither is counted."""

from __future__ import annotations

import numpy as np
import pytest

from companion.config import load_config
from companion.ingest.pipeline import IngestPipeline
from companion.mavlink.messages import AccelArrayFlat, ImuSample
from tests.conftest import ROOT

SECONDS = 4.0


def _messages(rng: np.random.Generator) -> list[tuple[float, object]]:
    """(arrival µs, message) of a 1 kHz gyro (FC clock) and a 5 kHz array in batches of 10 (its
    own clock, 2 s ahead), arriving ~0.5 ms after their newest sample, in arrival order."""
    out: list[tuple[float, object]] = []
    for i in range(int(SECONDS * 1000)):
        t = 1_000_000 + i * 1000
        w = tuple(float(x) for x in 0.05 * rng.standard_normal(3))
        out.append((t + 500.0 + float(rng.uniform(0, 50)), ImuSample(t, 1, 1, 0, w, (0.0, 0.0, -9.81))))
    for j in range(int(SECONDS * 500)):
        t = 1_000_000 + j * 2000
        vals = [float(x) for x in rng.normal(0.0, 0.01, 60)]
        arrival = t + 1800.0 + 500.0 + float(rng.uniform(0, 50))
        out.append((arrival, AccelArrayFlat(t + 2_000_000, 200, 1, 0, 6, 10, vals)))
    out.sort(key=lambda m: m[0])
    return out


def _play(messages: list[tuple[float, object]], tick_us: float = 20_000.0) -> IngestPipeline:
    pipe = IngestPipeline(load_config(ROOT / "config" / "default.yaml"))
    next_tick = messages[0][0] + tick_us
    for arrival, msg in messages:
        while arrival >= next_tick:
            pipe.advance()
            next_tick += tick_us
        pipe.route(msg, arrival * 1e-6, round(arrival))  # type: ignore[arg-type]
    pipe.advance()
    return pipe


def _gyro_index(messages: list[tuple[float, object]], t_us: int) -> int:
    return next(i for i, (_, m) in enumerate(messages) if isinstance(m, ImuSample) and m.t_us == t_us)


def _tick(messages: list[tuple[float, object]], arrival_us: float, tick_us: float = 20_000.0) -> int:
    return int((arrival_us - messages[0][0]) // tick_us)


def _deliver_after(msgs: list[tuple[float, object]], sample: object, after_t_us: int) -> None:
    """Put `sample` right after the gyro sample stamped `after_t_us`, arriving 1 µs after it."""
    j = _gyro_index(msgs, after_t_us)
    msgs.insert(j + 1, (msgs[j][0] + 1.0, sample))


@pytest.mark.parametrize("case", ["clean", "across ticks", "within a tick", "duplicate"])
def test_a_gyro_sample_reordered_across_ticks_is_counted_as_dropped(case: str) -> None:
    msgs = _messages(np.random.default_rng(1))
    # A gyro sample well after the alignment whose successor arrives in the same tick.
    t_k = next(t for t in range(1_000_000 + 3000 * 1000, 1_000_000 + 3100 * 1000, 1000)
               if _tick(msgs, msgs[_gyro_index(msgs, t)][0]) == _tick(msgs, msgs[_gyro_index(msgs, t + 1000)][0] + 1.0))
    k = _gyro_index(msgs, t_k)
    sample = msgs[k][1]
    if case == "across ticks":
        del msgs[k]
        _deliver_after(msgs, sample, t_k + 50_000)  # 50 ms late: its successors went on the grid before
    elif case == "within a tick":
        del msgs[k]
        _deliver_after(msgs, sample, t_k + 1000)  # after its successor, in the same tick: sorted, used
    elif case == "duplicate":
        _deliver_after(msgs, sample, t_k + 50_000)  # again, 50 ms later
    pipe = _play(msgs)
    assert pipe.clock is not None
    expected = 1 if case == "across ticks" else 0
    assert pipe.grid.counters.gyro_dropped == expected, (case, pipe.grid.counters, pipe.clock.gyro_missing)
    if case == "within a tick":
        assert pipe.clock.fc.counter.stats.late == 1  # the counter did see it out of order
