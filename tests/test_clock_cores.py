"""The compiled clock cores (``_clockfast``: the counter's arithmetic, the windowed line's step, a
source clock's usual batch) against their Python forms, on streams with everything a link and a
board do to stamps: the same verdicts, counts and clock maps, to the bit.

Skipped where ``_clockfast`` was not built (then only the Python forms run:
tests/test_install_without_compiler.py)."""

from __future__ import annotations

import numpy as np
import pytest

from companion.timing.clockmap import ClockMap
from companion.timing.counter import PySampleCounter, SampleCounter
from companion.timing.counter import compiled as counter_compiled
from companion.timing.timebase import PySourceClock, SourceClock

pytestmark = pytest.mark.skipif(not counter_compiled(), reason="the compiled clock cores were not built")

INTERVAL_US = 200.0


def _stream(rng: np.random.Generator, n: int) -> list[tuple[int, int, float]]:
    """(first stamp, count, arrival µs) of `n` batches of a 5 kHz board, 150 ppm fast, stamps
    jittered ±40 µs, arriving 0.4 ms + an exponential tail later; with losses, reorders,
    duplicates, stamps from the future, a reboot, a stray jump, and a spell where the link's delay
    drops after a larger one (the map re-learned)."""
    out: list[tuple[int, int, float]] = []
    t_board = 3_000_000.0
    local = 10_000_000.0
    base_delay = 400.0
    for i in range(n):
        count = 10
        step = count * INTERVAL_US
        t_board += step * (1 + 150e-6)
        local += step
        if i == n // 3:
            t_board = 500_000.0  # a reboot: the board's clock restarts
        if i == n // 2:
            base_delay = 80_000.0  # a congested spell (longer than the map's 8 windows) ...
        elif i == n // 2 + 3000:
            base_delay = 400.0  # ... then clear: the stamps look ahead of the stale map
        stamp = int(t_board + rng.uniform(-40, 40))
        arrival = local + base_delay + float(rng.exponential(150.0))
        r = rng.random()
        if r < 0.02:
            continue  # lost
        if r < 0.03 and out:
            stamp_again, count_again, _ = out[int(rng.integers(max(0, len(out) - 30), len(out)))]
            out.append((stamp_again, count_again, arrival))  # again, later
        elif r < 0.035:
            out.append((stamp + 5_000_000, count, arrival))  # from the future
        elif r < 0.037:
            out.append((stamp - 3_000_000, count, arrival))  # a stray jump back
        elif r < 0.04 and len(out) > 2:
            out[-1], out[-2] = out[-2], out[-1]  # reordered
        out.append((stamp, count, arrival))
    return out


def _fit_tuple(clock: ClockMap) -> tuple[float, ...] | None:
    f = clock.fit()
    return None if f is None else (f.source_c_us, f.local_c_us, f.rate, f.var_c_us2, f.var_rate, f.windows)


@pytest.mark.parametrize("seed", range(4))
def test_source_clock_cores_agree_to_the_bit(seed: int) -> None:
    rng = np.random.default_rng(seed)
    stream = _stream(rng, 12_000)
    fast = SourceClock(INTERVAL_US, clock=ClockMap(windows=8))
    ref = PySourceClock(INTERVAL_US, counter=PySampleCounter(INTERVAL_US), clock=ClockMap(windows=8, compiled=False))
    assert type(fast.counter) is SampleCounter and type(ref.counter) is PySampleCounter
    kinds = set()
    for stamp, count, arrival in stream:
        v = fast.on_batch(stamp, count, arrival)
        assert v == ref.on_batch(stamp, count, arrival)
        kinds.add(v.kind)
        assert fast.holding == ref.holding
    assert _fit_tuple(fast.clock) == _fit_tuple(ref.clock)
    assert fast.summary() == ref.summary()
    assert fast.clock.arrivals == ref.clock.arrivals
    s = fast.summary()
    # The stream did exercise the unusual paths (so the compiled one handed them over correctly).
    assert s["reboots"] >= 1 and s["relearned"] >= 1 and s["implausible"] > 0
    assert s["late"] + s["duplicates"] > 0 and s["gaps"] > 0
    assert len(kinds) >= 5


def test_windowed_line_cores_agree_on_round_trips() -> None:
    rng = np.random.default_rng(7)
    fast, ref = ClockMap(), ClockMap(compiled=False)
    t = 1_000_000.0
    for _ in range(20_000):
        t += 1000.0
        rtt = float(rng.exponential(300.0)) + 100.0
        send = t * (1 - 80e-6) + 5e5
        for m in (fast, ref):
            m.add_round_trip(send, t, send + rtt)
            m.add_arrival(t, send + 0.5 * rtt)
        assert _fit_tuple(fast) == _fit_tuple(ref)
    assert fast.one_way_delay_us() == ref.one_way_delay_us()


