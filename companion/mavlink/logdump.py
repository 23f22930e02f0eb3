"""Run pymavlink's ``mavlogdump.py`` with our dialect, so ACCEL_ARRAY etc. print by name.

mavlogdump's ``--dialect NAME`` makes mavutil import ``pymavlink.dialects.v20.NAME`` (and, failing
that, tries to generate it into site-packages).  Instead of installing a file there, this wrapper
registers our generated module under that name in ``sys.modules`` and then runs the unmodified
mavlogdump in this process, with ``--dialect companion`` put in front of the user's arguments::

    .venv/bin/python -m companion.mavlink.logdump flight.tlog
    .venv/bin/python -m companion.mavlink.logdump --types ACCEL_ARRAY,GYRO_DRIFT_ESTIMATE flight.tlog

Every mavlogdump option works (``--format json``, ``--show-source``, ...).  ``--mav10`` does not:
the dialect is MAVLink 2 only.
"""

from __future__ import annotations

import os
import runpy
import sys

from companion.mavlink.dialect import companion as dialect
from companion.mavlink.link import register_dialect

DIALECT_NAME = dialect.DIALECT  # "companion"


def main(argv: list[str] | None = None) -> None:
    args = sys.argv[1:] if argv is None else argv
    register_dialect()
    # mavutil loads MAVLINK_DIALECT at import (an unknown name would fail there): point it at
    # ours, as MAVLink 2 (mavlogdump sets MAVLINK20 itself too, unless --mav10).
    os.environ["MAVLINK_DIALECT"] = DIALECT_NAME
    os.environ["MAVLINK20"] = "1"
    sys.argv = ["mavlogdump.py", "--dialect", DIALECT_NAME, *args]
    runpy.run_module("pymavlink.tools.mavlogdump", run_name="__main__", alter_sys=True)


if __name__ == "__main__":
    main()
