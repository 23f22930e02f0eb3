"""`companion replay --tlog`: run the estimator offline over a recording of a live run.

The recording (``link.tlog``, or any MAVProxy/QGroundControl .tlog) is read one record at a time
(``mavlink.tlog.read_tlog``); the input streams are rebuilt exactly as the service does it, with
the same ``companion.ingest.pipeline.IngestPipeline`` (router → grid → engine), only without the
clock: messages are taken in recorded order and the pipeline advances every ``_CHUNK_MESSAGES``
messages.  The companion's own outputs in
the recording are ignored by the source filters (they come from component 191).  Parameter
changes made during the live run are not replayed: the config (and --method) decide.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from companion.config import Config
from companion.errors import InputDataError
from companion.ingest.pipeline import IngestPipeline
from companion.mavlink import messages as mm
from companion.mavlink.tlog import read_tlog
from companion.progress import Progress
from companion.replay.live_check import GridRecord, LiveOutputs, compare
from companion.replay.output import write_estimate
from companion.replay.summary import all_windows, estimate_summary, gyro_error_summary, replay_config
from companion.timing.timesync import TimesyncRequester

# Messages routed between two pushes (about 50 ms of a 1 kHz gyro + 5 kHz array recording).
_CHUNK_MESSAGES = 100
_TLOG_RECORD_HEADER = 8  # the µs time stamp before each packet


def replay_tlog(path: str, config_path: str | None, method: str | None, output: str | None,
                progress: Progress | None, check_live: bool = False) -> dict[str, Any]:
    """Replay a .tlog through the service's input path and estimator; returns a summary.

    The summary's ``live_agreement`` compares the replayed estimate with the bias the live
    service published in the same recording (and, with `check_live`, its attitude outputs: this
    keeps the grid's gyro samples in memory, about 120 kB per second of recording).
    """
    t_start = time.perf_counter()
    cfg = replay_config(config_path, method)
    pipe = IngestPipeline(cfg, record=True)
    engine = pipe.engine
    live = LiveOutputs()
    grid = GridRecord() if check_live else None

    def push() -> None:
        blocks = pipe.advance()
        if grid is not None:
            for b in blocks:
                grid.t_us.append(b.t_us)
                grid.gyro_rad_s.append(b.gyro_rad_s)
        if not engine.finite:
            engine.reset(keep_state=False)

    damaged: list[int] = []  # byte offsets of the records skipped as damaged
    records, malformed = route_tlog(path, cfg, pipe, push, on_own=live.add, progress=progress,
                                    on_skipped=lambda offset, _reason: damaged.append(offset))
    if progress is not None:
        progress(1.0)
    c = pipe.grid.counters
    if c.grid_samples == 0:
        raise InputDataError(
            f"{path}: no aligned samples: gyro {cfg.inputs.gyro.message} from "
            f"{cfg.inputs.gyro.system_id}/{cfg.inputs.gyro.component_id} id {cfg.inputs.gyro.imu_id} "
            f"({c.gyro_samples_in} samples) and {cfg.inputs.accel.message} ({c.accel_samples_in} samples)")
    if not engine.recorded:
        raise InputDataError(f"{path}: too short: {c.grid_samples} samples do not complete the alignment "
                             f"({cfg.filter.align_s:g} s) and one filter window")
    win = all_windows([w for _, w in engine.recorded])
    t_end_us = np.concatenate([t for t, _ in engine.recorded])
    if output:
        write_estimate(output, t_end_us * 1e-6, win)
    start = engine.last_start
    drv = engine.driver
    lag_us = (drv.lag_samples if drv is not None else 0) * 1e6 / cfg.filter.sample_rate_hz
    agreement = compare(live, t_end_us, win, lag_us, grid, 1.0 / cfg.filter.sample_rate_hz)
    return {
        "input": path, "method": cfg.filter.method, "records": records, "malformed": malformed,
        "damaged_records": {"skipped": len(damaged), "first_at_byte": damaged[0] if damaged else None},
        "samples": int(c.grid_samples), "samples_dropped": int(c.accel_dropped + c.gyro_dropped),
        **estimate_summary(win), "rejected_windows": engine.counters.rejected_windows,
        "alignments": engine.counters.alignments, "start": None if start is None else start.text(),
        "latitude_deg": engine.latitude_deg,
        **gyro_error_summary(drv.estimator.gyro_errors if drv is not None else None),
        # Raised at any time (the check restarts with each filter rebuild, so count the rises).
        "calibration_suspect": engine.calibration_suspect_count > 0 if (
            drv is not None and drv.estimator.calibration_check is not None) else None,
        "first_window_t_s": float(t_end_us[0]) * 1e-6, "last_window_t_s": float(t_end_us[-1]) * 1e-6,
        "live_agreement": agreement,
        "output": output, "wall_s": time.perf_counter() - t_start,
    }


def route_tlog(path: str, cfg: Config, pipe: IngestPipeline, push: Callable[[], None], *,
               on_own: Callable[[Any], None] | None = None,
               progress: Progress | None = None,
               on_skipped: Callable[[int, str], None] | None = None) -> tuple[int, int]:
    """Route every input message of a recording into `pipe` as the live service routed it (its
    arrival stamps feed the clock maps, the service's TIMESYNC round trips are rebuilt), calling
    `push` every ``_CHUNK_MESSAGES`` records and once at the end.  The service's own outputs go to
    `on_own` instead; `on_skipped` is told of each damaged record skipped (``read_tlog``).
    Returns (records, malformed messages)."""
    try:
        size = max(1, os.path.getsize(path))
    except OSError:
        size = 1  # read_tlog reports the missing file with its own message
    ours = (cfg.link.system_id, cfg.link.component_id)
    requests = TimesyncRequester(tag=cfg.link.component_id % 1000)
    records = consumed = malformed = 0
    for t_unix_us, msg in read_tlog(path, on_skipped=on_skipped):
        records += 1
        consumed += _TLOG_RECORD_HEADER + mm.wire_length(msg)
        try:
            item = mm.decode_stream(msg)
            ctl = None if item is not None else mm.decode_control(msg)
        except mm.MessageError:
            malformed += 1
            continue
        if item is not None:
            if (getattr(item, "system_id", None), getattr(item, "component_id", None)) == ours:
                if on_own is not None:
                    on_own(item)  # the service's own output, recorded beside its inputs
            else:
                pipe.route(item, t_unix_us * 1e-6, t_unix_us)
        elif isinstance(ctl, mm.Timesync) and pipe.clock is not None:
            # The live service's TIMESYNC round trips with the FC, rebuilt from the recording.
            sender = (ctl.system_id, ctl.component_id)
            if sender == ours and ctl.is_request:
                requests.register(ctl.ts1_ns)
            elif not ctl.is_request:
                rt = requests.on_response(ctl.tc1_ns, ctl.ts1_ns, t_unix_us * 1000)
                if rt is not None:
                    pipe.on_round_trip(ctl.system_id, ctl.component_id, rt)
        if records % _CHUNK_MESSAGES == 0:
            push()
            if progress is not None:
                progress(min(consumed / size, 0.999))
    push()
    return records, malformed
