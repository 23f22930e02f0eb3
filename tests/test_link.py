"""Link over real sockets: UDP both ways, TCP, errors, signing, tlog recording, env independence."""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from companion.errors import LinkError
from companion.mavlink import messages as cm
from companion.mavlink.link import Link, open_link, signing_timestamp_now
from companion.mavlink.tlog import read_tlog

KEY = bytes(range(32))
SAMPLES = [[0.5 * s + 0.25 * c for c in range(6)] for s in range(10)]


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def receive(link: Link, n: int, timeout_s: float = 2.0, *, frames: bool = False) -> list[Any]:
    """Wait for n messages (or the timeout) with wait_readable + recv_all, as the service will."""
    got: list[Any] = []
    deadline = time.monotonic() + timeout_s
    while len(got) < n and time.monotonic() < deadline:
        if link.wait_readable(0.05):
            got.extend(link.recv_all(100, frames=frames))
    return got


def _open(url: str, **kw: Any) -> Link:
    return open_link(url, baud=57600, system_id=1, component_id=kw.pop("component_id", 191), **kw)


def use_receive(compiled: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    """Links opened after this receive with the compiled batch receive (skipped where it was not
    built) or with the Python one, a socket.recvmsg per datagram."""
    from companion.mavlink import link as link_module

    if compiled and link_module._recv_batch is None:
        pytest.skip("the _fastrx extension was not built here")
    if not compiled:
        monkeypatch.setattr(link_module, "_recv_batch", None)


@pytest.fixture
def udp_pair(request: pytest.FixtureRequest) -> Iterator[tuple[Link, Link]]:
    keys = getattr(request, "param", (None, None))
    port = free_port()
    server = _open(f"udpin:127.0.0.1:{port}", signing_key=keys[0])
    client = _open(f"udpout:127.0.0.1:{port}", component_id=42, signing_key=keys[1])
    yield server, client
    client.close()
    server.close()


def test_accel_array_over_udp_and_reply(udp_pair: tuple[Link, Link]) -> None:
    server, client = udp_pair
    client.send(cm.encode_accel_array(client.mav, 5_000_000, 200, SAMPLES))
    (msg,) = receive(server, 1)
    batch = cm.decode(msg)
    assert isinstance(batch, cm.AccelArrayBatch)
    assert batch.samples_m_s2 == tuple(tuple(r) for r in SAMPLES)
    assert (batch.t_us, batch.system_id, batch.component_id) == (5_000_000, 1, 42)
    assert msg.get_msgbuf()[0] == 0xFD  # MAVLink 2 on the wire
    # udpin answers the client it heard from (the companion replying to the FC).
    server.send(cm.encode_drift_estimate(server.mav, 5_000_000, (1e-3, 0, 0), (1e-4,) * 3, (0,) * 3,
                                        1.0, 0, 0))
    (reply,) = receive(client, 1)
    assert reply.get_type() == "GYRO_DRIFT_ESTIMATE" and reply.get_srcComponent() == 191
    assert (server.packets_received, server.packets_sent) == (1, 1)


def test_recv_all_limit_and_wait_readable(udp_pair: tuple[Link, Link]) -> None:
    server, client = udp_pair
    assert server.recv_all(10) == []
    t0 = time.monotonic()
    assert server.wait_readable(0.05) is False
    assert time.monotonic() - t0 < 1.0
    for i in range(5):
        client.send(cm.encode_heartbeat(client.mav, i % 4))
    assert server.wait_readable(1.0)
    time.sleep(0.05)  # let all five datagrams arrive
    first = server.recv_all(2)
    assert len(first) == 2
    assert server.wait_readable(0.0)  # more may be waiting: do not sleep on select
    rest = first + receive(server, 3)
    assert [m.get_seq() for m in rest] == [0, 1, 2, 3, 4]
    assert isinstance(server.fileno(), int)
    with pytest.raises(ValueError):
        server.recv_all(0)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="kernel receive stamps: Linux")
def test_arrival_is_the_kernels_receive_time_not_the_drain(udp_pair: tuple[Link, Link]) -> None:
    """The clock maps' envelope needs when a datagram arrived; the loop drains up to a tick later."""
    from companion.mavlink.link import link_time_us

    server, client = udp_pair
    sent_us = link_time_us()
    client.send(cm.encode_heartbeat(client.mav, 0))
    client.send(cm.encode_heartbeat(client.mav, 1))
    time.sleep(0.08)
    drained_us = link_time_us()
    msgs = server.recv_all(10)
    assert len(msgs) == 2
    for msg in msgs:
        arrival = cm.arrival_us(msg, -1)
        assert sent_us - 4 <= arrival <= sent_us + 30_000  # loopback: well under the 80 ms wait
        assert drained_us - arrival >= 50_000
    assert server.udp_peers == 1  # the sender is still learnt as a peer (answered)


