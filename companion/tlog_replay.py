"""`companion replay --tlog`: run the estimator offline over a recording of a live run.

The recording (``link.tlog``, or any MAVProxy/QGroundControl .tlog) is read one record at a time
(``mavlink.tlog.read_tlog``); the input streams are rebuilt exactly as the service does it, with
the same ``InputRouter`` (configured sources), ``StreamAligner`` (the grid) and ``Engine``
(alignment, filter), only without the clock: messages are taken in recorded order and the
aligned samples are pushed every ``_CHUNK_MESSAGES`` messages.  The companion's own outputs in
the recording are ignored by the source filters (they come from component 191).  Parameter
changes made during the live run are not replayed: the config (and --method) decide.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from companion.config import Config, default_config_path, load_config
from companion.errors import InputDataError
from companion.estimate_io import write_estimate
from companion.mavlink import messages as mm
from companion.mavlink.tlog import read_tlog
from companion.pipeline import concat_windows
from companion.service.aligner import aligner_for
from companion.service.engine import Engine
from companion.service.inputs import InputRouter

Progress = Callable[[float], None]
# Messages routed between two pushes (about 50 ms of a 1 kHz gyro + 5 kHz array recording).
_CHUNK_MESSAGES = 100
_TLOG_RECORD_HEADER = 8  # the µs time stamp before each packet


def _load(config_path: str | None, method: str | None) -> Config:
    cfg = load_config(config_path or default_config_path())
    return cfg.with_method(method) if method else cfg


def replay_tlog(path: str, config_path: str | None, method: str | None, output: str | None,
                progress: Progress | None) -> dict[str, Any]:
    """Replay a .tlog through the service's input path and estimator; returns a summary."""
    t_start = time.perf_counter()
    cfg = _load(config_path, method)
    try:
        size = max(1, os.path.getsize(path))
    except OSError:
        size = 1  # read_tlog reports the missing file with its own message
    router = InputRouter(cfg)
    aligner = aligner_for(cfg)
    engine = Engine(cfg, record=True)
    records = 0
    consumed = 0
    malformed = 0

    def push() -> None:
        inp = router.collect()
        aligner.add_gyro(inp.gyro_t_us, inp.gyro_rad_s)
        aligner.add_accel(inp.accel_t_us, inp.accel_m_s2)
        engine.feed(aligner.take(), *inp.fc_accel(), inp.attitudes)  # fc_accel(): measured rows only
        if not engine.finite:
            engine.reset(keep_state=False)

    for t_unix_us, msg in read_tlog(path):
        records += 1
        consumed += _TLOG_RECORD_HEADER + mm.wire_length(msg)
        try:
            item = mm.decode_stream(msg)
        except mm.MessageError:
            malformed += 1
            continue
        if item is not None:
            router.route(item, t_unix_us * 1e-6)
        if records % _CHUNK_MESSAGES == 0:
            push()
            if progress is not None:
                progress(min(consumed / size, 0.999))
    push()
    if progress is not None:
        progress(1.0)
    c = aligner.counters
    if c.grid_samples == 0:
        raise InputDataError(
            f"{path}: no aligned samples: gyro {cfg.inputs.gyro.message} from "
            f"{cfg.inputs.gyro.system_id}/{cfg.inputs.gyro.component_id} id {cfg.inputs.gyro.imu_id} "
            f"({c.gyro_samples_in} samples) and {cfg.inputs.accel.message} ({c.accel_samples_in} samples)")
    if not engine.recorded:
        raise InputDataError(f"{path}: too short: {c.grid_samples} samples do not complete the alignment "
                             f"({cfg.filter.align_s:g} s) and one filter window")
    win = concat_windows([w for _, w in engine.recorded])
    t_end_us = np.concatenate([t for t, _ in engine.recorded])
    if output:
        write_estimate(output, t_end_us * 1e-6, win, win.gyro_end_rad_s)
    finite = win.nis[np.isfinite(win.nis)]
    start = engine.last_start
    return {
        "input": path, "method": cfg.filter.method, "records": records, "malformed": malformed,
        "samples": int(c.grid_samples), "samples_dropped": int(c.accel_dropped + c.gyro_dropped),
        "windows": int(win.end_sample.size), "rejected_windows": engine.counters.rejected_windows,
        "alignments": engine.counters.alignments, "start": None if start is None else start.text(),
        "first_window_t_s": float(t_end_us[0]) * 1e-6, "last_window_t_s": float(t_end_us[-1]) * 1e-6,
        "final_gyro_bias_rad_s": [float(v) for v in win.gyro_bias_rad_s[-1]],
        "final_gyro_bias_std_rad_s": [float(v) for v in win.gyro_bias_std_rad_s[-1]],
        "nis_mean": float(np.mean(finite)) if finite.size else None,
        "output": output, "wall_s": time.perf_counter() - t_start,
    }
