"""The tunable settings as MAVLink parameters (PARAM protocol: MAVProxy, QGroundControl).

Every parameter is a REAL32 on the wire (PARAM_VALUE carries float32), named ``CMP_*`` (at most
16 characters), with a range and an effect saying what the service must redo when it changes:

* ``OUTPUTS``: output rates and switches, applied on the next tick;
* ``FILTER``: estimator settings, the running filter is rebuilt keeping its estimate (the whole
  state when the method keeps its state shape, else the gyro bias);
* ``ALIGNMENT``: used at the next alignment;
* ``SERVICE``: health thresholds, applied on the next tick.

A value outside the range (or not an integer where one is needed, or a combination the config
would reject, e.g. a window shorter than one sample or the paper method on a layout without
radial pairs) is refused: the table keeps the old value, the service replies with it and a
STATUSTEXT saying why.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from companion.config import Config
from companion.errors import ConfigError
from companion.estimator.geometry import check_layout
from companion.estimator.methods import Method


class Effect(enum.Enum):
    OUTPUTS = "outputs"
    FILTER = "filter"
    ALIGNMENT = "alignment"
    SERVICE = "service"


@dataclass(frozen=True, slots=True)
class ParamSpec:
    name: str
    lo: float
    hi: float
    integer: bool
    effect: Effect
    get: Callable[[Config], float]
    put: Callable[[Config, float], Config]
    doc: str


def _f(c: Config, **kw: Any) -> Config:
    return replace(c, filter=replace(c.filter, **kw))


def _o(c: Config, **kw: Any) -> Config:
    return replace(c, outputs=replace(c.outputs, **kw))


def _g(c: Config, **kw: Any) -> Config:
    return replace(c, sensors=replace(c.sensors, gyro=replace(c.sensors.gyro, **kw)))


def _a(c: Config, **kw: Any) -> Config:
    return replace(c, sensors=replace(c.sensors, accel=replace(c.sensors.accel, **kw)))


def _s(c: Config, **kw: Any) -> Config:
    return replace(c, service=replace(c.service, **kw))


_O, _F, _A, _S = Effect.OUTPUTS, Effect.FILTER, Effect.ALIGNMENT, Effect.SERVICE

PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec("CMP_METHOD", 0, len(Method) - 1, True, _F, lambda c: float(c.filter.method.code),
              lambda c, v: _f(c, method=Method.from_code(int(v))),
              "estimator: " + ", ".join(f"{m.code} {m.value}" for m in Method)),
    ParamSpec("CMP_OUT_HZ", 0.1, 1000.0, False, _O, lambda c: c.outputs.rate_hz,
              lambda c, v: _o(c, rate_hz=v), "attitude / HIGHRES_IMU / ODOMETRY rate, Hz (<= tick rate)"),
    ParamSpec("CMP_DRIFT_HZ", 0.1, 1000.0, False, _O, lambda c: c.outputs.drift_estimate_rate_hz,
              lambda c, v: _o(c, drift_estimate_rate_hz=v), "GYRO_DRIFT_ESTIMATE rate, Hz (<= tick rate)"),
    ParamSpec("CMP_OUT_ATTQ", 0, 1, True, _O, lambda c: float(c.outputs.attitude_quaternion),
              lambda c, v: _o(c, attitude_quaternion=bool(v)), "send ATTITUDE_QUATERNION"),
    ParamSpec("CMP_OUT_ATT", 0, 1, True, _O, lambda c: float(c.outputs.attitude),
              lambda c, v: _o(c, attitude=bool(v)), "send ATTITUDE"),
    ParamSpec("CMP_OUT_IMU", 0, 1, True, _O, lambda c: float(c.outputs.highres_imu),
              lambda c, v: _o(c, highres_imu=bool(v)), "send HIGHRES_IMU with the corrected gyro"),
    ParamSpec("CMP_OUT_IMU_ID", 0, 255, True, _O, lambda c: float(c.outputs.highres_imu_id),
              lambda c, v: _o(c, highres_imu_id=int(v)), "HIGHRES_IMU id of the corrected gyro"),
    ParamSpec("CMP_OUT_DRIFT", 0, 1, True, _O, lambda c: float(c.outputs.drift_estimate),
              lambda c, v: _o(c, drift_estimate=bool(v)), "send GYRO_DRIFT_ESTIMATE"),
    ParamSpec("CMP_ODOM", 0, 1, True, _O, lambda c: float(c.outputs.odometry),
              lambda c, v: _o(c, odometry=bool(v)), "send ODOMETRY (attitude and rates only)"),
    ParamSpec("CMP_GYR_ND", 1e-7, 0.1, False, _F, lambda c: c.sensors.gyro.noise_density_rad_s_rthz,
              lambda c, v: _g(c, noise_density_rad_s_rthz=v), "gyro noise density, rad/s/sqrt(Hz)"),
    ParamSpec("CMP_GYR_BIAS", 1e-9, 1.0, False, _F, lambda c: c.sensors.gyro.bias_sigma_rad_s,
              lambda c, v: _g(c, bias_sigma_rad_s=v), "gyro turn-on bias 1-sigma, rad/s (prior)"),
    ParamSpec("CMP_GYR_MK_SIG", 1e-9, 1.0, False, _F, lambda c: c.sensors.gyro.markov_sigma_rad_s,
              lambda c, v: _g(c, markov_sigma_rad_s=v), "gyro Gauss-Markov drift 1-sigma, rad/s"),
    ParamSpec("CMP_GYR_MK_TAU", 0.1, 1e5, False, _F, lambda c: c.sensors.gyro.markov_tau_s,
              lambda c, v: _g(c, markov_tau_s=v), "gyro Gauss-Markov time constant, s"),
    ParamSpec("CMP_ACC_ND", 1e-6, 1.0, False, _F, lambda c: c.sensors.accel.noise_density_m_s2_rthz,
              lambda c, v: _a(c, noise_density_m_s2_rthz=v), "accelerometer noise density, m/s^2/sqrt(Hz)"),
    ParamSpec("CMP_ACC_BIAS", 1e-9, 10.0, False, _F, lambda c: c.sensors.accel.bias_sigma_m_s2,
              lambda c, v: _a(c, bias_sigma_m_s2=v), "accelerometer turn-on bias 1-sigma, m/s^2 (prior)"),
    ParamSpec("CMP_ACC_MK_SIG", 1e-9, 10.0, False, _F, lambda c: c.sensors.accel.markov_sigma_m_s2,
              lambda c, v: _a(c, markov_sigma_m_s2=v), "accelerometer Gauss-Markov drift 1-sigma, m/s^2"),
    ParamSpec("CMP_ACC_MK_TAU", 0.1, 1e5, False, _F, lambda c: c.sensors.accel.markov_tau_s,
              lambda c, v: _a(c, markov_tau_s=v), "accelerometer Gauss-Markov time constant, s"),
    ParamSpec("CMP_WIN_S", 1e-4, 1.0, False, _F, lambda c: c.filter.window_s,
              lambda c, v: _f(c, window_s=v), "filter window (one batched update), s"),
    ParamSpec("CMP_NIS_P", 0.5, 0.9999999, False, _F, lambda c: c.filter.nis_gate_probability,
              lambda c, v: _f(c, nis_gate_probability=v), "NIS outlier gate, chi-square probability"),
    ParamSpec("CMP_PAP_RATE", 0.01, 10.0, False, _F, lambda c: c.filter.paper_nominal_rate_rad_s,
              lambda c, v: _f(c, paper_nominal_rate_rad_s=v), "paper method: nominal rate, rad/s"),
    ParamSpec("CMP_ALIGN_S", 0.05, 60.0, False, _A, lambda c: c.filter.align_s,
              lambda c, v: _f(c, align_s=v), "alignment length, s (next alignment)"),
    ParamSpec("CMP_STALE_S", 0.01, 60.0, False, _S, lambda c: c.service.stale_timeout_s,
              lambda c, v: _s(c, stale_timeout_s=v), "input stale after this long, s (failed after 10x)"),
    ParamSpec("CMP_MAX_REJ", 1, 100000, True, _S, lambda c: float(c.service.max_rejections),
              lambda c, v: _s(c, max_rejections=int(v)), "NIS rejections in a row before degraded"),
)


def float32(value: float) -> float:
    """The value a REAL32 parameter can carry."""
    return float(np.float32(value))


def _check(cfg: Config) -> str | None:
    """Cross-field rules of the config (as config.py applies them at load), or None when fine."""
    f = cfg.filter
    if f.window_s * f.sample_rate_hz < 1:
        return f"window shorter than 1 sample at {f.sample_rate_hz:g} Hz"
    tick = cfg.service.tick_hz
    if cfg.outputs.rate_hz > tick or cfg.outputs.drift_estimate_rate_hz > tick:
        return f"rate above the tick rate {tick:g} Hz"
    try:
        check_layout(cfg.array.positions_b_m, cfg.array.axes_b, method=f.method)
    except ConfigError as exc:
        return str(exc)
    return None


@dataclass(frozen=True, slots=True)
class SetResult:
    accepted: bool
    index: int
    value: float  # the value in force afterwards (REAL32)
    effect: Effect | None  # None when refused or unchanged
    message: str | None  # why it was refused


class ParamTable:
    """The parameters over a Config: read by name or index, set with validation."""

    def __init__(self, cfg: Config) -> None:
        self.cfg = cfg
        self._index = {p.name: i for i, p in enumerate(PARAMS)}

    @property
    def count(self) -> int:
        return len(PARAMS)

    def name(self, index: int) -> str:
        return PARAMS[index].name

    def index_of(self, name: str) -> int | None:
        return self._index.get(name.upper())

    def value(self, index: int) -> float:
        return float32(PARAMS[index].get(self.cfg))

    def set(self, name: str, value: float) -> SetResult | None:
        """Validate and apply; None for an unknown name (the PARAM protocol ignores those)."""
        index = self.index_of(name)
        if index is None:
            return None
        spec = PARAMS[index]
        v = float(value)
        refusal: str | None = None
        if not math.isfinite(v):
            refusal = "not finite"
        elif spec.integer and v != round(v):
            refusal = "must be an integer"
        elif not spec.lo <= v <= spec.hi:
            refusal = f"out of range {spec.lo:g}..{spec.hi:g}"
        if refusal is None:
            new_cfg = spec.put(self.cfg, float(round(v)) if spec.integer else v)
            refusal = _check(new_cfg)
        if refusal is not None:
            return SetResult(False, index, self.value(index), None, f"{spec.name} {v:g}: {refusal}")
        if float32(spec.get(new_cfg)) == self.value(index):
            return SetResult(True, index, self.value(index), None, None)
        self.cfg = new_cfg
        return SetResult(True, index, self.value(index), spec.effect, None)
