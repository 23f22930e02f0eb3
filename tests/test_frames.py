"""The two hot streams decoded from their frames (``messages.decode_frame``) give exactly what the
parser and ``decode_stream`` give, for any content, and decline every frame they must not take."""

from __future__ import annotations

import math
import socket
import time
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.mavlink import messages as mm
from companion.mavlink.dialect import companion as dialect
from companion.mavlink.tlog import read_tlog
from tests.test_link import _open, free_port, receive, use_receive

FLOATS = st.floats(width=32, allow_nan=True, allow_infinity=True)
TIMES = st.one_of(st.integers(0, 2**64 - 1), st.integers(mm.TIME_LIMIT_US - 3, mm.TIME_LIMIT_US + 3),
                  st.integers(0, 10**12))
IDS = st.integers(0, 255)


def _sender(system_id: int, component_id: int) -> Any:
    return dialect.MAVLink(None, srcSystem=system_id, srcComponent=component_id)


def _parsed(frame: bytes) -> mm.ImuSample | mm.AccelArrayFlat | mm.MessageError | None:
    """What the service gets from the parser: the decoded sample, the error, or None."""
    parser = dialect.MAVLink(None)
    parser.robust_parsing = True  # as the link's
    msg = parser.parse_char(frame)
    if msg is None or msg.get_type() == "BAD_DATA":
        return None
    try:
        item = mm.decode_stream(msg)
    except mm.MessageError as exc:
        return exc
    assert item is None or isinstance(item, mm.ImuSample | mm.AccelArrayFlat)
    return item


# The Python decoder, and the compiled one (_fastrx.c) where it was built: each must agree with
# the parser, so with each other.
DECODERS = [mm.decode_frame_py] + ([mm.decode_frame] if mm.decode_frame is not mm.decode_frame_py else [])


def _same(frame: bytes) -> None:
    slow = _parsed(frame)
    for decode in DECODERS:
        fast = decode(frame)
        if fast is not None:
            # repr: NaN equal to NaN, -0.0 told from 0.0.
            assert repr(fast) == repr(slow)
        else:
            # Declined: the parser must not have a sample either (it then takes the frame itself).
            assert not isinstance(slow, mm.ImuSample | mm.AccelArrayFlat)
    results = [decode(frame) for decode in DECODERS]
    assert len({repr(r) for r in results}) == 1
    if "nan" not in repr(results[0]).replace("(nan, nan, nan)", ""):
        # Equal as objects too (the unmeasured accelerometer is the same math.nan in both; a NaN
        # read from the wire is a new float in each, as in two runs of either decoder).
        assert all(r == results[0] for r in results)


@settings(max_examples=300, deadline=None)
@given(t=TIMES, values=st.lists(FLOATS, min_size=13, max_size=13), fields=st.integers(0, 0xFFFF), imu=IDS,
       system=IDS, component=IDS)
def test_highres_imu_as_the_parser_decodes_it(t: int, values: list[float], fields: int, imu: int, system: int,
                                              component: int) -> None:
    frame = bytes(dialect.MAVLink_highres_imu_message(t, *values, fields, imu).pack(_sender(system, component)))
    _same(frame)
    gyro_ok = all(math.isfinite(v) for v in values[3:6])
    assert (mm.decode_frame(frame) is not None) == (gyro_ok and t < mm.TIME_LIMIT_US)


@settings(max_examples=300, deadline=None)
@given(t=TIMES, interval=st.integers(0, 0xFFFF), channels=st.integers(0, 255), count=st.integers(0, 255),
       values=st.lists(FLOATS, min_size=60, max_size=60), system=IDS, component=IDS)
def test_accel_array_as_the_parser_decodes_it(t: int, interval: int, channels: int, count: int, values: list[float],
                                              system: int, component: int) -> None:
    frame = bytes(dialect.MAVLink_accel_array_message(t, interval, channels, count, values).pack(
        _sender(system, component)))
    _same(frame)
    shape_ok = 1 <= channels <= 12 and count >= 1 and channels * count <= 60
    assert (mm.decode_frame(frame) is not None) == (shape_ok and t < mm.TIME_LIMIT_US)


