from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from companion.config import Config, load_config

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def default_cfg() -> Config:
    return load_config(ROOT / "config" / "default.yaml")


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)
