"""Read a pose recording, run the calibration maths (companion.estimator.calibration), refuse a
recording that cannot determine the fit, write the calibrated config and the report."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from numpy.typing import NDArray

from companion import EARTH_RATE_RAD_S
from companion.config import Config, load_config, parse_config, read_yaml
from companion.errors import ConfigError, InputDataError
from companion.estimator import calibration as cal
from companion.replay.grid import check_grid
from companion.replay.npzstream import NpzStream

Array = NDArray[np.float64]

RECORDING_KEYS = ("t_s", "gyro_rad_s", "accel_m_s2", "fc_accel_m_s2")
# A gyro term group is written as a prior only when every entry's σ is below this.
DETERMINED_SIGMA = {"scale_factor_sigma": 1e-3, "misalignment_sigma_rad": 1e-3,
                    "g_sensitivity_sigma_rad_s_per_m_s2": 5e-5}
# At rest the gyro reads its bias: more than this many σ of the config's bias is a rotation.
STILL_BIAS_K = 5.0
# A fitted axis this far from the configured one is reported (wrong axis, sign or channel order?).
AXIS_WARNING_RAD = math.radians(5.0)
ASSUMPTIONS = (
    "The flight controller's accelerometer is the reference: its axes are the body axes and its scale "
    "is taken as exact. Its constant offset cancels (it folds into each channel's bias_m_s2); its own "
    "scale and cross-axis errors pass one to one into the fitted scales and axes.",
    "The flight controller's gyro and accelerometer share one frame; the gyro's cross-axis terms are "
    "measured against the accelerometer's axes.",
    "At rest the rotation terms vanish, so the accelerometers' positions play no part.",
    "The noise model of the config's sensors section (white density, Gauss-Markov drift) weights the "
    "fit; chi2_per_dof near 1 says it held.",
    "bias_m_s2 is the offset at the time of the recording, turn-on bias included.",
)
_FACE_HINT = {0: "nose up / nose down", 1: "on the right / left side", 2: "level / upside down"}


def load_recording(path: str, channels: int) -> dict[str, Array]:
    """The four arrays of a pose recording, checked for shape, finiteness and a uniform grid."""
    # Read as replay --input reads (headers checked before any array is allocated, members
    # streamed and CRC-checked, no pickles), so a header that lies about its shape is an error.
    with NpzStream(path) as npz:
        missing = [k for k in RECORDING_KEYS if k not in npz.members]
        if missing:
            raise InputDataError(f"{path}: missing {', '.join(missing)} (a pose recording has "
                                 f"{', '.join(RECORDING_KEYS)})")
        t_shape = npz.shape("t_s")
        n = t_shape[0] if len(t_shape) == 1 else -1
        expected = {"t_s": (n,), "gyro_rad_s": (n, 3), "accel_m_s2": (n, channels), "fc_accel_m_s2": (n, 3)}
        for key, shape in expected.items():
            if npz.shape(key) != shape:
                raise InputDataError(f"{path}: {key} must have shape {shape if n >= 0 else '(n,)'} (the config "
                                     f"has {channels} accelerometers), got {npz.shape(key)}")
        data = {k: npz.read(k) for k in RECORDING_KEYS}
    for key in RECORDING_KEYS:
        if not np.all(np.isfinite(data[key])):
            raise InputDataError(f"{path}: {key} holds non-finite values")
    if n < 2:
        raise InputDataError(f"{path}: fewer than 2 samples")
    step = float(np.median(np.diff(data["t_s"])))
    if not step > 0:
        raise InputDataError(f"{path}: t_s must increase (its median step is {step:g} s)")
    check_grid([data["t_s"]], 1.0 / step, path)
    return data


def _direction_words(v: Array) -> str:
    axis = int(np.argmax(np.abs(v)))
    return f"body [{v[0]:+.2f}, {v[1]:+.2f}, {v[2]:+.2f}] (mostly {'xyz'[axis]}: poses {_FACE_HINT[axis]})"


def calibrate(input_path: str, config_path: str, output_path: str | None) -> dict[str, Any]:
    """`companion calibrate --input`: the fit of a pose recording (.npz)."""
    cfg = load_config(config_path)
    data = load_recording(input_path, len(cfg.array.accelerometers))
    return calibrate_recording(data, input_path, cfg, config_path, output_path)


def calibrate_tlog(tlog_path: str, config_path: str, output_path: str | None) -> dict[str, Any]:
    """`companion calibrate --tlog`: the fit of a pose recording in a tlog of the service (its
    HIGHRES_IMU and ACCEL_ARRAY through the service's ingest path, `recording.from_tlog`)."""
    from companion.calibration.recording import from_tlog

    cfg = load_config(config_path)
    data, info = from_tlog(tlog_path, cfg)
    report = calibrate_recording(data, tlog_path, cfg, config_path, output_path)
    report["recording"] = info
    return report


def find_segments(data: dict[str, Array], cfg: Config) -> tuple[float, list[cal.Segment]]:
    """(sample rate, still segments) of a pose recording, with the config's noise model."""
    t = data["t_s"]
    fs = 1.0 / float(np.median(np.diff(t)))
    gyro_m, accel_m = cfg.sensors.gyro, cfg.sensors.accel
    ranges = cal.still_segments(data["gyro_rad_s"], data["fc_accel_m_s2"], fs,
                                gyro_noise_density=gyro_m.noise_density_rad_s_rthz,
                                accel_noise_density=accel_m.noise_density_m_s2_rthz,
                                gyro_bias_bound_rad_s=STILL_BIAS_K * math.hypot(gyro_m.bias_sigma_rad_s,
                                                                               gyro_m.markov_sigma_rad_s))
    return fs, cal.segment_means(t, data["gyro_rad_s"], data["accel_m_s2"], data["fc_accel_m_s2"], ranges)


def weakest_direction(f_b_m_s2: Array) -> str | None:
    """None when the poses cover every direction, else the words for the one they miss."""
    cover = cal.coverage(f_b_m_s2)
    return None if cover.min_singular_value >= cal.MIN_COVERAGE else _direction_words(cover.weakest_direction_b)


def calibrate_recording(data: dict[str, Array], source: str, cfg: Config, config_path: str,
                        output_path: str | None) -> dict[str, Any]:
    """The fit of a pose recording (`RECORDING_KEYS`, checked as `load_recording` does), whatever
    it came from (`source` names it in messages and the report): an .npz, a tlog or a live link."""
    t = data["t_s"]
    gyro_m, accel_m = cfg.sensors.gyro, cfg.sensors.accel
    fs, segments = find_segments(data, cfg)
    f = np.array([s.f_b_m_s2 for s in segments]).reshape(-1, 3)
    poses = cal.distinct_poses(f) if segments else 0
    if poses < cal.MIN_POSES:
        raise InputDataError(
            f"{source}: {poses} distinct still poses found ({len(segments)} still stretches of at least "
            f"{cal.MIN_STILL_S:g} s); the calibration needs {cal.MIN_POSES}: set the vehicle still for a few "
            f"seconds on each face (level, upside down, each side, nose up, nose down)")
    cover = cal.coverage(f)
    if cover.min_singular_value < cal.MIN_COVERAGE:
        raise InputDataError(
            f"{source}: the poses do not cover every direction (smallest singular value "
            f"{cover.min_singular_value:.3f} < {cal.MIN_COVERAGE}, condition number {cover.condition_number:.1f}); "
            f"gravity is missing along {_direction_words(cover.weakest_direction_b)}")
    durations = np.array([(s.stop - s.start) / fs for s in segments])
    t_mid = np.array([s.t_mid_s for s in segments])
    # The channel's white noise and the reference's add up (|s n| ≈ 1); the drift is the channel's.
    accel_noise = cal.Noise(math.hypot(accel_m.noise_density_m_s2_rthz, accel_m.noise_density_m_s2_rthz),
                            accel_m.markov_sigma_m_s2, accel_m.markov_tau_s)
    fits = cal.fit_channels(f, np.array([s.accel_m_s2 for s in segments]),
                            cal.segment_covariance(t_mid, durations, accel_noise))
    gyro_noise = cal.Noise(gyro_m.noise_density_rad_s_rthz, gyro_m.markov_sigma_rad_s, gyro_m.markov_tau_s)
    gyro = cal.fit_gyro(data["gyro_rad_s"], data["fc_accel_m_s2"], fs, segments,
                        cal.segment_covariance(t_mid, durations, gyro_noise, EARTH_RATE_RAD_S**2))
    priors = gyro_priors(gyro)
    report = build_report(source, config_path, output_path, cfg, fs, t, segments, cover, fits, gyro, priors)
    if output_path:
        write_config(config_path, output_path, fits, priors, report)
    return report


def gyro_priors(g: cal.GyroFit) -> dict[str, float | None]:
    """Prior σ per gyro term group: rms of the fitted terms with their σ, None if not determined."""
    off = ~np.eye(3, dtype=bool)
    groups = {"scale_factor_sigma": (np.diag(g.error_matrix), np.diag(g.error_matrix_sigma)),
              "misalignment_sigma_rad": (g.error_matrix[off], g.error_matrix_sigma[off]),
              "g_sensitivity_sigma_rad_s_per_m_s2": (g.g_sensitivity.ravel(), g.g_sensitivity_sigma.ravel())}
    out: dict[str, float | None] = {}
    for key, (value, sigma) in groups.items():
        ok = bool(np.all(np.isfinite(sigma)) and np.max(sigma) <= DETERMINED_SIGMA[key])
        out[key] = float(np.sqrt(np.mean(value**2) + np.mean(sigma**2))) if ok else None
    return out


def _rounded(v: Array, digits: int) -> list[float]:
    return [round(float(x), digits) for x in np.ravel(v)]


def build_report(input_path: str, config_path: str, output_path: str | None, cfg: Config, fs: float, t: Array,
                 segments: list[cal.Segment], cover: cal.Coverage, fits: list[cal.ChannelFit], gyro: cal.GyroFit,
                 priors: dict[str, float | None]) -> dict[str, Any]:
    channels = []
    warnings = []
    for acc, fit in zip(cfg.array.accelerometers, fits, strict=True):
        change = float(np.arccos(np.clip(np.dot(fit.axis_b, acc.axis_b), -1.0, 1.0)))
        if change > AXIS_WARNING_RAD:
            warnings.append(f"channel {acc.name}: fitted axis {np.rad2deg(change):.1f} deg from the configured one "
                            f"(wiring, sign or channel order?)")
        channels.append({
            "name": acc.name, "axis_b": _rounded(fit.axis_b, 9), "axis_change_mrad": 1e3 * change,
            "axis_sigma_mrad": 1e3 * fit.axis_sigma_rad, "scale": fit.scale, "scale_sigma_ppm": 1e6 * fit.scale_sigma,
            "bias_m_s2": fit.bias_m_s2, "bias_sigma_m_s2": fit.bias_sigma_m_s2,
            "residual_rms_m_s2": fit.residual_rms_m_s2, "chi2_per_dof": fit.chi2_per_dof})
    K, Ks = gyro.error_matrix, gyro.error_matrix_sigma
    off = K - np.diag(np.diag(K))
    return {
        "input": input_path, "config": config_path, "output": output_path,
        "sample_rate_hz": fs, "duration_s": float(t[-1] - t[0]),
        "still_segments": len(segments), "poses": cover.poses,
        "coverage": {"singular_values": [float(v) for v in cover.singular_values],
                     "min_singular_value": cover.min_singular_value, "condition_number": cover.condition_number,
                     "weakest_direction_b": _rounded(cover.weakest_direction_b, 3)},
        "channels": channels,
        "gyro": {
            "turns": gyro.turns,
            "scale_factor": [float(v) for v in np.diag(K)], "scale_factor_sigma": [float(v) for v in np.diag(Ks)],
            "cross_axis_rad": [[float(v) for v in row] for row in off],
            "cross_axis_sigma_rad": [[float(v) if i != j else 0.0 for j, v in enumerate(row)]
                                     for i, row in enumerate(Ks)],
            "g_sensitivity_rad_s_per_m_s2": [[float(v) for v in row] for row in gyro.g_sensitivity],
            "g_sensitivity_sigma": [[float(v) for v in row] for row in gyro.g_sensitivity_sigma],
            "bias_rad_s": [float(v) for v in gyro.bias_rad_s],
            "turn_residual_rms_rad": gyro.turn_residual_rms_rad,
            "rest_residual_rms_rad_s": gyro.rest_residual_rms_rad_s,
            "priors_written": {k: v for k, v in priors.items() if v is not None},
            "not_determined": [k for k, v in priors.items() if v is None],
        },
        "assumptions": list(ASSUMPTIONS), "warnings": warnings,
    }


def write_config(config_path: str, output_path: str, fits: list[cal.ChannelFit], priors: dict[str, float | None],
                 report: dict[str, Any]) -> None:
    """The input config with the fitted channels (and determined gyro priors), validated, as YAML."""
    raw = read_yaml(config_path)
    for entry, fit in zip(raw["array"]["accelerometers"], fits, strict=True):
        entry["axis_b"] = _rounded(fit.axis_b, 9)
        entry["scale"] = round(fit.scale, 9)
        entry["bias_m_s2"] = round(fit.bias_m_s2, 7)
    for key, value in priors.items():
        if value is not None:
            raw["sensors"]["gyro"][key] = float(f"{value:.4g}")
    try:
        parse_config(raw)
    except ConfigError as exc:  # pragma: no cover - the fit produces valid values by construction
        raise InputDataError(f"{output_path}: the calibrated config does not validate ({exc})") from None
    worst_axis = max(c["axis_sigma_mrad"] for c in report["channels"])
    worst_scale = max(c["scale_sigma_ppm"] for c in report["channels"])
    header = (f"# Calibrated by `companion calibrate` from {report['input']} ({report['poses']} poses, "
              f"{report['still_segments']} still segments)\n"
              f"# on {config_path}: axis 1σ ≤ {worst_axis:.3f} mrad, scale 1σ ≤ {worst_scale:.0f} ppm.\n")
    text = header + yaml.safe_dump(raw, sort_keys=False, allow_unicode=True, default_flow_style=None, width=110)
    try:
        Path(output_path).write_text(text, encoding="utf-8")
    except OSError as exc:
        raise InputDataError(f"{output_path}: cannot write ({exc.strerror})") from None
