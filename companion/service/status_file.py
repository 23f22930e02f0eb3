"""The service's own health in a small file (``service.status_file``), for health checks.

The loop writes ``{"health": "running", "t_unix_s": 1765800000.1, "pid": 1}`` about once a second
(with the HEARTBEAT); ``companion health`` reads it.  A container engine's HEALTHCHECK can so
report what the service itself thinks (waiting for input, aligning, running, degraded, failed)
rather than only that a process exists: a stuck loop stops refreshing the file and goes stale.

Writing is atomic (a temporary file in the same directory, then ``os.replace``) so a reader
never sees a torn document.  It is not fsync'ed: the file says how the service is *now*, and
after a power loss its age makes it stale anyway; an fsync a second would wear flash for
nothing.  ``t_unix_s`` is the wall clock because the reader is another process (possibly in
another container sharing the volume), for which the writer's monotonic clock means nothing.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from companion.errors import InputDataError
from companion.records import record

if TYPE_CHECKING:
    from companion.service.health import Health

# ``Health`` values, spelled here so that reading the file imports nothing heavy (the health
# module pulls in the MAVLink dialect); a test keeps the two in step.
STATES = ("waiting", "aligning", "running", "degraded", "failed")
# The states in which the service is working as it should: WAITING (no input yet) is the
# autopilot's or the router's problem, not the companion's; restarting it would not help.
HEALTHY = frozenset({"waiting", "aligning", "running"})
# Written about once a second: a file older than this means the loop is stuck or gone.
DEFAULT_MAX_AGE_S = 5.0


@record
class Status:
    health: str  # a Health value (STATES)
    t_unix_s: float  # wall clock of the write
    pid: int  # the writing process


def check_writable(path: str) -> None:
    """At start-up: the status file's directory must exist and be writable (ConfigError if not)."""
    # Imported here: `companion health` reads status files and must not load numpy.
    from companion.ingest.state_file import check_writable as check_directory

    check_directory(path, "service.status_file")


def write_status(path: str | Path, status: Status) -> None:
    """Replace the file atomically; raises OSError."""
    p = Path(path)
    doc = {"health": status.health, "t_unix_s": status.t_unix_s, "pid": status.pid}
    import tempfile  # here: 10 ms of every command's start-up otherwise (the CLI imports this module)

    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.resolve().parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            json.dump(doc, f)
        os.replace(tmp, p)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def read_status(path: str | Path) -> Status:
    """The status in the file; InputDataError (saying why) when it is missing or unusable."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputDataError(f"{p}: no status file (service not started, or service.status_file not set)") from None
    except OSError as exc:
        raise InputDataError(f"{p}: cannot read status file ({exc.strerror})") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputDataError(f"{p}: status file is not valid JSON ({exc.msg})") from None
    if not isinstance(doc, dict):
        raise InputDataError(f"{p}: status file is not a JSON object")
    health = doc.get("health")
    if not isinstance(health, str) or health not in STATES:
        raise InputDataError(f"{p}: unknown health {health!r}")
    t, pid = doc.get("t_unix_s"), doc.get("pid")
    if isinstance(t, bool) or not isinstance(t, int | float):
        raise InputDataError(f"{p}: status file has no t_unix_s")
    if isinstance(pid, bool) or not isinstance(pid, int):
        raise InputDataError(f"{p}: status file has no pid")
    return Status(health, float(t), pid)


def judge(status: Status, now_unix_s: float, max_age_s: float) -> tuple[bool, str]:
    """(healthy, one line saying why) for a status read at `now_unix_s`."""
    age = now_unix_s - status.t_unix_s
    where = f"pid {status.pid}"
    if age > max_age_s:
        return False, f"stale: written {age:.1f} s ago (> {max_age_s:g} s), {status.health}, {where}"
    if age < -max_age_s:
        # A clock that jumped back, or a writer on another host: the age means nothing.
        return False, f"written {-age:.1f} s in the future: clocks disagree, {where}"
    if status.health not in HEALTHY:
        return False, f"{status.health} ({age:.1f} s ago, {where})"
    return True, f"{status.health} ({age:.1f} s ago, {where})"


class StatusWriter:
    """What the loop holds: writes the health to ``path`` (nothing when `path` is None).

    A failed write is logged once (until a write succeeds again) and never stops the service:
    the health check then goes stale, which is the right verdict for an unwritable volume.
    """

    def __init__(self, path: str | None, log: Callable[[str], None],
                 clock: Callable[[], float] = time.time) -> None:
        if path is not None:
            check_writable(path)
        self.path = path
        self._log = log
        self._clock = clock
        self._error: str | None = None
        self.writes = 0

    def write(self, health: Health) -> None:
        if self.path is None:
            return
        try:
            write_status(self.path, Status(health.value, self._clock(), os.getpid()))
            self._error = None
            self.writes += 1
        except OSError as exc:
            text = f"cannot write status to {self.path} ({exc.strerror or exc})"
            if text != self._error:
                self._error = text
                self._log(f"warning: {text}")
