"""What a sleep costs the work after it on this machine: the CPU of the same work back to back
against after a sleep as long as the live loop's between ticks, for work that stays in the caches
and for work that walks memory.

The live service sleeps ~19 ms between its 50 Hz ticks.  On a machine where the caches and the
TLB are lost while the CPU idles (a virtual machine whose host runs other guests meanwhile, with
two-level page tables to walk on every TLB miss), the tick after the sleep runs slower than the
same tick back to back, by how much memory it touches rather than how many instructions it runs.
This measures that with two workloads of the same kind as the loop's (Python bytecode):

* ``compute``: arithmetic on a few locals (cache resident);
* ``memory``: reads of random elements of a 4-million-entry list (32 MiB of pointers and the
  integers they point to: a working set far larger than the caches, as the service's objects are
  spread over its heap);

each timed by its thread's CPU clock, ``calls`` times back to back and ``calls`` times after a
sleep of ``sleep_s``; the medians and their ratio are reported.  With ``huge_pages`` (Linux) the
memory workload's pages are first collapsed into 2 MiB pages (madvise MADV_COLLAPSE), which takes
the TLB's part out of it.  ``python -m companion.wake_cost --json`` (tools/write_benchmarks.py
puts the figures in BENCHMARKS.md).
"""

from __future__ import annotations

import argparse
import ctypes
import json
import random
import sys
import time
from collections.abc import Callable
from typing import Any

from companion.timing.median import median

_MADV_HUGEPAGE = 14
_MADV_COLLAPSE = 25  # Linux ≥ 6.1
_HUGE_PAGE = 2 << 20
_TABLE = 4_000_000  # entries of the memory workload's list


def _timed(work: Callable[[], object], calls: int, sleep_s: float) -> float:
    """Median thread CPU (s) of `work`, each call after a sleep of `sleep_s` (0: back to back)."""
    out: list[float] = []
    for _ in range(calls):
        if sleep_s > 0:
            time.sleep(sleep_s)
        c0 = time.thread_time()
        work()
        out.append(time.thread_time() - c0)
    return median(out)


def collapse_to_huge_pages() -> int:
    """Collapse the process's anonymous writable memory into 2 MiB pages where the kernel lets it
    (Linux: madvise MADV_HUGEPAGE, then MADV_COLLAPSE); returns the bytes collapsed (0 elsewhere)."""
    if not sys.platform.startswith("linux"):
        return 0
    libc = ctypes.CDLL(None, use_errno=True)
    libc.madvise.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
    done = 0
    with open("/proc/self/maps", encoding="ascii") as maps:
        for line in maps:
            parts = line.split()
            lo, hi = (int(x, 16) for x in parts[0].split("-"))
            path = parts[5] if len(parts) > 5 else ""
            if "w" not in parts[1] or (path and path != "[heap]"):
                continue
            a, b = -(-lo // _HUGE_PAGE) * _HUGE_PAGE, hi // _HUGE_PAGE * _HUGE_PAGE
            if b > a and libc.madvise(a, b - a, _MADV_HUGEPAGE) == 0 and libc.madvise(a, b - a, _MADV_COLLAPSE) == 0:
                done += b - a
    return done


def measure(*, sleep_s: float = 0.019, calls: int = 200, huge_pages: bool = True,
            rng: random.Random | None = None) -> dict[str, Any]:
    """The two workloads back to back and after `sleep_s` (see the module docstring)."""
    rng = rng or random.Random(1)
    table = list(range(_TABLE))
    picks = [rng.randrange(_TABLE) for _ in range(5_000)]

    def compute() -> int:
        s = 0
        for i in range(20_000):
            s += i * i
        return s

    def memory() -> int:
        s = 0
        for i in picks:
            s += table[i]
        return s

    out: dict[str, Any] = {"sleep_s": sleep_s, "calls": calls}
    runs: list[tuple[str, Callable[[], object]]] = [("compute", compute), ("memory", memory)]
    for name, work in runs:
        back, slept = _timed(work, calls, 0.0), _timed(work, calls, sleep_s)
        out[name] = {"back_to_back_us": round(back * 1e6, 1), "after_sleep_us": round(slept * 1e6, 1),
                     "ratio": round(slept / back, 2)}
    if huge_pages:
        collapsed = collapse_to_huge_pages()
        out["huge_pages_mib"] = collapsed >> 20
        if collapsed:
            back, slept = _timed(memory, calls, 0.0), _timed(memory, calls, sleep_s)
            out["memory_huge_pages"] = {"back_to_back_us": round(back * 1e6, 1),
                                        "after_sleep_us": round(slept * 1e6, 1), "ratio": round(slept / back, 2)}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sleep", type=float, default=0.019, help="s of sleep before each timed call")
    ap.add_argument("--calls", type=int, default=200, help="timed calls per workload and mode")
    ap.add_argument("--no-huge-pages", action="store_true", help="skip the huge-page run")
    ap.add_argument("--json", action="store_true", help="one JSON object (else a line per workload)")
    args = ap.parse_args(argv)
    if args.calls < 1 or args.sleep < 0:
        ap.error("--calls must be >= 1 and --sleep >= 0")
    r = measure(sleep_s=args.sleep, calls=args.calls, huge_pages=not args.no_huge_pages)
    if args.json:
        print(json.dumps(r))
        return 0
    for name in ("compute", "memory", "memory_huge_pages"):
        if name in r:
            f = r[name]
            print(f"{name:18s} back to back {f['back_to_back_us']:8.1f} us   after a {1e3 * args.sleep:g} ms sleep "
                  f"{f['after_sleep_us']:8.1f} us   x{f['ratio']:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
