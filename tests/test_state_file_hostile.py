"""State file refusals: unhealthy saves, another layout, too old, and the directory fsync."""

from __future__ import annotations

import os
import stat
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from companion.config import ArrayConfig, Config
from companion.errors import InputDataError
from companion.ingest import state_file as sf
from companion.service.health import Health

DAY_S = 86400.0


def _state(n: int = 15, saved_unix_s: float = 1.8e9, method: str = "ekf") -> sf.SavedState:
    rng = np.random.default_rng(3)
    A = rng.normal(size=(n, n))
    return sf.SavedState(method, rng.normal(size=n), A @ A.T, np.array([0.01, -0.002, 0.003]),
                         np.full(3, 1e-4), np.zeros(6), saved_unix_s)


@pytest.mark.parametrize("health", [Health.DEGRADED, Health.FAILED])
def test_no_save_while_degraded_or_failed(tmp_path: Path, default_cfg: Config, health: Health) -> None:
    path = tmp_path / "s.json"
    assert sf.save_state(path, _state(), health=Health.RUNNING.value, cfg=default_cfg)
    before = path.read_bytes()
    assert sf.save_state(path, _state(n=9), health=health.value, cfg=default_cfg) is False
    assert path.read_bytes() == before  # the last healthy estimate is kept


def test_fingerprint_refuses_another_layout_or_method(tmp_path: Path, default_cfg: Config) -> None:
    path = tmp_path / "s.json"
    sf.save_state(path, _state(), health=Health.RUNNING.value, cfg=default_cfg)
    back = sf.load_state(path, cfg=default_cfg)
    assert back is not None and back.x.shape == (15,)
    acc = default_cfg.array.accelerometers
    swapped = replace(default_cfg, array=ArrayConfig((acc[1], acc[0], *acc[2:])))  # two channels re-ordered
    with pytest.raises(InputDataError, match="another array layout"):
        sf.load_state(path, cfg=swapped)
    moved = replace(default_cfg, array=ArrayConfig((replace(acc[0], position_b_m=(0.0, 0.11, 0.0)), *acc[1:])))
    with pytest.raises(InputDataError, match="another array layout"):
        sf.load_state(path, cfg=moved)
    sf.save_state(path, _state(method="paper", n=9), health=Health.RUNNING.value, cfg=default_cfg)
    assert sf.load_state(path, cfg=default_cfg) is not None  # fingerprint of the saved method
    doc = path.read_text().replace('"method": "paper"', '"method": "ekf"')
    path.write_text(doc)
    with pytest.raises(InputDataError, match="another array layout or method"):
        sf.load_state(path, cfg=default_cfg)


def test_file_without_fingerprint_is_refused_with_a_config(tmp_path: Path, default_cfg: Config) -> None:
    path = tmp_path / "s.json"
    sf.save_state(path, _state(), health=Health.RUNNING.value)
    assert sf.load_state(path) is not None
    with pytest.raises(InputDataError, match="fingerprint None"):
        sf.load_state(path, cfg=default_cfg)


def test_age_limit(tmp_path: Path) -> None:
    path = tmp_path / "s.json"
    t0 = 1.8e9
    sf.save_state(path, _state(saved_unix_s=t0), health=Health.RUNNING.value)
    assert sf.load_state(path, max_age_s=7 * DAY_S, now_unix_s=t0 + 6 * DAY_S) is not None
    with pytest.raises(InputDataError, match=r"8\.0 days old"):
        sf.load_state(path, max_age_s=7 * DAY_S, now_unix_s=t0 + 8 * DAY_S)
    with pytest.raises(InputDataError, match="future"):
        sf.load_state(path, max_age_s=7 * DAY_S, now_unix_s=t0 - DAY_S)


def test_directory_is_fsynced_after_the_rename(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "s.json"
    events: list[str] = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd: int) -> None:
        events.append("fsync dir" if stat.S_ISDIR(os.fstat(fd).st_mode) else "fsync file")
        real_fsync(fd)

    def replace_(src: str, dst: str) -> None:
        events.append("rename")
        real_replace(src, dst)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace_)
    sf.save_state(path, _state(), health=Health.RUNNING.value)
    assert events == ["fsync file", "rename", "fsync dir"]
