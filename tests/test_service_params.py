"""The parameter table (ranges, validation, effects) and the PARAM protocol of the service."""

from __future__ import annotations

import contextlib
from dataclasses import replace
from typing import Any

import numpy as np
import pytest

from companion.config import Config
from companion.estimator.ekf import EkfEstimator
from companion.estimator.methods import Method
from companion.mavlink import messages as mm
from companion.mavlink.dialect import companion as dialect
from companion.service.loop import Service
from companion.service.params import PARAMS, Effect, ParamTable, float32


class FakeLink:
    """The parts of Link the service uses, in memory: inbox of parsed messages, outbox of sent ones."""

    def __init__(self) -> None:
        self.mav = dialect.MAVLink(None, srcSystem=1, srcComponent=191)
        self.inbox: list[Any] = []
        self.outbox: list[Any] = []
        self.packets_received = self.packets_sent = self.bad_packets = 0
        self.url = "fake"
        self.notices: list[str] = []  # problems that do not stop the link (as Link.notices)
        self.released_at: list[int] = []  # len(outbox) at each send_held

    def send(self, msg: Any) -> None:
        msg.pack(self.mav)
        self.outbox.append(msg)

    def send_fields(self, fields: mm.Fields) -> None:
        self.send(fields.message())

    def together(self) -> contextlib.AbstractContextManager[None]:
        return contextlib.nullcontext()

    def send_held(self) -> None:
        """Nothing is held (``together`` holds nothing here): where it was called is noted."""
        self.released_at.append(len(self.outbox))

    def dispatch(self, max_messages: int, on_message: Any, on_sample: Any = None, now_s: float = 0.0) -> int:
        out, self.inbox = self.inbox, []  # messages only
        for msg in out:
            on_message(msg)
        return len(out)

    def wait_readable(self, timeout_s: float) -> bool:
        return False


def wire(msg: Any, system: int = 255, component: int = 190) -> Any:
    tx = dialect.MAVLink(None, srcSystem=system, srcComponent=component)
    parsed = dialect.MAVLink(None).parse_char(msg.pack(tx))
    assert parsed is not None
    return parsed


def _gcs() -> Any:
    return dialect.MAVLink(None, srcSystem=255, srcComponent=190)


def _service(cfg: Config) -> tuple[Service, FakeLink]:
    link = FakeLink()
    clock = [100.0]
    svc = Service(cfg, link, clock=lambda: clock[0], log=lambda text: None)  # type: ignore[arg-type]
    return svc, link


def _exchange(svc: Service, link: FakeLink, *requests: Any) -> list[Any]:
    link.inbox.extend(wire(r) for r in requests)
    link.outbox.clear()
    svc._drain(100.0)
    svc._tick(100.0)
    return [m for m in link.outbox if m.get_type() in ("PARAM_VALUE", "STATUSTEXT")]


# ---------------------------------------------------------------------------------------------
# Table


def test_names_fit_mavlink_and_are_unique() -> None:
    names = [p.name for p in PARAMS]
    assert len(set(names)) == len(names)
    assert all(1 <= len(n) <= 16 and n.startswith("CMP_") and n.isupper() for n in names)
    assert all(p.lo <= p.hi for p in PARAMS)


def test_values_are_the_config_as_float32(default_cfg: Config) -> None:
    t = ParamTable(default_cfg)
    assert t.value(t.index_of("CMP_METHOD") or 0) == 0.0
    assert t.value(t.index_of("CMP_OUT_HZ")) == 50.0  # type: ignore[arg-type]
    i = t.index_of("cmp_gyr_nd")  # case-insensitive lookup
    assert i is not None and t.value(i) == float32(default_cfg.sensors.gyro.noise_density_rad_s_rthz)
    for i, spec in enumerate(PARAMS):
        assert spec.lo <= t.value(i) <= float32(spec.hi) * (1 + 1e-7), spec.name


def test_set_applies_and_reports_the_effect(default_cfg: Config) -> None:
    t = ParamTable(default_cfg)
    r = t.set("CMP_OUT_HZ", 25.0)
    assert r is not None and r.accepted and r.effect is Effect.OUTPUTS and r.value == 25.0
    assert t.cfg.outputs.rate_hz == 25.0
    r = t.set("CMP_METHOD", 1.0)
    assert r is not None and r.effect is Effect.FILTER and t.cfg.filter.method == "paper"
    r = t.set("CMP_ODOM", 0.0)
    assert r is not None and t.cfg.outputs.odometry is False
    r = t.set("CMP_STALE_S", 2.0)
    assert r is not None and r.effect is Effect.SERVICE and t.cfg.service.stale_timeout_s == 2.0
    r = t.set("CMP_ALIGN_S", 5.0)
    assert r is not None and r.effect is Effect.ALIGNMENT