def test_mavlink2_frames_on_the_wire() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
        raw.bind(("127.0.0.1", 0))
        raw.settimeout(2.0)
        with _open(f"udpout:127.0.0.1:{raw.getsockname()[1]}") as link:
            link.send(cm.encode_heartbeat(link.mav, 0))
            data, _ = raw.recvfrom(1024)
    assert data[0] == 0xFD
    assert data[5:7] == bytes([1, 191])  # our system/component id


def test_second_udpin_on_same_port_raises() -> None:
    port = free_port()
    with _open(f"udpin:127.0.0.1:{port}"), pytest.raises(LinkError, match="in use") as info:
        _open(f"udpin:127.0.0.1:{port}")
    assert "\n" not in str(info.value)


@pytest.mark.parametrize(("url", "match"), [
    ("/dev/ttyNOPE", "ttyNOPE"),
    ("udp:nocolon", "host:port"),
    ("udpin:127.0.0.1:70000", "0-65535"),
    ("udpout:nosuchhost.invalid:14550", "resolve"),
    ("tcpin:127.0.0.1:notaport", "cannot open"),
    ("flight.tlog", "is a file"),
    ("", "not a MAVLink"),
])
def test_bad_urls_raise_link_error(url: str, match: str) -> None:
    with pytest.raises(LinkError, match=match) as info:
        _open(url)
    assert "\n" not in str(info.value)


def test_refused_tcp_fails_fast() -> None:
    t0 = time.monotonic()
    with pytest.raises(LinkError, match="refused"):
        _open(f"tcp:127.0.0.1:{free_port(socket.SOCK_STREAM)}")
    assert time.monotonic() - t0 < 2.0


def test_tcp_stream_and_client_reconnect() -> None:
    port = free_port(socket.SOCK_STREAM)
    with _open(f"tcpin:127.0.0.1:{port}") as server:
        for round_ in range(2):  # the second client arrives after the first hung up
            client = _open(f"tcp:127.0.0.1:{port}", component_id=42)
            for i in range(20):
                client.send(cm.encode_accel_array(client.mav, i, 200, SAMPLES))
            got = receive(server, 20)
            assert [m.time_usec for m in got] == list(range(20)), round_
            client.close()
            receive(server, 1, timeout_s=0.2)  # sees the hang-up and re-listens
        assert server.bad_packets == 0


@pytest.mark.parametrize("udp_pair", [(KEY, KEY)], indirect=True)
def test_signed_link(udp_pair: tuple[Link, Link]) -> None:
    server, client = udp_pair
    assert server.signing and client.signing
    # A stamp 10 min old (as pymavlink's +1 per packet drifts to) is caught up to the wall clock
    # on send; otherwise the receiver would reject this new stream as > 1 min behind its clock.
    client.mav.signing.timestamp -= 600 * 100_000
    client.send(cm.encode_accel_array(client.mav, 1, 200, SAMPLES))
    (msg,) = receive(server, 1)
    assert msg.get_signed() and msg.get_type() == "ACCEL_ARRAY"
    assert msg.get_msgbuf()[2] & 0x01  # incompat flag "signed"
    assert len(msg.get_msgbuf()) == 10 + msg.get_header().mlen + 2 + 13
    # The signature timestamp follows the wall clock (10 µs units since 2015-01-01).
    stamp = int.from_bytes(msg.get_msgbuf()[-12:-6], "little")
    assert 0 <= signing_timestamp_now() - stamp < 2 * 100_000


@pytest.mark.parametrize("udp_pair", [(KEY, None), (KEY, bytes(32))], indirect=True)
def test_signing_receiver_drops_unsigned_and_wrongly_signed(udp_pair: tuple[Link, Link]) -> None:
    server, client = udp_pair
    client.send(cm.encode_heartbeat(client.mav, 0))
    assert receive(server, 1, timeout_s=0.3) == []
    assert server.bad_packets == 1


def test_signing_key_must_be_32_bytes() -> None:
    with pytest.raises(LinkError, match="32 bytes"):
        _open(f"udpin:127.0.0.1:{free_port()}", signing_key=b"short")


