"""Decoders under hostile content: every bad value is a MessageError with a reason, never a traceback."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from companion.config import Config
from companion.errors import InputDataError
from companion.ingest.inputs import InputRouter
from companion.mavlink import messages as cm
from companion.mavlink.dialect import companion as dialect
from companion.mavlink.tlog import TlogWriter

INF, NAN = math.inf, math.nan
ALL_UPDATED = 0x3F  # x/y/z acc and x/y/z gyro


def _wire(msg: Any, src: tuple[int, int] = (7, 9)) -> Any:
    tx = dialect.MAVLink(None, srcSystem=src[0], srcComponent=src[1])
    (parsed,) = dialect.MAVLink(None).parse_buffer(msg.pack(tx))
    return parsed


def _mav() -> Any:
    return dialect.MAVLink(None)


def _highres(t_us: int = 1000, acc: tuple[float, float, float] = (0.0, 0.0, -9.8),
             gyro: tuple[float, float, float] = (0.01, 0.0, 0.0), updated: int = ALL_UPDATED) -> Any:
    return _mav().highres_imu_encode(t_us, *acc, *gyro, NAN, NAN, NAN, NAN, NAN, NAN, NAN, updated, 0)


def _hostile() -> list[tuple[Any, str]]:
    mav = _mav()
    return [
        (mav.attitude_encode(10, INF, 0.0, 0.0, 0.0, 0.0, 0.0), "non_finite"),
        (mav.attitude_encode(10, 0.0, NAN, 0.0, 0.0, 0.0, 0.0), "non_finite"),
        (mav.attitude_encode(10, 0.0, 0.0, -INF, 0.0, 0.0, 0.0), "non_finite"),
        (mav.attitude_quaternion_encode(10, NAN, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, (0.0,) * 4), "non_finite"),
        (mav.attitude_quaternion_encode(10, INF, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, (0.0,) * 4), "non_finite"),
        (_highres(t_us=2**63), "time_range"),
        (_highres(t_us=2**64 - 1), "time_range"),
        (_highres(gyro=(NAN, 0.0, 0.0)), "non_finite"),
        (_highres(gyro=(0.0, INF, 0.0)), "non_finite"),
        (mav.accel_array_encode(2**63, 200, 6, 10, [0.0] * 60), "time_range"),
        (mav.accel_array_encode(0, 200, 13, 1, [0.0] * 60), "shape"),
        (mav.gyro_drift_estimate_encode(2**63 + 5, (0.0,) * 3, (0.0,) * 3, (0.0,) * 3, 1.0, 0, 0),
         "time_range"),
    ]


@pytest.mark.parametrize("index", range(len(_hostile())))
def test_hostile_values_raise_message_error_with_reason(index: int) -> None:
    msg, reason = _hostile()[index]
    wired = _wire(msg)
    for decode in (cm.decode, cm.decode_stream):
        with pytest.raises(cm.MessageError) as info:
            decode(wired)
        assert info.value.reason == reason
        assert "7/9" in str(info.value) or reason == "shape" or msg.get_type().startswith("ATTITUDE")


def test_malformed_counter_counts_by_reason() -> None:
    counter = cm.MalformedCounter(keep=2)
    for msg, _ in _hostile():
        try:
            cm.decode_stream(_wire(msg))
        except cm.MessageError as exc:
            counter.add(exc)
    assert counter.total == len(_hostile())
    assert counter.by_reason == {"non_finite": 7, "time_range": 4, "shape": 1}
    assert len(counter.first) == 2


def test_highres_accel_unflagged_or_nan_is_not_used() -> None:
    gyro_only = ALL_UPDATED & ~0x07  # gyro bits only
    for msg in (_highres(updated=gyro_only), _highres(acc=(NAN, NAN, NAN)),
                _highres(acc=(0.0, INF, -9.8))):
        s = cm.decode(_wire(msg))
        assert isinstance(s, cm.ImuSample)
        assert s.accel_valid is False and all(math.isnan(a) for a in s.accel_b_m_s2)
        assert s.omega_b_rad_s == pytest.approx((0.01, 0.0, 0.0))
    good = cm.decode(_wire(_highres()))
    assert isinstance(good, cm.ImuSample) and good.accel_valid and good.accel_b_m_s2[2] == pytest.approx(-9.8)


def test_router_keeps_unmeasured_fc_accel_out_of_alignment(default_cfg: Config) -> None:
    router = InputRouter(default_cfg)
    gyro_only = ALL_UPDATED & ~0x07
    for k, updated in enumerate((ALL_UPDATED, gyro_only, ALL_UPDATED)):
        s = cm.decode(_wire(_highres(t_us=1000 * (k + 1), updated=updated), src=(1, 1)))
        assert s is not None
        router.route(s, 0.0)
    inp = router.collect()
    assert inp.gyro_t_us.tolist() == [1000, 2000, 3000]  # every gyro sample is used
    t, f = inp.fc_accel()
    assert t.tolist() == [1000, 3000] and np.all(np.isfinite(f))


def test_replay_tlog_survives_hostile_packets(tmp_path: Path) -> None:
    from companion.replay.tlog import replay_tlog

    path = tmp_path / "hostile.tlog"
    tx = dialect.MAVLink(None, srcSystem=1, srcComponent=1)
    with TlogWriter(path) as w:
        for i, (msg, _) in enumerate(_hostile()):
            w.write(1_700_000_000_000_000 + 4 * i, msg.pack(tx))
    # Nothing usable in it: a one-line input error, not a traceback from math.cos(inf).
    with pytest.raises(InputDataError, match="no aligned samples"):
        replay_tlog(str(path), None, None, None, None)
