"""Where the estimator is, and the silence that counts as a failed input (shared by the ingest
path and the service's health rules)."""

from __future__ import annotations

import enum

# Silence for this multiple of service.stale_timeout_s makes the service fail; a time jump beyond
# it is a discontinuity of the input.
FAIL_FACTOR = 10.0


class Phase(enum.Enum):
    """Where the estimator is (reported by ``companion.ingest.engine.Engine``)."""

    IDLE = "idle"  # no grid sample since the (re)start
    ALIGNING = "aligning"  # collecting the alignment samples
    RUNNING = "running"  # filter running
