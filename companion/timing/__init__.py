"""Clocks of the sources (pure: every time is passed in, nothing here reads a clock).

* ``counter.SampleCounter``: a source's samples counted on its nominal grid from its stamps
  (jitter and µs rounding never make a discontinuity; gaps, late batches and resets are told
  apart), with a de-jittered stamp for every sample index;
* ``clockmap.ClockMap``: the source clock mapped to the local monotonic clock, offset and drift,
  from arrival times (minimum-delay envelope) or TIMESYNC round trips;
* ``timesync``: both sides of MAVLink TIMESYNC (answer requests, ask peers, filter round trips);
* ``timebase``: one source's counter and map together, and the array's samples in the flight
  controller's time base.

Times: source stamps are integer µs of the source's clock; local times are µs (float) of the
service's monotonic clock; TIMESYNC fields are integer ns.
"""
