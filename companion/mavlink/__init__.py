"""The MAVLink side of the companion.

* ``companion.xml`` — our dialect (ACCEL_ARRAY, GYRO_DRIFT_ESTIMATE on top of common.xml);
  ``dialect/companion.py`` is its mavgen output (regenerate: ``python tools/gen_dialect.py``).
* ``link`` — ``open_link()``: any pymavlink connection string, parsed/packed with our dialect.
* ``messages`` — pymavlink message objects ↔ SI dataclasses (the only unit conversions).
* ``tlog`` — ``.tlog`` recording and reading; ``logdump`` — mavlogdump with our dialect.

Nothing here is imported eagerly: importing this package loads neither pymavlink.mavutil nor
the (large) generated dialect.
"""
