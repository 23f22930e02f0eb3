"""CPU cost of the service loop per second of traffic, in process, from a recorded tlog.

The live benchmark (`companion bench`) measures `companion run` against `companion sim` in real
time; its CPU figure moves with whatever else the machine runs.  This tool plays the packets a
live run recorded (``link.tlog``) through the very same ``Service`` loop — link parsing, routing,
clock models, grid, estimator, health, publishing — with the loop's clock, sleeps and the link's
clock replaced by a simulated clock that follows the recording.  Nothing waits in real time, so
the CPU seconds spent per recorded second are the loop's own cost, repeatable to a few percent
on a busy machine, and a profile of it shows the live loop without the simulator beside it.

    python -m companion.loop_cost --tlog live.tlog [--config config/default.yaml] [--profile out.prof]
        [--real-sleep] [--seconds S]

Only packets from other components are fed in (the service's own outputs in the recording are
dropped); packets the service sends go nowhere.

With ``real_sleep`` (``--real-sleep``) the loop also really sleeps whenever it sleeps on the
simulated clock, so it runs in the recording's real time, idle between ticks as the live service
is, but with nothing else running: the same work (the same ticks, windows and outputs), and the
CPU it costs when each tick starts after a sleep.  On a virtual machine that costs more than the
same work back to back (caches, TLB and branch predictors are others' while a vCPU sleeps); the
live benchmark reports both.
"""

from __future__ import annotations

import argparse
import cProfile
import json
import sys
import time
import types
from collections import deque
from dataclasses import replace
from pathlib import Path
from typing import Any

from companion.config import default_config_path, load_config
from companion.errors import CompanionError, InputDataError
from companion.mavlink import link as link_mod
from companion.mavlink.link import Link, make_parser
from companion.mavlink.tlog import read_tlog
from companion.service import loop as loop_mod

_MIN_SLEEP_S = 1e-6


class _SimClock:
    """Seconds of recording time; sleeping moves it on.  The CPU is counted from the moment it
    first passes `count_from_s`; from there on, with `real_sleep`, it also sleeps for real."""

    def __init__(self, start_s: float, real_sleep: bool, count_from_s: float) -> None:
        self.now_s = start_s
        self.real_sleep = real_sleep
        self.count_from_s = count_from_s
        self.counted_from_cpu_s: float | None = None  # the process CPU time at count_from_s

    def monotonic(self) -> float:
        return self.now_s

    def sleep(self, dt_s: float) -> None:
        counting = self.counted_from_cpu_s is not None
        if self.real_sleep and dt_s > 0.0 and counting:
            time.sleep(dt_s)  # only where the CPU is counted: the start-up is played at full speed
        # At least the µs a real sleep takes: a clock of UNIX seconds absorbs a sub-ulp step, and
        # the loop's "sleep the rest until the early drain" can be one (it would never get there).
        self.now_s += max(dt_s, _MIN_SLEEP_S)
        if not counting and self.now_s >= self.count_from_s:
            self.counted_from_cpu_s = time.process_time()


class _RecordedConn:
    """A mavutil-like connection that hands out the recorded datagrams once their time has come."""

    datagrams = True  # one packet per recv, as a UDP link (the link then decodes the hot frames itself)

    def __init__(self, packets: deque[tuple[float, bytes]], clock: _SimClock) -> None:
        self._packets = packets
        self._clock = clock
        self.sent_bytes = 0

    def recv(self, n: int = 0) -> bytes:
        if self._packets and self._packets[0][0] <= self._clock.now_s:
            return self._packets.popleft()[1]
        return b""

    def write(self, buf: bytes) -> None:
        self.sent_bytes += len(buf)

    def close(self) -> None:
        pass


def load_packets(path: str, ours: tuple[int, int], seconds: float | None = None
                 ) -> list[tuple[float, bytes]]:
    """(record time s, packet bytes) of every packet in the tlog not sent by `ours` (of its first
    `seconds` only, if given)."""
    out: list[tuple[float, bytes]] = []
    for t_us, msg in read_tlog(path):
        if (msg.get_srcSystem(), msg.get_srcComponent()) == ours:
            continue
        t_s = t_us * 1e-6
        if seconds is not None and out and t_s - out[0][0] > seconds:
            break
        out.append((t_s, bytes(msg.get_msgbuf())))
    return out


