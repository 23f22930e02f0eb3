"""Scenario files (config/scenarios/*.yaml): what the simulator plays and the sensors' truth.

    profile: paper            # paper | level | static | aggressive | fixed_wing | fixed_wing_cruise | calibration_poses
    duration_s: 600
    sample_rate_hz: 5000
    start: flight             # flight (attitude from the flight controller, no rest) | rest
    rest_s: 0                 # seconds at rest before the profile starts (start: rest needs > align_s)
    config: null              # filter config for this scenario, relative to this file
    config_overrides: {}      # merged into that config's YAML before it is validated, e.g.
                              # {filter: {self_calibration: true}, sensors: {accel: {...}}}
    airspeed_m_s: 15          # fixed_wing, fixed_wing_cruise only: airspeed along the body x axis
    latitude_deg: null        # Earth rate on at this latitude (null: the Earth is inertial)
    latitude_given: false     # the filter is told latitude_deg (navigation.latitude_deg), as an
                              # autopilot's GLOBAL_POSITION_INT would tell it
    poses: {hold_s: [2.5, 3.5], move_s: [2.0, 3.0]}   # calibration_poses only: each pose is held,
                              # and each turn to the next takes, a uniform draw within these bounds
    truth:                    # what the sensors really are (default: what the config says)
      array: {accelerometers: [...]}   # per channel also `scale` and `bias_m_s2`
      sensors: {gyro: {...}, accel: {...}}
    clocks:                   # how each device stamps (companion.sim.clocks; default: ideal)
      flight_controller: {offset_s: 0, drift_ppm: 0, jitter_us: 0, jitter: uniform,
                          rounding: nearest, reboot_s: null, reboot_outage_s: 0.5, delay_ms: 0}
      array: {...}            # the accelerometer board, same keys
      timesync: false         # the flight controller answers TIMESYNC (in its own clock)
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from companion.config import (
    ArrayConfig,
    SensorsConfig,
    _mapping,
    _number,
    _unknown_keys,
    parse_array,
    parse_sensors,
    read_yaml,
)
from companion.errors import ConfigError
from companion.records import record
from companion.sim.clocks import IDEAL_CLOCK, DeviceClock, parse_clock
from companion.sim.truth import AIRSPEED_PROFILES, DEFAULT_AIRSPEED_M_S, POSE_HOLD_S, POSE_MOVE_S, PROFILES

SCENARIO_DIR = Path(__file__).resolve().parents[2] / "config" / "scenarios"


@record
class Scenario:
    name: str
    profile: str
    duration_s: float
    sample_rate_hz: float
    start: str
    rest_s: float
    config_path: Path | None
    truth_array: ArrayConfig | None
    truth_sensors: SensorsConfig | None
    fc_clock: DeviceClock = IDEAL_CLOCK
    array_clock: DeviceClock = IDEAL_CLOCK
    timesync: bool = False
    airspeed_m_s: float = DEFAULT_AIRSPEED_M_S
    latitude_deg: float | None = None
    latitude_given: bool = False
    config_overrides: dict[str, Any] | None = None  # merged into the config's YAML (scenario_config)
    pose_hold_s: tuple[float, float] = POSE_HOLD_S
    pose_move_s: tuple[float, float] = POSE_MOVE_S


def scenario_path(name_or_path: str) -> Path:
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml") or p.exists():
        return p
    return SCENARIO_DIR / f"{name_or_path}.yaml"


def available_scenarios() -> list[str]:
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.yaml"))


def parse_scenario(raw: Any, name: str, base_dir: Path) -> Scenario:
    top = _mapping(raw, "scenario")
    _unknown_keys(top, "scenario", {"profile", "duration_s", "sample_rate_hz", "start", "rest_s", "config",
                                    "truth", "description", "clocks", "airspeed_m_s", "latitude_deg",
                                    "config_overrides",
                                    "latitude_given", "poses"})
    profile = top.get("profile", "paper")
    if profile not in PROFILES:
        raise ConfigError(f"profile: must be one of {', '.join(PROFILES)}, got {profile!r}")
    duration = _number(top.get("duration_s", 600.0), "duration_s", minimum=0.0, strict=True)
    rate = _number(top.get("sample_rate_hz", 5000.0), "sample_rate_hz", minimum=0.0, strict=True)
    start = top.get("start", "flight")
    if start not in ("flight", "rest"):
        raise ConfigError(f"start: must be flight or rest, got {start!r}")
    rest = _number(top.get("rest_s", 0.0), "rest_s", minimum=0.0)
    if start == "rest" and rest <= 0:
        raise ConfigError("rest_s: start: rest needs a rest period > 0")
    if rest >= duration:
        raise ConfigError(f"rest_s: must be shorter than duration_s ({duration:g})")
    airspeed = _number(top.get("airspeed_m_s", DEFAULT_AIRSPEED_M_S), "airspeed_m_s", minimum=0.0, strict=True)
    if "airspeed_m_s" in top and profile not in AIRSPEED_PROFILES:
        raise ConfigError(f"airspeed_m_s: only the {' and '.join(AIRSPEED_PROFILES)} profiles use it "
                          f"(profile is {profile})")
    latitude = top.get("latitude_deg")
    if latitude is not None:
        latitude = _number(latitude, "latitude_deg")
        if abs(latitude) > 90.0:
            raise ConfigError(f"latitude_deg: must be within [-90, 90], got {latitude!r}")
    given = top.get("latitude_given", False)
    if not isinstance(given, bool):
        raise ConfigError(f"latitude_given: must be true or false, got {given!r}")
    if given and latitude is None:
        raise ConfigError("latitude_given: needs latitude_deg")
    poses = _mapping(top.get("poses"), "poses")
    _unknown_keys(poses, "poses", {"hold_s", "move_s"})
    if poses and profile != "calibration_poses":
        raise ConfigError(f"poses: only the calibration_poses profile uses it (profile is {profile})")
    hold = _bounds(poses.get("hold_s", list(POSE_HOLD_S)), "poses.hold_s")
    move = _bounds(poses.get("move_s", list(POSE_MOVE_S)), "poses.move_s")
    cfg = top.get("config")
    config_path = None if cfg is None else (base_dir / str(cfg)).resolve()
    truth = _mapping(top.get("truth"), "truth")
    _unknown_keys(truth, "truth", {"array", "sensors"})
    array = parse_array(truth["array"], "truth.array") if "array" in truth else None
    sensors = parse_sensors(truth["sensors"], "truth.sensors") if "sensors" in truth else None
    clocks = _mapping(top.get("clocks"), "clocks")
    _unknown_keys(clocks, "clocks", {"flight_controller", "array", "timesync"})
    fc_clock = parse_clock(clocks.get("flight_controller"), "clocks.flight_controller")
    array_clock = parse_clock(clocks.get("array"), "clocks.array")
    timesync = clocks.get("timesync", False)
    if not isinstance(timesync, bool):
        raise ConfigError(f"clocks.timesync: must be true or false, got {timesync!r}")
    overrides = top.get("config_overrides")
    if overrides is not None:
        overrides = dict(_mapping(overrides, "config_overrides"))
    return Scenario(name, str(profile), duration, rate, str(start), rest, config_path, array, sensors,
                    fc_clock, array_clock, timesync, airspeed, latitude, given, overrides, hold, move)


def _bounds(raw: Any, key: str) -> tuple[float, float]:
    """[low, high] seconds, 0 < low <= high."""
    if not isinstance(raw, list | tuple) or len(raw) != 2:
        raise ConfigError(f"{key}: must be [low, high] in seconds, got {raw!r}")
    low, high = (_number(v, key, minimum=0.0, strict=True) for v in raw)
    if low > high:
        raise ConfigError(f"{key}: low must not exceed high, got {raw!r}")
    return float(low), float(high)


def load_scenario(name_or_path: str) -> Scenario:
    path = scenario_path(name_or_path)
    if not path.exists():
        raise ConfigError(f"scenario {name_or_path!r}: no such file {path} "
                          f"(available: {', '.join(available_scenarios())})")
    raw = read_yaml(path)  # its errors already name the file
    try:
        return parse_scenario(raw, path.stem, path.parent)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
