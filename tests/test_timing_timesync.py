"""TIMESYNC: answering requests, asking peers, matching answers; the message conversion."""

from __future__ import annotations

from typing import Any

import pytest

from companion.mavlink import messages as mm
from companion.mavlink.dialect import companion as dialect
from companion.timing.timesync import RoundTrip, TimesyncRequester, TimesyncResponder, answer


def _through_wire(msg: Any, src: tuple[int, int]) -> Any:
    tx = dialect.MAVLink(None, srcSystem=src[0], srcComponent=src[1])
    parsed = dialect.MAVLink(None).parse_buffer(msg.pack(tx))
    assert parsed is not None and len(parsed) == 1
    return parsed[0]


def test_answer_mirrors_ts1_with_the_local_clock() -> None:
    assert answer(0, 123_456_000, 9_000_000_000) == (9_000_000_000, 123_456_000)
    assert answer(5, 123_456_000, 9_000_000_000) is None  # a response, not a request
    assert answer(0, 42, 0) == (1, 42)  # tc1 = 0 would read as a request
    r = TimesyncResponder()
    assert r.answer(0, 1, 2) == (2, 1) and r.answer(3, 1, 2) is None and r.answer(0, 7, 8) == (8, 7)
    assert r.answered == 2


def test_round_trip_between_two_components() -> None:
    # We (local clock) ask; the flight controller (its clock = ours + 2 s) answers 300 µs later,
    # and the answer arrives 500 µs after that.
    req = TimesyncRequester(tag=191)
    t1 = 10_000_123_456
    tc1, ts1 = req.request(t1)
    assert tc1 == 0 and ts1 % 1000 == 191 and abs(ts1 - t1) < 1000
    reply = answer(tc1, ts1, t1 + 2_000_000_000 + 300_000)
    assert reply is not None
    rt = req.on_response(*reply, t1 + 800_000)
    # The send time is kept to the µs (what a recording of the request can give back).
    t1_us = t1 - t1 % 1000
    assert rt == RoundTrip(t1_us, t1 + 2_000_300_000, t1 + 800_000)
    assert rt.rtt_ns == 800_000 + (t1 - t1_us)
    # Offset at the midpoint: 2 s minus the 100 µs asymmetry (300 up, 500 down).
    assert rt.offset_ns == pytest.approx(2_000_000_000 - 100_000)
    # A second peer answering the same broadcast request is a round trip too.
    assert req.on_response(t1 + 5, ts1, t1 + 900_000) is not None
    assert req.stats.answered == 2


def test_foreign_slow_and_aged_answers_are_refused() -> None:
    req = TimesyncRequester(tag=7, max_rtt_ns=10_000_000, open_requests=4)
    _, ts1 = req.request(1_000_000_000)
    assert req.on_response(1, ts1 + 1, 1_000_100_000) is None  # another requester's
    assert req.on_response(1, ts1, 1_020_000_000) is None  # 20 ms round trip
    assert req.on_response(0, ts1, 1_000_100_000) is None  # a request, not an answer
    for k in range(1, 5):
        req.request(1_000_000_000 + k * 100_000_000)
    assert req.on_response(1, ts1, 1_400_100_000) is None  # aged out of the open requests
    assert req.stats.foreign == 2 and req.stats.slow == 1 and req.stats.sent == 5


def test_due_follows_the_period() -> None:
    req = TimesyncRequester(tag=1, period_ns=100_000_000)
    assert req.due(0)
    req.request(0)
    assert not req.due(99_999_999) and req.due(100_000_000)
    with pytest.raises(ValueError):
        TimesyncRequester(tag=1000)


def test_timesync_message_round_trip() -> None:
    mav = dialect.MAVLink(None, srcSystem=1, srcComponent=191)
    msg = _through_wire(mm.encode_timesync(mav, 0, 1_234_567_891), (1, 191))
    ts = mm.decode_control(msg)
    assert ts == mm.Timesync(1, 191, 0, 1_234_567_891) and isinstance(ts, mm.Timesync) and ts.is_request
    assert mm.decode(msg) is None  # not a sensor input
    back = mm.decode_control(_through_wire(mm.encode_timesync(mav, -(2**63), 2**63 - 1), (1, 1)))
    assert isinstance(back, mm.Timesync) and (back.tc1_ns, back.ts1_ns) == (-(2**63), 2**63 - 1)
    assert not back.is_request
    with pytest.raises(mm.MessageError):
        mm.encode_timesync(mav, 2**63, 0)
