"""Fuzz the service's whole input path with hypothesis: bytes → parser → decoders → aligner → estimator.

Each generated input is a short sequence (1-12) of datagrams, fed through a fresh pipeline built
exactly as the service builds it:

* ``Link.recv_all(frames=True)`` over an in-memory transport, as the service calls it: half the
  inputs as datagrams (UDP: whole unsigned HIGHRES_IMU / ACCEL_ARRAY packets decoded from their
  bytes by ``messages.decode_frame``), half as a byte stream (serial, TCP: packets split across
  reads put back together); everything else by our dialect's parser
  (``companion.mavlink.link.make_parser``: robust parsing, our signature check); half the inputs
  go to a link with a signing key, and some frames are signed with it so they get through;
* ``messages.decode_stream`` / ``decode_control`` (a ``MessageError`` is the expected answer to
  bad content and is counted, anything else is a crash);
* ``IngestPipeline`` (``companion.ingest``: input router → time grid → estimator, the very
  path of the service and of ``replay --tlog``), with a 20 ms alignment so the short streams
  reach the filter: the grid blocks must be finite, strictly increasing in time and of
  consistent shapes, the bias finite or the engine must say it is not (then it is reset, as
  the service does);
* PARAM requests through ``ParamTable.request`` / ``admit_list`` (the write policy).

Inputs are either coherent flight-controller streams (1 kHz HIGHRES_IMU + 5 kHz ACCEL_ARRAY, so
the aligner produces grid samples) disturbed by time jumps, reboots, far-future stamps, NaN,
dropped, duplicated or wrongly shaped batches and injected frames, or datagrams of three kinds:
random bytes; valid frames of the messages the service
reads, with extreme field values (NaN, ±inf, float32 extremes, uint64 times up to 2^64-1,
random ids and flags); and mutated valid frames (byte flips, truncation, length and flag changes,
splices), most with their CRC recomputed so the mutation reaches the decoders.  The sender is
mostly the configured flight controller (1/1), so the router and the aligner get the data.

Usage: ``python tools/fuzz_inputs.py --count 100000`` (progress on stderr, a JSON summary on
stdout; exit status 1 and the shrunk failing input when something crashes).
"""

from __future__ import annotations

import argparse
import json
import math
import struct
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from companion.config import Config, load_config
from companion.ingest.pipeline import IngestPipeline
from companion.mavlink import messages as mm
from companion.mavlink.dialect import companion as dialect
from companion.mavlink.link import Link, make_parser
from companion.service.params import ParamTable

KEY = bytes(range(32))
# The messages the service reads (sensor inputs and the link-management ones).
MESSAGES = ("HIGHRES_IMU", "RAW_IMU", "SCALED_IMU", "SCALED_IMU2", "SCALED_IMU3", "ACCEL_ARRAY", "ATTITUDE",
            "ATTITUDE_QUATERNION", "GYRO_DRIFT_ESTIMATE", "HEARTBEAT", "SYS_STATUS", "STATUSTEXT",
            "PARAM_VALUE", "PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET", "TIMESYNC")
_CLASSES = {name: dialect.mavlink_map[next(i for i, c in dialect.mavlink_map.items() if c.msgname == name)]
            for name in MESSAGES}
_INT_RANGES = {"uint8_t": (0, 2**8 - 1), "int8_t": (-(2**7), 2**7 - 1), "uint16_t": (0, 2**16 - 1),
               "int16_t": (-(2**15), 2**15 - 1), "uint32_t": (0, 2**32 - 1), "int32_t": (-(2**31), 2**31 - 1),
               "uint64_t": (0, 2**64 - 1), "int64_t": (-(2**63), 2**63 - 1)}
_T0_US = 1_000_000
_DATAGRAMS_PER_TICK = 6


# ---------------------------------------------------------------------------------------------
# Strategies


