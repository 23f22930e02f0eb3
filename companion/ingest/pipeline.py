"""The one ingest path, shared by the live loop and the tlog replay: router → grid → engine.

Decoded messages go in (``route``); ``advance`` turns everything routed since the last call into
grid samples and moves the estimator over them.  The live service calls ``advance`` on its ticks,
the tlog replay every few records, so both filter the very same samples the same way.
"""

from __future__ import annotations

from companion.config import Config
from companion.ingest.engine import Engine
from companion.ingest.grid import GridBlock, GridResampler, resampler_for
from companion.ingest.inputs import InputRouter
from companion.ingest.state_file import SavedState
from companion.mavlink.messages import AccelArrayFlat, Decoded


class IngestPipeline:
    def __init__(self, cfg: Config, *, resume: SavedState | None = None, record: bool = False) -> None:
        self.router = InputRouter(cfg)
        self.grid: GridResampler = resampler_for(cfg)
        self.engine = Engine(cfg, resume=resume, record=record)

    def route(self, item: Decoded | AccelArrayFlat, arrival_s: float) -> None:
        """One decoded input message, received at `arrival_s` (the local monotonic clock, s)."""
        self.router.route(item, arrival_s)

    def advance(self) -> list[GridBlock]:
        """Put everything routed so far on the grid and feed it to the engine; returns the blocks."""
        inp = self.router.collect()
        self.grid.add_gyro(inp.gyro_t_us, inp.gyro_rad_s)
        self.grid.add_accel(inp.accel_t_us, inp.accel_m_s2)
        blocks = self.grid.take()
        self.engine.feed(blocks, *inp.fc_accel(), inp.attitudes)  # fc_accel(): measured rows only
        return blocks
