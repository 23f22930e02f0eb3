from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from companion.config import Config, load_config

ROOT = Path(__file__).resolve().parents[1]

# A test module that starts processes, opens sockets or reads the clock is `realtime`: its flights
# and timing bounds must have the cores to themselves.  `make test` runs the other modules on two
# workers first, then these one after another (a rate bound of a live flight failed once while
# another test ran beside it).  Told from the module's text, so a new module errs on this side.
_REALTIME = re.compile(r"subprocess|Popen|start_service|run_sim|socket|live_run|udp(in|out)|time\.sleep|"
                       r"monotonic|perf_counter|ThreadPool|threading|companion\(")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    realtime: dict[Path, bool] = {}
    for item in items:
        path = Path(str(item.fspath))
        if path not in realtime:
            realtime[path] = bool(_REALTIME.search(path.read_text()))
        if realtime[path]:
            item.add_marker(pytest.mark.realtime)


@pytest.fixture(scope="session")
def default_cfg() -> Config:
    return load_config(ROOT / "config" / "default.yaml")


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)
