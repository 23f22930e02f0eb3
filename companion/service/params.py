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

Who may write (``WritePolicy``, applied by ``ParamTable.request``): with MAVLink 2 signing on,
only PARAM_SETs that arrived signed; without signing, only those from a system id listed in
``link.gcs_system_ids``.  Other writes get no reply at all (nothing to learn from, nothing to
flood with).  Every accepted change comes back with a STATUSTEXT text naming the parameter, the
old and new value and the sender, so the pilot sees it.

Rate limits (``TokenBucket``, time passed in by the caller, no clock here): PARAM_REQUEST_LIST
costs one PARAM_VALUE per parameter, so lists are answered at most ``LIST_BURST`` at once and
``LIST_RATE_PER_S`` on average; PARAM_SETs that rebuild the filter (``Effect.FILTER``) at most
``REBUILD_BURST`` at once and ``REBUILD_RATE_PER_S`` on average (a refused one is answered with
the old value and says "rate limited").
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np

from companion.config import Config, LinkConfig, self_calibration_problem
from companion.errors import ConfigError
from companion.estimator.geometry import check_layout
from companion.estimator.methods import Method
from companion.mavlink.messages import ParamSet
from companion.records import mutable_record, record

LIST_RATE_PER_S = 0.2
LIST_BURST = 3.0
REBUILD_RATE_PER_S = 1.0
REBUILD_BURST = 5.0


class Effect(enum.Enum):
    OUTPUTS = "outputs"
    FILTER = "filter"
    ALIGNMENT = "alignment"
    SERVICE = "service"


@record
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


# CMP_LAT above 90 deg: the latitude is not given (navigation.latitude_deg null).  A REAL32 cannot
# say "null", and NaN is refused like every non-finite value.
LATITUDE_NOT_GIVEN = 91.0


def _get_latitude(c: Config) -> float:
    lat = c.navigation.latitude_deg
    return LATITUDE_NOT_GIVEN if lat is None else lat


def _put_latitude(c: Config, v: float) -> Config:
    return replace(c, navigation=replace(c.navigation, latitude_deg=None if v > 90.0 else v))


_O, _F, _A, _S = Effect.OUTPUTS, Effect.FILTER, Effect.ALIGNMENT, Effect.SERVICE

PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec("CMP_METHOD", 0, len(Method) - 1, True, _F, lambda c: float(c.filter.method.code),
              lambda c, v: _f(c, method=Method.from_code(int(v))),
              "estimator: " + ", ".join(f"{m.code} {m.value}" for m in Method)),
    ParamSpec("CMP_OUT_HZ", 0.1, 1000.0, False, _O, lambda c: c.outputs.rate_hz,
              lambda c, v: _o(c, rate_hz=v), "attitude / HIGHRES_IMU rate, Hz (<= tick rate)"),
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
              lambda c, v: _o(c, odometry=bool(v)), "send ODOMETRY (attitude + covariance)"),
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
    ParamSpec("CMP_LAT", -90.0, LATITUDE_NOT_GIVEN, False, _F, _get_latitude, _put_latitude,
              "latitude for the Earth rate, deg (+ north; 91: not given; a GPS fix wins)"),
    ParamSpec("CMP_ALIGN_S", 0.05, 60.0, False, _A, lambda c: c.filter.align_s,
              lambda c, v: _f(c, align_s=v), "alignment length, s (next alignment)"),
    ParamSpec("CMP_STALE_S", 0.01, 60.0, False, _S, lambda c: c.service.stale_timeout_s,
              lambda c, v: _s(c, stale_timeout_s=v), "input stale after this long, s (failed after 10x)"),
    ParamSpec("CMP_MAX_REJ", 1, 100000, True, _S, lambda c: float(c.service.max_rejections),
              lambda c, v: _s(c, max_rejections=int(v)), "NIS rejections in a row before degraded"),
    ParamSpec("CMP_SELFCAL", 0, 1, True, _F, lambda c: float(c.filter.self_calibration),
              lambda c, v: _f(c, self_calibration=bool(v)),
              "in-flight self-calibration of the array (needs sensors.accel priors)"),
    ParamSpec("CMP_GYR_ERR", 0, 1, True, _F, lambda c: float(c.filter.gyro_error_states),
              lambda c, v: _f(c, gyro_error_states=bool(v)), "estimate the gyro scale and cross-axis errors"),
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
    return self_calibration_problem(f, cfg.sensors)


