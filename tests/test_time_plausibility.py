"""Plausibility of time: a stamp far from its source's clock model is refused and counted, not
believed, while a genuine reboot or a real gap still re-synchronises.

A simulated flight (paper profile) goes through the ingest path as the service runs it
(``IngestPipeline``: router → clock models → grid → estimator), the board's clock 2 s ahead of
the flight controller's, with one forged message in the middle; the grid samples and the
estimate must be those of the clean run, sample for sample.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from companion.config import ChannelSource
from companion.ingest.grid import GridBlock
from companion.ingest.pipeline import IngestPipeline
from companion.mavlink.messages import AccelArrayFlat, AttitudeSample, Decoded, ImuSample
from companion.sim.run import SimulatedRun, scenario_config, simulate_scenario
from companion.sim.scenario import load_scenario
from companion.timing.counter import Kind
from companion.timing.timebase import SourceClock

DURATION_S = 7.0
AT_S = 4.0  # the forged message arrives here (after the 2 s alignment)
ARRAY_OFFSET_US = 2_000_000  # the board's clock is 2 s ahead
BATCH = 10  # array samples per ACCEL_ARRAY; 2 gyro samples per batch (1 kHz against 5 kHz)
FC_LAG_US, ARRAY_LAG_US = 500, 500  # arrival after the stamp

# (sim sample index, stamp µs, arrival µs) → messages to route in place of / besides the genuine one.
Hook = Callable[[str, int, int, int], list[tuple[Decoded | AccelArrayFlat, int]] | None]


@pytest.fixture(scope="module")
def flight() -> tuple[SimulatedRun, Any]:
    sc = dataclasses.replace(load_scenario("paper"), duration_s=DURATION_S)
    cfg = scenario_config(sc, None, "ekf")
    cfg = dataclasses.replace(cfg, inputs=dataclasses.replace(
        cfg.inputs, accel=dataclasses.replace(cfg.inputs.accel, estimate_delay=False)))
    return simulate_scenario(sc, cfg, 1), cfg


def _gyro(t_us: int, w: Any) -> ImuSample:
    return ImuSample(t_us, 1, 1, 0, tuple(float(x) for x in w), (0.0, 0.0, -9.81))


def _array(t_us: int, values: Any) -> AccelArrayFlat:
    flat = [float(x) for x in np.asarray(values).ravel()]
    return AccelArrayFlat(t_us, 200, 1, 0, 6, len(flat) // 6, flat)


def play(flight: tuple[SimulatedRun, Any], hook: Hook | None = None) -> tuple[IngestPipeline, list[GridBlock]]:
    """Route the flight into a fresh pipeline (advancing every 10 ms); `hook` may replace or add
    messages: hook(kind, sample index, stamp µs, arrival µs) → [(message, arrival µs)] or None."""
    run, cfg = flight
    m = run.meas
    pipe = IngestPipeline(cfg)
    blocks: list[GridBlock] = []
    pipe.route(AttitudeSample(0, tuple(float(x) for x in run.truth.q_nb[0]), 1, 1), FC_LAG_US * 1e-6, FC_LAG_US)
    n = m.t_s.shape[0] - BATCH
    for k in range(0, n, BATCH):
        t_us = round(float(m.t_s[k]) * 1e6)
        items: list[tuple[Decoded | AccelArrayFlat, int]] = []
        for j in (k, k + BATCH // 2):
            tj = round(float(m.t_s[j]) * 1e6)
            got = hook("gyro", j, tj, tj + FC_LAG_US) if hook else None
            items += [(_gyro(tj, m.gyro_rad_s[j]), tj + FC_LAG_US)] if got is None else got
        got = hook("array", k, t_us + ARRAY_OFFSET_US, t_us + ARRAY_LAG_US) if hook else None
        items += [(_array(t_us + ARRAY_OFFSET_US, m.accel_m_s2[k:k + BATCH]), t_us + ARRAY_LAG_US)] if (
            got is None) else got
        for item, arrival in items:
            pipe.route(item, arrival * 1e-6, arrival)
        if k % (5 * BATCH) == 0:
            blocks += pipe.advance()
    blocks += pipe.advance()
    return pipe, blocks


@pytest.fixture(scope="module")
def clean(flight: tuple[SimulatedRun, Any]) -> tuple[IngestPipeline, list[GridBlock]]:
    return play(flight)


def _grid(blocks: list[GridBlock]) -> tuple[np.ndarray, np.ndarray]:
    return np.concatenate([b.t_us for b in blocks]), np.concatenate([b.gyro_rad_s for b in blocks])


def _inject(kind: str, make: Callable[[int, int], Decoded | AccelArrayFlat]) -> Hook:
    """A hook that adds one forged message after the genuine one at AT_S."""
    done: list[bool] = []

    def hook(k: str, index: int, stamp: int, arrival: int) -> list[tuple[Decoded | AccelArrayFlat, int]] | None:
        if k != kind or done or index < AT_S * 5000:
            return None
        done.append(True)
        return [(_genuine(k, index, stamp), arrival), (make(stamp, arrival), arrival)]

    return hook


_FLIGHT: dict[str, Any] = {}


def _genuine(kind: str, index: int, stamp: int) -> Decoded | AccelArrayFlat:
    m = _FLIGHT["run"].meas
    return _gyro(stamp, m.gyro_rad_s[index]) if kind == "gyro" else _array(stamp, m.accel_m_s2[index:index + BATCH])


@pytest.fixture(autouse=True)
def _remember(flight: tuple[SimulatedRun, Any]) -> None:
    _FLIGHT["run"] = flight[0]


def _same_as_clean(clean: tuple[IngestPipeline, list[GridBlock]], pipe: IngestPipeline,
                   blocks: list[GridBlock]) -> None:
    t0, g0 = _grid(clean[1])
    t1, g1 = _grid(blocks)
    np.testing.assert_array_equal(t1, t0)  # no real sample dropped, none made up
    np.testing.assert_array_equal(g1, g0)  # nothing interpolated toward the forged value
    assert pipe.engine.counters.restarts == 0 and pipe.engine.counters.alignments == 1
    np.testing.assert_array_equal(pipe.engine.estimate().gyro_bias_rad_s, clean[0].engine.estimate().gyro_bias_rad_s)
    assert pipe.grid.counters.as_dict() == clean[0].grid.counters.as_dict()


@pytest.mark.parametrize("ahead_s", [4.0, 1.0, 0.2])
def test_one_gyro_stamp_ahead_is_refused_and_counted(flight: tuple[SimulatedRun, Any], clean: tuple[
        IngestPipeline, list[GridBlock]], ahead_s: float) -> None:
    pipe, blocks = play(flight, _inject("gyro", lambda stamp, _: _gyro(stamp + round(ahead_s * 1e6), (5.0, 5.0, 5.0))))
    _same_as_clean(clean, pipe, blocks)
    assert pipe.implausible_stamps == 1 and pipe.clock is not None and pipe.clock.counters.fc_implausible == 1
    assert pipe.clock.counters.fc_reboots == 0
    assert pipe.notices.count("FC time implausible: stamp refused") == 1


@pytest.mark.parametrize("ahead_s", [4.0, 3600.0, 1.0])
def test_one_far_future_accel_array_is_refused_and_counted(flight: tuple[SimulatedRun, Any], clean: tuple[
        IngestPipeline, list[GridBlock]], ahead_s: float) -> None:
    pipe, blocks = play(flight, _inject("array", lambda stamp, _: _array(stamp + round(ahead_s * 1e6),
                                                                         np.full((BATCH, 6), 50.0))))
    _same_as_clean(clean, pipe, blocks)
    assert pipe.clock is not None and pipe.clock.counters.array_implausible == 1
    assert pipe.clock.counters.array_reboots == 0 and pipe.clock.array.holding == 0
    assert pipe.notices.count("array time implausible: stamp refused") == 1


def test_one_stamp_far_in_the_past_is_refused(flight: tuple[SimulatedRun, Any], clean: tuple[
        IngestPipeline, list[GridBlock]]) -> None:
    """Behind the grid by more than any reordering, like a reboot: held, and dropped when the
    stream goes on on its grid."""
    pipe, blocks = play(flight, _inject("gyro", lambda stamp, _: _gyro(12_345, (5.0, 5.0, 5.0))))
    _same_as_clean(clean, pipe, blocks)
    assert pipe.clock is not None and pipe.clock.counters.fc_implausible == 1
    assert pipe.clock.counters.fc_reboots == 0


def test_flight_controller_reboot_still_resyncs(flight: tuple[SimulatedRun, Any]) -> None:
    """The FC's clock restarts near 0 at AT_S and goes on: a reboot (re-align on the new time
    base, as before), not refused stamps."""
    reboot_us = round(AT_S * 1e6)

    def hook(kind: str, index: int, stamp: int, arrival: int) -> list[tuple[Decoded | AccelArrayFlat, int]] | None:
        if kind != "gyro" or stamp < reboot_us:
            return None
        return [(_genuine("gyro", index, stamp - reboot_us + 1000), arrival)]

    pipe, blocks = play(flight, hook)
    assert pipe.clock is not None
    c = pipe.clock.counters
    assert c.fc_reboots == 1 and c.fc_implausible == 0
    t, _ = _grid(blocks)
    assert t[-1] < 0.5 * DURATION_S * 1e6  # the outputs are in the rebooted FC clock
    assert pipe.engine.counters.restarts == 1  # re-aligned once on the new time base
    assert not any("implausible" in n for n in pipe.notices)


def test_board_reboot_still_resyncs_and_keeps_the_estimate(flight: tuple[SimulatedRun, Any]) -> None:
    reboot_us = round(AT_S * 1e6)

    def hook(kind: str, index: int, stamp: int, arrival: int) -> list[tuple[Decoded | AccelArrayFlat, int]] | None:
        if kind != "array" or stamp - ARRAY_OFFSET_US < reboot_us:
            return None
        return [(_genuine("array", index, stamp - ARRAY_OFFSET_US - reboot_us + 300_000), arrival)]

    pipe, blocks = play(flight, hook)
    assert pipe.clock is not None
    assert pipe.clock.counters.array_reboots == 1 and pipe.clock.counters.array_implausible == 0
    assert pipe.engine.counters.alignments == 1 and pipe.engine.counters.restarts == 0
    assert pipe.grid.counters.accel_dropped == 2 * BATCH  # the two batches that confirmed the jump
    t, _ = _grid(blocks)
    assert np.all(np.diff(t) > 0)


def test_a_real_gap_still_resyncs(flight: tuple[SimulatedRun, Any]) -> None:
    """Both streams silent for 2.5 s (longer than the counters count through), then back on
    the same clocks: a silence, not a jump; nothing refused."""
    lo, hi = round(AT_S * 1e6), round((AT_S + 2.5) * 1e6)

    def hook(kind: str, index: int, stamp: int, arrival: int) -> list[tuple[Decoded | AccelArrayFlat, int]] | None:
        return [] if lo <= arrival < hi else None

    pipe, _ = play(flight, hook)
    assert pipe.clock is not None
    assert pipe.implausible_stamps == 0 and pipe.clock.counters.array_reboots == 0
    assert pipe.clock.array.silences == 1 and pipe.clock.fc.silences == 1


# ---------------------------------------------------------------------------------------------
# SourceClock alone (hand-made stamps: 1 kHz, arrival 300 µs after the stamp)


def _source(n: int, clock: SourceClock | None = None, t0_us: int = 0) -> tuple[SourceClock, list[Kind]]:
    c = clock or SourceClock(1000.0)
    kinds = [c.on_batch(t0_us + 1000 * k, 1, 1000.0 * k + 300.0 + t0_us).kind for k in range(n)]
    return c, kinds


def test_source_clock_refuses_a_stamp_ahead_of_its_arrival() -> None:
    c, _ = _source(3000)
    v = c.on_batch(3000 * 1000 + 200_000, 1, 3000 * 1000.0 + 300.0)  # 0.2 s ahead: a counter GAP
    assert v.kind is Kind.IMPLAUSIBLE and c.implausible == 1
    assert c.on_batch(3000 * 1000, 1, 3000 * 1000.0 + 310.0).kind is Kind.NEXT
    assert c.counter.stats.gaps == 0 and c.counter.stats.resets == 0


def test_source_clock_confirms_a_jump_back_after_two_more_batches() -> None:
    c, _ = _source(3000)
    base = 3000 * 1000.0 + 300.0
    verdicts = [c.on_batch(5_000 + 1000 * k, 1, base + 1000.0 * k) for k in range(5)]
    assert [v.kind for v in verdicts] == [Kind.IMPLAUSIBLE, Kind.IMPLAUSIBLE, Kind.NEXT, Kind.NEXT, Kind.NEXT]
    # The new epoch starts at the first held sample: the confirming one is its index 2 (the two
    # held ones are not delivered; the grid bridges them as lost).
    assert [(v.epoch, v.index) for v in verdicts[2:]] == [(1, 2), (1, 3), (1, 4)]
    assert c.reboots == 1 and c.implausible == 0 and c.holding == 0


def test_source_clock_interleaved_forgeries_are_never_confirmed() -> None:
    c, _ = _source(3000)
    for k in range(3000, 3100):  # a consistent forged stream far in the past, between genuine stamps
        t = 1000 * k
        assert c.on_batch(t - 2_000_000, 1, t + 300.0).kind is Kind.IMPLAUSIBLE
        assert c.on_batch(t, 1, t + 310.0).kind is Kind.NEXT
    assert c.reboots == 0 and c.counter.epoch == 0 and c.implausible == 100


# ---------------------------------------------------------------------------------------------
# Stock hardware: the accelerometer channels are axes of the flight controller's own IMU messages
# (HIGHRES_IMU instances 1 and 2), on its clock; no clock model of their own.


@pytest.fixture(scope="module")
def stock(flight: tuple[SimulatedRun, Any]) -> tuple[SimulatedRun, Any]:
    run, cfg = flight
    channels = tuple(ChannelSource("HIGHRES_IMU", 1 + i // 3, ("xacc", "yacc", "zacc")[i % 3]) for i in range(6))
    accel = dataclasses.replace(cfg.inputs.accel, message="HIGHRES_IMU", component_id=1, channels=channels)
    return run, dataclasses.replace(cfg, inputs=dataclasses.replace(cfg.inputs, accel=accel))


def play_stock(flight: tuple[SimulatedRun, Any], forged: tuple[ImuSample, ...] = ()) -> tuple[
        IngestPipeline, list[GridBlock]]:
    """The flight as stock-hardware messages; `forged` routed once, right after AT_S (their t_us:
    how far ahead of the genuine stamp)."""
    run, cfg = flight
    m = run.meas
    pipe = IngestPipeline(cfg)
    blocks: list[GridBlock] = []
    pipe.route(AttitudeSample(0, tuple(float(x) for x in run.truth.q_nb[0]), 1, 1), FC_LAG_US * 1e-6, FC_LAG_US)
    for k in range(m.t_s.shape[0]):
        t_us = round(float(m.t_s[k]) * 1e6)
        local = t_us + FC_LAG_US
        if k % 5 == 0:
            pipe.route(_gyro(t_us, m.gyro_rad_s[k]), local * 1e-6, local)
        for imu in (1, 2):
            acc = tuple(float(x) for x in m.accel_m_s2[k, 3 * (imu - 1):3 * imu])
            pipe.route(ImuSample(t_us, 1, 1, imu, (0.0, 0.0, 0.0), acc), local * 1e-6, local)
        if k == round(AT_S * 5000):
            for f in forged:
                pipe.route(dataclasses.replace(f, t_us=t_us + f.t_us), local * 1e-6, local)
        if k % 50 == 0:
            blocks += pipe.advance()
    blocks += pipe.advance()
    return pipe, blocks


@pytest.mark.parametrize("imu_ids", [(0,), (1, 2)])  # the gyro's message; every accelerometer channel's
def test_stock_hardware_stamp_ahead_is_refused(stock: tuple[SimulatedRun, Any], imu_ids: tuple[int, ...]) -> None:
    clean_pipe, clean_blocks = play_stock(stock)
    forged = tuple(ImuSample(4_000_000, 1, 1, i, (5.0, 5.0, 5.0), (50.0, 50.0, 50.0)) for i in imu_ids)
    pipe, blocks = play_stock(stock, forged)
    _same_as_clean((clean_pipe, clean_blocks), pipe, blocks)
    assert pipe.implausible_stamps == len(imu_ids)
    assert pipe.notices.count("FC time implausible: stamp refused") == 1


def _block(t_us: list[int], restart: bool) -> GridBlock:
    n = len(t_us)
    return GridBlock(np.asarray(t_us, dtype=np.int64), np.zeros((n, 3)), np.zeros((n, 6)), np.zeros(n, dtype=bool),
                     restart)


def test_samples_before_fc_time_zero_are_dropped_and_a_restart_kept(default_cfg: Any) -> None:
    """Hand case of IngestPipeline._after_fc_zero: negative FC times are skipped (counted), and a
    restart whose samples were all dropped passes to the next sample kept, in a later call too."""
    pipe = IngestPipeline(default_cfg)
    skipped = pipe.grid.counters.skipped
    out = pipe._after_fc_zero([_block([-400, -200, 0, 200], True), _block([400], False)])
    assert [b.t_us.tolist() for b in out] == [[0, 200], [400]] and [b.restart for b in out] == [True, False]
    out = pipe._after_fc_zero([_block([-600, -400], True)])
    assert out == [] and pipe.grid.counters.skipped == skipped + 4
    out = pipe._after_fc_zero([_block([600, 800], False), _block([1000], False)])
    assert [b.restart for b in out] == [True, False]
    out = pipe._after_fc_zero([_block([1200], False)])
    assert [b.restart for b in out] == [False]


def _fc_blocks(pipe: IngestPipeline, blocks: list[GridBlock]) -> list[tuple[list[int], bool]]:
    """The blocks as take() hands them on: reboots found on the full times, then what is before
    FC time 0 dropped."""
    return [(b.t_us.tolist(), b.restart) for b in pipe._after_fc_zero(pipe._in_fc_time(blocks))]


def test_a_reboot_below_fc_time_zero_keeps_its_restart(default_cfg: Any) -> None:
    """The jump back that marks a reboot is found before the negative samples are dropped, across
    blocks and inside one; a small step back is still taken out, not dropped."""
    pipe = IngestPipeline(default_cfg)
    assert _fc_blocks(pipe, [_block([100_000, 150_000], False)]) == [([100_000, 150_000], False)]
    assert _fc_blocks(pipe, [_block([-200_000, -100_000, 60_000, 62_500], False)]) == [([60_000, 62_500], True)]
    pipe = IngestPipeline(default_cfg)
    out = _fc_blocks(pipe, [_block([100_000, 150_000, -200_000, -100_000, 60_000, 62_500], False)])
    assert out == [([100_000, 150_000], False), ([60_000, 62_500], True)]
    pipe = IngestPipeline(default_cfg)
    _fc_blocks(pipe, [_block([40_000, 50_000], False)])
    assert _fc_blocks(pipe, [_block([-30_000, -10_000, 10_000, 30_000], False)]) == [
        ([50_001, 50_002, 50_003, 50_004], False)]


@pytest.mark.parametrize("bump_us", [60_000.0, 150_000.0])
def test_source_clock_relearns_its_map_after_the_link_delay_drops(bump_us: float) -> None:
    """A link whose delay rises for a while (a radio buffering) moves the map's lower envelope with
    it; when the delay drops back, genuine stamps look ahead of their own arrival.  They continue
    the counter's grid, so it is the map that is wrong, not the stamps: after a few such batches it
    is learned again, instead of refusing the source for the rest of the run."""
    c = SourceClock(1000.0)
    kinds = []
    for k in range(40_000):  # 40 s at 1 kHz; 0.3 ms of delay, bump_us more from 10 s for 15 s
        t = 1000 * k
        delay = 300.0 + (bump_us if 10_000 <= k < 25_000 else 0.0)
        kinds.append(c.on_batch(t, 1, t + delay).kind)
    after = kinds[25_000:]
    # about 10 ms of batches (timebase.DEFAULT_RELEARN_SPAN_US) refused while they show the map stale
    assert sum(k is Kind.IMPLAUSIBLE for k in kinds) <= 30 and sum(k is Kind.IMPLAUSIBLE for k in after) <= 15
    assert all(k is Kind.NEXT for k in after[1000:])
    assert c.relearned >= 1 and c.implausible == 0  # the refused batches were genuine: not counted as stray
    fit = c.fit()
    assert fit is not None and abs(fit.to_local_us(39_999_000) - (39_999_000 + 300.0)) < 1_000.0
    assert c.counter.epoch == 0  # the stream itself never broke: no restart


def test_source_clock_stamps_ahead_that_do_not_continue_the_grid_are_still_refused() -> None:
    """The map is re-learned only from batches that continue the counter's own grid: forged
    future stamps, however consistent among themselves, never move it."""
    c, _ = _source(3000)
    for k in range(3000, 3100):
        t = 1000 * k
        assert c.on_batch(t + 400_000, 1, t + 300.0).kind is Kind.IMPLAUSIBLE  # 0.4 s ahead, consistent
        assert c.on_batch(t, 1, t + 310.0).kind is Kind.NEXT
    fit = c.fit()
    assert fit is not None and abs(fit.to_local_us(3_099_000) - (3_099_000 + 300.0)) < 50.0
    assert c.implausible == 100


def _records(path: Any) -> list[tuple[int, bytes]]:
    """(stamp µs, raw packet) of each record of a tlog (8-byte big-endian stamp, then the packet)."""
    data, out, i = path.read_bytes(), [], 0
    while i < len(data):
        stamp = int.from_bytes(data[i:i + 8], "big")
        magic, plen = data[i + 8], data[i + 9]
        size = (12 + plen + (13 if data[i + 10] & 1 else 0)) if magic == 0xFD else 8 + plen
        out.append((stamp, data[i + 8:i + 8 + size]))
        i += 8 + size
    return out


def test_replay_tlog_keeps_its_samples_through_a_spell_of_link_delay(tmp_path: Any) -> None:
    """The recording's arrival stamps carry 150 ms more delay for 4 s (a radio buffering), then
    drop back: the packets sent just after the drop arrive before those still in the buffer.
    Before the map could be learned again, every flight-controller sample after the drop was
    refused as 'from the future' (two thirds of this recording lost, silently)."""
    from companion.replay.tlog import replay_tlog
    from companion.sim.record import record

    clean = tmp_path / "clean.tlog"
    record("paper", str(clean), seed=2, duration_s=30.0)
    recs = _records(clean)
    t0 = recs[0][0]
    bumped = []
    for stamp, packet in recs:
        age_s = (stamp - t0) * 1e-6
        bumped.append((stamp + (150_000 if 10.0 <= age_s < 14.0 else 0), packet))
    bumped.sort(key=lambda r: r[0])  # as the log was written: in order of arrival
    delayed = tmp_path / "delayed.tlog"
    delayed.write_bytes(b"".join(stamp.to_bytes(8, "big") + packet for stamp, packet in bumped))
    config = str(load_scenario("paper").config_path or "config/default.yaml")
    base = replay_tlog(str(clean), config, None, None, None)
    out = replay_tlog(str(delayed), config, None, None, None)
    assert out["samples"] >= 0.99 * base["samples"], (out["samples"], base["samples"])
    np.testing.assert_allclose(out["final_gyro_bias_rad_s"], base["final_gyro_bias_rad_s"], atol=2e-4)


def test_replay_tlog_of_every_packet_twice_drops_nothing(tmp_path: Any) -> None:
    """A log of two links to the same vehicle (MAVProxy with two masters, a router forwarding one
    stream twice) holds every packet twice.  The duplicates are dropped as such; the flight
    controller's sample interval, learnt from its first stamps, must not come out as 0 (it did:
    the median step of doubled stamps is 0, so the interval became 1 µs and samples_dropped
    counted every µs of the run as a lost sample)."""
    from companion.replay.tlog import replay_tlog
    from companion.sim.record import record

    clean = tmp_path / "clean.tlog"
    record("paper", str(clean), seed=3, duration_s=20.0)
    twice = tmp_path / "twice.tlog"
    twice.write_bytes(b"".join(2 * (stamp.to_bytes(8, "big") + packet) for stamp, packet in _records(clean)))
    config = str(load_scenario("paper").config_path or "config/default.yaml")
    base = replay_tlog(str(clean), config, None, None, None)
    out = replay_tlog(str(twice), config, None, None, None)
    assert out["samples"] == base["samples"]
    assert out["samples_dropped"] <= base["samples_dropped"] + 10, (out["samples_dropped"], base["samples_dropped"])
    np.testing.assert_allclose(out["final_gyro_bias_rad_s"], base["final_gyro_bias_rad_s"], atol=1e-6)
