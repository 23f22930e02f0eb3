"""The companion service (docs/design.md §6–7), one concept per module:

* ``inputs``     pick the configured streams out of the decoded messages, batch them per tick;
* ``aligner``    put gyro and accelerometers on the filter's sample grid by timestamp;
* ``engine``     alignment, the running DriftFilter, rebuilds;
* ``health``     the health states and their transition rules;
* ``params``     the tunable settings as MAVLink parameters;
* ``publisher``  what is sent, at which rate, in which state;
* ``state_file`` atomic save and resume of the estimate;
* ``loop``       the fixed-rate loop, signals and statistics (``run_service``).
"""

from companion.service.loop import Service, run_service

__all__ = ["Service", "run_service"]
