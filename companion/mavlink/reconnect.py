"""Stream links that survive their peer going away: a serial device unplugged, a TCP peer gone.

``Reconnecting`` stands where ``Link`` expects a mavutil connection (``recv``, ``write``, ``fd``,
``close``).  When the transport under it fails (a read or write raises ``OSError``, pyserial's
``SerialException`` included, or the peer closes the stream) it is closed, the failure is told
once (``on_event``: "link lost (...); reconnecting") and reopened in the background with a
growing delay (0.5, 1, 2, 4, then every 5 s); meanwhile reads return nothing and writes are
dropped, so the service goes on (its inputs go stale, its health says so) instead of ending.  On
success it says "link back after N s".  Nothing here blocks: a serial device opens at once or
not at all, and ``TcpClient`` connects without blocking (``TcpConnect``).

``TcpClient`` is the ``tcp:`` transport itself (in place of mavutil's ``mavtcp``, whose connect
blocks until the kernel gives up, ~2 min for an address that does not answer):
``TcpClient.connect`` waits at most ``timeout_s`` at start-up.
"""

from __future__ import annotations

import contextlib
import errno
import math
import os
import select
import socket
import time
from collections.abc import Callable
from typing import Any

# Delays between reopening attempts (s); the last one repeats.
BACKOFF_S = (0.5, 1.0, 2.0, 4.0, 5.0)
# How long one TCP connection attempt may take (s), at start-up and in the background.
CONNECT_TIMEOUT_S = 3.0


def _reason(exc: BaseException) -> str:
    text = getattr(exc, "strerror", None) or str(exc) or type(exc).__name__
    return " ".join(str(text).split())


class TcpClient:
    """A connected, non-blocking TCP socket with the interface ``Link`` reads and writes."""

    def __init__(self, sock: socket.socket) -> None:
        sock.setblocking(False)
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.port = sock
        self.fd: int | None = sock.fileno()

    @classmethod
    def connect(cls, host: str, port: int, timeout_s: float = CONNECT_TIMEOUT_S) -> TcpClient:
        """Connect within `timeout_s` (OSError, TimeoutError included, on failure)."""
        return cls(socket.create_connection((host, port), timeout=timeout_s))

    def recv(self, n: int) -> bytes:
        try:
            data = self.port.recv(n)
        except (BlockingIOError, InterruptedError):
            return b""
        if not data:
            raise ConnectionResetError(errno.ECONNRESET, "connection closed by the peer")
        return data

    def write(self, buf: bytes | bytearray) -> None:
        # A peer that does not read: this packet is dropped, as on a full radio link.
        with contextlib.suppress(BlockingIOError, InterruptedError):
            self.port.send(bytes(buf))

    def close(self) -> None:
        self.port.close()
        self.fd = None


class TcpConnect:
    """One background (non-blocking) TCP connection attempt: ``poll`` until it gives a client."""

    def __init__(self, host: str, port: int, timeout_s: float = CONNECT_TIMEOUT_S) -> None:
        self._deadline = time.monotonic() + timeout_s
        addr = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0]
        self._sock = socket.socket(addr[0], addr[1], addr[2])
        self._sock.setblocking(False)
        code = self._sock.connect_ex(addr[4])
        if code not in (0, errno.EINPROGRESS, errno.EALREADY, errno.EWOULDBLOCK):
            self._sock.close()
            raise OSError(code, os.strerror(code))

    def poll(self) -> TcpClient | None:
        """The client once connected, None while connecting; OSError when it failed or timed out."""
        _, writable, _ = select.select([], [self._sock], [], 0)
        if writable:
            code = self._sock.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR)
            if code:
                self._sock.close()
                raise OSError(code, os.strerror(code))
            return TcpClient(self._sock)
        if time.monotonic() > self._deadline:
            self._sock.close()
            raise TimeoutError(errno.ETIMEDOUT, "connect timed out")
        return None

    def close(self) -> None:
        self._sock.close()


# An opener returns the transport, None while it is still being set up (a TCP connect in
# progress), or raises OSError.
Opener = Callable[[], Any]


class Reconnecting:
    """A stream transport reopened in the background after it fails (module docstring)."""

    def __init__(self, url: str, conn: Any, reopen: Opener, *, on_event: Callable[[str], None] | None = None,
                 prepare: Callable[[Any], None] | None = None, clock: Callable[[], float] = time.monotonic) -> None:
        self.url = url
        self.inner: Any = conn
        self._reopen = reopen
        self.on_event = on_event
        self.prepare = prepare  # applied to every new transport (its parser, buffers)
        self._clock = clock
        self._lost_s: float | None = None
        self._next_try_s = -math.inf
        self._attempts = 0
        self.mav: Any = None  # set by open_link, like a mavutil connection's
        self.losses = 0  # times the transport failed
        self.reconnects = 0  # times it came back
        self.writes_dropped = 0  # packets not sent while it was down

    @property
    def connected(self) -> bool:
        return self.inner is not None

    @property
    def fd(self) -> int | None:
        """What to select() on; None while down (Link then polls at a short interval)."""
        return None if self.inner is None else getattr(self.inner, "fd", None)

    @property
    def port(self) -> Any:
        return None if self.inner is None else getattr(self.inner, "port", None)

    def _say(self, text: str) -> None:
        if self.on_event is not None:
            self.on_event(text)

    def _lost(self, exc: BaseException) -> None:
        with contextlib.suppress(OSError):
            self.inner.close()
        self.inner = None
        self.losses += 1
        self._lost_s = self._clock()
        self._attempts = 0
        self._next_try_s = self._lost_s + BACKOFF_S[0]
        self._say(f"link lost ({_reason(exc)}); reconnecting")

    def _try_reopen(self) -> None:
        now = self._clock()
        if now < self._next_try_s:
            return
        try:
            conn = self._reopen()
        except OSError:
            self._attempts += 1
            self._next_try_s = now + BACKOFF_S[min(self._attempts, len(BACKOFF_S) - 1)]
            return
        if conn is None:
            return  # still connecting: asked again on the next read
        if self.prepare is not None:
            self.prepare(conn)
        self.inner = conn
        self.reconnects += 1
        down = now - (self._lost_s if self._lost_s is not None else now)
        self._say(f"link back after {down:.1f} s")

    def recv(self, n: int) -> bytes:
        if self.inner is None:
            self._try_reopen()
            if self.inner is None:
                return b""
        try:
            data: bytes = self.inner.recv(n)
        except OSError as exc:
            self._lost(exc)
            return b""
        return data

    def write(self, buf: bytes | bytearray) -> None:
        if self.inner is None:
            self.writes_dropped += 1
            return
        try:
            self.inner.write(buf)
        except OSError as exc:
            self._lost(exc)
            return
        if getattr(self.inner, "portdead", False):  # mavutil's serial swallows its write errors
            self._lost(OSError(errno.EIO, "write failed"))

    def close(self) -> None:
        if self.inner is not None:
            with contextlib.suppress(OSError):
                self.inner.close()
            self.inner = None
        self.on_event = None  # closed on purpose: nothing more to tell


def tcp_reopener(host: str, port: int) -> Opener:
    """A background opener for a tcp: link: one non-blocking attempt at a time."""
    attempt: list[TcpConnect] = []

    def reopen() -> TcpClient | None:
        if not attempt:
            attempt.append(TcpConnect(host, port))
        try:
            client = attempt[0].poll()
        except OSError:
            attempt.clear()
            raise
        if client is not None:
            attempt.clear()
        return client

    return reopen
