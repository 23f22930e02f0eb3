"""YAML configuration → frozen, validated dataclasses.

Every error names the key it is about (``filter.sample_rate_hz: must be > 0, got -5``).  Only the
sections ``array``, ``sensors`` and ``filter`` are needed; every other section has defaults.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from companion.errors import ConfigError
from companion.estimator.methods import Method
from companion.records import record

GYRO_MESSAGES = ("HIGHRES_IMU", "RAW_IMU", "SCALED_IMU", "SCALED_IMU2", "SCALED_IMU3")
ACCEL_MESSAGES = ("ACCEL_ARRAY", "HIGHRES_IMU", "RAW_IMU", "SCALED_IMU", "SCALED_IMU2", "SCALED_IMU3")
# Which autopilot the ODOMETRY output is shaped for (frames, estimator type); none = no ODOMETRY.
AUTOPILOTS = ("ardupilot", "px4", "none")
# ArduPilot's EKF3 keeps at most one external-nav sample per 20 ms (extNavIntervalMin_ms).
ODOMETRY_MAX_RATE_HZ = 50.0


# --------------------------------------------------------------------------------------------
# Dataclasses


@record
class Accelerometer:
    """One single-axis accelerometer: where it is and what it senses (body FRD)."""

    name: str
    position_b_m: tuple[float, float, float]
    axis_b: tuple[float, float, float]  # unit vector (normalised at load)
    # Reading = scale · axis_bᵀ(specific force at the sensor) + bias_m_s2 (+ turn-on bias, noise):
    # what `companion calibrate` fits.  The estimator input undoes both
    # (companion.estimator.calibration.correct_array) before projecting.
    scale: float = 1.0
    bias_m_s2: float = 0.0


@record
class ArrayConfig:
    accelerometers: tuple[Accelerometer, ...]

    @property
    def positions_b_m(self) -> np.ndarray:
        """(m, 3) positions from the reference point O, body FRD, m."""
        return np.array([a.position_b_m for a in self.accelerometers], dtype=float)

    @property
    def axes_b(self) -> np.ndarray:
        """(m, 3) unit sensing axes, body FRD."""
        return np.array([a.axis_b for a in self.accelerometers], dtype=float)

    @property
    def scales(self) -> np.ndarray:
        """(m,) scale factors (1 = as the axis says)."""
        return np.array([a.scale for a in self.accelerometers], dtype=float)

    @property
    def biases_m_s2(self) -> np.ndarray:
        """(m,) calibrated offsets, m/s²."""
        return np.array([a.bias_m_s2 for a in self.accelerometers], dtype=float)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(a.name for a in self.accelerometers)


@record
class GyroModel:
    noise_density_rad_s_rthz: float
    bias_sigma_rad_s: float
    markov_sigma_rad_s: float
    markov_tau_s: float
    # Simulation-only imperfections (ignored by the filter).
    quantisation_rad_s: float = 0.0
    saturation_rad_s: float = math.inf
    # ω_gyro = (I + K) ω_ib + G f + b + n: 1σ of the per-axis scale errors (diagonal of K), of the
    # cross-axis terms (off-diagonal of K, rad) and of each entry of G (rad/s per m/s²).  The
    # simulator draws its truth gyro from them; they are the priors of gyro error states.
    scale_factor_sigma: float = 0.0
    misalignment_sigma_rad: float = 0.0
    g_sensitivity_sigma_rad_s_per_m_s2: float = 0.0


@record
class AccelModel:
    noise_density_m_s2_rthz: float
    bias_sigma_m_s2: float
    markov_sigma_m_s2: float
    markov_tau_s: float
    # Each channel's scale error and axis tilt (1σ, rad): what the simulator draws its truth array
    # from, and the priors of the self-calibration states (filter.self_calibration).
    scale_factor_sigma: float = 0.0
    misalignment_sigma_rad: float = 0.0


@record
class SensorsConfig:
    gyro: GyroModel
    accel: AccelModel


@record
class FilterConfig:
    method: Method = Method.EKF
    sample_rate_hz: float = 5000.0
    # Length of one batched update (docs/design.md §4.6): the filter linearises once per window.
    window_s: float = 0.05
    # Half width of the centred least-squares derivative of the gyro used for ω̇ (zero phase).
    derivative_half_window_s: float = 0.025
    # Windows whose NIS exceeds this chi-square quantile are rejected (outlier gate).
    nis_gate_probability: float = 0.999999
    # Alignment at rest: average the gyro over this long to seed the bias.
    align_s: float = 2.0
    # `paper` method: the rate at which its constant measurement noise is evaluated.
    paper_nominal_rate_rad_s: float = 0.3
    # `ekf`: estimate the gyro's scale and cross-axis errors (states E, priors from
    # sensors.gyro.scale_factor_sigma and misalignment_sigma_rad; none when both are 0).
    gyro_error_states: bool = True
    # `ekf`: in-flight self-calibration of the array (docs/design.md §4.14): states for the leak of
    # specific force into y and the channels' scale errors, priors sensors.accel.scale_factor_sigma
    # and misalignment_sigma_rad.
    self_calibration: bool = False


@record
class NavigationConfig:
    # Latitude of the flight (deg, + north), for the Earth rate the strapdown removes
    # (7.3e-5 rad/s · (cos φ, 0, −sin φ) in NED).  A GLOBAL_POSITION_INT or GPS_RAW_INT fix from
    # the autopilot takes precedence.  None: not known, the navigation frame is taken as inertial.
    latitude_deg: float | None = None
    # 1σ of the flight controller's own roll/pitch and heading when the filter aligns to its
    # ATTITUDE (deg): the start of the filter's attitude covariance, and so of ODOMETRY's.
    # Without an ATTITUDE the heading is unknown (σ = π/√3) and the tilt is the accelerometer
    # bias over g.
    reference_tilt_sigma_deg: float = 0.5
    reference_yaw_sigma_deg: float = 3.0


@record
class LinkConfig:
    url: str = "udpin:0.0.0.0:14550"
    baud: int = 921600
    system_id: int = 1
    component_id: int = 191
    signing_key_hex: str | None = None  # 64 hex characters = 32-byte MAVLink 2 signing key
    signing_key_file: str | None = None  # file of 64 hex characters or 32 bytes, mode 600
    signing_passphrase: str | None = None  # hashed with SHA-256 into the key, as MAVProxy does
    # Where the signing timestamp is kept across restarts (written at least once a minute).
    signing_timestamp_file: str | None = None
    tlog: str | None = None
    # Without signing, PARAM_SET is obeyed only from these system ids (255: MAVProxy, QGC).
    gcs_system_ids: tuple[int, ...] = (255,)


@record
class GyroSource:
    message: str = "HIGHRES_IMU"
    system_id: int = 1
    component_id: int = 1
    imu_id: int = 0  # HIGHRES_IMU `id` / RAW_IMU `id` extension


@record
class ChannelSource:
    """One accelerometer channel read from one axis of a standard IMU message."""

    message: str
    imu_id: int
    field: str  # xacc | yacc | zacc


@record
class AccelSource:
    message: str = "ACCEL_ARRAY"
    system_id: int = 1
    component_id: int | None = None  # None = any component
    channels: tuple[ChannelSource, ...] = ()  # only for standard IMU messages
    # Residual delay of the array's samples against the gyro's, s (positive: the array's stamps
    # are late): subtracted when the array is put into the flight controller's time base.
    delay_s: float = 0.0
    # Estimate that delay from the data and compensate it once it is known (docs/design.md §7.5).
    estimate_delay: bool = True


@record
class InputsConfig:
    gyro: GyroSource = field(default_factory=GyroSource)
    accel: AccelSource = field(default_factory=AccelSource)


@record
class OutputsConfig:
    rate_hz: float = 50.0
    attitude_quaternion: bool = True
    attitude: bool = True
    highres_imu: bool = True
    highres_imu_id: int = 9
    drift_estimate: bool = True
    drift_estimate_rate_hz: float = 10.0
    # ODOMETRY (external yaw for the autopilot): sent when `odometry` is on and `autopilot` is
    # not "none"; its rate is at most ODOMETRY_MAX_RATE_HZ (ArduPilot drops anything closer).
    odometry: bool = True
    # 25 Hz: every other tick of the 50 Hz outputs, so ODOMETRY needs no estimator advance of its own.
    odometry_rate_hz: float = 25.0
    autopilot: str = "ardupilot"


@record
class ServiceConfig:
    tick_hz: float = 200.0
    # A stream silent for this long makes the service degraded (then failed after 10x).
    stale_timeout_s: float = 0.5
    state_file: str | None = None
    state_save_interval_s: float = 10.0
    # A state file older than this is not resumed (s; the bias drifts with time and temperature).
    state_max_age_s: float = 7 * 86400.0
    # Where the health is written about once a second for `companion health` (container HEALTHCHECK).
    status_file: str | None = None
    # This many NIS-gate rejections in a row (one per filter window) make the service degraded.
    max_rejections: int = 25
    # DEGRADED returns to RUNNING after this long without a degrading condition.
    recover_s: float = 1.0
    # More than this fraction of the samples of the last second dropped (lost, late, refused)
    # makes the service degraded.  A few lost packets are bridged on the grid and cost nothing:
    # degrading on every one kept a link with 1 % loss DEGRADED for good.
    max_drop_fraction: float = 0.05
    # Accelerometer gaps up to this long are bridged for the filter; longer ones are crossed on
    # the gyro alone (the filter is restarted after them, keeping its estimate).
    max_gap_fill_s: float = 0.02
    # Between ticks, wait on the link and drain every datagram as it arrives (True), or drain
    # once per tick (False).  Outputs are published on ticks either way, so their latency is
    # nearly the same; draining on arrival costs a wake-up per datagram (measured +5 % of a core
    # at 1.5 k datagrams/s on a 2-core VM).
    drain_on_arrival: bool = False
    # Without drain_on_arrival: also drain this long before each deadline (s; 0, the default: no
    # early wake-up), and run a filter window the samples then complete, so the tick itself drains
    # only what came in since.  Each early wake-up costs more CPU than its work on the benchmark
    # machine (the caches are cold after a sleep); drain_before_outputs keeps the latency without it.
    early_drain_s: float = 0.0
    # With early_drain_s: the early drain before every deadline (True), or only before those at
    # which a filter window will be complete, forecast from the sample counts (False).
    early_drain_every_tick: bool = True
    # When a tick's advance ran a filter window: drain again and advance over what came in
    # meanwhile, so that the outputs carry the samples that arrived while the window ran (the
    # output latency is the tick's work after its newest sample arrived; docs/design.md §7.1).
    drain_before_outputs: bool = True
    # Skip the ticks at which nothing is due (no output, estimator update, heartbeat, status or
    # save): the loop then wakes ~60 times a second instead of tick_hz, on the same deadline grid
    # (not with drain_on_arrival, which waits on the link between deadlines anyway).
    skip_idle_ticks: bool = True


@record
class Config:
    array: ArrayConfig
    sensors: SensorsConfig
    filter: FilterConfig
    link: LinkConfig = field(default_factory=LinkConfig)
    inputs: InputsConfig = field(default_factory=InputsConfig)
    outputs: OutputsConfig = field(default_factory=OutputsConfig)
    service: ServiceConfig = field(default_factory=ServiceConfig)
    navigation: NavigationConfig = field(default_factory=NavigationConfig)

    def with_method(self, method: str) -> Config:
        try:
            m = Method.parse(method)
        except ValueError as exc:
            raise ConfigError(f"filter.method: {exc}") from None
        return replace(self, filter=replace(self.filter, method=m))


# --------------------------------------------------------------------------------------------
# Parsing helpers: each takes the key path so its error names it.


def _mapping(value: Any, key: str) -> Mapping[str, Any]:
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise ConfigError(f"{key}: must be a mapping, got {type(value).__name__}")
    return value


def _number(value: Any, key: str, *, minimum: float | None = None, strict: bool = False,
            allow_inf: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(f"{key}: must be a number, got {value!r}")
    number = float(value)
    if math.isnan(number) or (math.isinf(number) and not allow_inf):
        raise ConfigError(f"{key}: must be finite, got {value!r}")
    if minimum is not None:
        if strict and not number > minimum:
            raise ConfigError(f"{key}: must be > {minimum:g}, got {value!r}")
        if not strict and number < minimum:
            raise ConfigError(f"{key}: must be >= {minimum:g}, got {value!r}")
    return number


def _integer(value: Any, key: str, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(f"{key}: must be an integer, got {value!r}")
    if not lo <= value <= hi:
        raise ConfigError(f"{key}: must be in [{lo}, {hi}], got {value}")
    return value


def _boolean(value: Any, key: str) -> bool:
    if not isinstance(value, bool):
        raise ConfigError(f"{key}: must be true or false, got {value!r}")
    return value


def _choice(value: Any, key: str, choices: tuple[str, ...]) -> str:
    if not isinstance(value, str) or value not in choices:
        raise ConfigError(f"{key}: must be one of {', '.join(choices)}, got {value!r}")
    return value


def _vector3(value: Any, key: str) -> tuple[float, float, float]:
    if not isinstance(value, list | tuple) or len(value) != 3:
        raise ConfigError(f"{key}: must be a list of 3 numbers, got {value!r}")
    x, y, z = (_number(v, f"{key}[{i}]") for i, v in enumerate(value))
    return (x, y, z)


def _unknown_keys(section: Mapping[str, Any], key: str, allowed: set[str]) -> None:
    unknown = sorted(set(section) - allowed)
    if unknown:
        raise ConfigError(f"{key}.{unknown[0]}: unknown key (allowed: {', '.join(sorted(allowed))})")


def _require(section: Mapping[str, Any], key: str, name: str) -> Any:
    if name not in section:
        raise ConfigError(f"{key}.{name}: required key is missing" if key else f"{name}: required key is missing")
    return section[name]


def _dataclass_fields(cls: type) -> set[str]:
    return {f.name for f in fields(cls)}


def _scalar_section(cls: type, raw: Any, key: str, base: Any = None, zero_ok: frozenset[str] = frozenset()) -> Any:
    """Build a dataclass of scalar fields from a mapping, type-checking each against the default
    (a number must be > 0, or >= 0 for the fields named in `zero_ok`)."""
    section = _mapping(raw, key)
    _unknown_keys(section, key, _dataclass_fields(cls))
    obj = base if base is not None else cls()
    values: dict[str, Any] = {}
    for f in fields(cls):
        if f.name not in section:
            continue
        current = getattr(obj, f.name)
        value = section[f.name]
        sub = f"{key}.{f.name}"
        if isinstance(current, bool):
            values[f.name] = _boolean(value, sub)
        elif isinstance(current, int) and not isinstance(current, bool):
            values[f.name] = _integer(value, sub, 0, 2**31)
        elif isinstance(current, float):
            values[f.name] = _number(value, sub, minimum=0.0, strict=f.name not in zero_ok)
        elif current is None or isinstance(current, str):
            if value is not None and not isinstance(value, str | int):
                raise ConfigError(f"{sub}: must be a string, got {value!r}")
            values[f.name] = None if value is None else value
        else:  # pragma: no cover - only scalar dataclasses use this helper
            raise ConfigError(f"{sub}: unsupported")
    return replace(obj, **values)


# --------------------------------------------------------------------------------------------
# Sections


def parse_array(raw: Any, key: str = "array") -> ArrayConfig:
    section = _mapping(raw, key)
    _unknown_keys(section, key, {"accelerometers"})
    items = _require(section, key, "accelerometers")
    if not isinstance(items, list) or not items:
        raise ConfigError(f"{key}.accelerometers: must be a non-empty list")
    if len(items) > 12:
        raise ConfigError(f"{key}.accelerometers: at most 12 channels (ACCEL_ARRAY), got {len(items)}")
    accels = []
    names: set[str] = set()
    for i, item in enumerate(items):
        sub = f"{key}.accelerometers[{i}]"
        entry = _mapping(item, sub)
        _unknown_keys(entry, sub, {"name", "position_b_m", "axis_b", "scale", "bias_m_s2"})
        name = str(entry.get("name", f"ch{i}"))
        if name in names:
            raise ConfigError(f"{sub}.name: duplicate name {name!r}")
        names.add(name)
        position = _vector3(_require(entry, sub, "position_b_m"), f"{sub}.position_b_m")
        axis = np.array(_vector3(_require(entry, sub, "axis_b"), f"{sub}.axis_b"))
        norm = float(np.linalg.norm(axis))
        if norm < 1e-9:
            raise ConfigError(f"{sub}.axis_b: must not be the zero vector")
        unit = axis / norm
        scale = _number(entry.get("scale", 1.0), f"{sub}.scale", minimum=0.0, strict=True)
        if not 0.5 <= scale <= 2.0:  # a factor this far from 1 is a wrong axis or unit, not a scale error
            raise ConfigError(f"{sub}.scale: must be within [0.5, 2], got {scale!r}")
        bias = _number(entry.get("bias_m_s2", 0.0), f"{sub}.bias_m_s2")
        accels.append(Accelerometer(name, position, (float(unit[0]), float(unit[1]), float(unit[2])),
                                    scale, bias))
    return ArrayConfig(tuple(accels))


def _noise_figures(section: Mapping[str, Any], key: str, names: tuple[str, str, str, str]) -> dict[str, float]:
    """The four required figures of a sensor model: density (> 0), bias σ, Markov σ, τ (> 0)."""
    values = {name: _number(_require(section, key, name), f"{key}.{name}", minimum=0.0) for name in names}
    for name in (names[0], names[3]):
        if values[name] <= 0:
            raise ConfigError(f"{key}.{name}: must be > 0, got {values[name]}")
    return values


def parse_gyro_model(raw: Any, key: str) -> GyroModel:
    section = _mapping(raw, key)
    _unknown_keys(section, key, _dataclass_fields(GyroModel))
    values = _noise_figures(section, key, ("noise_density_rad_s_rthz", "bias_sigma_rad_s", "markov_sigma_rad_s",
                                           "markov_tau_s"))
    quant = _number(section.get("quantisation_rad_s", 0.0), f"{key}.quantisation_rad_s", minimum=0.0)
    sat = _number(section.get("saturation_rad_s", math.inf), f"{key}.saturation_rad_s",
                  minimum=0.0, strict=True, allow_inf=True)
    errors = {name: _number(section.get(name, 0.0), f"{key}.{name}", minimum=0.0)
              for name in ("scale_factor_sigma", "misalignment_sigma_rad", "g_sensitivity_sigma_rad_s_per_m_s2")}
    return GyroModel(quantisation_rad_s=quant, saturation_rad_s=sat, **errors, **values)


def parse_accel_model(raw: Any, key: str) -> AccelModel:
    section = _mapping(raw, key)
    _unknown_keys(section, key, _dataclass_fields(AccelModel))
    values = _noise_figures(section, key, ("noise_density_m_s2_rthz", "bias_sigma_m_s2", "markov_sigma_m_s2",
                                           "markov_tau_s"))
    sf = _number(section.get("scale_factor_sigma", 0.0), f"{key}.scale_factor_sigma", minimum=0.0)
    mis = _number(section.get("misalignment_sigma_rad", 0.0), f"{key}.misalignment_sigma_rad", minimum=0.0)
    return AccelModel(scale_factor_sigma=sf, misalignment_sigma_rad=mis, **values)


def parse_sensors(raw: Any, key: str = "sensors") -> SensorsConfig:
    section = _mapping(raw, key)
    _unknown_keys(section, key, {"gyro", "accel"})
    gyro = parse_gyro_model(_require(section, key, "gyro"), f"{key}.gyro")
    accel = parse_accel_model(_require(section, key, "accel"), f"{key}.accel")
    return SensorsConfig(gyro, accel)


def parse_filter(raw: Any, key: str = "filter") -> FilterConfig:
    section = dict(_mapping(raw, key))
    try:
        method = Method.parse(section.pop("method", "ekf"))
    except ValueError as exc:
        raise ConfigError(f"{key}.method: {exc}") from None
    cfg: FilterConfig = _scalar_section(FilterConfig, section, key)
    if cfg.nis_gate_probability >= 1.0:
        raise ConfigError(f"{key}.nis_gate_probability: must be < 1, got {cfg.nis_gate_probability}")
    if cfg.window_s * cfg.sample_rate_hz < 1:
        raise ConfigError(f"{key}.window_s: shorter than one sample at {cfg.sample_rate_hz:g} Hz")
    return replace(cfg, method=method)


def parse_latitude(value: Any, key: str) -> float | None:
    """A latitude in degrees within [-90, 90], or None (null)."""
    if value is None:
        return None
    lat = _number(value, key)
    if abs(lat) > 90.0:
        raise ConfigError(f"{key}: must be within [-90, 90] deg, got {value!r}")
    return lat


def parse_navigation(raw: Any, key: str = "navigation") -> NavigationConfig:
    section = _mapping(raw, key)
    _unknown_keys(section, key, _dataclass_fields(NavigationConfig))
    d = NavigationConfig()
    sigmas = {name: _number(section.get(name, getattr(d, name)), f"{key}.{name}", minimum=0.0, strict=True)
              for name in ("reference_tilt_sigma_deg", "reference_yaw_sigma_deg")}
    for name, value in sigmas.items():
        if value > 180.0:
            raise ConfigError(f"{key}.{name}: must be at most 180 deg, got {value:g}")
    return NavigationConfig(latitude_deg=parse_latitude(section.get("latitude_deg"), f"{key}.latitude_deg"),
                            **sigmas)


def parse_link(raw: Any, key: str = "link") -> LinkConfig:
    from companion.mavlink.signing import resolve_key  # local: keeps config free of the link package

    section = dict(_mapping(raw, key))
    raw_ids = section.pop("gcs_system_ids", None)
    cfg: LinkConfig = _scalar_section(LinkConfig, section, key)
    _integer(cfg.system_id, f"{key}.system_id", 1, 255)
    _integer(cfg.component_id, f"{key}.component_id", 1, 255)
    # Checks the key now (file permissions included), so a bad one stops the start with its name.
    resolve_key(cfg.signing_key_hex, cfg.signing_key_file, cfg.signing_passphrase, key)
    if raw_ids is not None:
        if not isinstance(raw_ids, list):
            raise ConfigError(f"{key}.gcs_system_ids: must be a list of system ids, got {raw_ids!r}")
        ids = tuple(_integer(v, f"{key}.gcs_system_ids[{i}]", 1, 255) for i, v in enumerate(raw_ids))
        cfg = replace(cfg, gcs_system_ids=ids)
    return cfg


def signing_key(link: LinkConfig) -> bytes | None:
    """The MAVLink 2 signing key the link settings give (None: signing off); ConfigError if bad."""
    from companion.mavlink.signing import resolve_key

    return resolve_key(link.signing_key_hex, link.signing_key_file, link.signing_passphrase)


def parse_inputs(raw: Any, key: str = "inputs") -> InputsConfig:
    section = _mapping(raw, key)
    _unknown_keys(section, key, {"gyro", "accel"})
    gsec = dict(_mapping(section.get("gyro"), f"{key}.gyro"))
    gmsg = _choice(gsec.pop("message", "HIGHRES_IMU"), f"{key}.gyro.message", GYRO_MESSAGES)
    gyro = replace(_scalar_section(GyroSource, gsec, f"{key}.gyro"), message=gmsg)
    _integer(gyro.system_id, f"{key}.gyro.system_id", 1, 255)

    asec = dict(_mapping(section.get("accel"), f"{key}.accel"))
    amsg = _choice(asec.pop("message", "ACCEL_ARRAY"), f"{key}.accel.message", ACCEL_MESSAGES)
    comp = asec.pop("component_id", None)
    comp_id = None if comp is None else _integer(comp, f"{key}.accel.component_id", 0, 255)
    raw_channels = asec.pop("channels", None)
    delay_s = _number(asec.pop("delay_s", 0.0), f"{key}.accel.delay_s")  # either sign
    base = replace(_scalar_section(AccelSource, asec, f"{key}.accel"), delay_s=delay_s)
    channels: list[ChannelSource] = []
    if raw_channels is not None:
        if not isinstance(raw_channels, list):
            raise ConfigError(f"{key}.accel.channels: must be a list")
        for i, item in enumerate(raw_channels):
            sub = f"{key}.accel.channels[{i}]"
            entry = _mapping(item, sub)
            _unknown_keys(entry, sub, {"message", "imu_id", "field"})
            msg = _choice(entry.get("message", amsg), f"{sub}.message", GYRO_MESSAGES)
            imu = _integer(entry.get("imu_id", i + 1), f"{sub}.imu_id", 0, 255)
            fld = _choice(entry.get("field", "xacc"), f"{sub}.field", ("xacc", "yacc", "zacc"))
            channels.append(ChannelSource(msg, imu, fld))
    if amsg != "ACCEL_ARRAY" and not channels:
        raise ConfigError(f"{key}.accel.channels: required when accel.message is {amsg}")
    accel = replace(base, message=amsg, component_id=comp_id, channels=tuple(channels))
    if not abs(accel.delay_s) <= 0.05:
        raise ConfigError(f"{key}.accel.delay_s: must be within ±0.05 s, got {accel.delay_s:g}")
    return InputsConfig(gyro, accel)


def parse_outputs(raw: Any, key: str = "outputs") -> OutputsConfig:
    cfg: OutputsConfig = _scalar_section(OutputsConfig, raw, key)
    _choice(cfg.autopilot, f"{key}.autopilot", AUTOPILOTS)
    if cfg.odometry_rate_hz > ODOMETRY_MAX_RATE_HZ:
        raise ConfigError(f"{key}.odometry_rate_hz: must be <= {ODOMETRY_MAX_RATE_HZ:g} (the autopilots "
                          f"drop external-nav samples closer than 20 ms), got {cfg.odometry_rate_hz:g}")
    return cfg


def parse_service(raw: Any, key: str = "service") -> ServiceConfig:
    cfg: ServiceConfig = _scalar_section(ServiceConfig, raw, key, zero_ok=frozenset({"early_drain_s"}))
    for name in ("state_file", "status_file"):
        value = getattr(cfg, name)
        if value is not None and (not isinstance(value, str) or not value.strip()):
            raise ConfigError(f"{key}.{name}: must be a file path or null, got {value!r}")
    if not cfg.max_drop_fraction <= 1.0:
        raise ConfigError(f"{key}.max_drop_fraction: must be within (0, 1], got {cfg.max_drop_fraction!r}")
    if cfg.status_file is not None and cfg.status_file == cfg.state_file:
        raise ConfigError(f"{key}.status_file: must differ from {key}.state_file ({cfg.state_file})")
    return cfg


SECTIONS = {"array", "sensors", "filter", "link", "inputs", "outputs", "service", "navigation"}


def self_calibration_problem(filt: FilterConfig, sensors: SensorsConfig) -> str | None:
    """Why self-calibration cannot run with these sensors (None: it can, or it is off)."""
    if filt.self_calibration and not (sensors.accel.scale_factor_sigma or sensors.accel.misalignment_sigma_rad):
        return "needs the priors of its states, sensors.accel.scale_factor_sigma or misalignment_sigma_rad > 0"
    return None


def parse_config(raw: Any) -> Config:
    """Validate a parsed YAML document and run the layout check (docs/design.md §3.5)."""
    from companion.estimator.geometry import check_layout  # local: geometry imports nothing of ours

    top = _mapping(raw, "config")
    unknown = sorted(set(top) - SECTIONS)
    if unknown:
        raise ConfigError(f"{unknown[0]}: unknown section (allowed: {', '.join(sorted(SECTIONS))})")
    array = parse_array(_require(top, "", "array"))
    sensors = parse_sensors(_require(top, "", "sensors"))
    filt = parse_filter(_require(top, "", "filter"))
    selfcal = self_calibration_problem(filt, sensors)
    if selfcal is not None:
        raise ConfigError(f"filter.self_calibration: {selfcal}")
    inputs = parse_inputs(top.get("inputs"))
    if inputs.accel.channels and len(inputs.accel.channels) != len(array.accelerometers):
        raise ConfigError(
            f"inputs.accel.channels: {len(inputs.accel.channels)} channels for "
            f"{len(array.accelerometers)} accelerometers in array.accelerometers")
    cfg = Config(
        array=array, sensors=sensors, filter=filt, link=parse_link(top.get("link")), inputs=inputs,
        outputs=parse_outputs(top.get("outputs")), service=parse_service(top.get("service")),
        navigation=parse_navigation(top.get("navigation")))
    check_layout(array.positions_b_m, array.axes_b, method=filt.method)
    return cfg


# libyaml's parser where PyYAML was built with it (the same safe constructors; the pure-Python
# parser took ~15 ms of every start on the default config).
_YAML_LOADER: type = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


def read_yaml(path: str | Path) -> Any:
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{p}: file not found") from None
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read ({exc.strerror})") from None
    try:
        return yaml.load(text, Loader=_YAML_LOADER)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" line {mark.line + 1}" if mark is not None else ""
        raise ConfigError(f"{p}:{where} not valid YAML ({getattr(exc, 'problem', exc)})") from None


def merged(base: Any, overrides: Any) -> Any:
    """`base` (parsed YAML) with `overrides` laid over it: mappings merge key by key, anything
    else (scalars, lists) replaces."""
    if isinstance(base, dict) and isinstance(overrides, dict):
        out = dict(base)
        for key, value in overrides.items():
            out[key] = merged(base.get(key), value) if key in base else value
        return out
    return overrides


def load_config(path: str | Path) -> Config:
    """Read and validate a config file; raises ConfigError naming the file and the key."""
    try:
        return parse_config(read_yaml(path))
    except ConfigError as exc:
        msg = str(exc)
        if msg.startswith(str(path)):
            raise
        raise type(exc)(f"{path}: {msg}") from None


DEFAULT_CONFIG = Path(__file__).resolve().parent.parent / "config" / "default.yaml"


def default_config_path() -> Path:
    """config/default.yaml beside the package (source checkout or editable install)."""
    return DEFAULT_CONFIG
