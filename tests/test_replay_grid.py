"""`companion.replay.grid.check_grid`: stamps that jitter are one grid; gaps, repeats and steps back are not."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.errors import InputDataError
from companion.replay.grid import check_grid

FS = 5000.0


def chunked(t: np.ndarray, size: int) -> list[np.ndarray]:
    return [t[i:i + size] for i in range(0, t.shape[0], size)]


def test_hand_cases() -> None:
    t = np.arange(20) / FS
    check_grid([t], FS, "ok.npz")
    check_grid([], FS, "empty.npz")
    check_grid([t[:1]], FS, "one.npz")
    with pytest.raises(InputDataError, match=r"t_s jumps by 0\.0004 s at row 7 \(1 sample missing at 5000 Hz\)"):
        check_grid([np.delete(t, 7)], FS, "gap.npz")
    with pytest.raises(InputDataError, match=r"t_s does not increase at row 5 "):
        check_grid([np.concatenate((t[:5], t[4:]))], FS, "repeat.npz")
    with pytest.raises(InputDataError, match=r"steps by only 5e-05 s at row 3"):
        check_grid([np.insert(t, 3, t[2] + 0.25 / FS)], FS, "extra.npz")
    with pytest.raises(InputDataError, match=r"samples are at 1000 Hz but filter.sample_rate_hz is 5000"):
        check_grid([np.arange(20) / 1000.0], FS, "slow.npz")
    # each step within the tolerance, but 0.2 % fast over the whole recording
    with pytest.raises(InputDataError, match=r"5010 Hz over the whole recording"):
        check_grid([np.arange(20_000) / 5010.0], FS, "fast.npz")
    with pytest.raises(InputDataError, match=r"does not increase at row 4"):
        check_grid([np.where(np.arange(20) == 4, np.nan, t)], FS, "nan.npz")


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), jitter=st.floats(0.0, 0.2), size=st.integers(1, 500),
       offset=st.floats(-1e4, 1e4))
def test_jitter_below_the_tolerance_is_one_grid(seed: int, jitter: float, size: int, offset: float) -> None:
    rng = np.random.default_rng(seed)
    t = offset + (np.arange(2000) + rng.uniform(-jitter, jitter, 2000)) / FS
    check_grid(chunked(t, size), FS, "jitter.npz")


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), row=st.integers(1, 1998), lost=st.integers(1, 50), size=st.integers(1, 500))
def test_a_gap_is_found_at_its_row_whatever_the_chunks(seed: int, row: int, lost: int, size: int) -> None:
    rng = np.random.default_rng(seed)
    t = (np.arange(2000 + lost) + rng.uniform(-0.1, 0.1, 2000 + lost)) / FS
    t = np.delete(t, np.s_[row:row + lost])
    with pytest.raises(InputDataError, match=rf"at row {row} \({lost} samples? missing"):
        check_grid(chunked(t, size), FS, "gap.npz")
