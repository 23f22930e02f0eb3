"""The companion service (docs/design.md §6–7), one concept per module:

* ``health``          the health states and their transition rules;
* ``params``          the tunable settings as MAVLink parameters;
* ``param_protocol``  answering PARAM_REQUEST_LIST / _READ / PARAM_SET;
* ``publisher``       what is sent, at which rate, in which state;
* ``status``          SYS_STATUS and the final statistics;
* ``loop``            the fixed-rate scheduler over one link;
* ``main``            ``companion run``: config, link, signals (``run_service``).

The input path (routing, time grid, estimator start-up and rebuilds, the state file) is
``companion.ingest``, shared with the tlog replay.
"""

from companion.service.loop import Service
from companion.service.main import run_service

__all__ = ["Service", "run_service"]
