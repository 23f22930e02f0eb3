"""CPU cost of the service loop per second of traffic, in process, from a recorded tlog.

The live benchmark (`companion bench`) measures `companion run` against `companion sim` in real
time; its CPU figure moves with whatever else the machine runs.  This tool plays the packets a
live run recorded (``link.tlog``) through the very same ``Service`` loop — link parsing, routing,
clock models, grid, estimator, health, publishing — with the loop's clock, sleeps and the link's
clock replaced by a simulated clock that follows the recording.  Nothing waits in real time, so
the CPU seconds spent per recorded second are the loop's own cost, repeatable to a few percent
on a busy machine, and a profile of it shows the live loop without the simulator beside it.

    python tools/loop_cost.py --tlog live.tlog [--config config/default.yaml] [--profile out.prof]

Only packets from other components are fed in (the service's own outputs in the recording are
dropped); packets the service sends go nowhere.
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
from companion.mavlink import link as link_mod
from companion.mavlink.link import Link, make_parser
from companion.mavlink.tlog import read_tlog
from companion.service import loop as loop_mod


class _SimClock:
    """Seconds of recording time; sleeping moves it on."""

    def __init__(self, start_s: float) -> None:
        self.now_s = start_s

    def monotonic(self) -> float:
        return self.now_s

    def sleep(self, dt_s: float) -> None:
        self.now_s += max(dt_s, 0.0)


class _RecordedConn:
    """A mavutil-like connection that hands out the recorded datagrams once their time has come."""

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


def load_packets(path: str, ours: tuple[int, int]) -> list[tuple[float, bytes]]:
    """(record time s, packet bytes) of every packet in the tlog not sent by `ours`."""
    out = []
    for t_us, msg in read_tlog(path):
        if (msg.get_srcSystem(), msg.get_srcComponent()) == ours:
            continue
        out.append((t_us * 1e-6, bytes(msg.get_msgbuf())))
    return out


def measure(tlog: str, config: str, profile: str | None = None) -> dict[str, Any]:
    cfg = load_config(config)
    cfg = replace(cfg, link=replace(cfg.link, tlog=None), service=replace(cfg.service, state_file=None))
    packets = load_packets(tlog, (cfg.link.system_id, cfg.link.component_id))
    if not packets:
        raise SystemExit(f"{tlog}: no input packets")
    t0_s = packets[0][0] - 0.5
    clock = _SimClock(t0_s)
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
        cpu0 = time.process_time()
        if prof is not None:
            prof.enable()
        stats = service.run(duration_s)
        if prof is not None and profile is not None:
            prof.disable()
            prof.dump_stats(profile)
        cpu_s = time.process_time() - cpu0
    finally:
        for mod, name, value in saved:
            setattr(mod, name, value)
    recorded_s = packets[-1][0] - packets[0][0]
    return {
        "tlog": tlog, "packets_in": len(packets), "recorded_s": round(recorded_s, 3),
        "cpu_s": round(cpu_s, 3), "cpu_fraction": round(cpu_s / recorded_s, 4),
        "cpu_us_per_packet": round(cpu_s / len(packets) * 1e6, 2),
        "ticks": stats["ticks"], "windows": stats["windows"], "samples_dropped": stats["samples_dropped"],
        "health": stats["health"], "packets_out": link.packets_sent,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tlog", required=True, help="a tlog recorded by `companion run` (link.tlog)")
    ap.add_argument("--config", default=str(default_config_path()))
    ap.add_argument("--profile", help="write a cProfile of the loop here")
    ap.add_argument("--repeat", type=int, default=1, help="measure this many times, report each")
    args = ap.parse_args(argv)
    if not Path(args.tlog).is_file():
        print(f"loop_cost: {args.tlog}: no such file", file=sys.stderr)
        return 2
    for _ in range(max(1, args.repeat)):
        print(json.dumps(measure(args.tlog, args.config, args.profile)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
