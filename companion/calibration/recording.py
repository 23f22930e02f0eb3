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

from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.config import Config
from companion.errors import InputDataError
from companion.ingest.grid import GridBlock
from companion.ingest.pipeline import IngestPipeline

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]

class GridRecording:
    """Grid blocks and the flight controller's accelerometer in, a pose recording out."""

    def __init__(self, cfg: Config, *, keep_longest: bool = False) -> None:
        self.cfg = cfg
        # After a discontinuity the recording starts again; with keep_longest the longest
        # continuous part is what it gives (a tlog: a gap after the poses, e.g. datagrams lost
        # while the live fit ran, must not leave only the last few samples), else the newest
        # (live: the guidance counts the poses of the part being recorded).
        self.keep_longest = keep_longest
        self._best: tuple[int, int, int, list[IntArray], list[Array], list[Array], list[IntArray],
                          list[Array]] | None = None  # samples, filled, fc_samples and the parts
        self.channels = len(cfg.array.accelerometers)
        self.interval_us = 1e6 / cfg.filter.sample_rate_hz
        self._t: list[IntArray] = []
        self._gyro: list[Array] = []
        self._accel: list[Array] = []
        self._fc_t: list[IntArray] = []
        self._fc_f: list[Array] = []
        self.samples = 0
        self.filled = 0  # grid samples bridging a short gap of the array (linear)
        self.restarts = 0  # discontinuities after which the recording started again
        self.fc_samples = 0

    def reset(self) -> None:
        """Forget everything (after a discontinuity: the recording starts again)."""
        self._t, self._gyro, self._accel = [], [], []
        self._fc_t, self._fc_f = [], []
        self.samples = self.filled = self.fc_samples = 0

    def add(self, blocks: list[GridBlock], fc_t_us: IntArray, fc_accel_m_s2: Array) -> None:
        """One `IngestPipeline.take` (its blocks and ``inputs.fc_accel()``)."""
        for b in blocks:
            if b.restart and self.samples:
                self.restarts += 1
                if self.keep_longest and (self._best is None or self.samples > self._best[0]):
                    self._best = (self.samples, self.filled, self.fc_samples, self._t, self._gyro, self._accel,
                                  self._fc_t, self._fc_f)
                self.reset()
            self._t.append(b.t_us)
            self._gyro.append(b.gyro_rad_s)
            self._accel.append(b.accel_m_s2)
            self.samples += int(b.t_us.shape[0])
            self.filled += int(np.count_nonzero(b.filled))
        if fc_t_us.size:
            self._fc_t.append(np.asarray(fc_t_us, dtype=np.int64))
            self._fc_f.append(np.asarray(fc_accel_m_s2, dtype=float).reshape(-1, 3))
            self.fc_samples += int(fc_t_us.shape[0])

    def _consolidate(self) -> None:
        for name in ("_t", "_gyro", "_accel", "_fc_t", "_fc_f"):
            parts = getattr(self, name)
            if len(parts) > 1:
                setattr(self, name, [np.concatenate(parts)])

    def arrays(self, source: str) -> dict[str, Array]:
        """`t_s`, `gyro_rad_s`, `accel_m_s2`, `fc_accel_m_s2` on the array's grid (t_s from the
        first sample); InputDataError when there is nothing to fit.  The samples are one continuous
        grid: the pipeline marks a discontinuity with `restart`, after which `add` starts again."""
        if self._best is not None and self._best[0] > self.samples:
            (self.samples, self.filled, self.fc_samples, self._t, self._gyro, self._accel, self._fc_t,
             self._fc_f) = self._best
            self._best = None
        self._consolidate()
        if not self.samples:
            raise InputDataError(f"{source}: no array samples on the grid")
        if not self.fc_samples:
            raise InputDataError(f"{source}: no flight-controller accelerometer ({self.cfg.inputs.gyro.message} "
                                 f"without its acceleration fields)")
        t_us = self._t[0]
        fc_t, fc_f = self._fc_t[0], self._fc_f[0]
        order = np.argsort(fc_t, kind="stable")
        fc_t, fc_f = fc_t[order].astype(np.float64), fc_f[order]
        grid = t_us.astype(np.float64)
        fc_on_grid = np.column_stack([np.interp(grid, fc_t, fc_f[:, k]) for k in range(3)])
        # The grid is uniform by construction (the array's sample count); its stamps in the FC's
        # time base move a little with each refit of the clock maps, the uniform grid does not.
        t_s = np.arange(t_us.shape[0], dtype=np.float64) * (self.interval_us * 1e-6)
        return {"t_s": t_s, "gyro_rad_s": self._gyro[0], "accel_m_s2": self._accel[0], "fc_accel_m_s2": fc_on_grid}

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
