"""Both sides of MAVLink TIMESYNC (pure: the caller passes its clock and sends what comes back).

The protocol (mavlink.io "Time Synchronization Protocol"; PX4 ``mavlink_timesync.cpp``,
ArduPilot ``GCS_MAVLINK::handle_timesync``): one message with two int64 fields in ns.

* A **request** has ``tc1 = 0`` and the requester's clock in ``ts1``.
* A component receiving a request **answers** with its own clock in ``tc1`` and the request's
  ``ts1`` mirrored.
* A **response** (``tc1 != 0``) whose ``ts1`` is one the requester sent closes a round trip:
  sent at t1 = ts1, received at t4, the peer's clock read tc1 at about (t1 + t4)/2, within
  ± RTT/2 where RTT = t4 − t1.  Round trips slower than ``max_rtt_ns`` are dropped (PX4: 10 ms);
  the clock map then keeps the fastest one per window.

Our TIMESYNC has no target fields (protocol v1): a request is broadcast and every component that
implements the protocol may answer it.  Each answer is a valid round trip to *its sender's*
clock, so a request stays open for several answers (until it ages out) and the caller routes
each round trip to the sender's clock map.  As ArduPilot does, the requester puts its own tag
(its system id) in the lowest digits of ts1, so answers to other requesters' requests are
recognised even if their times collide with ours.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import fields

from companion.records import mutable_record, record

DEFAULT_PERIOD_NS = 100_000_000  # 10 Hz: a few round trips per clock-map window
DEFAULT_MAX_RTT_NS = 10_000_000
DEFAULT_OPEN_REQUESTS = 32  # requests kept open for answers (3.2 s at 10 Hz)
_TAG_MODULUS = 1000  # the tag lives in the ns digits below the µs


@record
class RoundTrip:
    """One answered request: local send/receive times and the peer's clock, ns."""

    local_send_ns: int
    peer_ns: int
    local_receive_ns: int

    @property
    def rtt_ns(self) -> int:
        return self.local_receive_ns - self.local_send_ns

    @property
    def offset_ns(self) -> float:
        """Peer clock minus local clock at the midpoint of the round trip."""
        return self.peer_ns - 0.5 * (self.local_send_ns + self.local_receive_ns)


def answer(tc1_ns: int, ts1_ns: int, local_now_ns: int) -> tuple[int, int] | None:
    """(tc1, ts1) to send back for a received TIMESYNC, or None when it is not a request."""
    if tc1_ns != 0:
        return None
    # tc1 = 0 would read as a request: a clock that reads exactly 0 answers 1 ns.
    return (max(int(local_now_ns), 1), int(ts1_ns))


@mutable_record
class RequesterStats:
    sent: int = 0
    answered: int = 0  # round trips accepted
    slow: int = 0  # answers slower than max_rtt_ns
    foreign: int = 0  # responses to requests that are not ours (or aged out)

    def as_dict(self) -> dict[str, int]:
        return {f.name: int(getattr(self, f.name)) for f in fields(self)}


class TimesyncRequester:
    """Asks the peers for their clocks and turns their answers into round trips."""

    def __init__(self, tag: int, *, period_ns: int = DEFAULT_PERIOD_NS, max_rtt_ns: int = DEFAULT_MAX_RTT_NS,
                 open_requests: int = DEFAULT_OPEN_REQUESTS) -> None:
        if not 0 <= tag < _TAG_MODULUS:
            raise ValueError(f"tag must be in 0..{_TAG_MODULUS - 1}, got {tag}")
        self.tag = tag
        self.period_ns = int(period_ns)
        self.max_rtt_ns = int(max_rtt_ns)
        self._open: OrderedDict[int, int] = OrderedDict()  # ts1 sent → local send time
        self._limit = open_requests
        self._last_sent_ns: int | None = None
        self.stats = RequesterStats()

    def due(self, local_now_ns: int) -> bool:
        return self._last_sent_ns is None or local_now_ns - self._last_sent_ns >= self.period_ns

    def request(self, local_now_ns: int) -> tuple[int, int]:
        """(tc1, ts1) of a new request to send now."""
        now = int(local_now_ns)
        ts1 = now - now % _TAG_MODULUS + self.tag
        if ts1 == 0:
            ts1 = _TAG_MODULUS + self.tag  # ts1 = 0 is never a valid stamp
        self.register(ts1)
        self._last_sent_ns = now
        self.stats.sent += 1
        return (0, ts1)

    def register(self, ts1_ns: int) -> None:
        """Open a request sent with `ts1_ns` (its send time: ts1 without the tag, to the µs).

        ``request`` calls it; a replay of a recording calls it for each recorded request, so
        the answers close the same round trips as they did live."""
        ts1 = int(ts1_ns)
        self._open[ts1] = ts1 - ts1 % _TAG_MODULUS
        while len(self._open) > self._limit:
            self._open.popitem(last=False)

    def on_response(self, tc1_ns: int, ts1_ns: int, local_now_ns: int) -> RoundTrip | None:
        """The round trip a received TIMESYNC response closes, or None (not ours, too slow)."""
        if tc1_ns == 0:
            return None  # a request: answer() it
        sent = self._open.get(int(ts1_ns))
        if sent is None:
            self.stats.foreign += 1
            return None
        rt = RoundTrip(sent, int(tc1_ns), int(local_now_ns))
        if not 0 <= rt.rtt_ns <= self.max_rtt_ns:
            self.stats.slow += 1
            return None
        self.stats.answered += 1
        return rt


class TimesyncResponder:
    """Answers TIMESYNC requests with the local clock, as every MAVLink component should."""

    def __init__(self) -> None:
        self.answered = 0

    def answer(self, tc1_ns: int, ts1_ns: int, local_now_ns: int) -> tuple[int, int] | None:
        reply = answer(tc1_ns, ts1_ns, local_now_ns)
        if reply is not None:
            self.answered += 1
        return reply