_FLOAT_SPECIALS = (math.nan, math.inf, -math.inf, 3.4028235e38, -3.4028235e38, 1e-45, -0.0, 1e30)
_TIME_SPECIALS = (0, 2**32 - 1, 2**53 - 1, 2**53, 2**62, 2**63 - 1, 2**63, 2**64 - 1)
_PARAM_NAMES = (b"CMP_METHOD", b"CMP_STALE_S", b"CMP_MAX_REJ", b"CMP_NIS_P", b"CMP_OUT_HZ", b"")
# Plausible values of the fields whose value steers the decoders (else: uniform over the type).
_TYPICAL: dict[str, tuple[int, ...]] = {
    "channels": (6, 6, 6, 1, 12, 13, 0), "count": (10, 10, 1, 6, 0, 61), "sample_interval_us": (200, 200, 0, 199),
    "fields_updated": (0x3F, 0x3F, 0x38, 0x07, 0, 0xFFFF), "target_system": (0, 1, 1, 2),
    "target_component": (0, 191, 191, 1), "id": (0, 0, 1, 2)}


def _value(rng: np.random.Generator, name: str, ctype: str, length: int, extreme: bool) -> Any:
    """One field value: plausible, or (``extreme``) a special value or anything of the type."""
    if ctype == "char":
        if extreme:
            return bytes(rng.integers(0, 256, size=int(rng.integers(0, max(length, 1) + 1))).tolist())
        return _PARAM_NAMES[int(rng.integers(len(_PARAM_NAMES)))]
    if ctype in ("float", "double"):
        def one() -> float:
            if extreme and rng.random() < 0.7:
                return float(_FLOAT_SPECIALS[int(rng.integers(len(_FLOAT_SPECIALS)))])
            return float(np.float32(rng.normal(0.0, 10.0 if not extreme else 1e6)))
        if length:
            base = [float(np.float32(rng.normal(0.0, 5.0))) for _ in range(length)]
            if extreme:
                for k in rng.integers(0, length, size=int(rng.integers(1, 5))):
                    base[int(k)] = one()
            return base
        return one()
    lo, hi = _INT_RANGES[ctype]

    def integer() -> int:
        if name in ("time_usec", "time_boot_ms"):
            if extreme:
                return min(hi, int(_TIME_SPECIALS[int(rng.integers(len(_TIME_SPECIALS)))]))
            scale = 1000 if name == "time_boot_ms" else 1
            return (_T0_US + int(rng.integers(0, 300_000))) // scale
        if not extreme and name in _TYPICAL:
            return min(hi, max(lo, _TYPICAL[name][int(rng.integers(len(_TYPICAL[name])))]))
        if extreme and rng.random() < 0.5:
            return lo if rng.random() < 0.5 else hi
        return int(rng.integers(lo, hi, endpoint=True, dtype=np.uint64 if lo >= 0 else np.int64))
    if length:
        return [integer() for _ in range(length)]
    return integer()


def _values(name: str, seed: int, extreme_mask: int) -> tuple[Any, ...]:
    cls = _CLASSES[name]
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    rng = np.random.default_rng(seed)
    return tuple(_value(rng, n, t, lengths[n], bool(extreme_mask >> i & 1))
                 for i, (n, t) in enumerate(zip(cls.fieldnames, cls.fieldtypes, strict=True)))


_SYSTEMS = (1, 1, 1, 255, 0, 2, 254)
_COMPONENTS = (1, 1, 190, 191, 0, 42)
_MUTATIONS = ("flip", "byte", "truncate", "length", "flags", "splice", "extend", "msgid")
_EVENTS = ("jump", "back", "nan", "drop", "dup", "shape", "inject", "far", "fields")
Frame = tuple[bytes, bool]  # (datagram, signed with KEY)


def _pick(rng: np.random.Generator, options: tuple[Any, ...]) -> Any:
    return options[int(rng.integers(len(options)))]


def _pack(name: str, values: tuple[Any, ...], sender: tuple[int, int], signing: tuple[int, int] | None) -> bytes:
    mav = dialect.MAVLink(None, srcSystem=sender[0], srcComponent=sender[1])
    if signing is not None:
        mav.signing.secret_key = KEY
        mav.signing.sign_outgoing = True
        mav.signing.link_id, mav.signing.timestamp = signing
    data: bytes = _CLASSES[name](*values).pack(mav)
    return data