def _imu_frame(t_us: int = 1_000_000, mav: Any = None) -> bytes:
    msg = dialect.MAVLink_highres_imu_message(t_us, 0.1, 0.2, -9.8, 0.01, 0.02, 0.03, 0, 0, 0, 0, 0, 0, 0.0,
                                              0x3F, 0)
    return bytes(msg.pack(mav or _sender(1, 1)))


@settings(max_examples=300, deadline=None)
@given(position=st.integers(0, 200), value=st.integers(0, 255))
def test_a_corrupt_frame_is_declined_or_read_as_the_parser_reads_it(position: int, value: int) -> None:
    frame = bytearray(_imu_frame())
    frame[position % len(frame)] = value
    _same(bytes(frame))


@pytest.mark.parametrize("decode", DECODERS)
def test_frames_it_must_leave_to_the_parser(decode: Any) -> None:
    frame = _imu_frame()
    assert decode(frame) is not None
    assert decode(frame + frame) is None  # two packets in one datagram
    assert decode(frame[:-1]) is None  # truncated
    assert decode(b"") is None and decode(frame[:11]) is None
    bad_crc = bytearray(frame)
    bad_crc[-1] ^= 0xFF
    assert decode(bytes(bad_crc)) is None
    heartbeat = bytes(dialect.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(_sender(1, 1)))
    assert decode(heartbeat) is None  # not a hot stream
    v1 = bytes(dialect.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(_sender(1, 1), force_mavlink1=True))
    assert decode(v1) is None
    signer = _sender(1, 1)
    signer.signing.secret_key = bytes(range(32))
    signer.signing.sign_outgoing = True
    signer.signing.timestamp = 1
    assert decode(_imu_frame(mav=signer)) is None  # signed: the parser's check decides


@settings(max_examples=300, deadline=None)
@given(data=st.binary(min_size=0, max_size=300), prefix=st.sampled_from([b"", b"\xfd"]))
def test_any_bytes_decode_alike_in_python_and_compiled(data: bytes, prefix: bytes) -> None:
    frame = prefix + data
    assert len({repr(decode(frame)) for decode in DECODERS}) == 1


def test_the_compiled_decoder_is_used_where_it_was_built() -> None:
    import importlib.util

    if importlib.util.find_spec("companion.mavlink._fastrx") is None:
        pytest.skip("the _fastrx extension was not built here")
    assert mm.decode_frame is not mm.decode_frame_py


def _with_crc(frame: bytearray) -> bytes:
    """The frame with its CRC recomputed for the message id it now carries (0 extra if unknown)."""
    msg_id = frame[7] | (frame[8] << 8) | (frame[9] << 16)
    cls = dialect.mavlink_map.get(msg_id)
    c = dialect.x25crc(bytes(frame[1:-2]))
    c.accumulate(bytes((cls.crc_extra if cls is not None else 0,)))
    frame[-2], frame[-1] = c.crc & 0xFF, c.crc >> 8
    return bytes(frame)


@pytest.mark.parametrize("incompat", [0x02, 0x04, 0x80])
def test_unknown_incompat_flags_are_left_to_the_parser(incompat: int) -> None:
    frame = bytearray(_imu_frame())
    frame[2] = incompat
    frame = bytearray(_with_crc(frame))
    assert mm.decode_frame(bytes(frame)) is None and _parsed(bytes(frame)) is None  # BAD_DATA there


def test_compat_flags_payload_length_and_message_id_as_the_parser() -> None:
    base = bytearray(_imu_frame())
    compat = bytearray(base)
    compat[3] = 0x01  # compat flags: ignored by both
    _same(_with_crc(compat))
    assert mm.decode_frame(_with_crc(compat)) is not None
    other_id = bytearray(base)
    other_id[9] = 0x01  # msgid high byte: not HIGHRES_IMU any more
    assert mm.decode_frame(_with_crc(other_id)) is None
    # A payload longer than the message's (a newer dialect's extensions): the extra bytes ignored.
    longer = bytearray(base[:-2]) + bytearray(b"\x07\x08\x09") + bytearray(2)
    longer[1] += 3
    _same(_with_crc(longer))
    assert mm.decode_frame(_with_crc(longer)) is not None
    # Cut to its first 20 bytes of payload (MAVLink 2 truncation): the rest reads as zeros.
    short = bytearray(base[:10 + 20]) + bytearray(2)
    short[1] = 20
    _same(_with_crc(short))


