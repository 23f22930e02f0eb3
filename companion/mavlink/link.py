"""A MAVLink connection that parses and packs with our dialect, per connection.

``open_link`` lets ``pymavlink.mavutil.mavlink_connection`` open the transport (every connection
string users know: ``udpin:``, ``udpout:``, ``tcp:``, ``tcpin:``, a serial device with ``baud``,
...) and then replaces the connection's ``mav`` with an instance of our generated dialect's
``MAVLink`` class.  Nothing here calls ``mavutil.set_dialect``.  Two details of mavutil need care:

* Importing mavutil reads ``MAVLINK_DIALECT``/``MAVLINK20`` and loads that dialect as its global
  (a bogus value makes the import fail).  ``_import_mavutil`` imports it with both pinned to our
  own dialect (registered as ``pymavlink.dialects.v20.companion``, see ``register_dialect``), then
  restores the environment, so the user's environment cannot affect us.  It happens on the first
  ``open_link``, not when ``companion`` is imported.  The import would also load every dialect
  of MAVLink 1 (``pymavlink.dialects.v10.all``, "for pyinstaller", an import whose failure it
  ignores); that one is blocked for the import.  With it and the common dialect as mavutil's
  global, mavutil's import took 43 ms of the service's start-up, 13 ms without (numpy loaded,
  bytecode compiled; python -X importtime), for modules never used.
* On the first received byte 0xFD mavutil's ``auto_mavlink_version`` would switch its global
  dialect to MAVLink 2 and replace ``mav`` with one of that dialect; we mark the connection as
  already MAVLink 2 so it never does.

Receiving bypasses mavutil's ``recv_msg``/``recv_match`` (and their per-message bookkeeping of
vehicle state we do not use): bytes come from the transport's ``recv`` and go straight into our
``mav.parse_char``.  Measured on ACCEL_ARRAY in batches of 100: ~110k msg/s against ~97k for a
``recv_msg`` loop and ~87k for ``recv_match(blocking=False)`` (parsing only; pymavlink's decode
dominates all three).

Signing (MAVLink 2): with a key, every packet we send is signed and only correctly signed packets
are accepted; pymavlink turns the others (unsigned, wrong key, replayed timestamp) into BAD_DATA,
which ``recv_all`` drops and counts in ``Link.bad_packets``.  The signature check is ours
(``companion.mavlink.signing.check_signature``: HMAC before timestamp, bounded stream table),
installed by subclassing the generated ``MAVLink`` class, not by editing it.  With
``signing_timestamp_file`` the timestamp is restored on open (the larger of it and the clock) and
saved every ``signing.SAVE_INTERVAL_S`` and on close.

UDP server (``udpin:``): mavutil sends every packet to every address it ever heard from.  Here a
peer silent for ``udp_peer_timeout_s`` is forgotten and at most ``max_udp_peers`` are kept (the
most recently heard), so spoofed source ports cannot multiply our sends.

Problems that must not end the service (a full disk under the tlog, an unwritable timestamp
file) are put in ``Link.notices`` once each, for the service to log and announce.

Serial devices and ``tcp:`` clients are wrapped in ``reconnect.Reconnecting``: a device unplugged
or a TCP peer gone is reopened in the background with backoff, the loss and the return told
through ``Link.notices`` each time, instead of ending the service.  ``tcp:`` is our own
``reconnect.TcpClient`` (its connect is bounded by ``reconnect.CONNECT_TIMEOUT_S``; mavutil's
would block until the kernel gives up, ~2 min).
"""

from __future__ import annotations

import contextlib
import math
import os
import select
import socket
import struct
import sys
import time
from collections.abc import Callable, Iterator
from types import ModuleType, TracebackType
from typing import Any

from companion.errors import LinkError
from companion.mavlink import messages as mm
from companion.mavlink import signing as sig
from companion.mavlink.dialect import companion as dialect
from companion.mavlink.messages import MessageError
from companion.mavlink.reconnect import Reconnecting, TcpClient, tcp_reopener
from companion.mavlink.tlog import TlogWriter

_recv_batch: Callable[[int, int], list[tuple[bytes, Any, int]]] | None
_route_frames: Callable[..., tuple[int, bool]] | None
_compiled_decode: Callable[[bytes], Any] | None
try:  # the compiled receive (Linux recvmmsg); without it one socket.recvmsg per datagram
    from companion.mavlink._fastrx import decode_frame as _compiled_decode
    from companion.mavlink._fastrx import recv_batch as _recv_batch
    from companion.mavlink._fastrx import route_frames as _route_frames
except ImportError:
    _recv_batch = _route_frames = _compiled_decode = None

# A udpin: peer silent this long stops receiving our packets (s); a GCS heartbeats at 1 Hz.
UDP_PEER_TIMEOUT_S = 10.0
MAX_UDP_PEERS = 8

