"""The companion service (DESIGN §6-7), one concept per module:

* ``inputs``     pick the configured streams out of the decoded messages, batch them per tick;
* ``aligner``    put gyro and accelerometers on the filter's sample grid by timestamp;
* ``engine``     alignment, the running DriftFilter, rebuilds;
* ``health``     the health states and their transition rules;
* ``params``     the tunable settings as MAVLink parameters;
* ``publisher``  what is sent, at which rate, in which state;
* ``state_file`` atomic save and resume of the estimate;
* ``status_file`` the health, written for ``companion health`` (a container HEALTHCHECK);
* ``loop``       the fixed-rate loop, signals and statistics (``run_service``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from companion.service.loop import Service, run_service

__all__ = ["Service", "run_service"]


def __getattr__(name: str) -> Any:
    # Imported on first use, so `companion health` (every few seconds in a container) reads its
    # small status file without loading numpy, pymavlink and the estimator (0.7 s of CPU).
    if name in __all__:
        from companion.service import loop

        return getattr(loop, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