def valid_frame(rng: np.random.Generator) -> Frame:
    """A well-formed frame of a message we read, some fields extreme; signed with KEY or not."""
    name = _pick(rng, MESSAGES)
    signing = None
    if rng.random() < 0.5:
        stamp = 2**48 - 1 if rng.random() < 0.1 else int(rng.integers(1, 2**48 - 1))
        signing = (int(rng.integers(0, 256)), stamp)
    mode = rng.random()
    mask = 0 if mode < 0.3 else 1 << int(rng.integers(0, 16)) if mode < 0.7 else int(rng.integers(0, 2**16))
    values = _values(name, int(rng.integers(0, 2**32)), mask)
    return _pack(name, values, (_pick(rng, _SYSTEMS), _pick(rng, _COMPONENTS)), signing), signing is not None


def _fix_crc(frame: bytearray) -> None:
    """Recompute a MAVLink 2 frame's CRC (with the CRC extra of its id, if known) in place."""
    if len(frame) < 12 or frame[0] != dialect.PROTOCOL_MARKER_V2:
        return
    n = frame[1]
    end = 10 + n
    if len(frame) < end + 2:
        return
    msgid = frame[7] | frame[8] << 8 | frame[9] << 16
    cls = dialect.mavlink_map.get(msgid)
    crc = dialect.x25crc(bytes(frame[1:end]))
    crc.accumulate(struct.pack("B", cls.crc_extra if cls is not None else 0))
    frame[end:end + 2] = struct.pack("<H", crc.crc)


def mutated_frame(rng: np.random.Generator) -> Frame:
    """A valid frame after 1-4 mutations; the CRC recomputed 7 times in 10 (so decoders see it)."""
    data, signed = valid_frame(rng)
    frame = bytearray(data)
    for _ in range(int(rng.integers(1, 5))):
        kind = _pick(rng, _MUTATIONS)
        if kind in ("flip", "byte") and frame:
            i = int(rng.integers(len(frame)))
            frame[i] = frame[i] ^ (1 << int(rng.integers(8))) if kind == "flip" else int(rng.integers(256))
        elif kind == "truncate" and frame:
            del frame[int(rng.integers(len(frame))):]
        elif kind == "length" and len(frame) > 1:
            frame[1] = int(rng.integers(256))
        elif kind == "flags" and len(frame) > 2:
            frame[2] = int(rng.integers(256))
        elif kind == "msgid" and len(frame) > 9:
            frame[7:10] = int(rng.integers(2**24)).to_bytes(3, "little")
        elif kind == "splice":
            other, _ = valid_frame(rng)
            frame = frame[:int(rng.integers(len(frame) + 1))] + bytearray(other)
        else:
            frame += rng.bytes(int(rng.integers(1, 41)))
    if rng.random() < 0.7:
        _fix_crc(frame)
    return bytes(frame), signed


def datagram(rng: np.random.Generator) -> Frame:
    r = rng.random()
    if r < 0.2:
        return rng.bytes(int(rng.integers(0, 301))), bool(rng.random() < 0.5)
    if r < 0.5:
        return valid_frame(rng)
    if r < 0.85:
        return mutated_frame(rng)
    # Several frames in one datagram happen on real links (and stream transports join them).
    frames = [valid_frame(rng) for _ in range(int(rng.integers(2, 5)))]
    return b"".join(f for f, _ in frames), frames[0][1]


def stream(rng: np.random.Generator, steps: int) -> list[Frame]:
    """A coherent 1 kHz gyro + 5 kHz ACCEL_ARRAY stream from the configured FC (so the aligner
    produces grid samples), some 2 ms steps disturbed: time jumps, reboots, far-future stamps,
    NaN, unflagged accel, dropped / duplicated / wrongly shaped batches, injected frames."""
    t0 = (int(rng.integers(_T0_US, _T0_US + 10**7)) if rng.random() < 0.8
          else _pick(rng, (0, 2**53 - 10**6, 2**62 - 10**6, 2**63 - 10**6)))
    events = {int(rng.integers(steps)): _pick(rng, _EVENTS) for _ in range(int(rng.integers(0, 5)))}
    jump = int(rng.integers(-(10**7), 10**7))
    out: list[Frame] = []
    mav = dialect.MAVLink(None, srcSystem=1, srcComponent=1)
    offset = 0
    for k in range(steps):
        ev = events.get(k)
        if ev == "jump":
            offset += jump
        elif ev == "back":
            offset -= 5_000_000
        t = max(0, min(2**64 - 1, t0 + offset + 2000 * k))
        tf = 2**63 + 5 if ev == "far" else t
        value = math.nan if ev == "nan" else 0.01 * k
        gyro = [mav.highres_imu_encode(min(2**64 - 1, tf + 1000 * j), 0.0, 0.0, -9.8, value, 0.0, 0.0,
                                       *([math.nan] * 7), 0x38 if ev == "fields" else 0x3F, 0) for j in range(2)]
        channels = 5 if ev == "shape" else 6
        accel = mav.accel_array_encode(tf, 200, channels, 10, [value + 0.1 * c for c in range(channels)] * 10
                                       + [0.0] * (60 - 10 * channels))
        frames = [] if ev == "drop" else [accel, *gyro] + ([accel] if ev == "dup" else [])
        out.extend((m.pack(mav), False) for m in frames)
        if ev == "inject":
            out.append(datagram(rng))
    return out


