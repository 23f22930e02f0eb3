"""Parameter write policy, rate limits and announcements: the table, then a real service process."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from companion.config import Config
from companion.mavlink import messages as mm
from companion.mavlink.link import Link, open_link
from companion.service.params import (
    LIST_BURST,
    LIST_RATE_PER_S,
    REBUILD_BURST,
    ParamTable,
    TokenBucket,
    WritePolicy,
)
from tests.test_service_live import free_udp_ports, start_service, write_config

KEY = bytes(range(32))


def _set(name: str, value: float, system: int = 255, signed: bool = False) -> mm.ParamSet:
    return mm.ParamSet(system, 190, 1, 191, name, value, 9, signed)


def test_without_signing_only_gcs_system_ids_write(default_cfg: Config) -> None:
    t = ParamTable(default_cfg, WritePolicy(False, (255,)))
    assert t.request(_set("CMP_METHOD", 2.0, system=66), 0.0) is None  # silent, unchanged
    assert t.cfg.filter.method == "ekf" and t.policy_counters.refused_writes == 1
    r = t.request(_set("CMP_METHOD", 2.0), 0.0)
    assert r is not None and r.accepted and t.cfg.filter.method == "off"
    assert r.message == "CMP_METHOD 0 -> 2 by 255/190 (off)"


def test_with_signing_only_signed_writes(default_cfg: Config) -> None:
    t = ParamTable(default_cfg, WritePolicy(True, (255,)))
    assert t.request(_set("CMP_STALE_S", 60.0), 0.0) is None
    r = t.request(_set("CMP_STALE_S", 60.0, system=7, signed=True), 0.0)
    assert r is not None and r.accepted and r.message == "CMP_STALE_S 0.5 -> 60 by 7/190"


def test_policy_from_config(default_cfg: Config) -> None:
    from dataclasses import replace

    assert WritePolicy.for_link(default_cfg.link) == WritePolicy(False, (255,))
    link = replace(default_cfg.link, signing_passphrase="x", gcs_system_ids=())
    assert WritePolicy.for_link(link) == WritePolicy(True, ())


def test_unchanged_or_refused_values_are_not_announced_as_changes(default_cfg: Config) -> None:
    t = ParamTable(default_cfg)
    r = t.request(_set("CMP_OUT_HZ", 50.0), 0.0)
    assert r is not None and r.accepted and r.effect is None and r.message is None
    r = t.request(_set("CMP_OUT_HZ", 5000.0), 0.0)
    assert r is not None and not r.accepted and r.message is not None and "out of range" in r.message


def test_rebuilding_sets_are_rate_limited(default_cfg: Config) -> None:
    t = ParamTable(default_cfg)
    results = [t.request(_set("CMP_NIS_P", 0.99 if k % 2 else 0.999), 0.0) for k in range(20)]
    changed = [r for r in results if r is not None and r.effect is not None]
    assert len(changed) == REBUILD_BURST  # the rest: refused ("rate limited") or already in force
    limited = [r for r in results if r is not None and r.message and "rate limited" in r.message]
    assert len(limited) == t.policy_counters.rate_limited_sets > 0
    # Output settings do not rebuild the filter: not limited.
    assert all(t.request(_set("CMP_OUT_HZ", 20.0 + k), 0.0).accepted for k in range(20))  # type: ignore[union-attr]
    r = t.request(_set("CMP_NIS_P", 0.9), 1.0)  # a token back after 1 s
    assert r is not None and r.accepted


def test_request_lists_are_rate_limited(default_cfg: Config) -> None:
    t = ParamTable(default_cfg)
    admitted = sum(t.admit_list(0.001 * k) for k in range(20_000))
    # 20,000 lists in 20 s of a flood: the burst and 0.2/s refill, not 460,000 replies.
    assert admitted == int(LIST_BURST + LIST_RATE_PER_S * 19.999)
    assert t.admit_list(30.0)


@given(st.lists(st.floats(0.0, 100.0), min_size=1, max_size=200), st.floats(0.1, 10.0), st.integers(1, 10))
def test_token_bucket_never_exceeds_rate(times: list[float], rate: float, burst: int) -> None:
    b = TokenBucket(rate, burst)
    times = sorted(times)
    taken = sum(b.take(t) for t in times)
    assert taken <= burst + rate * (times[-1] - times[0]) + 1e-9


# ---------------------------------------------------------------------------------------------
# A real service over UDP


def _gcs_link(port: int, system_id: int, key: bytes | None = None) -> Link:
    return open_link(f"udpout:127.0.0.1:{port}", baud=0, system_id=system_id, component_id=190,
                     signing_key=key, input=False)


def _ask(link: Link, msg: Any, want: int = 0, timeout_s: float = 2.0) -> list[Any]:
    """Send, then collect PARAM_VALUE/STATUSTEXT replies until `want` came (0: for 0.5 s)."""
    link.send(msg)
    got: list[Any] = []
    deadline = time.monotonic() + (timeout_s if want else 0.5)
    while time.monotonic() < deadline and (not want or len(got) < want):
        if link.wait_readable(0.05):
            got.extend(m for m in link.recv_all(500) if m.get_type() in ("PARAM_VALUE", "STATUSTEXT"))
    return got


@pytest.mark.parametrize("signed", [False, True])
def test_service_process_obeys_the_write_policy(tmp_path: Path, signed: bool) -> None:
    link_cfg: dict[str, Any] = {"signing_key_hex": KEY.hex()} if signed else {}
    cfg = write_config(tmp_path / "c.yaml", link=link_cfg)
    (port,) = free_udp_ports()
    service = start_service(cfg, f"udpin:127.0.0.1:{port}")
    try:
        intruder = _gcs_link(port, 66 if not signed else 255)  # unlisted / unsigned
        gcs = _gcs_link(port, 255, KEY if signed else None)
        try:
            out = _ask(intruder, mm.encode_param_set(intruder.mav, 1, 191, "CMP_METHOD", 2.0))
            assert out == []  # no reply, no change
            gcs.send(mm.encode_heartbeat(gcs.mav, 0))  # the service now answers this address
            out = _ask(gcs, mm.encode_param_request_read(gcs.mav, 1, 191, "CMP_METHOD"), want=1)
            assert [(m.param_id, m.param_value) for m in out if m.get_type() == "PARAM_VALUE"] == [("CMP_METHOD", 0.0)]
            out = _ask(gcs, mm.encode_param_set(gcs.mav, 1, 191, "CMP_METHOD", 2.0), want=2)
            assert ("CMP_METHOD", 2.0) in [(m.param_id, m.param_value) for m in out if m.get_type() == "PARAM_VALUE"]
            assert "CMP: CMP_METHOD 0 -> 2 by 255/190 (off)" in [m.text for m in out if m.get_type() == "STATUSTEXT"]
        finally:
            intruder.close()
            gcs.close()
    finally:
        rc, _ = service.stop()
    assert rc == 0