def test_the_same_value_changes_nothing(default_cfg: Config) -> None:
    t = ParamTable(default_cfg)
    r = t.set("CMP_GYR_ND", default_cfg.sensors.gyro.noise_density_rad_s_rthz)
    assert r is not None and r.accepted and r.effect is None


@pytest.mark.parametrize(("name", "value", "why"), [
    ("CMP_OUT_HZ", 500.0, "tick rate"),  # within the range but above tick_hz
    ("CMP_OUT_HZ", 0.0, "out of range"),
    ("CMP_METHOD", 1.5, "integer"),
    ("CMP_METHOD", 3.0, "out of range"),
    ("CMP_WIN_S", 1e-4, "shorter than 1 sample"),
    ("CMP_GYR_ND", float("nan"), "not finite"),
])
def test_refused_values_keep_the_old_one(default_cfg: Config, name: str, value: float, why: str) -> None:
    t = ParamTable(default_cfg)
    i = t.index_of(name)
    assert i is not None
    before = t.value(i)
    r = t.set(name, value)
    assert r is not None and not r.accepted and r.effect is None
    assert r.value == before and t.value(i) == before and t.cfg is default_cfg
    assert r.message is not None and why in r.message and name in r.message


def test_paper_method_needs_radial_pairs(default_cfg: Config) -> None:
    from companion.config import Accelerometer, ArrayConfig

    # Turn pair C/D so C and D no longer share an axis: no longer three radial pairs.
    acc = list(default_cfg.array.accelerometers)
    acc[3] = Accelerometer("D", acc[3].position_b_m, (0.0, 0.0, 1.0))
    cfg = replace(default_cfg, array=ArrayConfig(tuple(acc)))
    t = ParamTable(cfg)
    r = t.set("CMP_METHOD", 1.0)
    assert r is not None and not r.accepted  # the layout check refuses it with its own explanation
    assert r.message is not None and r.message.startswith("CMP_METHOD 1:") and "pair" in r.message
    assert t.cfg.filter.method == "ekf"


def test_unknown_name_is_none(default_cfg: Config) -> None:
    assert ParamTable(default_cfg).set("CMP_NOPE", 1.0) is None


# ---------------------------------------------------------------------------------------------
# Protocol


def test_request_list_sends_every_parameter_with_index_and_count(default_cfg: Config) -> None:
    svc, link = _service(default_cfg)
    out = _exchange(svc, link, mm.encode_param_request_list(_gcs(), 1, 191))
    values = [m for m in out if m.get_type() == "PARAM_VALUE"]
    assert [m.param_index for m in values] == list(range(len(PARAMS)))
    assert {m.param_count for m in values} == {len(PARAMS)}
    assert [m.param_id for m in values] == [p.name for p in PARAMS]
    assert all(m.get_srcSystem() == 1 and m.get_srcComponent() == 191 for m in values)


@pytest.mark.parametrize(("system", "component", "answered"), [
    (1, 191, True), (0, 0, True), (1, 0, True), (0, 191, True), (1, 1, False), (2, 191, False)])
def test_only_requests_for_us_are_answered(default_cfg: Config, system: int, component: int,
                                           answered: bool) -> None:
    svc, link = _service(default_cfg)
    out = _exchange(svc, link, mm.encode_param_request_read(_gcs(), system, component, "CMP_OUT_HZ"))
    assert bool(out) is answered


def test_read_by_name_and_by_index(default_cfg: Config) -> None:
    svc, link = _service(default_cfg)
    (by_name,) = _exchange(svc, link, mm.encode_param_request_read(_gcs(), 1, 191, "CMP_DRIFT_HZ"))
    assert (by_name.param_id, by_name.param_value) == ("CMP_DRIFT_HZ", 10.0)
    (by_index,) = _exchange(svc, link, mm.encode_param_request_read(_gcs(), 1, 191, "", by_name.param_index))
    assert by_index.param_id == "CMP_DRIFT_HZ"
    assert _exchange(svc, link, mm.encode_param_request_read(_gcs(), 1, 191, "CMP_NOPE")) == []
    assert _exchange(svc, link, mm.encode_param_request_read(_gcs(), 1, 191, "", 999)) == []


