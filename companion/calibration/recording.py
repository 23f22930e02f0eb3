"""A pose recording from MAVLink: HIGHRES_IMU and ACCEL_ARRAY through the service's ingest path.

The flight controller and the accelerometer board stamp in their own clocks; the service's
``IngestPipeline`` (router, clock maps, grid) puts the gyro on the array's sample grid in the
flight controller's time base, exactly as for the filter (``take``: without running the
filter).  ``GridRecording`` keeps those grid samples and the flight controller's own
accelerometer, and turns them into the arrays of an .npz pose recording (``RECORDING_KEYS``):
the flight controller's specific force is interpolated to the grid times (the poses are still;
in the turns it only feeds the gyro fit's small g-sensitivity correction).

``from_tlog`` reads a recording of the service (``link.tlog``) the way ``companion replay
--tlog`` does (``companion.replay.tlog.route_tlog``); the live source (``live.py``) feeds the
same recorder from the link.
"""

from __future__ import annotations

from dataclasses import field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.config import Config
from companion.errors import InputDataError
from companion.ingest.grid import GridBlock
from companion.ingest.pipeline import IngestPipeline
from companion.records import mutable_record

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]

@mutable_record
class _Part:
    """One continuous part of a recording: its grid blocks and the FC's accelerometer, in pieces."""

    t: list[IntArray] = field(default_factory=list)
    gyro: list[Array] = field(default_factory=list)
    accel: list[Array] = field(default_factory=list)
    fc_t: list[IntArray] = field(default_factory=list)
    fc_f: list[Array] = field(default_factory=list)
    samples: int = 0
    filled: int = 0  # grid samples bridging a short gap of the array (linear)
    fc_samples: int = 0


class GridRecording:
    """Grid blocks and the flight controller's accelerometer in, a pose recording out."""

    def __init__(self, cfg: Config, *, keep_longest: bool = False) -> None:
        self.cfg = cfg
        # After a discontinuity the recording starts again; with keep_longest the longest
        # continuous part is what it gives (a tlog: a gap after the poses, e.g. datagrams lost
        # while the live fit ran, must not leave only the last few samples), else the newest
        # (live: the guidance counts the poses of the part being recorded).
        self.keep_longest = keep_longest
        self.channels = len(cfg.array.accelerometers)
        self.interval_us = 1e6 / cfg.filter.sample_rate_hz
        self._part = _Part()
        self._best: _Part | None = None  # keep_longest: the longest part before the current one
        self.restarts = 0  # discontinuities after which the recording started again

    @property
    def samples(self) -> int:
        return self._part.samples

    @property
    def filled(self) -> int:
        return self._part.filled

    @property
    def fc_samples(self) -> int:
        return self._part.fc_samples

    def reset(self) -> None:
        """Forget everything (after a discontinuity: the recording starts again)."""
        self._part = _Part()

    def add(self, blocks: list[GridBlock], fc_t_us: IntArray, fc_accel_m_s2: Array) -> None:
        """One `IngestPipeline.take` (its blocks and ``inputs.fc_accel()``)."""
        for b in blocks:
            if b.restart and self._part.samples:
                self.restarts += 1
                if self.keep_longest and (self._best is None or self._part.samples > self._best.samples):
                    self._best = self._part
                self.reset()
            part = self._part
            part.t.append(b.t_us)
            part.gyro.append(b.gyro_rad_s)
            part.accel.append(b.accel_m_s2)
            part.samples += int(b.t_us.shape[0])
            part.filled += int(np.count_nonzero(b.filled))
        if fc_t_us.size:
            self._part.fc_t.append(np.asarray(fc_t_us, dtype=np.int64))
            self._part.fc_f.append(np.asarray(fc_accel_m_s2, dtype=float).reshape(-1, 3))
            self._part.fc_samples += int(fc_t_us.shape[0])

    def arrays(self, source: str) -> dict[str, Array]:
        """`t_s`, `gyro_rad_s`, `accel_m_s2`, `fc_accel_m_s2` on the array's grid (t_s from the
        first sample); InputDataError when there is nothing to fit.  The samples are one continuous
        grid: the pipeline marks a discontinuity with `restart`, after which `add` starts again."""
        if self._best is not None and self._best.samples > self._part.samples:
            self._part, self._best = self._best, None
        part = self._part
        if not part.samples:
            raise InputDataError(f"{source}: no array samples on the grid")
        if not part.fc_samples:
            raise InputDataError(f"{source}: no flight-controller accelerometer ({self.cfg.inputs.gyro.message} "
                                 f"without its acceleration fields)")
        for name in ("t", "gyro", "accel", "fc_t", "fc_f"):
            pieces = getattr(part, name)
            if len(pieces) > 1:
                setattr(part, name, [np.concatenate(pieces)])
        t_us = part.t[0]
        fc_t, fc_f = part.fc_t[0], part.fc_f[0]
        order = np.argsort(fc_t, kind="stable")
        fc_t, fc_f = fc_t[order].astype(np.float64), fc_f[order]
        grid = t_us.astype(np.float64)
        fc_on_grid = np.column_stack([np.interp(grid, fc_t, fc_f[:, k]) for k in range(3)])
        # The grid is uniform by construction (the array's sample count); its stamps in the FC's
        # time base move a little with each refit of the clock maps, the uniform grid does not.
        t_s = np.arange(t_us.shape[0], dtype=np.float64) * (self.interval_us * 1e-6)
        return {"t_s": t_s, "gyro_rad_s": part.gyro[0], "accel_m_s2": part.accel[0], "fc_accel_m_s2": fc_on_grid}

    def summary(self) -> dict[str, Any]:
        return {"grid_samples": self.samples, "filled_samples": self.filled, "restarts": self.restarts,
                "fc_accel_samples": self.fc_samples}


def from_tlog(path: str, cfg: Config) -> tuple[dict[str, Array], dict[str, Any]]:
    """The pose recording in a tlog of the service, and what was read (counters for the report)."""
    from companion.replay.tlog import route_tlog

    if cfg.inputs.accel.message != "ACCEL_ARRAY":
        raise InputDataError(f"{path}: the calibration reads the array from ACCEL_ARRAY; the config takes it "
                             f"from {cfg.inputs.accel.message}")
    pipe = IngestPipeline(cfg)
    rec = GridRecording(cfg, keep_longest=True)

    def push() -> None:
        blocks, inputs = pipe.take()
        rec.add(blocks, *inputs.fc_accel())

    records, malformed = route_tlog(path, cfg, pipe, push)
    router, c = pipe.router.counters, pipe.grid.counters
    gyro = cfg.inputs.gyro
    if router.gyro_messages == 0:
        raise InputDataError(f"{path}: no {gyro.message} from {gyro.system_id}/{gyro.component_id} id {gyro.imu_id} "
                             f"({records} records): the calibration needs the flight controller's gyro and "
                             f"accelerometer")
    if router.accel_messages == 0:
        reasons = f" ({'; '.join(router.rejected_reasons)})" if router.rejected_reasons else ""
        raise InputDataError(f"{path}: no ACCEL_ARRAY from system {cfg.inputs.accel.system_id} "
                             f"({records} records){reasons}: the calibration needs the array's samples")
    data = rec.arrays(path)
    info = {"source": "tlog", "records": records, "malformed": malformed, **rec.summary(),
            "samples_dropped": int(c.accel_dropped + c.gyro_dropped)}
    return data, info
