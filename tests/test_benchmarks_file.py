"""BENCHMARKS.md is exactly what tools/write_benchmarks.py renders from the raw measurements the
file carries: no figure in it was typed or edited by hand, and the rendering still works on the
benchmark's current output (a change to `companion bench` that breaks it fails here)."""

from __future__ import annotations

import json

from tests.conftest import ROOT
from tools.write_benchmarks import render


def test_benchmarks_md_is_the_rendering_of_its_own_raw_output() -> None:
    text = (ROOT / "BENCHMARKS.md").read_text(encoding="utf-8")
    raw = json.loads(text.split("```json\n", 1)[1].split("\n```", 1)[0])
    quick = "--quick: shortened runs" in text.splitlines()[2]
    assert render(raw, quick) == text
