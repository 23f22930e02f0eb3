"""The link under attack and faults, over real sockets and processes: forged signatures, spoofed UDP
peers, the signing timestamp across restarts, a full disk and a killed recorder."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from companion.mavlink import messages as cm
from companion.mavlink import signing as sig
from companion.mavlink.dialect import companion as dialect
from companion.mavlink.link import Link, signing_timestamp_now
from companion.mavlink.tlog import TlogWriter, read_tlog, whole_records_length
from tests.test_link import _open, free_port, receive

KEY = bytes(range(32))
ROOT = Path(__file__).resolve().parents[1]


def _signed_packet(key: bytes, timestamp: int, src: tuple[int, int] = (1, 42), t_us: int = 1000) -> bytes:
    mav = dialect.MAVLink(None, srcSystem=src[0], srcComponent=src[1])
    mav.signing.secret_key = key
    mav.signing.link_id = 0
    mav.signing.sign_outgoing = True
    mav.signing.timestamp = timestamp
    buf: bytes = cm.encode_highres_imu(mav, t_us, (0.0, 0.0, 0.0), (0.0, 0.0, -9.8), 0).pack(mav)
    return buf


@pytest.fixture
def signed_server() -> Iterator[tuple[Link, int]]:
    port = free_port()
    server = _open(f"udpin:127.0.0.1:{port}", signing_key=KEY)
    yield server, port
    server.close()


def test_forged_far_future_packet_does_not_lock_out_the_genuine_stream(signed_server: tuple[Link, int]) -> None:
    server, port = signed_server
    far_future = signing_timestamp_now() + 100 * 86400 * 100_000  # 100 days ahead
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
        raw.sendto(_signed_packet(bytes(32), far_future), ("127.0.0.1", port))  # wrong key
        time.sleep(0.05)
        assert server.recv_all(10) == [] and server.bad_packets == 1
        # The genuine sender (same link id, system, component), stamped with the real time.
        for i in range(5):
            raw.sendto(_signed_packet(KEY, signing_timestamp_now() + i, t_us=1000 + i), ("127.0.0.1", port))
        got = receive(server, 5)
    assert [m.get_type() for m in got] == ["HIGHRES_IMU"] * 5
    assert server.bad_packets == 1
    assert server.mav.signing.timestamp < far_future


def test_replayed_packet_is_refused(signed_server: tuple[Link, int]) -> None:
    server, port = signed_server
    packet = _signed_packet(KEY, signing_timestamp_now())
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
        raw.sendto(packet, ("127.0.0.1", port))
        assert len(receive(server, 1)) == 1
        raw.sendto(packet, ("127.0.0.1", port))
        time.sleep(0.05)
    assert server.recv_all(10) == [] and server.bad_packets == 1


def test_stream_table_is_bounded_and_forgeries_add_nothing(signed_server: tuple[Link, int]) -> None:
    server, port = signed_server
    now = signing_timestamp_now()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
        for comp in range(1, 250):  # random-key streams: refused without an entry
            raw.sendto(_signed_packet(bytes([comp]) * 32, now, src=(9, comp)), ("127.0.0.1", port))
        time.sleep(0.1)
        server.recv_all(1000)
        assert server.mav.signing.stream_timestamps == {}
        for n in range(sig.MAX_STREAMS + 40):  # authentic streams: the table stays bounded
            raw.sendto(_signed_packet(KEY, now + n, src=(2 + n // 200, 1 + n % 200)), ("127.0.0.1", port))
            if n % 50 == 49:
                time.sleep(0.02)
                server.recv_all(1000)
        time.sleep(0.1)
        server.recv_all(1000)
    assert len(server.mav.signing.stream_timestamps) == sig.MAX_STREAMS


def test_signing_timestamp_persisted_and_restored(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "signing.ts"
    port, peer = free_port(), free_port()
    ahead = signing_timestamp_now() + 3600 * 100_000  # an hour ahead of the clock (a GCS clock)
    monkeypatch.setattr(sig, "SAVE_INTERVAL_S", 0.05)
    link = _open(f"udpout:127.0.0.1:{peer}", signing_key=KEY, signing_timestamp_file=str(path), input=False)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rx:
        rx.bind(("127.0.0.1", peer))
        link.mav.signing.timestamp = ahead
        link.send(cm.encode_heartbeat(link.mav, 0))
        time.sleep(0.1)
        link.send(cm.encode_heartbeat(link.mav, 0))  # saved while running, not only on close
        stored = int(path.read_text())
        assert stored >= ahead
        link.close()
    del port
    again = _open(f"udpout:127.0.0.1:{peer}", signing_key=KEY, signing_timestamp_file=str(path), input=False)
    try:
        assert again.mav.signing.timestamp > int(path.read_text()) - 1 >= ahead
    finally:
        again.close()


def test_udp_server_forgets_silent_peers_and_bounds_them() -> None:
    port = free_port()
    server = _open(f"udpin:127.0.0.1:{port}", udp_peer_timeout_s=0.3, max_udp_peers=4)
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(12)]
    try:
        hb = dialect.MAVLink(None, srcSystem=1, srcComponent=1).heartbeat_encode(6, 8, 0, 0, 4)
        packet = hb.pack(dialect.MAVLink(None, srcSystem=1, srcComponent=1))
        for s in socks:
            s.bind(("127.0.0.1", 0))
            s.setblocking(False)
            s.sendto(packet, ("127.0.0.1", port))
            time.sleep(0.005)
        assert len(receive(server, 12)) == 12
        assert server.udp_peers == 4  # the four most recently heard
        server.send(cm.encode_heartbeat(server.mav, 0))
        time.sleep(0.05)

        def heard(s: socket.socket) -> bool:
            try:
                s.recv(300)
                return True
            except BlockingIOError:
                return False

        assert [heard(s) for s in socks] == [False] * 8 + [True] * 4
        time.sleep(0.4)  # all silent past the timeout; one new peer speaks
        socks[0].sendto(packet, ("127.0.0.1", port))
        assert len(receive(server, 1)) == 1
        server.send(cm.encode_heartbeat(server.mav, 0))
        time.sleep(0.05)
        assert [heard(s) for s in socks] == [True] + [False] * 11
        assert server.udp_peers == 1
    finally:
        for s in socks:
            s.close()
        server.close()


@pytest.mark.parametrize("partial", [b"\xfd", b"\xfd\xff\x00\x00\x07\x01\x01", "truncated"])
def test_incomplete_packet_in_a_datagram_does_not_eat_the_next_ones(partial: bytes | str) -> None:
    """A stranger's datagram ending in an incomplete frame (a lone 0xFD claiming a payload, a
    cut-off packet): the flight controller's next datagrams must still be received whole."""
    port = free_port()
    mav = dialect.MAVLink(None, srcSystem=1, srcComponent=1)
    genuine = [cm.encode_accel_array(mav, 1000 + i, 200, [[0.1 * i] * 6] * 10).pack(mav) for i in range(5)]
    cut = genuine[0][:30] if partial == "truncated" else partial
    assert isinstance(cut, bytes)
    with _open(f"udpin:127.0.0.1:{port}") as server, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as stranger, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as fc:
        stranger.sendto(cut, ("127.0.0.1", port))
        time.sleep(0.02)
        for packet in genuine:
            fc.sendto(packet, ("127.0.0.1", port))
        got = receive(server, 5)
        assert [m.time_usec for m in got] == [1000, 1001, 1002, 1003, 1004]
        assert server.bad_packets == 1