def test_tlog_records_both_directions(tmp_path: Path) -> None:
    path = tmp_path / "link.tlog"
    port = free_port()
    before_us = time.time_ns() // 1000
    with _open(f"udpin:127.0.0.1:{port}", tlog_path=str(path)) as server, \
            _open(f"udpout:127.0.0.1:{port}", component_id=42) as client:
        client.send(cm.encode_accel_array(client.mav, 7, 200, SAMPLES))
        assert len(receive(server, 1)) == 1
        server.send(cm.encode_heartbeat(server.mav, 0))
    records = list(read_tlog(path))
    assert [(m.get_type(), m.get_srcComponent()) for _, m in records] == [
        ("ACCEL_ARRAY", 42), ("HEARTBEAT", 191)]
    after_us = time.time_ns() // 1000
    for t, _ in records:
        assert before_us - 4 <= t <= after_us
        assert t & 3 == 0  # link 0 in mavutil's reading of tlog stamps
    with pytest.raises(LinkError, match="cannot create tlog"):
        _open(f"udpin:127.0.0.1:{free_port()}", tlog_path=str(tmp_path / "no" / "such" / "dir.tlog"))


def test_import_does_not_touch_mavutil_and_env_is_ignored() -> None:
    script = textwrap.dedent("""
        import os, sys
        import companion, companion.mavlink.link, companion.mavlink.messages, companion.mavlink.tlog
        assert "pymavlink.mavutil" not in sys.modules, "importing companion imported mavutil"
        from companion.mavlink.link import open_link
        link = open_link("udpin:127.0.0.1:0", baud=0, system_id=1, component_id=191)
        from pymavlink import mavutil
        from companion.mavlink.dialect import companion as dialect
        print(os.environ.get("MAVLINK_DIALECT"), os.environ.get("MAVLINK20"),
              mavutil.mavlink.__name__, isinstance(link.mav, dialect.MAVLink), link.mav.signing.secret_key)
        link.close()
    """)
    env = {k: v for k, v in os.environ.items() if k != "MAVLINK20"}
    env["MAVLINK_DIALECT"] = "bogus"  # would make a plain `import mavutil` fail
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60,
                            env=env, check=False)
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == ["bogus", "None", "companion.mavlink.dialect.companion", "True", "None"]


@pytest.mark.parametrize("udp_pair", [(None, None), (bytes(range(32)), bytes(range(32)))], indirect=True)
def test_send_fields_is_send_of_the_message(udp_pair: tuple[Link, Link]) -> None:
    """Packed straight into its frame or through pymavlink, in any order: the peer parses the same
    messages with consecutive sequence numbers (signed too, where the link signs)."""
    server, client = udp_pair
    q, w = (0.9, 0.1, -0.3, 0.3), (0.01, -0.02, 0.5)
    client.send(cm.encode_heartbeat(client.mav, 0))
    client.send_fields(cm.attitude_fields(1_234_567, q, w))
    client.send(cm.encode_attitude(client.mav, 1_234_567, q, w))
    client.send_fields(cm.odometry_fields(1_234_567, q, (1e-4, 2e-4, 3e-4), 80, 3, "px4"))
    client.send(cm.encode_odometry(client.mav, 1_234_567, q, (1e-4, 2e-4, 3e-4), 80, 3, "px4"))
    got = receive(server, 5)
    assert [m.get_type() for m in got] == ["HEARTBEAT", "ATTITUDE", "ATTITUDE", "ODOMETRY", "ODOMETRY"]
    assert got[1].to_dict() == got[2].to_dict()
    assert repr(got[3].to_dict()) == repr(got[4].to_dict())  # repr: NaN fields equal
    seqs = [m.get_seq() for m in got]
    assert seqs == [(seqs[0] + i) % 256 for i in range(5)]
    assert client.packets_sent == 5 and client.mav.total_packets_sent == 5
    assert all(m.get_signed() == (client.mav.signing.sign_outgoing is True) for m in got)


