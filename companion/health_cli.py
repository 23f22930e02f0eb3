"""`companion health --status-file PATH [--max-age S]`: is the running service healthy?

For a container HEALTHCHECK (or a systemd watchdog script): reads the file the service writes
about once a second (``service.status_file``) and exits 0 when it is fresh and the health is
waiting, aligning or running, 1 otherwise, printing one line saying why either way.  It never
exits 2: a container engine reserves that status, so a missing or unreadable file is unhealthy (1).
"""

from __future__ import annotations

import argparse
import sys
import time

from companion.errors import InputDataError
from companion.service.status_file import DEFAULT_MAX_AGE_S, judge, read_status

HEALTHY, UNHEALTHY = 0, 1


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> argparse.ArgumentParser:
    h = sub.add_parser("health", help="exit 0 when the running service reports itself healthy (HEALTHCHECK)")
    h.add_argument("--status-file", required=True, help="the service's service.status_file")
    h.add_argument("--max-age", type=_positive, default=DEFAULT_MAX_AGE_S,
                   help=f"a status older than this many seconds is stale (default {DEFAULT_MAX_AGE_S:g})")
    return h


def main(args: argparse.Namespace) -> int:
    try:
        status = read_status(args.status_file)
    except InputDataError as exc:
        print(f"unhealthy: {exc}")
        return UNHEALTHY
    ok, why = judge(status, time.time(), args.max_age)
    print(f"{'healthy' if ok else 'unhealthy'}: {why}")
    sys.stdout.flush()
    return HEALTHY if ok else UNHEALTHY