def test_set_replies_with_the_new_value_and_applies_it(default_cfg: Config) -> None:
    svc, link = _service(default_cfg)
    out = _exchange(svc, link, mm.encode_param_set(_gcs(), 1, 191, "CMP_OUT_HZ", 25.0))
    (reply,) = [m for m in out if m.get_type() == "PARAM_VALUE"]
    assert (reply.param_id, reply.param_value) == ("CMP_OUT_HZ", 25.0)
    # Every accepted change is announced.
    assert [m.text for m in out if m.get_type() == "STATUSTEXT"] == ["CMP: CMP_OUT_HZ 50 -> 25 by 255/190"]
    assert svc.publisher.outputs.rate_hz == 25.0 and svc.cfg.outputs.rate_hz == 25.0
    assert svc.publisher._out.period_s == pytest.approx(0.04)


def test_out_of_range_set_replies_unchanged_with_a_statustext(default_cfg: Config) -> None:
    svc, link = _service(default_cfg)
    out = _exchange(svc, link, mm.encode_param_set(_gcs(), 1, 191, "CMP_OUT_HZ", 5000.0))
    texts = [m for m in out if m.get_type() == "STATUSTEXT"]
    values = [m for m in out if m.get_type() == "PARAM_VALUE"]
    assert len(values) == 1 and values[0].param_value == 50.0
    assert len(texts) == 1 and "CMP_OUT_HZ" in texts[0].text and texts[0].severity == dialect.MAV_SEVERITY_WARNING
    assert svc.cfg.outputs.rate_hz == 50.0


def test_set_of_an_unknown_name_is_ignored(default_cfg: Config) -> None:
    svc, link = _service(default_cfg)
    assert _exchange(svc, link, mm.encode_param_set(_gcs(), 1, 191, "CMP_NOPE", 1.0)) == []


def test_filter_parameters_rebuild_the_running_filter_keeping_the_bias(default_cfg: Config) -> None:
    from companion.ingest.grid import GridBlock

    svc, link = _service(default_cfg)
    eng = svc.engine
    fs = default_cfg.filter.sample_rate_hz
    n = int(3 * fs)
    t = (np.arange(n) * 200).astype(np.int64)
    rng = np.random.default_rng(5)
    bias = np.array([0.01, -0.02, 0.005])
    g = bias + rng.normal(0, 1e-3, (n, 3))
    a = np.tile([0.0, 0.0, 0.0, 0.0, 9.80665, 9.80665], (n, 1)) * np.array([1, 1, 1, 1, -1, -1])
    eng.feed([GridBlock(t, g, a, np.zeros(n, dtype=bool), True)], t[::5], np.tile([0, 0, -9.80665], (n // 5, 1)), [])
    assert eng.driver is not None and eng.last_start is not None and eng.last_start.at_rest
    before = eng.estimate().gyro_bias_rad_s.copy()
    np.testing.assert_allclose(before, bias, atol=2e-4)
    _exchange(svc, link, mm.encode_param_set(_gcs(), 1, 191, "CMP_GYR_ND", 2e-4))
    assert eng.counters.rebuilds == 1 and eng.driver is not None
    assert isinstance(eng.driver.estimator, EkfEstimator)
    assert eng.driver.estimator.settings.gyro.density_rad_s_rthz == pytest.approx(2e-4)
    np.testing.assert_allclose(eng.estimate().gyro_bias_rad_s, before, atol=1e-12)  # whole state kept
    _exchange(svc, link, mm.encode_param_set(_gcs(), 1, 191, "CMP_METHOD", 1.0))
    assert eng.driver is not None and eng.driver.estimator.method is Method.PAPER
    np.testing.assert_allclose(eng.estimate().gyro_bias_rad_s, before, atol=1e-9)  # bias seeded across methods
    _exchange(svc, link, mm.encode_param_set(_gcs(), 1, 191, "CMP_METHOD", 2.0))
    assert eng.driver is not None and eng.driver.estimator.method is Method.OFF
    assert not np.any(eng.estimate().gyro_bias_rad_s)