@pytest.mark.parametrize("udp_pair", [(None, None), (bytes(range(32)), bytes(range(32)))], indirect=True)
def test_packets_sent_together_leave_in_one_datagram_in_order(udp_pair: tuple[Link, Link]) -> None:
    """``Link.together`` (the tick's outputs): the packets leave in one datagram at its end, in
    the order sent, with consecutive sequence numbers, counted and logged as they were sent; a
    datagram stays under the MTU (more packets: more datagrams); the peer's parser takes them
    all, signed too."""
    from companion.mavlink import link as link_module

    server, client = udp_pair
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    raw.bind(("127.0.0.1", 0))
    raw.settimeout(2.0)
    peer = _open(f"udpout:127.0.0.1:{raw.getsockname()[1]}")
    q, w = (0.9, 0.1, -0.3, 0.3), (0.01, -0.02, 0.5)
    try:
        with client.together():
            client.send_fields(cm.highres_imu_fields(1_234_567, w, (0.1, 0.2, -9.8), 9))
            client.send_fields(cm.attitude_fields(1_234_567, q, w))
            client.send(cm.encode_heartbeat(client.mav, 0))
            client.send_fields(cm.odometry_fields(1_234_567, q, (1e-4, 2e-4, 3e-4), 80, 3, "px4"))
            assert receive(server, 1, timeout_s=0.2) == []  # held until the end
        got = receive(server, 4)
        assert [m.get_type() for m in got] == ["HIGHRES_IMU", "ATTITUDE", "HEARTBEAT", "ODOMETRY"]
        seqs = [m.get_seq() for m in got]
        assert seqs == [(seqs[0] + i) % 256 for i in range(4)]
        assert client.packets_sent == 4 and client.mav.total_packets_sent == 4
        assert all(m.get_signed() == (client.mav.signing.sign_outgoing is True) for m in got)
        # The datagrams themselves: one for a tick's few packets, more for many, each under the bound.
        att = cm.attitude_fields(1_234_567, q, w)
        odo = cm.odometry_fields(1_234_567, q, (1e-4, 2e-4, 3e-4), 80, 3, "px4")
        with peer.together():
            for _ in range(3):
                peer.send_fields(att)
        assert len(raw.recv(65535)) == 3 * len(cm.pack_frame(att, 0, 1, 191))
        with peer.together():
            for _ in range(60):
                peer.send_fields(odo)
        sizes: list[int] = []
        raw.settimeout(0.3)
        with contextlib.suppress(TimeoutError):
            while True:
                sizes.append(len(raw.recv(65535)))
        one = len(cm.pack_frame(odo, 0, 1, 191))
        assert sum(sizes) == 60 * one and peer.packets_sent == 63
        assert len(sizes) == -(-60 // (link_module._TOGETHER_MAX_BYTES // one))
        assert all(n <= link_module._TOGETHER_MAX_BYTES for n in sizes)
        # send_held: what is held leaves at once, one datagram; what follows is held on to the end.
        raw.settimeout(2.0)
        hi = cm.highres_imu_fields(1_234_567, w, (0.1, 0.2, -9.8), 9)
        with peer.together():
            peer.send_fields(hi)
            peer.send_fields(att)
            peer.send_held()
            assert len(raw.recv(65535)) == len(cm.pack_frame(hi, 0, 1, 191)) + len(cm.pack_frame(att, 0, 1, 191))
            peer.send_held()  # nothing held: nothing sent
            peer.send_fields(odo)
            raw.settimeout(0.1)
            with pytest.raises(TimeoutError):
                raw.recv(65535)  # held until the end
        raw.settimeout(2.0)
        assert len(raw.recv(65535)) == one and peer.packets_sent == 66
        peer.send_held()  # outside together: nothing held, no effect
    finally:
        raw.close()
        peer.close()


@pytest.mark.parametrize("compiled_receive", [False, True])
def test_empty_datagrams_do_not_end_a_drain(compiled_receive: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    """A neighbour sending empty datagrams (UDP allows them) must not cut every drain short: an
    empty datagram read as "nothing waiting" left the rest for the next tick, one datagram a
    drain under a flood."""
    use_receive(compiled_receive, monkeypatch)
    port = free_port()
    server = _open(f"udpin:127.0.0.1:{port}")
    client = _open(f"udpout:127.0.0.1:{port}", component_id=42)
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for _ in range(5):
            client.send(cm.encode_heartbeat(client.mav, 0))
            stranger.sendto(b"", ("127.0.0.1", port))
        time.sleep(0.2)
        got = server.recv_all(100, frames=True)
    finally:
        stranger.close()
        client.close()
        server.close()
    assert [m.get_type() for m in got] == ["HEARTBEAT"] * 5
    assert server.bad_packets == 5  # each empty datagram counted as a bad packet