def test_the_compiled_source_clock_takes_what_the_python_one_takes() -> None:
    # numpy integers and floats as stamps go the Python way (int() of them), with the same verdicts.
    fast = SourceClock(INTERVAL_US)
    ref = PySourceClock(INTERVAL_US, counter=PySampleCounter(INTERVAL_US), clock=ClockMap(compiled=False))
    for k in range(500):
        stamp = [np.int64(k * 2000), k * 2000, float(k * 2000)][k % 3]
        assert fast.on_batch(stamp, 10, k * 2000 + 700.0) == ref.on_batch(stamp, 10, k * 2000 + 700.0)  # type: ignore[arg-type]
    with pytest.raises(TypeError):
        fast.on_batch(None, 10, 0.0)  # type: ignore[arg-type]


def _two_streams(rng: np.random.Generator, seconds: float) -> list[tuple[str, int, int, float]]:
    """(kind, stamp µs, count, arrival µs) of a flight controller's 1 kHz gyro and a board's 5 kHz
    array in batches of 10, each on its own clock (the board 2 s ahead, 150 ppm fast; the FC 40
    ppm slow), arriving 0.3-0.5 ms + a tail later, in arrival order; with losses, a duplicated
    and a reordered batch, a gyro stamp from the future and a board reboot."""
    out: list[tuple[str, int, int, float]] = []
    n_gyro = int(seconds * 1000)
    for i in range(n_gyro):
        t = 1e6 + i * 1000.0
        stamp = int(t * (1 - 40e-6) + rng.uniform(-30, 30))
        if i == n_gyro // 2:
            stamp += 3_000_000  # from the future
        if rng.random() > 0.01:
            out.append(("gyro", stamp, 1, t + 300.0 + float(rng.exponential(80.0))))
    board_zero = 0.0
    for j in range(int(seconds * 500)):
        t = 1e6 + j * 2000.0
        if j == int(seconds * 500 * 0.6):
            board_zero = t - 400_000.0  # the board reboots: its clock restarts near 0.4 s
        stamp = int((t - board_zero + 2e6 * (board_zero == 0.0)) * (1 + 150e-6) + rng.uniform(-40, 40))
        arrival = t + 1800.0 + 400.0 + float(rng.exponential(100.0))
        r = rng.random()
        if r < 0.01:
            continue
        out.append(("array", stamp, 10, arrival))
        if r > 0.995:
            out.append(("array", stamp, 10, arrival + 50.0))  # duplicated
    out.sort(key=lambda m: m[3])
    k = len(out) // 3
    out[k], out[k + 1] = out[k + 1], out[k]  # reordered
    return out


@pytest.mark.parametrize("seed", range(3))
def test_clock_model_cores_agree_to_the_bit(seed: int) -> None:
    from companion.ingest.clocks import ClockModel, PyClockModel

    rng = np.random.default_rng(seed)
    stream = _two_streams(rng, 20.0)
    fast, ref = ClockModel(200, 0.0), PyClockModel(200, 0.0)
    assert type(fast.array.counter) is SampleCounter and type(ref.array.counter) is PySampleCounter
    grids: list[int] = []
    for i, (kind, stamp, count, arrival) in enumerate(stream):
        if i == len(stream) // 2:
            for m in (fast, ref):
                m.schedule_delay(float(stamp) + 2e5, 0.0003)  # a residual delay moved in
        if kind == "gyro":
            assert fast.on_gyro(stamp, arrival) == ref.on_gyro(stamp, arrival)
            g = fast.gyro_grid_us(stamp)
            assert g == ref.gyro_grid_us(stamp)
        else:
            g = fast.on_array_batch(stamp, count, arrival)
            assert g == ref.on_array_batch(stamp, count, arrival)
        if g is not None:
            grids.append(g)
    t = np.asarray(sorted(set(grids))[-5000:], dtype=np.int64)
    np.testing.assert_array_equal(fast.grid_to_fc_us(t), ref.grid_to_fc_us(t))
    assert fast.summary() == ref.summary()
    s = fast.summary()
    assert s["array_reboots"] >= 1 and s["fc_implausible"] >= 1 and s["array_batches_duplicate"] >= 1
    assert s["fc"]["missing"] > 0 and s["array"]["missing"] > 0


