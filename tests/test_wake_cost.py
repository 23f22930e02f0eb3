"""companion.wake_cost: the two workloads, timed back to back and after a sleep."""

from __future__ import annotations

import random

import pytest

from companion.wake_cost import main, measure


def test_both_workloads_are_timed_both_ways() -> None:
    r = measure(sleep_s=0.001, calls=3, huge_pages=False, rng=random.Random(3))
    for name in ("compute", "memory"):
        f = r[name]
        assert f["back_to_back_us"] > 0 and f["after_sleep_us"] > 0
        assert abs(f["ratio"] - f["after_sleep_us"] / f["back_to_back_us"]) < 0.02
    assert "memory_huge_pages" not in r


def test_bad_arguments_are_refused() -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--calls", "0"])
    assert exc.value.code == 2