@pytest.mark.parametrize("compiled_receive", [False, True])
@pytest.mark.parametrize("frames", [False, True])
def test_link_gives_the_same_samples_and_the_same_tlog_either_way(tmp_path: Path, frames: bool,
                                                                  compiled_receive: bool,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    use_receive(compiled_receive, monkeypatch)
    port = free_port()
    tlog = tmp_path / "in.tlog"
    server = _open(f"udpin:127.0.0.1:{port}", tlog_path=str(tlog))
    client = _open(f"udpout:127.0.0.1:{port}", component_id=42)
    try:
        samples = [[0.1 * k + c for c in range(6)] for k in range(10)]
        client.send(mm.encode_accel_array(client.mav, 5_000_000, 200, samples))
        client.send(mm.encode_highres_imu(client.mav, 5_000_000, (0.01, 0.02, 0.03), (0.1, 0.2, -9.8), 0))
        client.send(mm.encode_heartbeat(client.mav, 0))
        got = receive(server, 3, frames=frames)
    finally:
        client.close()
        server.close()
    assert len(got) == 3
    kinds = [type(m) is mm.Arrived for m in got]
    assert kinds == ([True, True, False] if frames else [False, False, False])
    decoded = [mm.decode_stream(m) for m in got[:2]]
    assert isinstance(decoded[0], mm.AccelArrayFlat) and decoded[0].values_m_s2 == pytest.approx(
        [v for row in samples for v in row], abs=1e-6)
    assert isinstance(decoded[1], mm.ImuSample) and decoded[1].component_id == 42
    assert all(mm.arrival_us(m, -1) > 0 for m in got)
    # The tlog holds the datagrams as they came: its replay decodes the same samples.
    replayed = [mm.decode_stream(msg) for _t, msg in read_tlog(tlog)][:2]
    assert repr(replayed) == repr(decoded)


def test_link_leaves_frames_to_the_parser_when_signing(tmp_path: Path) -> None:
    port = free_port()
    key = bytes(range(32))
    server = _open(f"udpin:127.0.0.1:{port}", signing_key=key)
    client = _open(f"udpout:127.0.0.1:{port}", component_id=42)  # unsigned: must be refused
    try:
        client.send(mm.encode_highres_imu(client.mav, 5_000_000, (0.01, 0.02, 0.03), (0.1, 0.2, -9.8), 0))
        time.sleep(0.2)
        got = server.recv_all(100, frames=True)
    finally:
        client.close()
        server.close()
    assert got == [] and server.bad_packets == 1


@pytest.mark.parametrize("compiled_receive", [False, True])
@pytest.mark.parametrize("max_messages", [1, 3, 100])
def test_hot_frames_and_parsed_packets_keep_their_order_in_any_drain(max_messages: int, compiled_receive: bool,
                                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """Hot frames (taken straight from the batch receive), other packets (the parser's, one
    datagram holding two) and garbage, interleaved: drained `max_messages` at a time, every
    message comes once, in the order sent, and no drain returns more than asked."""
    use_receive(compiled_receive, monkeypatch)
    port = free_port()
    server = _open(f"udpin:127.0.0.1:{port}")
    client = _open(f"udpout:127.0.0.1:{port}", component_id=42)
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sender = _sender(1, 42)
    sent: list[str] = []
    try:
        for i in range(12):
            client.send(mm.encode_highres_imu(client.mav, 1_000_000 + i, (0.01, 0.02, 0.03), (0.1, 0.2, -9.8), 0))
            sent.append(f"imu{i}")
            if i % 3 == 0:
                client.send(mm.encode_heartbeat(client.mav, 0))
                sent.append("HEARTBEAT")
            if i % 4 == 1:
                two = (bytes(mm.encode_heartbeat(sender, 0).pack(sender))
                       + bytes(mm.encode_heartbeat(sender, 0).pack(sender)))
                raw.sendto(two, ("127.0.0.1", port))
                sent += ["HEARTBEAT", "HEARTBEAT"]
            if i % 5 == 2:
                raw.sendto(b"\x00garbage", ("127.0.0.1", port))
        time.sleep(0.2)
        got: list[Any] = []
        for _ in range(200):
            batch = server.recv_all(max_messages, frames=True)
            assert len(batch) <= max_messages
            got += batch
            if len(got) >= len(sent) and not batch:
                break
    finally:
        raw.close()
        client.close()
        server.close()
    names = [f"imu{mm.decode_stream(m).t_us - 1_000_000}" if type(m) is mm.Arrived else m.get_type() for m in got]
    assert names == sent


@pytest.mark.parametrize("compiled_loop", [False, True])
@pytest.mark.parametrize("max_messages", [1, 4, 100])
def test_dispatch_hands_out_every_message_in_order_to_its_sink(max_messages: int, compiled_loop: bool,
                                                               monkeypatch: pytest.MonkeyPatch) -> None:
    """``Link.dispatch`` (the service's drain): hot frames go to the sample sink with the
    drain's `now_s` and their arrival, everything else to the message sink, in the order sent;
    the same with the compiled loop over the batch (``_fastrx.route_frames``) and the Python one,
    and no drain hands out more than asked."""
    from companion.mavlink import link as link_module

    use_receive(True, monkeypatch)
    if compiled_loop and link_module._route_frames is None:
        pytest.skip("the _fastrx extension was not built here")
    if not compiled_loop:
        monkeypatch.setattr(link_module, "_route_frames", None)
    port = free_port()
    server = _open(f"udpin:127.0.0.1:{port}")
    client = _open(f"udpout:127.0.0.1:{port}", component_id=42)
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sent: list[str] = []
    values = [[0.5 * k + c for c in range(6)] for k in range(10)]
    try:
        for i in range(15):
            client.send(mm.encode_highres_imu(client.mav, 1_000_000 + i, (0.01, 0.02, 0.03), (0.1, 0.2, -9.8), 0))
            sent.append(f"imu{i}")
            if i % 2 == 0:
                client.send(mm.encode_accel_array(client.mav, 2_000_000 + i, 200, values))
                sent.append(f"array{i}")
            if i % 4 == 1:
                client.send(mm.encode_heartbeat(client.mav, 0))
                sent.append("HEARTBEAT")
            if i % 5 == 2:
                raw.sendto(b"\x00garbage", ("127.0.0.1", port))
        time.sleep(0.2)
        got: list[str] = []
        arrivals: list[int] = []
        t0_us = link_module.link_time_us()

        def on_sample(sample: mm.ImuSample | mm.AccelArrayFlat, now_s: float, rx_us: int) -> None:
            assert now_s == 12.5
            arrivals.append(rx_us)
            if isinstance(sample, mm.ImuSample):
                got.append(f"imu{sample.t_us - 1_000_000}")
            else:
                assert sample.values_m_s2 == pytest.approx([v for row in values for v in row], abs=1e-6)
                got.append(f"array{sample.t_us - 2_000_000}")

        for _ in range(200):
            n = server.dispatch(max_messages, lambda msg: got.append(msg.get_type()), on_sample, 12.5)
            assert n <= max_messages
            if len(got) >= len(sent) and not n:
                break
    finally:
        raw.close()
        client.close()
        server.close()
    assert got == sent
    assert server.packets_received == len(sent) and server.bad_packets == 3
    # The arrivals are the kernel's stamps on the link's clock: before the drain, in order.
    assert arrivals == sorted(arrivals) and t0_us - 1_000_000 < arrivals[0] and arrivals[-1] <= t0_us
