"""The companion service (docs/design.md §6–7), one concept per module:

* ``health``          the health states and their transition rules;
* ``params``          the tunable settings as MAVLink parameters;
* ``param_protocol``  answering PARAM_REQUEST_LIST / _READ / PARAM_SET;
* ``publisher``       what is sent, at which rate, in which state;
* ``status``          SYS_STATUS and the final statistics;
* ``status_file``     the health written for ``companion health`` (a container HEALTHCHECK);
* ``loop``            the fixed-rate scheduler over one link;
* ``main``            ``companion run``: config, link, signals (``run_service``).

The input path (routing, time grid, estimator start-up and rebuilds, the state file) is
``companion.ingest``, shared with the tlog replay.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from companion.service.loop import Service
    from companion.service.main import run_service

__all__ = ["Service", "run_service"]


def __getattr__(name: str) -> Any:
    # Imported on first use, so `companion health` (every few seconds in a container) reads its
    # small status file without loading numpy, pymavlink and the estimator (0.7 s of CPU).
    if name == "Service":
        from companion.service.loop import Service

        return Service
    if name == "run_service":
        from companion.service.main import run_service

        return run_service
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
