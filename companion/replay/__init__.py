"""Offline replay: a simulated scenario, an .npz of samples or a .tlog of a live run, through the
same estimator the service runs.

* ``scenario``  simulate a scenario and score the estimate against truth;
* ``npz``       stream recorded samples on one grid through the filter;
* ``tlog``      re-run a recording through the live service's own ingest path;
* ``output``    the estimate written to .npz;
* ``summary``   the config loader and the summary every replay prints;
* ``cli``       ``companion replay``.
"""
