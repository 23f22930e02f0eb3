"""companion.timing.median is np.median, to the bit, on what the clock maps give it."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.timing.median import median


@settings(max_examples=400, deadline=None)
@given(st.lists(st.floats(allow_nan=False, allow_infinity=False, width=64), min_size=1, max_size=60))
def test_floats_as_numpy(values: list[float]) -> None:
    a = np.asarray(values)
    assert repr(median(a)) == repr(float(np.median(a)))


@settings(max_examples=400, deadline=None)
@given(st.lists(st.integers(-(2**40), 2**40), min_size=1, max_size=60))
def test_integer_steps_as_numpy(values: list[int]) -> None:
    a = np.asarray(values, dtype=np.int64)
    assert median(a) == float(np.median(a))


def test_small_cases_by_hand() -> None:
    assert median([3.0]) == 3.0
    assert median([4, 1, 3]) == 3.0
    assert median([1.0, 2.0, 10.0, 4.0]) == 3.0
    assert math.isnan(median(np.array([1.0, math.nan, 2.0])))  # as numpy: NaN propagates
    assert math.isnan(median([]))
    with pytest.raises(ValueError, match="1-D"):
        median(np.ones((2, 2)))


def test_service_start_up_does_not_import_numpy_ma() -> None:
    code = ("import sys; from companion.config import load_config, default_config_path; "
            "from companion.ingest.build import warm_up; warm_up(load_config(default_config_path())); "
            "print('numpy.ma' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"
