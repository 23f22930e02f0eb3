"""ClockMap and TimeBase: offset and drift from arrivals and TIMESYNC; the array in FC time."""

from __future__ import annotations

import numpy as np
import pytest

from companion.timing.clockmap import ClockMap, Source
from companion.timing.timebase import SourceClock, TimeBase, status_text
from companion.timing.timesync import TimesyncRequester, answer

FS = 5000.0
BATCH = 10
LOCAL0_US = 5.0e10  # the service's monotonic clock when the run starts (arbitrary)




def _udp_delay_us(n: int, rng: np.random.Generator, floor_us: float) -> np.ndarray:
    """One-way delays: a floor, an exponential body and a 1 % tail of slow packets."""
    slow = (rng.random(n) < 0.01) * rng.exponential(5000.0, n)
    return floor_us + rng.exponential(400.0, n) + slow


def _board(duration_s: float, rng: np.random.Generator, *, offset_s: float = 2.0, ppm: float = 150.0,
           floor_us: float = 300.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(first-sample stamps, newest-sample truth time s, arrival local µs) per batch."""
    n = int(duration_s * FS / BATCH)
    t_first = np.arange(n) * BATCH / FS
    t_newest = t_first + (BATCH - 1) / FS
    stamps = np.floor((offset_s + t_first * (1 + ppm * 1e-6) + rng.uniform(-40e-6, 40e-6, n)) * 1e6)
    arrival = LOCAL0_US + t_newest * 1e6 + _udp_delay_us(n, rng, floor_us)
    return stamps.astype(np.int64), t_newest, arrival


def test_arrivals_recover_offset_and_drift() -> None:
    rng = np.random.default_rng(11)
    offset_s, ppm, floor_us = 2.0, 150.0, 300.0
    stamps, _, arrival = _board(120.0, rng, offset_s=offset_s, ppm=ppm, floor_us=floor_us)
    # Through the sample counter, which feeds the map the newest sample's de-jittered stamp (raw
    # stamps would bias the envelope by the jitter: it picks the most positive one).
    src = SourceClock(200.0)
    for s, a in zip(stamps, arrival, strict=True):
        src.on_batch(int(s), BATCH, float(a))
    f = src.fit()
    assert f is not None and f.source is Source.ARRIVAL
    # The envelope is the clock plus the minimum one-way delay; the fit spans the last minute
    # (10 s is an extrapolation over 50 s).
    for t in (10.0, 60.0, 119.0):
        source_us = (offset_s + t * (1 + ppm * 1e-6)) * 1e6
        truth_local = LOCAL0_US + t * 1e6 + floor_us
        assert abs(f.to_local_us(source_us) - truth_local) < 200.0  # the 0.2 ms
        assert t < 60.0 or abs(f.to_local_us(source_us) - truth_local) < 20.0  # what it does
        assert f.to_source_us(f.to_local_us(source_us)) == pytest.approx(source_us, abs=1e-3)
    assert f.source_ppm == pytest.approx(ppm, abs=5.0)
    assert f.source_ppm == pytest.approx(ppm, abs=0.5)
    assert f.std_us(float(stamps[-1])) < 5.0


def test_a_congested_stretch_does_not_move_the_map() -> None:
    rng = np.random.default_rng(12)
    stamps, t_newest, arrival = _board(60.0, rng, floor_us=300.0)
    stall = (t_newest > 20.0) & (t_newest < 23.0)
    arrival = arrival + stall * 30_000.0  # 3 s where every packet is 30 ms late
    m = ClockMap()
    for s, a in zip(stamps, arrival, strict=True):
        m.add_arrival(float(s), float(a))
    f = m.fit()
    assert f is not None
    # Fed the first sample's stamp: the envelope also holds the batch's 1.8 ms of sampling.
    truth_local = LOCAL0_US + 40.0 * 1e6 + (BATCH - 1) * 200.0 + 300.0
    assert abs(f.to_local_us((2.0 + 40.0 * (1 + 150e-6)) * 1e6) - truth_local) < 25.0


def test_timesync_map_has_no_one_way_delay() -> None:
    rng = np.random.default_rng(13)
    peer_offset_s, ppm = 7.5, -80.0  # the peer's clock: 7.5 s ahead of ours, 80 ppm slow
    req = TimesyncRequester(tag=191)
    m = ClockMap()
    for t in np.arange(0.0, 60.0, 0.1):
        send_ns = int(LOCAL0_US * 1e3 + t * 1e9)
        tc1, ts1 = req.request(send_ns)
        up, down = _udp_delay_us(2, rng, 300.0)
        peer_ns = int((peer_offset_s + (t + up * 1e-6) * (1 + ppm * 1e-6)) * 1e6) * 1000
        reply = answer(tc1, ts1, peer_ns)
        assert reply is not None
        rt = req.on_response(reply[0], reply[1], int(send_ns + (up + down) * 1e3))
        if rt is not None:
            m.add_round_trip(rt.local_send_ns * 1e-3, rt.peer_ns * 1e-3, rt.local_receive_ns * 1e-3)
        # The same peer's samples arriving with the same link delay (floor 300 µs).
        for dt in (0.0, 0.05):
            u = t + dt
            m.add_arrival((peer_offset_s + u * (1 + ppm * 1e-6)) * 1e6, LOCAL0_US + u * 1e6
                          + float(_udp_delay_us(1, rng, 300.0)[0]))
    f = m.fit()
    assert f is not None and f.source is Source.TIMESYNC
    truth_local = LOCAL0_US + 30.0 * 1e6
    assert abs(f.to_local_us((peer_offset_s + 30.0 * (1 + ppm * 1e-6)) * 1e6) - truth_local) < 50.0
    assert f.source_ppm == pytest.approx(ppm, abs=2.0)
    delay = m.one_way_delay_us()
    assert delay is not None and delay == pytest.approx(300.0, abs=60.0)
    assert req.stats.answered > 500 and req.stats.slow < 20


def test_reset_keeps_the_rate_and_consistency_tells_a_jump() -> None:
    rng = np.random.default_rng(14)
    stamps, _, arrival = _board(20.0, rng)
    m = ClockMap()
    for s, a in zip(stamps, arrival, strict=True):
        m.add_arrival(float(s), float(a))
    f = m.fit()
    assert f is not None
    assert m.consistent(float(stamps[-1]) + 2000.0, float(arrival[-1]) + 2000.0)
    assert not m.consistent(1000.0, float(arrival[-1]) + 2000.0)  # the clock restarted
    m.reset(keep_rate=True)
    assert m.fit() is None and m.prior_rate == pytest.approx(f.rate)
    m.add_arrival(1000.0, 7.0e10)
    g = m.fit()
    assert g is not None and g.rate == pytest.approx(f.rate) and g.to_local_us(1000.0) == pytest.approx(7.0e10)


def _feed_fc_and_array(tb: TimeBase, rng: np.random.Generator, duration_s: float, *,
                       reboot_s: float | None = None, fc_reboot_s: float | None = None,
                       timesync: bool = True) -> None:
    """The flight controller (1 kHz, own clock = truth, rounded, ±20 µs) and the board
    (2 s ahead, +150 ppm, ±40 µs, rounded; optionally rebooting) through one local clock."""
    n_g = int(duration_s * 1000)
    tg = (np.arange(n_g) * 5 + 2) / FS
    fc_clock_s = tg.copy()
    g_keep = np.ones(n_g, dtype=bool)
    if fc_reboot_s is not None:  # its clock restarts at 0, silent for 0.3 s
        fc_clock_s = np.where(tg >= fc_reboot_s, tg - fc_reboot_s, tg)
        g_keep = ~((tg >= fc_reboot_s) & (tg < fc_reboot_s + 0.3))
    g_stamp = np.floor((fc_clock_s + rng.uniform(-20e-6, 20e-6, n_g)) * 1e6).astype(np.int64)
    g_arrive = LOCAL0_US + (tg + 2 / FS) * 1e6 + _udp_delay_us(n_g, rng, 60.0)
    n_b = int(duration_s * FS / BATCH)
    t_first = np.arange(n_b) * BATCH / FS
    clock_s = 2.0 + t_first * (1 + 150e-6)
    if reboot_s is not None:
        after = t_first >= reboot_s
        clock_s[after] = 0.2 + (t_first[after] - reboot_s) * (1 + 150e-6)
        keep = ~((t_first >= reboot_s) & (t_first < reboot_s + 0.2))  # silent while booting
    else:
        keep = np.ones(n_b, dtype=bool)
    a_stamp = np.floor((clock_s + rng.uniform(-40e-6, 40e-6, n_b)) * 1e6).astype(np.int64)
    a_arrive = LOCAL0_US + (t_first + (BATCH - 1) / FS) * 1e6 + _udp_delay_us(n_b, rng, 80.0)
    events = sorted([(float(a), 0, i) for i, a in enumerate(a_arrive) if keep[i]]
                    + [(float(a), 1, i) for i, a in enumerate(g_arrive) if g_keep[i]])
    req = TimesyncRequester(tag=191)
    next_sync = LOCAL0_US
    for local_us, kind, i in events:
        if kind == 0:
            tb.array.on_batch(int(a_stamp[i]), BATCH, local_us)
        else:
            tb.fc.on_batch(int(g_stamp[i]), 1, local_us)
        if timesync and local_us >= next_sync:
            next_sync += 100_000.0
            tc1, ts1 = req.request(int(local_us * 1e3))
            up, down = _udp_delay_us(2, rng, 60.0)
            t_fc_us = local_us - LOCAL0_US + up  # the FC clock is truth here (until it reboots)
            if fc_reboot_s is not None and t_fc_us >= fc_reboot_s * 1e6:
                if t_fc_us < (fc_reboot_s + 0.3) * 1e6:
                    continue  # rebooting: no answer
                t_fc_us -= fc_reboot_s * 1e6
            fc_ns = int(t_fc_us // 1) * 1000
            reply = answer(tc1, ts1, fc_ns)
            assert reply is not None
            rt = req.on_response(reply[0], reply[1], int((local_us + up + down) * 1e3))
            if rt is not None:
                tb.fc.on_round_trip(rt)


def test_array_in_the_flight_controllers_time_base() -> None:
    rng = np.random.default_rng(15)
    tb = TimeBase(SourceClock(1000.0), SourceClock(200.0))
    _feed_fc_and_array(tb, rng, 120.0)
    rel = tb.relation()
    assert rel is not None
    # The board is 2 s ahead at FC time 0 and gains 150 ppm.  The flight controller answers
    # TIMESYNC (its map carries no delay, not the 400 µs its message leaves after the stamped
    # centre of its averaging); the board does not, so the relation carries the board's minimum
    # one-way delay (80 µs): what the residual-delay estimator then measures.
    assert rel.offset_at_fc_us(0.0) == pytest.approx(2.0e6 - 80.0, abs=40.0)
    assert rel.drift_ppm == pytest.approx(150.0, abs=5.0)
    k = np.array([0, 250_000, 599_990])
    t_fc = tb.array_to_fc_us(k)
    assert t_fc is not None
    np.testing.assert_allclose(t_fc, k * 200.0 + 80.0, atol=40.0)
    # The inverse: FC time back to the array's sample index (to put the gyro on its grid).
    back = tb.fc_to_array_index(t_fc)
    assert back is not None
    np.testing.assert_allclose(back, k, atol=1e-6)
    # The per-message scalar forms are the same arithmetic: equal to the bit.
    tb.array_delay_us = 123.25
    t_fc = tb.array_to_fc_us(k)
    back = tb.fc_to_array_index(t_fc)
    assert t_fc is not None and back is not None
    assert [tb.array_index_to_fc_us(float(i)) for i in k] == t_fc.tolist()
    assert [tb.fc_us_to_array_index(float(t)) for t in t_fc] == back.tolist()
    tb.array_delay_us = 0.0
    std = tb.array_to_fc_std_us(300_000.0)
    assert std is not None and 0 < std < 20.0
    assert status_text("array", rel, "arrival").startswith("clock array +20")
    assert len(status_text("array", rel, "arrival").encode()) <= 50
    assert tb.fc.summary()["clock_source"] == "timesync"
    assert tb.array.summary()["resets"] == 0 and tb.array.summary()["missing"] == 0  # reordering only


def test_board_reboot_remaps_within_two_seconds() -> None:
    rng = np.random.default_rng(16)
    tb = TimeBase(SourceClock(1000.0), SourceClock(200.0))
    _feed_fc_and_array(tb, rng, 62.0, reboot_s=60.0)
    assert tb.array.reboots == 1 and tb.array.counter.epoch == 1
    # Sample 0 of the new epoch is the first batch after the boot (truth 60.2 s).
    t_fc = tb.array_to_fc_us(np.array([0, 4000]))
    assert t_fc is not None
    np.testing.assert_allclose(t_fc, np.array([60.2e6, 60.2e6 + 4000 * 200.0]) + 80.0, atol=200.0)
    rel = tb.relation()
    assert rel is not None and rel.drift_ppm == pytest.approx(150.0, abs=5.0)


def test_flight_controller_reboot_moves_the_time_base() -> None:
    rng = np.random.default_rng(17)
    tb = TimeBase(SourceClock(1000.0), SourceClock(200.0))
    _feed_fc_and_array(tb, rng, 63.0, fc_reboot_s=60.0)
    assert tb.fc.reboots == 1 and tb.fc.counter.epoch == 1 and tb.array.counter.epoch == 0
    # Array samples now land in the rebooted FC clock: truth time minus 60 s.
    k = np.array([62.0 * FS], dtype=float)
    t_fc = tb.array_to_fc_us(k)
    assert t_fc is not None
    np.testing.assert_allclose(t_fc, (62.0 - 60.0) * 1e6 + 80.0, atol=200.0)
    assert tb.fc.summary()["clock_source"] == "timesync"


def test_no_map_before_data() -> None:
    tb = TimeBase(SourceClock(1000.0), SourceClock(200.0))
    assert not tb.ready() and tb.array_to_fc_us(0) is None and tb.relation() is None
    assert tb.array_index_to_fc_us(0.0) is None and tb.fc_us_to_array_index(0.0) is None