# MAVLink 2 signing timestamps count 10 µs units since 2015-01-01T00:00:00Z (mavlink.io signing).
_SIGNING_EPOCH_UNIX_S = 1420070400
_SIGNING_KEY_BYTES = 32
# Bytes asked of a stream transport per read (UDP returns one datagram whatever is asked).
_READ_SIZE = 4096
# mavutil reads the two low timestamp bits of a tlog record as a link number; ours is link 0.
_TLOG_LINK_BITS = 3
# Kernel receive time stamps of UDP datagrams (Linux SO_TIMESTAMPNS, asm-generic value: x86,
# ARM, AArch64; Python's socket module does not export it).  The control message carries a
# native struct timespec of CLOCK_REALTIME.
_SO_TIMESTAMPNS = 35
_TIMESPEC = struct.Struct("@ll")
_ANCILLARY_SIZE = socket.CMSG_SPACE(_TIMESPEC.size) if hasattr(socket, "CMSG_SPACE") else 0
_UDP_MAX_DATAGRAM = 65535
# A kernel stamp further than this from the drain is not believed (the wall clock was stepped
# between the datagram's arrival and now): the drain time is used instead (µs).
_KERNEL_STAMP_MAX_AGE_US = 1_000_000
# A datagram of packets sent together (``Link.together``) stays within this (bytes): under the
# 1,472 of an Ethernet MTU's UDP payload, and a serial write the size of a few packets.
_TOGETHER_MAX_BYTES = 1200
# Datagrams taken per recvmmsg (the compiled receive): a 20 ms tick at 1.5k datagrams a second
# brings ~30.
_RX_BATCH = 64
_NETWORK_PREFIXES = ("udpin:", "udpout:", "udpbcast:", "udp:", "tcp:", "tcpin:", "uds:", "unix:",
                     "mcast:", "ws:", "wss:", "wsserver:")
# mavlink_connection() would open these as log files (or run executables), not as links.
_LOG_SUFFIXES = (".tlog", ".bin", ".px4log", ".log", ".mavlink", ".raw", ".elf")


def register_dialect() -> None:
    """Make ``pymavlink.dialects.v20.companion`` importable as our generated module (mavutil's
    ``set_dialect`` and mavlogdump's ``--dialect`` only look there)."""
    import pymavlink.dialects.v20 as v20_package

    sys.modules[f"{v20_package.__name__}.{dialect.DIALECT}"] = dialect
    # set_dialect() walks the attributes from the top package after __import__.
    setattr(v20_package, dialect.DIALECT, dialect)


# Imported by mavutil only in case it is frozen by pyinstaller, inside ``try: … except Exception``.
_UNUSED_BY_MAVUTIL = "pymavlink.dialects.v10.all"


def _import_mavutil() -> ModuleType:
    """pymavlink.mavutil, imported (once) independently of MAVLINK_DIALECT and MAVLINK20."""
    module: ModuleType | None = sys.modules.get("pymavlink.mavutil")
    if module is not None:
        return module
    saved = {name: os.environ.get(name) for name in ("MAVLINK_DIALECT", "MAVLINK20")}
    # mavutil's import-time global dialect only serves its own bookkeeping once we replace
    # `mav`: ours, already loaded, instead of whatever the environment names.
    register_dialect()
    os.environ["MAVLINK_DIALECT"] = dialect.DIALECT
    os.environ["MAVLINK20"] = "1"
    blocked = _UNUSED_BY_MAVUTIL not in sys.modules
    if blocked:
        sys.modules[_UNUSED_BY_MAVUTIL] = None  # type: ignore[assignment]  # import raises ImportError
    try:
        from pymavlink import mavutil
    finally:
        if blocked and sys.modules.get(_UNUSED_BY_MAVUTIL) is None:
            sys.modules.pop(_UNUSED_BY_MAVUTIL, None)  # a later explicit import works as usual
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value
    imported: ModuleType = mavutil
    return imported


def _one_line(exc: BaseException) -> str:
    text = getattr(exc, "strerror", None) or str(exc) or type(exc).__name__
    return " ".join(str(text).split())


def _udp_address(url: str, input: bool) -> tuple[str, int, bool] | None:
    """(host, port, is_server) of a UDP URL as mavutil reads it, or None for other transports."""
    if url.startswith("udpin:"):
        spec, server = url[len("udpin:"):], True
    elif url.startswith(("udpout:", "udpbcast:")):
        spec, server = url.split(":", 1)[1], False
    elif url.startswith("udp:"):
        spec, server = url[len("udp:"):], input
    elif ":" in url and not url.startswith(_NETWORK_PREFIXES):
        spec, server = url, input  # bare host:port is a UDP link in mavutil
    else:
        return None
    host, sep, port = spec.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise LinkError(f"{url}: expected host:port")
    if int(port) > 65535:
        raise LinkError(f"{url}: port must be 0-65535")
    return host, int(port), server


