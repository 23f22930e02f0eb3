"""The yaw σ ODOMETRY carries covers the actual yaw error (tools/odometry_coverage.py, short run).

The full figure (acceptance scenarios, seeds 1–5) is in the README; this runs the same code on
40 s of two scenarios: one with plenty of rotation (small σ, tested for not being too small)
and one at rest (σ grows with the unobserved bias, tested for growing with the error).
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _tool() -> ModuleType:
    spec = importlib.util.spec_from_file_location("odometry_coverage_tool", ROOT / "tools" / "odometry_coverage.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("scenario", ["aggressive", "static"])
def test_yaw_sigma_covers_the_yaw_error(scenario: str) -> None:
    r = _tool().coverage(scenario, seed=2, duration_s=40.0)
    assert r["outputs"] == 40 * 20  # one per 50 ms filter window
    assert r["covered_3sigma"] >= 0.99
    # Not vacuous: the σ is not so large that the error is a tiny fraction of it everywhere.
    assert r["max_z"] > 0.5