class TokenBucket:
    """``burst`` tokens, refilled at ``rate_per_s``; full at the first call.  Time is passed in."""

    def __init__(self, rate_per_s: float, burst: float) -> None:
        if not (rate_per_s > 0 and burst >= 1):
            raise ValueError(f"need rate_per_s > 0 and burst >= 1, got {rate_per_s}, {burst}")
        self.rate_per_s = rate_per_s
        self.burst = burst
        self._tokens = burst
        self._t_s: float | None = None

    def take(self, now_s: float, cost: float = 1.0) -> bool:
        if self._t_s is not None and now_s > self._t_s:
            self._tokens = min(self.burst, self._tokens + (now_s - self._t_s) * self.rate_per_s)
        if self._t_s is None or now_s > self._t_s:
            self._t_s = now_s
        if self._tokens >= cost:
            self._tokens -= cost
            return True
        return False


@record
class WritePolicy:
    """Who may change parameters (see the module docstring)."""

    signing: bool
    gcs_system_ids: tuple[int, ...]

    @staticmethod
    def for_link(link: LinkConfig) -> WritePolicy:
        signing = any(v is not None for v in (link.signing_key_hex, link.signing_key_file, link.signing_passphrase))
        return WritePolicy(signing, tuple(link.gcs_system_ids))

    def refusal(self, req: ParamSet) -> str | None:
        """Why ``req`` may not write (None: it may)."""
        if self.signing:
            return None if req.signed else "unsigned"
        if req.system_id not in self.gcs_system_ids:
            return f"system {req.system_id} not in link.gcs_system_ids"
        return None


@mutable_record
class PolicyCounters:
    refused_writes: int = 0  # by WritePolicy (no reply)
    rate_limited_sets: int = 0
    rate_limited_lists: int = 0


@record
class SetResult:
    accepted: bool
    index: int
    value: float  # the value in force afterwards (REAL32)
    effect: Effect | None  # None when refused or unchanged
    message: str | None  # why it was refused, or (request) the announcement of the change


class ParamTable:
    """The parameters over a Config: read by name or index, set with validation.

    ``set`` is the validated write itself; ``request`` is a received PARAM_SET, which also goes
    through the write policy and the rate limits and announces what it changed.
    """

    def __init__(self, cfg: Config, policy: WritePolicy | None = None) -> None:
        self.cfg = cfg
        self._index = {p.name: i for i, p in enumerate(PARAMS)}
        self.policy = policy or WritePolicy.for_link(cfg.link)
        self.policy_counters = PolicyCounters()
        self._lists = TokenBucket(LIST_RATE_PER_S, LIST_BURST)
        self._rebuilds = TokenBucket(REBUILD_RATE_PER_S, REBUILD_BURST)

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

    def admit_list(self, now_s: float) -> bool:
        """Whether to answer a PARAM_REQUEST_LIST now (one reply per parameter)."""
        if self._lists.take(now_s):
            return True
        self.policy_counters.rate_limited_lists += 1
        return False

    def request(self, req: ParamSet, now_s: float) -> SetResult | None:
        """A PARAM_SET as received: None means stay silent (unknown name, or a sender not allowed)."""
        index = self.index_of(req.name)
        if index is None:
            return None
        if self.policy.refusal(req) is not None:
            self.policy_counters.refused_writes += 1
            return None
        spec = PARAMS[index]
        old = self.value(index)
        if spec.effect is Effect.FILTER and float32(req.value) != old and not self._rebuilds.take(now_s):
            self.policy_counters.rate_limited_sets += 1
            return SetResult(False, index, old, None, f"{spec.name} {req.value:g}: rate limited")
        result = self.set(req.name, req.value)
        if result is None or not result.accepted or result.effect is None:
            return result
        text = f"{spec.name} {old:g} -> {result.value:g} by {req.system_id}/{req.component_id}"
        if spec.name == "CMP_METHOD":
            text += f" ({Method.from_code(int(result.value)).value})"
        return replace(result, message=text)