def _check_url(url: str, input: bool) -> None:
    if not url or url != url.strip():
        raise LinkError(f"{url!r}: not a MAVLink connection string")
    lower = url.lower()
    if lower.startswith("csv:") or lower.endswith(_LOG_SUFFIXES) or os.path.isfile(url):
        raise LinkError(f"{url}: is a file, not a link (replay logs with the replay command)")
    address = _udp_address(url, input)
    if address is None:
        return
    host, port, server = address
    if not server:
        # mavutil resolves the destination on the first send and drops send errors silently.
        try:
            socket.gethostbyname(host)
        except OSError as exc:
            raise LinkError(f"{url}: cannot resolve {host} ({_one_line(exc)})") from None
        return
    if port == 0:
        return
    # mavutil binds UDP servers with SO_REUSEADDR, with which Linux lets a second socket bind
    # the same port and silently steal its packets.  A probe bind without it fails instead.
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        probe.bind((host, port))
    except OSError as exc:
        raise LinkError(f"{url}: cannot bind {host}:{port} ({_one_line(exc)})") from None
    finally:
        probe.close()


def signing_timestamp_now() -> int:
    """The MAVLink 2 signing timestamp of the current time (10 µs units since 2015-01-01)."""
    return max(0, int((time.time() - _SIGNING_EPOCH_UNIX_S) * 100_000))


# The link's clock: monotonic, expressed as Unix µs from the wall clock when the process started
# (a tlog's record stamps are Unix µs).  Arrivals, TIMESYNC round trips and tlog records all use
# it, so a replay of the recording sees the very times the live clock maps saw, and a wall clock
# stepped by NTP (a computer without RTC at boot) moves none of them.
_LINK_EPOCH_US = time.time_ns() // 1000 - time.monotonic_ns() // 1000


