"""The state file: atomic save, load, and what a bad file does."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from companion.errors import ConfigError, InputDataError
from companion.ingest import state_file as sf
from companion.service.health import Health


def _state(method: str = "ekf", n: int = 15) -> sf.SavedState:
    rng = np.random.default_rng(2)
    A = rng.normal(size=(n, n))
    return sf.SavedState(method, rng.normal(size=n), A @ A.T, np.array([0.01, -0.002, 0.003]),
                         np.array([1e-4, 2e-4, 3e-4]), np.array([0.05, -0.01, 0.0, 0.02, 0.01, 0.0]), 1.8e9)


def test_roundtrip(tmp_path: Path) -> None:
    path = tmp_path / "state.json"
    saved = _state()
    sf.save_state(path, saved, health=Health.RUNNING.value)
    back = sf.load_state(path)
    assert back is not None and back.method == "ekf"
    for name in ("x", "P", "gyro_bias_rad_s", "gyro_bias_std_rad_s", "accel_bias"):
        np.testing.assert_array_equal(getattr(back, name), getattr(saved, name))
    assert back.saved_unix_s == saved.saved_unix_s


def test_missing_file_is_none(tmp_path: Path) -> None:
    assert sf.load_state(tmp_path / "nope.json") is None


def test_save_is_atomic_replace_and_leaves_no_temporary(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "state.json"
    sf.save_state(path, _state(), health=Health.RUNNING.value)
    old = path.read_text()
    calls: list[tuple[str, str]] = []
    real_replace = os.replace

    def failing_replace(src: str, dst: str) -> None:
        calls.append((str(src), str(dst)))
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", failing_replace)
    with pytest.raises(OSError):
        sf.save_state(path, _state(n=9), health=Health.RUNNING.value)
    assert path.read_text() == old  # the old file is untouched
    assert len(calls) == 1 and Path(calls[0][0]).parent == tmp_path and calls[0][1] == str(path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["state.json"]  # temp removed
    monkeypatch.setattr(os, "replace", real_replace)
    sf.save_state(path, _state(n=9), health=Health.RUNNING.value)
    back = sf.load_state(path)
    assert back is not None and back.x.shape == (9,)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["state.json"]


@pytest.mark.parametrize("text", ["{not json", "[]", '{"version": 99}', '{"version": 1, "method": "ekf"}',
                                  '{"version": 1, "method": "ekf", "x": [1, 2], "P": [[1]], '
                                  '"gyro_bias_rad_s": [0, 0, 0], "gyro_bias_std_rad_s": [0, 0, 0], "accel_bias": []}'])
def test_bad_files_raise_input_data_error(tmp_path: Path, text: str) -> None:
    path = tmp_path / "state.json"
    path.write_text(text)
    with pytest.raises(InputDataError):
        sf.load_state(path)


def test_non_finite_values_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "state.json"
    sf.save_state(path, _state(), health=Health.RUNNING.value)
    doc = json.loads(path.read_text())
    doc["x"][0] = float("nan")
    path.write_text(json.dumps(doc))
    with pytest.raises(InputDataError, match="finite"):
        sf.load_state(path)


def test_check_writable(tmp_path: Path) -> None:
    sf.check_writable(str(tmp_path / "state.json"))
    with pytest.raises(ConfigError, match="does not exist"):
        sf.check_writable(str(tmp_path / "no" / "state.json"))
