"""The compiled receive (``_fastrx.recv_batch``): every datagram waiting on a UDP socket in one
system call, with its sender and its kernel receive stamp, as ``socket.recvmsg`` gives them one
at a time."""

from __future__ import annotations

import socket
import time

import pytest

fastrx = pytest.importorskip("companion.mavlink._fastrx")

_SO_TIMESTAMPNS = 35


def _pair() -> tuple[socket.socket, tuple[str, int]]:
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
    return rx, rx.getsockname()


def test_every_waiting_datagram_with_its_sender_and_stamp() -> None:
    rx, addr = _pair()
    a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        assert fastrx.recv_batch(rx.fileno(), 64) == []  # nothing waiting: never blocks
        before_ns = time.time_ns()
        sent = []
        for i in range(10):
            sender = a if i % 3 else b
            data = bytes([i]) * (1 + 37 * i)
            sender.sendto(data, addr)
            sent.append((data, ("127.0.0.1", sender.getsockname()[1])))
        time.sleep(0.05)
        after_ns = time.time_ns()
        got = fastrx.recv_batch(rx.fileno(), 64)
        assert [(d, s) for d, s, _ in got] == sent  # in order, whole, each with its sender
        stamps = [t for _, _, t in got]
        assert stamps == sorted(stamps)
        # CLOCK_REALTIME in ns, within a second (what the link believes of a stamp).  Not bounded by
        # the reads around the sends: just after a socket first asks for stamps the kernel enables
        # them asynchronously, and a datagram queued before that is stamped when it is read (seen
        # here: every stamp of a first socket 35-97 µs after `after_ns`, failing a tighter bound).
        assert all(before_ns - 1_000_000_000 <= t <= after_ns + 1_000_000_000 for t in stamps)
        assert fastrx.recv_batch(rx.fileno(), 64) == []
    finally:
        for s in (rx, a, b):
            s.close()


def test_at_most_max_count_the_rest_waits() -> None:
    rx, addr = _pair()
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for i in range(100):
            tx.sendto(i.to_bytes(2, "little"), addr)
        time.sleep(0.05)
        first = fastrx.recv_batch(rx.fileno(), 7)
        second = fastrx.recv_batch(rx.fileno(), 1000)  # at most 64 per call
        third = fastrx.recv_batch(rx.fileno(), 1000)
        values = [int.from_bytes(d, "little") for d, _, _ in first + second + third]
        assert (len(first), len(second), len(third)) == (7, 64, 29)
        assert values == list(range(100))
    finally:
        rx.close()
        tx.close()


def test_no_stamp_without_the_socket_option_and_errors_are_oserrors() -> None:
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        tx.sendto(b"x", rx.getsockname())
        time.sleep(0.05)
        assert [t for _, _, t in fastrx.recv_batch(rx.fileno(), 8)] == [-1]
        with pytest.raises(ValueError):
            fastrx.recv_batch(rx.fileno(), 0)
    finally:
        rx.close()
        tx.close()
    with pytest.raises(OSError):
        fastrx.recv_batch(rx.fileno(), 8)  # closed: EBADF


def test_a_refused_earlier_send_reads_as_nothing_waiting() -> None:
    """A connected UDP socket whose peer is gone gets ECONNREFUSED on its next receive: as
    socket.recvmsg's ConnectionRefusedError, the link reads it as no datagram."""
    gone = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gone.bind(("127.0.0.1", 0))
    addr = gone.getsockname()
    gone.close()
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        tx.connect(addr)
        tx.send(b"x")
        time.sleep(0.05)
        assert fastrx.recv_batch(tx.fileno(), 8) == []
    finally:
        tx.close()