def measure(tlog: str, config: str, profile: str | None = None, *, real_sleep: bool = False,
            seconds: float | None = None, skip_s: float = 0.0) -> dict[str, Any]:
    """The loop's CPU over the recording (its first `seconds`), as a JSON-ready dict.  With
    `skip_s` the CPU is counted from that many seconds of the recording on (the alignment and
    start-up are still played: the loop needs them), so the figure is the steady state's."""
    cfg = load_config(config)
    cfg = replace(cfg, link=replace(cfg.link, tlog=None), service=replace(cfg.service, state_file=None))
    packets = load_packets(tlog, (cfg.link.system_id, cfg.link.component_id),
                           None if seconds is None else seconds + skip_s)
    if not packets:
        raise InputDataError(f"{tlog}: no input packets")
    counted_from_s = packets[0][0] + max(skip_s, 0.0)
    recorded_s = packets[-1][0] - counted_from_s
    if recorded_s <= 0.0:
        raise InputDataError(f"{tlog}: {packets[-1][0] - packets[0][0]:.1f} s of input, nothing after the "
                             f"first {skip_s:g} s")
    # Half a second before the first packet: the loop sleeps into the recording, so the clock
    # passes counted_from_s on a sleep however small skip_s is.
    t0_s = packets[0][0] - 0.5
    clock = _SimClock(t0_s, real_sleep, counted_from_s)
    conn = _RecordedConn(deque(packets), clock)
    mav = make_parser(conn, system_id=cfg.link.system_id, component_id=cfg.link.component_id)
    link = Link(conn, mav, "recorded")
    # The loop's clock, its sleeps and the link's arrival clock all follow the recording.
    fake_time = types.SimpleNamespace(**{k: getattr(time, k) for k in dir(time) if not k.startswith("_")})
    fake_time.monotonic = clock.monotonic
    fake_time.sleep = clock.sleep
    def sim_link_time_us() -> int:
        return round(clock.now_s * 1e6)

    patches = [(loop_mod, "time", fake_time), (loop_mod, "link_time_us", sim_link_time_us),
               (link_mod, "link_time_us", sim_link_time_us)]
    saved = [(mod, name, getattr(mod, name)) for mod, name, _ in patches]
    for mod, name, value in patches:
        setattr(mod, name, value)
    try:
        service = loop_mod.Service(cfg, link, clock=clock.monotonic, log=lambda text: None)
        duration_s = packets[-1][0] - t0_s + 0.2
        prof = cProfile.Profile() if profile else None
        if prof is not None:
            prof.enable()
        stats = service.run(duration_s)
        if prof is not None and profile is not None:
            prof.disable()
            prof.dump_stats(profile)
        assert clock.counted_from_cpu_s is not None  # passed: the run ends after the last packet
        cpu_s = time.process_time() - clock.counted_from_cpu_s
    finally:
        for mod, name, value in saved:
            setattr(mod, name, value)
    return {
        "tlog": tlog, "real_sleep": real_sleep, "skipped_s": skip_s, "packets_in": len(packets),
        "recorded_s": round(recorded_s, 3),
        "cpu_s": round(cpu_s, 3), "cpu_fraction": round(cpu_s / recorded_s, 4),
        "cpu_us_per_packet": round(cpu_s / max(1, sum(1 for t, _ in packets if t >= counted_from_s)) * 1e6, 2),
        "ticks": stats["ticks"], "windows": stats["windows"], "samples_dropped": stats["samples_dropped"],
        "health": stats["health"], "packets_out": link.packets_sent,
        # The service's own split of its CPU (the whole run: --skip is not taken out of it).
        "cpu_s_by_stage": stats["cpu_s_by_stage"],
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tlog", required=True, help="a tlog recorded by `companion run` (link.tlog)")
    ap.add_argument("--config", default=str(default_config_path()))
    ap.add_argument("--profile", help="write a cProfile of the loop here")
    ap.add_argument("--repeat", type=int, default=1, help="measure this many times, report each")
    ap.add_argument("--real-sleep", action="store_true",
                    help="also sleep for real between ticks (the recording's real time, idle like the live loop)")
    ap.add_argument("--seconds", type=float, help="only this many seconds of the recording (after --skip)")
    ap.add_argument("--skip", type=float, default=0.0,
                    help="count the CPU from this many seconds into the recording on (start-up played, not counted)")
    args = ap.parse_args(argv)
    if not Path(args.tlog).is_file():
        print(f"loop_cost: {args.tlog}: no such file", file=sys.stderr)
        return 2
    try:
        for _ in range(max(1, args.repeat)):
            print(json.dumps(measure(args.tlog, args.config, args.profile, real_sleep=args.real_sleep,
                                     seconds=args.seconds, skip_s=args.skip)))
    except CompanionError as exc:
        print(f"loop_cost: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