def test_full_disk_stops_recording_not_the_link() -> None:
    if not Path("/dev/full").exists():
        pytest.skip("needs /dev/full")
    port = free_port()
    told: list[str] = []
    with _open(f"udpin:127.0.0.1:{port}", tlog_path="/dev/full", on_notice=told.append) as server, \
            _open(f"udpout:127.0.0.1:{port}", component_id=42, input=False) as client:
        for i in range(50):
            client.send(cm.encode_heartbeat(client.mav, 0))
            if i % 10 == 0:
                time.sleep(0.12)  # past the flush interval: the recorder writes and fails
        assert len(receive(server, 50)) == 50
        server.send(cm.encode_heartbeat(server.mav, 0))
        assert len(server.notices) == 1 and "No space left" in server.notices[0]
        assert told == server.notices  # said once, when it happened


def test_tlog_appends_and_cuts_a_torn_tail(tmp_path: Path) -> None:
    path = tmp_path / "a.tlog"
    mav = dialect.MAVLink(None, srcSystem=1, srcComponent=1)
    packet = cm.encode_heartbeat(mav, 0).pack(mav)
    with TlogWriter(path) as w:
        for i in range(3):
            w.write(1000 + 4 * i, packet)
    path.write_bytes(path.read_bytes() + (2000).to_bytes(8, "big") + packet[:5])  # a torn record
    torn: list[int] = []
    assert len(list(read_tlog(path, on_torn=torn.append))) == 3
    assert torn == [3 * (8 + len(packet))]
    with TlogWriter(path) as w:  # a restart: appends after the last whole record
        assert w.repaired_bytes == 13
        w.write(3000, packet)
    assert [t for t, _ in read_tlog(path, strict=True)] == [1000, 1004, 1008, 3000]


