"""`companion run`: load the config, open the link, run the loop until SIGTERM/SIGINT/SIGHUP.

SIGTERM, SIGINT and SIGHUP stop the loop within one tick; the estimate is saved, the final
statistics are printed to stderr as one JSON line (and written to ``stats_path``), and the exit
status is 0.  SIGHUP (the terminal or ssh session the service was started from going away, or a
supervisor's "reload") is a stop, not a reload: a supervisor restarts the service with the config
re-read, and the saved estimate is resumed.
"""

from __future__ import annotations

import json
import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from types import FrameType

import numpy as np

from companion.config import Config, load_config, signing_key
from companion.errors import CompanionError, InputDataError
from companion.ingest.state_file import SavedState, check_writable, load_state
from companion.mavlink.link import open_link
from companion.service.loop import Service

# Signals that stop the service cleanly (estimate saved, statistics printed, exit status 0).
STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)


def log(text: str) -> None:
    print(f"companion: {text}", file=sys.stderr, flush=True)


@contextmanager
def stop_on_signals(service: Service) -> Iterator[None]:
    """SIGTERM/SIGINT/SIGHUP ask the loop to stop (only the main thread may install handlers).

    Without a handler SIGHUP would end the process on the spot, the estimate unsaved."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: FrameType | None) -> None:
        service.request_stop()

    previous = {sig: signal.signal(sig, handler) for sig in STOP_SIGNALS}
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def saved_estimate(cfg: Config) -> SavedState | None:
    """The estimate saved by an earlier run, when there is a usable one."""
    path = cfg.service.state_file
    if path is None:
        return None
    check_writable(path)
    try:
        saved = load_state(path, cfg=cfg, max_age_s=cfg.service.state_max_age_s)  # layout, age checked
    except InputDataError as exc:
        log(f"warning: {exc}; starting without it")  # a bad file must not ground the vehicle
        return None
    if saved is not None and not np.all(np.isfinite(saved.gyro_bias_rad_s)):
        return None
    return saved


def run_service(config_path: str, *, link_url: str | None = None, duration_s: float | None = None,
                stats_path: str | None = None) -> int:
    """`companion run`: load the config, open the link, loop until SIGTERM/SIGINT/SIGHUP or the duration."""
    cfg = load_config(config_path)
    if duration_s is not None and not duration_s > 0:
        raise CompanionError(f"--duration: must be > 0, got {duration_s:g}")
    resume = saved_estimate(cfg)
    url = link_url or cfg.link.url
    key = signing_key(cfg.link)  # hex, key file or passphrase (companion.mavlink.signing)
    link = open_link(url, baud=cfg.link.baud, system_id=cfg.link.system_id, component_id=cfg.link.component_id,
                     signing_key=key, tlog_path=cfg.link.tlog, signing_timestamp_file=cfg.link.signing_timestamp_file,
                     on_notice=lambda text: log(f"warning: {text}"))  # e.g. disk full: recording stopped
    try:
        service = Service(cfg, link, resume=resume, log=log)
        with stop_on_signals(service):
            log(f"running on {url} as {cfg.link.system_id}/{cfg.link.component_id}"
                + (f", resumed bias {np.round(resume.gyro_bias_rad_s, 6).tolist()} rad/s" if resume else "")
                + f", started in {service.startup_s:.3f} s")
            stats = service.run(duration_s)
    finally:
        link.close()
    line = json.dumps(stats)
    print(line, file=sys.stderr, flush=True)
    if stats_path is not None:
        try:
            Path(stats_path).write_text(line + "\n", encoding="utf-8")
        except OSError as exc:
            raise CompanionError(f"{stats_path}: cannot write stats ({exc.strerror})") from None
    return 0