def link_time_us() -> int:
    """Now on the link's clock (µs; the tlog's record stamp of a packet received now)."""
    return (time.monotonic_ns() // 1000 + _LINK_EPOCH_US) & ~_TLOG_LINK_BITS


def _now_tlog_us() -> int:
    return link_time_us()


class _MAVLink(dialect.MAVLink):  # type: ignore[misc]
    """Our dialect's parser with the signature check done in the right order (see signing)."""

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:
        return sig.check_signature(self.signing, msgbuf, srcSystem, srcComponent)


class Link:
    """One open MAVLink connection.  Not thread safe; use from one thread."""

    def __init__(self, conn: Any, mav: Any, url: str, tlog: TlogWriter | None = None, *,
                 timestamp_store: sig.TimestampStore | None = None,
                 udp_peer_timeout_s: float = UDP_PEER_TIMEOUT_S, max_udp_peers: int = MAX_UDP_PEERS,
                 on_notice: Callable[[str], None] | None = None) -> None:
        self._conn = conn
        self._on_notice = on_notice
        self._mav = mav
        self._tlog = tlog
        self.notices: list[str] = []  # problems the service should log and announce (each once)
        self._noticed: set[str] = set()
        if tlog is not None:
            tlog.on_error = self._notice
        self._ts_store = timestamp_store
        self._ts_saved_s = time.monotonic()
        self._udp_server = bool(getattr(conn, "udp_server", False)) and hasattr(conn, "clients_last_alive")
        self._peer_timeout_s = udp_peer_timeout_s
        self._max_peers = max_udp_peers
        self._peers_checked_s = -math.inf
        self._pending = False  # recv_all stopped at max_messages: parsed data may be waiting
        self._closed = False
        # mavutil's tcpin: never notices a client hanging up (see _drop_tcp_client).
        self._tcp_server = type(conn).__name__ == "mavtcpin"
        # Each datagram holds whole packets: an incomplete one at its end is dropped (_drop_partial).
        self._datagrams = type(conn).__name__ in ("mavudp", "mavmcast") or getattr(conn, "datagrams", False) is True
        self._kernel_stamps = _enable_kernel_stamps(conn)
        self._datagram_rx_us: int | None = None  # kernel arrival of the datagram being parsed
        # Datagrams received by the compiled receive and not parsed yet, newest first (popped
        # from the end).
        self._rx_queue: list[tuple[bytes, Any, int]] = []
        self._held: list[bytes] | None = None  # packets held to leave together (``together``)
        self._held_bytes = 0
        self.url = url
        self.packets_received = 0
        self.packets_sent = 0
        self.bad_packets = 0  # BAD_DATA: corrupt bytes, and rejected signatures when signing

    @property
    def mav(self) -> Any:
        """Our dialect's MAVLink instance (to build messages: ``messages.encode_*(link.mav, ...)``)."""
        return self._mav

    @property
    def signing(self) -> bool:
        return self._mav.signing.secret_key is not None

    def announce(self, text: str) -> None:
        """Tell the service something about the link, every time (a serial or TCP link lost, back)."""
        self.notices.append(text)
        if self._on_notice is not None:
            self._on_notice(text)

    def _notice(self, text: str) -> None:
        if text not in self._noticed:
            self._noticed.add(text)
            self.notices.append(text)
            if self._on_notice is not None:
                self._on_notice(text)

    def save_signing_timestamp(self) -> None:
        """Write the signing timestamp now (also done every SAVE_INTERVAL_S by send/recv and on close)."""
        self._ts_saved_s = time.monotonic()
        if self._ts_store is None:
            return
        try:
            self._ts_store.save(self._mav.signing.timestamp)
        except OSError as exc:
            self._notice(f"cannot save signing timestamp to {self._ts_store.path} ({_one_line(exc)})")

    def _timestamp_due(self) -> None:
        if self._ts_store is not None and time.monotonic() - self._ts_saved_s >= sig.SAVE_INTERVAL_S:
            self.save_signing_timestamp()

    @property
    def udp_peers(self) -> int:
        """Addresses a udpin: link sends to (0 for other transports)."""
        return len(self._conn.clients) if self._udp_server else 0

    def _prune_udp_peers(self) -> None:
        """Forget silent udpin: peers and keep at most max_udp_peers (the most recently heard)."""
        conn = self._conn
        alive: dict[Any, float] = conn.clients_last_alive
        now = time.time()  # mavutil stamps peers with the wall clock
        self._peers_checked_s = time.monotonic()
        keep = [a for a in conn.clients if now - alive.get(a, -math.inf) <= self._peer_timeout_s]
        if len(keep) > self._max_peers:
            keep = sorted(keep, key=lambda a: alive[a])[-self._max_peers:]
        if len(keep) != len(conn.clients):
            conn.clients = set(keep)
            for a in [a for a in alive if a not in conn.clients]:
                del alive[a]

    def recv_all(self, max_messages: int, *, frames: bool = False) -> list[Any]:
        """Every message received so far, up to ``max_messages``; never blocks.

        With `frames`, a datagram that is one whole unsigned HIGHRES_IMU or ACCEL_ARRAY packet
        comes as ``messages.Arrived``, decoded from its bytes (``messages.decode_frame``) without
        the parser's message object: those two streams are nearly all the traffic, and the parser
        cost ~3× the decode (the tlog gets the same bytes, so a replay parses what was decoded).
        (``dispatch`` with a list as its two sinks.)"""
        out: list[Any] = []
        if frames:
            def sample(item: mm.ImuSample | mm.AccelArrayFlat, _now_s: float, rx_us: int) -> None:
                out.append(mm.Arrived(item, rx_us))
            self.dispatch(max_messages, out.append, sample)
        else:
            self.dispatch(max_messages, out.append)
        return out

    def dispatch(self, max_messages: int, on_message: Callable[[Any], object],
                 on_sample: Callable[[mm.ImuSample | mm.AccelArrayFlat, float, int], object] | None = None,
                 now_s: float = 0.0) -> int:
        """Every message received so far, up to ``max_messages``, handed out in arrival order as
        it is taken; returns how many.  Never blocks.

        With `on_sample`, a datagram that is one whole unsigned HIGHRES_IMU or ACCEL_ARRAY packet
        goes to ``on_sample(sample, now_s, rx_us)``, decoded from its bytes
        (``messages.decode_frame``) without the parser's message object (see ``recv_all``); every
        other message goes to ``on_message`` (with its arrival as ``messages.arrival_us`` reads
        it).  The service routes the samples so: per datagram nothing is built but the sample."""
        if max_messages < 1:
            raise ValueError(f"max_messages must be >= 1, got {max_messages}")
        mav, conn, tlog = self._mav, self._conn, self._tlog
        count = 0
        stamped = self._kernel_stamps
        # Only datagrams hold whole packets; with signing every packet goes through the check.
        frames = on_sample is not None and self._datagrams and mav.signing.secret_key is None
        now_us = link_time_us()
        wall_minus_link_us = time.time_ns() // 1000 - now_us
        fast = frames and stamped and _recv_batch is not None and tlog is None
        try:
            while count < max_messages:
                # A packet may be left in the buffer by the last read (stream transports, or a
                # datagram carrying several packets).  Skip the empty parse when there is
                # none: it cost a fifth of the drain time for one-packet datagrams.
                msg = mav.parse_char(b"") if mav.buf_len() else None
                if msg is None and fast:
                    assert on_sample is not None
                    taken, stopped = self._take_frames(on_sample, now_s, max_messages - count, now_us,
                                                       wall_minus_link_us)
                    count += taken
                    if not stopped:
                        break  # nothing waiting, or the bound reached; else a datagram for the parser, below
                if msg is None:
                    if self._datagrams and mav.buf_len():
                        self._drop_partial()
                    data = self._recv_stamped(now_us, wall_minus_link_us) if stamped else conn.recv(_READ_SIZE)
                    if not data:
                        if self._tcp_server and isinstance(data, bytes):
                            self._drop_tcp_client()
                        break
                    if frames:
                        sample = mm.decode_frame(data)
                        if sample is not None:
                            assert on_sample is not None
                            rx = self._datagram_rx_us
                            t_rx = rx if stamped and rx is not None else link_time_us()
                            count += 1
                            if tlog is not None:
                                tlog.write(t_rx, data)
                            on_sample(sample, now_s, t_rx)
                            continue
                    msg = mav.parse_char(data)
                    if msg is None:
                        continue
                if msg.get_type() == "BAD_DATA":
                    self.bad_packets += 1
                    continue
                count += 1
                # Arrival: the kernel's receive stamp of the datagram where there is one (the
                # clock maps' minimum-delay envelope needs the arrival, not this drain, which
                # comes up to a tick later); else now.
                t_rx = self._datagram_rx_us if stamped and self._datagram_rx_us is not None else link_time_us()
                msg._link_rx_us = t_rx  # arrival on the link's clock (messages.arrival_us)
                if tlog is not None:
                    tlog.write(t_rx, msg.get_msgbuf())
                on_message(msg)
        except OSError as exc:
            raise LinkError(f"{self.url}: receive failed ({_one_line(exc)})") from None
        finally:
            self.packets_received += count
            self._pending = count >= max_messages
        if self._udp_server and len(self._conn.clients) > self._max_peers:
            self._prune_udp_peers()
        self._timestamp_due()
        if tlog is not None:
            tlog.flush_due()  # records of a link gone quiet reach the file too
        return count

    def _take_frames(self, on_sample: Callable[[mm.ImuSample | mm.AccelArrayFlat, float, int], object],
                     now_s: float, limit: int, now_us: int, wall_minus_link_us: int) -> tuple[int, bool]:
        """The compiled receive's datagrams that are hot frames, each straight to `on_sample` (what
        the loop of ``dispatch`` does with them, without its per-datagram steps), at most `limit`:
        how many, and True when it stopped at one that is not (put back for the parser).  The
        loop itself compiled where ``decode_frame`` is (``_fastrx.route_frames``)."""
        queue = self._rx_queue
        taken = 0
        while taken < limit:
            if not queue and not self._receive_batch():
                return taken, False
            if _route_frames is not None and mm.decode_frame is _compiled_decode:
                n, stopped = _route_frames(queue, on_sample, now_s, limit - taken, now_us, wall_minus_link_us,
                                           _TLOG_LINK_BITS, _KERNEL_STAMP_MAX_AGE_US, link_time_us)
                taken += n
                if stopped:
                    return taken, True
                continue
            item = queue.pop()
            sample = mm.decode_frame(item[0])
            if sample is None:
                queue.append(item)
                return taken, True
            rx = _link_stamp(item[2], now_us, wall_minus_link_us)
            taken += 1
            on_sample(sample, now_s, link_time_us() if rx is None else rx)
        return taken, False

    def _receive_batch(self) -> bool:
        """Every datagram waiting (up to ``_RX_BATCH``, one ``recvmmsg``) onto ``_rx_queue``, its
        senders heard as peers; False when none was waiting.  An empty datagram is not kept: it
        holds no MAVLink (counted as a bad packet), and its sender is not made a peer."""
        kept: list[tuple[bytes, Any, int]] = []
        while not kept:
            batch = _recv_batch(self._conn.port.fileno(), _RX_BATCH)  # type: ignore[misc]
            if not batch:
                return False
            kept = [d for d in batch if d[0]]
            self.bad_packets += len(batch) - len(kept)
        wall_s = time.time()
        # Each sender once, at its newest datagram, in the order of those (the last is the newest).
        newest: dict[Any, int] = {}
        for _data, addr, stamp_ns in kept:
            newest.pop(addr, None)
            newest[addr] = stamp_ns
        for addr, stamp_ns in newest.items():
            # mavutil stamps its peers with the wall clock: the kernel's stamp is that clock at
            # the datagram's arrival (peers heard in one batch keep their order).
            self._heard(addr, stamp_ns * 1e-9 if stamp_ns >= 0 else wall_s)
        self._rx_queue.extend(reversed(kept))
        return True

    def _heard(self, addr: Any, wall_s: float) -> None:
        """mavutil's peer bookkeeping (its ``mavudp.recv``) for a datagram from `addr`, heard at
        wall-clock time `wall_s`."""
        conn = self._conn
        if conn.udp_server:
            conn.clients.add(addr)
            conn.clients_last_alive[addr] = wall_s
        elif conn.broadcast:
            conn.last_address = addr

    def _drop_partial(self) -> None:
        """Forget the incomplete packet at the end of a datagram (counted as a bad packet).

        The parser is a byte stream; left alone it would complete that packet with the first
        bytes of the next datagram, maybe another sender's: one truncated frame (or a lone 0xFD
        byte claiming a long payload) would make the next genuine packets BAD_DATA.
        """
        mav = self._mav
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = dialect.HEADER_LEN_V1 + 2
        self.bad_packets += 1

    def _recv_stamped(self, now_us: int, wall_minus_link_us: int) -> bytes:
        """One datagram with its kernel receive stamp (``_datagram_rx_us``, link clock), doing
        the peer bookkeeping of mavutil's ``mavudp.recv`` that it replaces; b"" when none waits.

        With the compiled receive (``_fastrx.recv_batch``) one system call takes every datagram
        waiting (up to ``_RX_BATCH``) and they are handed out one by one."""
        if _recv_batch is not None:
            if not self._rx_queue and not self._receive_batch():
                return b""
            data, _addr, stamp_ns = self._rx_queue.pop()
            self._datagram_rx_us = _link_stamp(stamp_ns, now_us, wall_minus_link_us)
            return data
        conn = self._conn
        while True:
            try:
                data, ancillary, _flags, addr = conn.port.recvmsg(_UDP_MAX_DATAGRAM, _ANCILLARY_SIZE)
            except (BlockingIOError, InterruptedError, ConnectionRefusedError):
                return b""
            if data:
                break
            self.bad_packets += 1  # an empty datagram: no MAVLink, and not a peer
        self._heard(addr, time.time())
        stamp_ns = -1
        for level, kind, payload in ancillary:
            if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(payload) >= _TIMESPEC.size:
                sec, nsec = _TIMESPEC.unpack_from(payload)
                stamp_ns = sec * 1_000_000_000 + nsec
        self._datagram_rx_us = _link_stamp(stamp_ns, now_us, wall_minus_link_us)
        return bytes(data)

    def _drop_tcp_client(self) -> None:
        """After a tcpin: client hung up, go back to accepting the next one.

        mavtcpin.recv returns "" (str) when no data is waiting but b"" (bytes) at end of stream,
        and then keeps its dead socket: select() would report it readable forever.  Do what its
        own error path does: close it and listen again.
        """
        conn = self._conn
        if conn.port is not None:
            conn.port.close()
            conn.port = None
            conn.fd = conn.listen.fileno()

    def send(self, msg: Any) -> None:
        """Pack ``msg`` with our mav (MAVLink 2, signed if configured), send and log it."""
        signing = self._mav.signing
        if signing.sign_outgoing:
            # pymavlink only adds 1 per packet; the spec wants the stamp to follow real time,
            # or after a while a peer seeing our stream anew rejects it as > 1 min old.
            signing.timestamp = max(signing.timestamp, signing_timestamp_now())
            self._timestamp_due()
        try:
            buf = bytes(msg.pack(self._mav))
        except struct.error as exc:
            raise MessageError(f"cannot pack {msg.get_type()}: {exc}") from None
        self._write_packed(buf)

    def send_fields(self, fields: mm.Fields) -> None:
        """``send(fields.message())``, packed straight into its frame (``messages.pack_frame``:
        the same bytes, the same sequence numbers) where the link does not sign."""
        mav = self._mav
        if mav.signing.sign_outgoing:
            self.send(fields.message())
            return
        try:
            buf = mm.pack_frame(fields, mav.seq, mav.srcSystem, mav.srcComponent)
        except struct.error as exc:
            raise MessageError(f"cannot pack {fields.cls.__name__}: {exc}") from None
        self._write_packed(buf)

    @contextlib.contextmanager
    def together(self) -> Iterator[None]:
        """The packets sent inside leave together at its end: on UDP in one datagram (up to
        ``_TOGETHER_MAX_BYTES``, then the next), as PX4 and ArduPilot send theirs (a receiver
        parses a datagram as a stream of packets).  The tick's outputs go so: each datagram
        costs the sender ~10 µs of kernel time on loopback, the packets in it ~1 each.  In the
        same order, counted and logged as they are sent; a failed write raises at the end."""
        if self._held is not None:
            yield  # already inside one
            return
        self._held, self._held_bytes = [], 0
        try:
            yield
        finally:
            try:
                self._release()
            finally:
                self._held = None

    def send_held(self) -> None:
        """Inside ``together``: the packets held so far leave now (one datagram), those sent
        after them are held on until its end.  Outside it there is nothing held: no effect."""
        self._release()

    def _release(self) -> None:
        """Write the packets held by ``together`` (one write)."""
        held = self._held
        if not held:
            return
        data = held[0] if len(held) == 1 else b"".join(held)
        held.clear()
        self._held_bytes = 0
        self._write(data)

    def _write(self, data: bytes) -> None:
        """One write to the transport (a failure is a LinkError)."""
        try:
            self._mav.file.write(data)
        except OSError as exc:
            raise LinkError(f"{self.url}: send failed ({_one_line(exc)})") from None

    def _write_packed(self, buf: bytes) -> None:
        """Send a frame packed with our mav's sequence number, as pymavlink's ``MAVLink.send``
        does after its pack (the write, then the counts), and log it."""
        if self._udp_server and time.monotonic() - self._peers_checked_s >= 0.5:
            self._prune_udp_peers()
        mav = self._mav
        held = self._held
        if held is not None:
            if self._held_bytes + len(buf) > _TOGETHER_MAX_BYTES:
                self._release()
            held.append(buf)
            self._held_bytes += len(buf)
        else:
            self._write(buf)
        mav.seq = (mav.seq + 1) % 256
        mav.total_packets_sent += 1
        mav.total_bytes_sent += len(buf)
        self.packets_sent += 1
        if self._tlog is not None:
            self._tlog.write(_now_tlog_us(), buf)

    def forward(self, msg: Any) -> None:
        """Send a received message on, byte for byte (its sender's ids and signature kept)."""
        data = bytes(msg.get_msgbuf())
        self._release()  # after what was sent before it
        self._write(data)
        self.packets_sent += 1
        if self._tlog is not None:
            self._tlog.write(_now_tlog_us(), data)

    def fileno(self) -> int:
        """The descriptor to select() on (it changes once a tcpin: client connects)."""
        fd = self._conn.fd
        if fd is None:
            raise LinkError(f"{self.url}: this connection has no selectable descriptor")
        return int(fd)

    def wait_readable(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` for something to read; False on timeout (then recv_all is empty)."""
        if self._pending:
            return True
        fd = self._conn.fd
        if fd is None:
            # Not selectable (serial without a descriptor): poll at a short interval.
            time.sleep(min(max(timeout_s, 0.0), 0.005))
            return True
        try:
            ready, _, _ = select.select([fd], [], [], max(timeout_s, 0.0))
        except (OSError, ValueError) as exc:
            raise LinkError(f"{self.url}: select failed ({_one_line(exc)})") from None
        return bool(ready)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._ts_store is not None:
            self.save_signing_timestamp()
        try:
            self._conn.close()
        except OSError:
            pass  # closing a dead port: nothing left to release
        finally:
            if self._tlog is not None:
                self._tlog.close()

    def __enter__(self) -> Link:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


def make_parser(conn: Any, *, system_id: int, component_id: int, signing_key: bytes | None = None) -> Any:
    """Our dialect's MAVLink parser/packer for ``conn``, set up as every Link uses it.

    ``conn`` is a mavutil connection (or anything with its ``write``); ``open_link`` installs the
    result as ``conn.mav``.  Public so tools (the input fuzzer) parse exactly as the service does.
    """
    mav = _MAVLink(conn, srcSystem=system_id, srcComponent=component_id)
    mav.robust_parsing = True  # corrupt bytes become BAD_DATA instead of exceptions
    if signing_key is not None:
        mav.signing.secret_key = bytes(signing_key)
        mav.signing.link_id = 0
        mav.signing.timestamp = signing_timestamp_now()
        mav.signing.sign_outgoing = True
        mav.signing.allow_unsigned_callback = None  # reject every unsigned packet
    return mav


# Receive buffer asked of the kernel for a network link (bytes): at 1 kHz gyro + 5 kHz array
# (~0.25 MB/s) the default ~208 KiB overflows after a scheduling stall of under a second, and the
# samples in the lost datagrams would be counted as dropped.  Linux caps it at net.core.rmem_max.
_RECEIVE_BUFFER_BYTES = 4 << 20


def _link_stamp(stamp_ns: int, now_us: int, wall_minus_link_us: int) -> int | None:
    """A datagram's kernel receive stamp (CLOCK_REALTIME ns; −1: none) on the link's clock (µs,
    its low tlog bits clear), or None when there is none or it is not believed: further than
    ``_KERNEL_STAMP_MAX_AGE_US`` from this drain (the wall clock was stepped between the
    datagram's arrival and now; a datagram may also arrive during the drain)."""
    if stamp_ns < 0:
        return None
    t = stamp_ns // 1000 - wall_minus_link_us
    return t & ~_TLOG_LINK_BITS if abs(t - now_us) <= _KERNEL_STAMP_MAX_AGE_US else None


def _enable_kernel_stamps(conn: object) -> bool:
    """Ask the kernel to stamp each datagram of a mavutil UDP connection on arrival (Linux)."""
    sock = getattr(conn, "port", None)
    if (type(conn).__name__ != "mavudp" or not isinstance(sock, socket.socket) or not sys.platform.startswith("linux")
            or not _ANCILLARY_SIZE or not hasattr(sock, "recvmsg")):
        return False
    try:
        sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
    except OSError:
        return False
    return True


def _enlarge_receive_buffer(conn: object) -> None:
    sock = getattr(conn, "port", None)
    if isinstance(sock, socket.socket):
        # The default buffer still works when refused; only a long stall then loses datagrams.
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _RECEIVE_BUFFER_BYTES)


def _tcp_address(url: str) -> tuple[str, int] | None:
    """(host, port) of a tcp: client URL, None for other transports."""
    if not url.startswith("tcp:"):
        return None
    host, sep, port = url[len("tcp:"):].rpartition(":")
    if not sep or not host or not port.isdigit() or int(port) > 65535:
        raise LinkError(f"{url}: expected tcp:host:port (port 0-65535)")
    return host, int(port)


def _open_transport(url: str, *, baud: int, system_id: int, component_id: int, input: bool) -> Any:
    """The transport of a URL: mavutil's, or a reconnecting one for serial devices and tcp:."""
    tcp = _tcp_address(url)
    if tcp is not None:
        try:
            client = TcpClient.connect(*tcp)
        except OSError as exc:
            raise LinkError(f"{url}: cannot open ({_one_line(exc)})") from None
        return Reconnecting(url, client, tcp_reopener(*tcp))
    mavutil = _import_mavutil()

    def connect(autoreconnect: bool) -> Any:
        return mavutil.mavlink_connection(
            url, baud=baud, source_system=system_id, source_component=component_id, input=input,
            autoreconnect=autoreconnect, retries=1)

    try:
        conn = connect(True)
    except (OSError, ValueError, OverflowError, ImportError) as exc:
        # OSError covers sockets, name resolution and serial.SerialException; ImportError an
        # optional transport package (websockets) that is not installed.
        raise LinkError(f"{url}: cannot open ({_one_line(exc)})") from None
    if type(conn).__name__ == "mavserial":
        conn.autoreconnect = False  # its own reopening runs on every write, and prints
        return Reconnecting(url, conn, lambda: _serial_reopen(connect))
    return conn


def _serial_reopen(connect: Callable[[bool], Any]) -> Any:
    try:
        conn = connect(False)
    except (ValueError, OverflowError) as exc:
        raise OSError(str(exc)) from None
    return conn


def open_link(url: str, *, baud: int, system_id: int, component_id: int, signing_key: bytes | None = None,
              tlog_path: str | None = None, input: bool = True, signing_timestamp_file: str | None = None,
              udp_peer_timeout_s: float = UDP_PEER_TIMEOUT_S, max_udp_peers: int = MAX_UDP_PEERS,
              on_notice: Callable[[str], None] | None = None) -> Link:
    """Open a pymavlink connection string as a Link of our dialect; failures raise LinkError.

    ``input`` only matters for ``udp:`` and bare ``host:port`` (True: listen, False: send to).
    A ``tcp:`` client tries to connect once, for at most ``reconnect.CONNECT_TIMEOUT_S``; once
    open, a serial device or a ``tcp:`` client that fails is reopened in the background.
    ``signing_timestamp_file`` (with a key) keeps the signing timestamp across restarts.
    ``on_notice`` is told each problem that does not stop the link (tlog write error, timestamp
    file) once, as it happens, and every loss and return of a reopened link (they are also kept
    in ``notices``).
    """
    if not udp_peer_timeout_s > 0 or max_udp_peers < 1:
        raise LinkError(f"{url}: udp_peer_timeout_s must be > 0 and max_udp_peers >= 1")
    if not 1 <= system_id <= 255 or not 0 <= component_id <= 255:
        raise LinkError(f"{url}: system_id must be 1..255 and component_id 0..255")
    if signing_key is not None and len(signing_key) != _SIGNING_KEY_BYTES:
        raise LinkError(f"{url}: signing key must be {_SIGNING_KEY_BYTES} bytes, got {len(signing_key)}")
    _check_url(url, input)
    conn = _open_transport(url, baud=baud, system_id=system_id, component_id=component_id, input=input)
    mav = make_parser(conn, system_id=system_id, component_id=component_id, signing_key=signing_key)

    def prepare(transport: Any) -> None:
        _enlarge_receive_buffer(transport)
        transport.mav = mav
        transport.first_byte = False
        transport.WIRE_PROTOCOL_VERSION = dialect.WIRE_PROTOCOL_VERSION  # "2.0": always pack MAVLink 2

    prepare(conn)
    if isinstance(conn, Reconnecting):
        prepare(conn.inner)
        conn.prepare = prepare
    store = None
    if signing_key is not None and signing_timestamp_file is not None:
        store = sig.TimestampStore(signing_timestamp_file)
        stored = store.load()
        if stored is not None:
            # Spec: start from the larger of the stored timestamp and the clock.
            mav.signing.timestamp = max(mav.signing.timestamp, stored + 1)

    tlog = None
    if tlog_path is not None:
        try:
            tlog = TlogWriter(tlog_path)
        except LinkError:
            conn.close()
            raise
    link = Link(conn, mav, url, tlog, timestamp_store=store, udp_peer_timeout_s=udp_peer_timeout_s,
                max_udp_peers=max_udp_peers, on_notice=on_notice)
    if isinstance(conn, Reconnecting):
        conn.on_event = link.announce
    return link