KINDS = ("datagrams", "stream", "stream+datagrams")


def make_case(kind: str, seed: int, size: int) -> list[Frame]:
    """One generated input: hypothesis picks the kind, the seed and the size (1..12)."""
    rng = np.random.default_rng(seed)
    if kind == "datagrams":
        return [datagram(rng) for _ in range(size)]
    out = stream(rng, 2 + 3 * size)
    if kind == "stream+datagrams":
        out += [datagram(rng) for _ in range(int(rng.integers(1, 5)))]
    return out


# Hypothesis draws three numbers per input: its engine costs ~10 ms per input with one draw per
# field (measured: 40 inputs/s), the seeded generator a fraction of that.
case_strategy = st.builds(make_case, st.sampled_from(KINDS), st.integers(0, 2**63 - 1), st.integers(1, 12))


# ---------------------------------------------------------------------------------------------
# The pipeline


class _MemoryTransport:
    """What Link needs of a mavutil connection: recv() of queued datagrams ("" when none)."""

    fd = None

    def __init__(self, datagrams: bool = True) -> None:
        self.queue: list[bytes] = []
        # True: as UDP, each recv() is one datagram (Link decodes whole hot frames itself and
        # drops a partial packet at a datagram's end); False: a byte stream (serial, TCP), where
        # the parser puts packets split across reads back together.
        self.datagrams = datagrams

    def recv(self, n: int = 0) -> bytes | str:
        return self.queue.pop(0) if self.queue else ""

    def write(self, buf: bytes) -> None:
        pass

    def close(self) -> None:
        pass


@dataclass
class Tally:
    cases: int = 0
    datagrams: int = 0
    messages: int = 0
    bad_packets: int = 0
    malformed: dict[str, int] = field(default_factory=dict)
    grid_samples: int = 0
    param_changes: int = 0
    filter_runs: int = 0  # ticks that ended with the estimator running
    estimator_resets: int = 0  # the estimate went non-finite and was discarded