@pytest.mark.parametrize("seed", range(2))
def test_input_router_cores_agree_to_the_bit(seed: int) -> None:
    """The compiled route against the Python one, with their clock models, on the two streams plus
    what the route must leave to the Python form or ignore: another IMU instance, another
    system's array, an array of the wrong channel count and interval, an attitude."""
    from companion.config import load_config
    from companion.ingest.clocks import ClockModel, PyClockModel
    from companion.ingest.inputs import InputRouter, PyInputRouter
    from companion.mavlink.messages import AccelArrayFlat, AttitudeSample, ImuSample
    from tests.conftest import ROOT

    cfg = load_config(ROOT / "config" / "default.yaml")
    fast, ref = InputRouter(cfg, ClockModel(200, 0.0)), PyInputRouter(cfg, PyClockModel(200, 0.0))
    assert fast._fast and type(fast).route is not type(ref).route
    rng = np.random.default_rng(seed)
    stream = _two_streams(rng, 12.0)
    for i, (kind, stamp, count, arrival) in enumerate(stream):
        now_s = arrival * 1e-6 + 0.001
        items: list[object]
        if kind == "gyro":
            w = tuple(float(x) for x in rng.normal(size=3))
            items = [ImuSample(stamp, 1, 1, 0, w, (0.1, -0.2, -9.8))]
            if i % 97 == 0:
                items.append(ImuSample(stamp, 1, 1, 1, w, (0.0, 0.0, -9.8)))  # another instance
        else:
            vals = [float(x) for x in rng.normal(size=6 * count)]
            items = [AccelArrayFlat(stamp, 200, 1, 0, 6, count, vals)]
            if i % 89 == 0:
                items.append(AccelArrayFlat(stamp, 200, 2, 0, 6, count, vals))  # another system
            if i % 131 == 0:
                items.append(AccelArrayFlat(stamp, 250, 1, 0, 6, count, vals))  # wrong interval
                items.append(AccelArrayFlat(stamp, 200, 1, 0, 4, count, vals[:4 * count]))  # wrong channels
            if i % 211 == 0:
                items.append(AttitudeSample(stamp, (1.0, 0.0, 0.0, 0.0), 1, 1))
        for item in items:
            fast.route(item, now_s, round(arrival))  # type: ignore[arg-type]
            ref.route(item, now_s, round(arrival))  # type: ignore[arg-type]
        if i % 25 == 0:
            a, b = fast.collect(), ref.collect()
            for name in ("gyro_t_us", "gyro_rad_s", "fc_accel_m_s2", "accel_t_us", "accel_m_s2", "gyro_grid_t_us"):
                x, y = getattr(a, name), getattr(b, name)
                np.testing.assert_array_equal(x, y, err_msg=name)
                assert x.dtype == y.dtype and x.shape == y.shape, name
            assert a.attitudes == b.attitudes
    assert fast.counters == ref.counters and fast.last_gyro_s == ref.last_gyro_s
    assert fast.last_accel_s == ref.last_accel_s and fast.take_new_reasons() == ref.take_new_reasons()
    c = fast.counters
    assert c.gyro_messages > 10_000 and c.accel_messages > 5_000 and c.rejected_batches > 0


def test_compiled_collect_takes_the_usual_lists_and_leaves_the_rest_to_python() -> None:
    """``collect`` on the compiled core's arrays (``RouterCore._arrays``) gives what the Python
    form gives: for consecutive batches, for batches that are not (their times then computed
    per batch), for nothing routed; and a list it does not take (an int among the values) goes to
    the Python form, with the same result."""
    from companion.config import load_config
    from companion.ingest.clocks import ClockModel, PyClockModel
    from companion.ingest.inputs import InputRouter, PyInputRouter
    from tests.conftest import ROOT

    cfg = load_config(ROOT / "config" / "default.yaml")
    fast, ref = InputRouter(cfg, ClockModel(200, 0.0)), PyInputRouter(cfg, PyClockModel(200, 0.0))
    if type(fast).route is type(ref).route:
        pytest.skip("the _clockfast extension was not built here")
    cases = {
        "consecutive": ([1000, 3000], [200, 200], [10, 10]),
        "a gap between batches": ([1000, 5000], [200, 200], [10, 10]),
        "the last of another interval": ([1000, 3000], [200, 250], [10, 10]),
        "nothing": ([], [], []),
    }
    for name, (t0s, dts, ns) in cases.items():
        for r in (fast, ref):
            r._clear()
            r._g_t.extend([5, 6])
            r._g_grid.extend([50, -1])
            r._g_w.extend([0.1 * k for k in range(6)])
            r._g_f.extend([0.2 * k for k in range(6)])
            r._b_t0.extend(t0s)
            r._b_dt.extend(dts)
            r._b_n.extend(ns)
            r._b_vals.extend([0.01 * k for k in range(6 * sum(ns))])
        assert fast._arrays(np.empty, np.int64) is not None and ref._arrays(np.empty, np.int64) is None
        a, b = fast.collect(), ref.collect()
        for field in ("gyro_t_us", "gyro_rad_s", "fc_accel_m_s2", "accel_t_us", "accel_m_s2", "gyro_grid_t_us"):
            x, y = getattr(a, field), getattr(b, field)
            np.testing.assert_array_equal(x, y, err_msg=f"{name}: {field}")
            assert x.dtype == y.dtype and x.shape == y.shape, f"{name}: {field}"
        assert fast._g_t == [] and fast._b_vals == []  # cleared, as the Python form
    fast._g_w.extend([1, 0.0, 0.0])  # an int: not the compiled core's
    assert fast._arrays(np.empty, np.int64) is None
    np.testing.assert_array_equal(fast.collect().gyro_rad_s, [[1.0, 0.0, 0.0]])