_RECORDER = textwrap.dedent("""
    import sys, time
    from companion.mavlink import messages as cm
    from companion.mavlink.dialect import companion as dialect
    from companion.mavlink.tlog import TlogWriter
    mav = dialect.MAVLink(None, srcSystem=1, srcComponent=1)
    w = TlogWriter(sys.argv[1])
    n = 0
    while True:
        msg = cm.encode_accel_array(mav, 1000 + n, 200, [[0.1 * n] * 6] * 10)
        w.write(1_700_000_000_000_000 + 4 * n, msg.pack(mav))
        n += 1
        if n == 2000:
            print("ready", flush=True)
        if n % 100 == 0:
            time.sleep(0.001)
""")


def test_kill_9_during_recording_leaves_a_readable_tlog(tmp_path: Path) -> None:
    path = tmp_path / "killed.tlog"
    proc = subprocess.Popen([sys.executable, "-c", _RECORDER, str(path)], cwd=ROOT, stdout=subprocess.PIPE,
                            text=True)
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
        time.sleep(0.3)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    size = path.stat().st_size
    whole = whole_records_length(path)
    # Each flush is one write of whole records, but Linux stops a write to a regular file between
    # two pages when a fatal signal is pending: the kill can leave a record cut at a page
    # boundary of the file, nowhere else.  The next writer cuts that tail off.
    assert whole == size or (size % 4096 == 0 and size - whole < 4096), (size, whole)
    if whole < size:
        with TlogWriter(path) as w:
            assert w.repaired_bytes == size - whole
    records = list(read_tlog(path, strict=True))  # whole records only
    assert len(records) >= 2000
    assert whole_records_length(path) == path.stat().st_size == whole
    assert [cm.decode(m).t_us for _, m in records[:3]] == [1000, 1001, 1002]  # type: ignore[union-attr]


def test_tlog_records_reach_the_file_when_the_link_goes_quiet(tmp_path: Path) -> None:
    path = tmp_path / "quiet.tlog"
    port = free_port()
    with _open(f"udpin:127.0.0.1:{port}", tlog_path=str(path)) as server, \
            _open(f"udpout:127.0.0.1:{port}", component_id=42, input=False) as client:
        client.send(cm.encode_heartbeat(client.mav, 0))
        assert len(receive(server, 1)) == 1
        time.sleep(0.15)
        assert server.recv_all(10) == []  # an idle drain, as every tick makes
        assert len(list(read_tlog(path, strict=True))) == 1  # on disk before close (kill -9 safe)


def test_service_process_survives_a_full_disk_under_its_tlog(tmp_path: Path) -> None:
    if not Path("/dev/full").exists():
        pytest.skip("needs /dev/full")
    from tests.test_service_live import free_udp_ports, start_service, write_config

    cfg = write_config(tmp_path / "c.yaml", link={"tlog": "/dev/full"})
    (port,) = free_udp_ports()
    service = start_service(cfg, f"udpin:127.0.0.1:{port}")
    try:
        with _open(f"udpout:127.0.0.1:{port}", component_id=42, input=False) as client:
            for _ in range(30):
                client.send(cm.encode_heartbeat(client.mav, 0))
                time.sleep(0.02)
            assert service.wait_for("recording stopped", 5.0)
            client.send(cm.encode_heartbeat(client.mav, 0))
            assert len(receive(client, 1)) >= 1  # still answering (its heartbeat)
    finally:
        rc, _ = service.stop()
    assert rc == 0
    assert sum("recording stopped" in line for line in service.stderr) == 1