class Pipeline:
    """A fresh service input path (one per generated input)."""

    def __init__(self, cfg: Config, signing: bool, datagrams: bool = True) -> None:
        self.transport = _MemoryTransport(datagrams)
        mav = make_parser(self.transport, system_id=cfg.link.system_id, component_id=cfg.link.component_id,
                          signing_key=KEY if signing else None)
        self.link = Link(self.transport, mav, "fuzz")
        self.pipe = IngestPipeline(cfg)  # router -> grid -> engine, as the service and replay --tlog
        self.params = ParamTable(cfg)
        self.channels = len(cfg.array.accelerometers)
        self.last_t_us: int | None = None
        self.fc_reboots = 0

    def run(self, datagrams: list[bytes], tally: Tally) -> None:
        now = 0.0
        for i, data in enumerate(datagrams):
            now += 0.002
            self.transport.queue.append(data)
            tally.datagrams += 1
            msgs = self.link.recv_all(1000, frames=True)  # as the service
            tally.messages += len(msgs)
            for msg in msgs:
                try:
                    item = mm.decode_stream(msg)
                    ctl = None if item is not None else mm.decode_control(msg)
                except mm.MessageError as exc:
                    tally.malformed[exc.reason] = tally.malformed.get(exc.reason, 0) + 1
                    continue
                if item is not None:
                    self.pipe.route(item, now)
                elif isinstance(ctl, mm.ParamSet):
                    r = self.params.request(ctl, now)
                    tally.param_changes += int(r is not None and r.effect is not None)
                elif isinstance(ctl, mm.ParamRequestList):
                    self.params.admit_list(now)
            if i % _DATAGRAMS_PER_TICK == _DATAGRAMS_PER_TICK - 1:
                self._step(tally)  # the service aligns once per tick, not per datagram
        self._step(tally)
        tally.bad_packets += self.link.bad_packets

    def _step(self, tally: Tally) -> None:
        clock = self.pipe.clock
        blocks = self.pipe.advance()
        self.pipe.router.take_new_reasons()
        if clock is not None and clock.counters.fc_reboots != self.fc_reboots:
            self.fc_reboots = clock.counters.fc_reboots
            self.last_t_us = None  # the FC clock restarted: its time base may go back
        for block in blocks:
            n = block.t_us.shape[0]
            assert n > 0 and block.gyro_rad_s.shape == (n, 3) and block.accel_m_s2.shape == (n, self.channels)
            assert block.filled.shape == (n,)
            assert np.all(np.isfinite(block.gyro_rad_s)) and np.all(np.isfinite(block.accel_m_s2))
            assert np.all(np.diff(block.t_us) > 0)
            assert block.t_us[0] >= 0  # outputs are stamped with these times (uint64 on the wire)
            if self.last_t_us is not None and not block.restart:
                assert block.t_us[0] > self.last_t_us
            self.last_t_us = int(block.t_us[-1])
            tally.grid_samples += n
        engine = self.pipe.engine
        est = engine.estimate()
        if not engine.finite:
            tally.estimator_resets += 1
            engine.reset(keep_state=False)  # what the service does on FAILED
        elif engine.driver is not None:
            tally.filter_runs += 1
            assert np.all(np.isfinite(est.gyro_bias_rad_s))


def fuzz_config(cfg: Config) -> Config:
    """The config with a 20 ms alignment, so the generated streams (6-76 ms) reach the filter."""
    return replace(cfg, filter=replace(cfg.filter, align_s=0.02))


def fuzz(cfg: Config, count: int, progress: Callable[[Tally, float], None] | None = None,
         progress_every: int = 5000, derandomize: bool = False) -> tuple[Tally, float]:
    """Run `count` generated inputs; raises (after shrinking) on the first crash."""
    tally = Tally()
    t0 = time.perf_counter()

    @settings(max_examples=count, deadline=None, database=None, derandomize=derandomize,
              phases=[Phase.generate, Phase.shrink],
              suppress_health_check=list(HealthCheck))
    @given(case=case_strategy, signing=st.booleans(), datagrams=st.booleans())
    def one(case: list[tuple[bytes, bool]], signing: bool, datagrams: bool) -> None:
        Pipeline(cfg, signing, datagrams).run([data for data, _ in case], tally)
        tally.cases += 1
        if progress is not None and tally.cases % progress_every == 0:
            progress(tally, time.perf_counter() - t0)

    one()
    return tally, time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--count", type=int, default=2000, help="generated inputs to run (default 2000)")
    ap.add_argument("--config", help="service config (default: config/default.yaml)")
    args = ap.parse_args(argv)
    from companion.config import default_config_path

    cfg = fuzz_config(load_config(args.config or default_config_path()))

    def progress(t: Tally, elapsed: float) -> None:
        print(f"fuzz: {t.cases}/{args.count} inputs, {t.cases / elapsed:.0f}/s, {t.messages} messages decoded, "
              f"{t.grid_samples} grid samples", file=sys.stderr, flush=True)

    try:
        tally, elapsed = fuzz(cfg, args.count, progress)
    except Exception as exc:  # any crash: say so in one line, then hypothesis shows the input
        print(f"fuzz: CRASH {type(exc).__name__}: {exc}", file=sys.stderr)
        raise
    print(json.dumps({"inputs": tally.cases, "datagrams": tally.datagrams, "messages": tally.messages,
                      "bad_packets": tally.bad_packets, "malformed": tally.malformed,
                      "grid_samples": tally.grid_samples, "param_changes": tally.param_changes,
                      "filter_runs": tally.filter_runs, "estimator_resets": tally.estimator_resets,
                      "seconds": round(elapsed, 1), "inputs_per_s": round(tally.cases / elapsed, 1),
                      "crashes": 0}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
