"""CPU cost of the service loop per second of traffic, in process, from a recorded tlog.

    python tools/loop_cost.py --tlog live.tlog [--config config/default.yaml] [--profile out.prof]
        [--real-sleep] [--seconds S]

The measurement is ``companion.loop_cost`` (the live benchmark uses it too); this is its
command line.
"""

from __future__ import annotations

from companion.loop_cost import main

if __name__ == "__main__":
    raise SystemExit(main())
