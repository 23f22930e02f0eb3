"""Two clocks on the live path: `companion run` fed by `companion sim` over real UDP, the board's
clock 2 s ahead of the flight controller's, +150 ppm, stamps jittered ±40 µs and truncated to the
µs, the flight controller's stamps truncated too (the `paper_clocks` scenario), shortened to keep
the suite fast; the full 120 s figures come from tools/live_clocks.py (README)."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from typing import Any

import pytest

from tools.live_clocks import ROOT, live_run

CONFIG = ROOT / "config" / "default.yaml"

# name: live_run arguments.  The three runs are real-time and mostly idle: they run side by side
# (the offset run's bound takes its own simulator's send latency, so the load they add is in it:
# side by side it measured −0.17 ms against a bound of 0.38–0.40 ms, twice).
RUNS = {
    "offset": ("paper_clocks", 60.0, 1, CONFIG),
    "reboot": ("paper_clocks_reboot", 30.0, 1, CONFIG, "--array-reboot", "15"),
    "delay": ("paper_clocks_delay", 40.0, 1, CONFIG),
}


@pytest.fixture(scope="module")
def runs() -> dict[str, dict[str, Any]]:
    with ThreadPoolExecutor(max_workers=len(RUNS)) as pool:
        futures = {name: pool.submit(live_run, *args) for name, args in RUNS.items()}
        return {name: f.result() for name, f in futures.items()}


def test_board_clock_offset_drift_and_jitter(runs: dict[str, dict[str, Any]]) -> None:
    r = runs["offset"]
    f, stats, score = r["figures"], r["stats"], r["score"]
    assert f["final_attitude_deg"] <= 2.0
    assert score["attitude_error_deg"]["paired_stamps"] == 1.0  # outputs in the FC's time base
    assert f["alignments"] == 1 and f["restarts"] == 0  # no re-alignment after the first
    assert f["statustext"] < 10
    # The flight controller on TIMESYNC, the board on its (kernel-stamped) arrivals: what is left
    # in the offset is the board link's floor — the simulator's own send latency, which no arrival
    # map can tell from the clock (0.05 ms on one host, 0.23 ms median on a slower one, where the
    # offset error measured 0.24–0.35 ms) — and the maps' noise, 0.2 ms.
    send_lag_ms = float(score["sim_send_lag_ms"]["p50"])
    assert abs(f["offset_error_ms"]) <= 0.2 + send_lag_ms, (f["offset_error_ms"], send_lag_ms)
    assert abs(f["drift_error_ppm"]) <= 5.0
    assert stats["discontinuities"] == 0


def test_board_reboot_keeps_the_estimate(runs: dict[str, dict[str, Any]]) -> None:
    r = runs["reboot"]
    f = r["figures"]
    assert f["array_reboots"] == 1
    assert f["alignments"] == 1  # the bias estimate was kept: no new alignment
    assert f["bridges"] >= 1  # the reboot's silence crossed on the gyro
    assert f["max_attitude_gap_s"] is not None and f["max_attitude_gap_s"] <= 2.0
    assert f["final_health"] == 0
    assert f["final_attitude_deg"] <= 2.0


@pytest.mark.slow
def test_array_transport_delay_is_estimated_and_compensated(runs: dict[str, dict[str, Any]]) -> None:
    r = runs["delay"]
    f = r["figures"]
    # What the service reports as the array's delay: what it moved into the time base plus its
    # current estimate of what is left (a coarse early step is refined later; 40 s may end
    # between the two).
    assert f["delay_compensated_ms"] >= 2.0  # moved in, not only estimated
    # 3 ms of transport delay plus the simulator's own send latency, which the arrival map takes
    # for delay as well (the offset test above).
    send_lag_ms = float(r["score"]["sim_send_lag_ms"]["p50"])
    assert f["delay_compensated_ms"] + f["delay_estimate_ms"] == pytest.approx(3.0 + send_lag_ms, abs=0.5)
