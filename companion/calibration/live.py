"""`companion calibrate --link URL`: collect a pose recording live, guided by STATUSTEXT.

The companion listens on the link as the service does (``companion.mavlink.link``, its
decoding in ``companion.mavlink.messages``, the same ingest path and clock maps, TIMESYNC asked
of the flight controller) and keeps the grid samples (``recording.GridRecording``).  Twice a
second it looks for the still stretches of what it has (``tool.find_segments``, the fit's own
stillness test) and says on the link, by STATUSTEXT, what to do next:

    calibration: place level
    calibration: pose 3/6 held 2.0 s
    calibration: turn, then place on the left side
    calibration done: residual 2.1e-03 m/s2

A pose counts once it has been still for ``hold_s`` and its gravity direction is more than
``DISTINCT_POSE_DEG`` from every pose held before.  With ``MIN_POSES`` of them and every
direction covered (the fit's coverage test) it fits the whole recording, turns included,
exactly as ``--input`` does, and writes the calibrated config.  While calibrating it sends
HEARTBEAT (MAV_STATE_CALIBRATING) and answers parameter reads from its config, as the service
would; parameter writes are ignored.  Every message is also printed to stderr.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from functools import partial
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.calibration.recording import GridRecording
from companion.calibration.tool import calibrate_recording, find_segments, weakest_direction
from companion.config import Config, load_config, signing_key
from companion.errors import CompanionError, InputDataError, LinkError
from companion.estimator import calibration as cal
from companion.ingest.pipeline import IngestPipeline
from companion.mavlink import messages as mm
from companion.mavlink.dialect import companion as dialect
from companion.mavlink.link import Link, link_time_us, open_link
from companion.service.health import Health
from companion.service.param_protocol import Address, ParamProtocol
from companion.service.params import ParamTable
from companion.service.publisher import Publisher
from companion.timing import timesync

Array = NDArray[np.float64]

DEFAULT_HOLD_S = 2.0
DEFAULT_TIMEOUT_S = 600.0
DISTINCT_POSE_DEG = 45.0
_ADVANCE_S = 0.05  # the grid is advanced this often
_CHECK_S = 0.5  # the poses are looked for this often
_CHECK_BUDGET = 5.0  # and at most every this many times what the last look took
_HEARTBEAT_S = 1.0
_MAX_MESSAGES = 10_000
# Where to put the vehicle next: the six faces, by the specific force they give (body FRD, at rest
# f = −g: level reads −g on z).
FACES: tuple[tuple[str, tuple[float, float, float]], ...] = (
    ("level", (0.0, 0.0, -1.0)), ("upside down", (0.0, 0.0, 1.0)),
    ("on the left side", (0.0, 1.0, 0.0)), ("on the right side", (0.0, -1.0, 0.0)),
    ("nose up", (1.0, 0.0, 0.0)), ("nose down", (-1.0, 0.0, 0.0)),
)


def _log(text: str) -> None:
    print(f"companion: {text}", file=sys.stderr, flush=True)


class PoseGuide:
    """Which poses are held, and what to say about it (pure: segments in, texts out)."""

    def __init__(self, hold_s: float, needed: int = cal.MIN_POSES) -> None:
        self.hold_s = hold_s
        self.needed = needed
        self.poses: list[Array] = []  # unit specific force of each distinct pose held
        self.started = False

    def _distinct(self, u: Array) -> bool:
        return all(float(np.dot(u, p)) < math.cos(math.radians(DISTINCT_POSE_DEG)) for p in self.poses)

    def next_face(self, weak_b: Array | None = None) -> str:
        """A face far from every pose held (the one along `weak_b`, when the poses miss it)."""
        faces = [(name, np.array(v)) for name, v in FACES]
        if weak_b is not None:
            faces.sort(key=lambda nv: -abs(float(np.dot(nv[1], weak_b))))
        for name, v in faces:
            if self._distinct(v):
                return f"place {name}"
        return "place it tilted on an edge or a corner"

    def update(self, segments: list[cal.Segment], fs: float) -> list[str]:
        """Texts for the still stretches found so far (each pose is said once)."""
        out: list[str] = []
        if not self.started:
            self.started = True
            out.append(f"calibration: {self.next_face()}")
        for s in segments:
            held_s = (s.stop - s.start) / fs
            if held_s < self.hold_s:
                continue
            u = s.f_b_m_s2 / np.linalg.norm(s.f_b_m_s2)
            if not self._distinct(u):
                continue
            self.poses.append(u)
            out.append(f"calibration: pose {len(self.poses)}/{self.needed} held {held_s:.1f} s")
            if len(self.poses) < self.needed:
                out.append(f"calibration: turn, then {self.next_face()}")
        return out

    @property
    def enough(self) -> bool:
        return len(self.poses) >= self.needed


class LiveCalibration:
    """The link side: receive, map the clocks, keep the grid, guide, until enough poses."""

    def __init__(self, cfg: Config, link: Link, *, hold_s: float, log: Callable[[str], None] = _log,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if cfg.inputs.accel.message != "ACCEL_ARRAY":
            raise InputDataError(f"{link.url}: the calibration reads the array from ACCEL_ARRAY; the config takes "
                                 f"it from {cfg.inputs.accel.message}")
        self.cfg = cfg
        self.link = link
        self.log = log
        self.clock = clock
        now = clock()
        self.pipe = IngestPipeline(cfg)
        self.recording = GridRecording(cfg)
        self.guide = PoseGuide(hold_s)
        self.publisher = Publisher(link, cfg.outputs, now)
        self.params = ParamProtocol(ParamTable(cfg), self.publisher,
                                    Address(cfg.link.system_id, cfg.link.component_id))
        self.requester = timesync.TimesyncRequester(tag=cfg.link.component_id % 1000)
        self.texts: list[str] = []  # every text said, in order
        self._link_failed = False  # a send or receive failed (said once)
        self.messages_in = 0
        self._restarts_seen = 0

    def say(self, text: str, severity: int = dialect.MAV_SEVERITY_INFO) -> None:
        self.texts.append(text)
        self.log(text)
        try:
            self.publisher.statustext(severity, text[:50])
        except (OSError, LinkError) as exc:
            self.log(f"warning: STATUSTEXT not sent ({exc})")

    def _send(self, send: Callable[[], None]) -> None:
        """A send that a vanished peer must not turn into a crash (a UDP peer gone answers with
        ICMP "port unreachable", which the next send or receive reports): said once, then quiet;
        the timeout ends the calibration if the peer does not come back."""
        try:
            send()
        except (OSError, LinkError) as exc:
            self._link_trouble(exc)

    def _link_trouble(self, exc: Exception) -> None:
        if not self._link_failed:
            self._link_failed = True
            self.log(f"warning: link trouble, going on until the timeout ({exc})")

    def _drain(self, now: float) -> None:
        try:
            msgs = self.link.recv_all(_MAX_MESSAGES, frames=True)
        except (OSError, LinkError) as exc:
            self._link_trouble(exc)
            return
        self.messages_in += len(msgs)
        now_us = round(now * 1e6)
        reads: list[Any] = []
        for msg in msgs:
            try:
                item = mm.decode_stream(msg)
                if item is not None:
                    self.pipe.route(item, now, mm.arrival_us(msg, now_us))
                    continue
                ctl = mm.decode_control(msg)
            except mm.MessageError:
                continue
            if isinstance(ctl, mm.ParamRequestList | mm.ParamRequestRead):
                reads.append(ctl)  # a write (PARAM_SET) is not for a calibration
            elif isinstance(ctl, mm.Timesync):
                self._timesync(ctl, mm.arrival_us(msg, now_us) * 1000)
        if reads:
            self.params.answer(reads, lambda effect: None, now)

    def _timesync(self, ts: mm.Timesync, arrival_ns: int) -> None:
        """As the service: answer requests, take the answers to ours into the clock maps."""
        if (ts.system_id, ts.component_id) == (self.cfg.link.system_id, self.cfg.link.component_id):
            return
        reply = timesync.answer(ts.tc1_ns, ts.ts1_ns, link_time_us() * 1000)
        if reply is not None:
            self.publisher.timesync(*reply)
            return
        rt = self.requester.on_response(ts.tc1_ns, ts.ts1_ns, arrival_ns)
        if rt is not None:
            self.pipe.on_round_trip(ts.system_id, ts.component_id, rt)

    def _advance(self) -> None:
        blocks, inputs = self.pipe.take()
        self.recording.add(blocks, *inputs.fc_accel())
        if self.recording.restarts > self._restarts_seen:
            self._restarts_seen = self.recording.restarts
            self.guide = PoseGuide(self.guide.hold_s, self.guide.needed)
            self.say("calibration: input time jumped, starting again", dialect.MAV_SEVERITY_WARNING)

    def _check(self) -> bool:
        """Look for the poses; True when there are enough and they cover every direction."""
        if self.recording.samples < 2 or not self.recording.fc_samples:
            return False
        data = self.recording.arrays(self.link.url)
        fs, segments = find_segments(data, self.cfg)
        for text in self.guide.update(segments, fs):
            self.say(text)
        if not self.guide.enough:
            return False
        f = np.array([s.f_b_m_s2 for s in segments])
        missing = weakest_direction(f)
        if missing is None:
            return True
        cover = cal.coverage(f)
        text = f"calibration: turn, then {self.guide.next_face(cover.weakest_direction_b)}"
        if not self.texts or self.texts[-1] != text:
            self.say(text)
        return False

    def collect(self, timeout_s: float) -> dict[str, Array]:
        """Receive until enough poses are held (the recording's arrays), or raise at the timeout."""
        start = self.clock()
        deadline = start + timeout_s
        next_advance = next_check = next_heartbeat = start
        while True:
            now = self.clock()
            if now >= deadline:
                raise self._timeout_error(timeout_s)
            if now >= next_heartbeat:
                next_heartbeat = now + _HEARTBEAT_S
                self._send(lambda: self.publisher.heartbeat(Health.ALIGNING))  # MAV_STATE_CALIBRATING
            if self.pipe.clock is not None:
                now_ns = link_time_us() * 1000
                if self.requester.due(now_ns):
                    self._send(partial(self.publisher.timesync, *self.requester.request(now_ns)))
            if now >= next_advance:
                next_advance = now + _ADVANCE_S
                self._advance()
            if now >= next_check:
                if self._check():
                    return self.recording.arrays(self.link.url)
                # The check reads the whole recording: on a long one, at most a fifth of the time.
                next_check = now + max(_CHECK_S, _CHECK_BUDGET * (self.clock() - now))
            wait = min(next_advance, next_check, next_heartbeat, deadline) - self.clock()
            if self.link.wait_readable(max(0.0, min(wait, _ADVANCE_S))):
                self._drain(self.clock())

    def _timeout_error(self, timeout_s: float) -> Exception:
        router = self.pipe.router.counters
        gyro = self.cfg.inputs.gyro
        if router.gyro_messages == 0 and router.accel_messages == 0:
            return LinkError(f"{self.link.url}: no {gyro.message} and no ACCEL_ARRAY within {timeout_s:g} s "
                             f"({self.messages_in} messages heard)")
        if router.gyro_messages == 0:
            return InputDataError(f"{self.link.url}: no {gyro.message} from {gyro.system_id}/{gyro.component_id} "
                                  f"id {gyro.imu_id} within {timeout_s:g} s: the calibration needs the flight "
                                  f"controller's gyro and accelerometer")
        if router.accel_messages == 0:
            reasons = f" ({'; '.join(router.rejected_reasons)})" if router.rejected_reasons else ""
            return InputDataError(f"{self.link.url}: no ACCEL_ARRAY from system {self.cfg.inputs.accel.system_id} "
                                  f"within {timeout_s:g} s{reasons}")
        if self.recording.fc_samples == 0:
            return InputDataError(f"{self.link.url}: {gyro.message} without its acceleration fields within "
                                  f"{timeout_s:g} s: the calibration needs the flight controller's accelerometer")
        return InputDataError(
            f"{self.link.url}: calibration timed out after {timeout_s:g} s with {len(self.guide.poses)} of "
            f"{self.guide.needed} distinct poses held {self.guide.hold_s:g} s (next: {self.guide.next_face()})")


def calibrate_live(url: str, config_path: str, output_path: str | None, *, timeout_s: float = DEFAULT_TIMEOUT_S,
                   hold_s: float = DEFAULT_HOLD_S, log: Callable[[str], None] = _log) -> dict[str, Any]:
    """`companion calibrate --link`: collect the poses on `url`, fit, write; the report."""
    if not timeout_s > 0:
        raise CompanionError(f"--timeout-s: must be > 0, got {timeout_s:g}")
    if not hold_s >= cal.MIN_STILL_S:
        raise CompanionError(f"--hold-s: must be at least {cal.MIN_STILL_S:g} s (the fit's shortest pose), "
                             f"got {hold_s:g}")
    cfg = load_config(config_path)
    link = open_link(url, baud=cfg.link.baud, system_id=cfg.link.system_id, component_id=cfg.link.component_id,
                     signing_key=signing_key(cfg.link), tlog_path=cfg.link.tlog,
                     signing_timestamp_file=cfg.link.signing_timestamp_file,
                     on_notice=lambda text: log(f"warning: {text}"))
    try:
        session = LiveCalibration(cfg, link, hold_s=hold_s, log=log)
        log(f"calibrating on {url}: set the vehicle still in {cal.MIN_POSES} orientations, {hold_s:g} s each")
        t0 = time.monotonic()
        try:
            data = session.collect(timeout_s)
            report = calibrate_recording(data, url, cfg, config_path, output_path)
        except InputDataError as exc:
            session.say(f"calibration failed: {str(exc).removeprefix(url + ': ')}", dialect.MAV_SEVERITY_ERROR)
            raise
        worst = max(c["residual_rms_m_s2"] for c in report["channels"])
        session.say(f"calibration done: residual {worst:.1e} m/s2")
        report["recording"] = {"source": "link", "url": url, "wall_s": round(time.monotonic() - t0, 3),
                               "messages": session.messages_in, **session.recording.summary(),
                               "statustext": session.texts}
        return report
    finally:
        link.close()
