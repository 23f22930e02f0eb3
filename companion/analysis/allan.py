"""Allan deviation of a still recording and the config's noise figures fitted to it.

Pure arithmetic on arrays (reading files is ``allan_cli``'s job).  For each channel (gyro axis or
accelerometer) of rate-like data y sampled at fs:

* the overlapping Allan deviation σ(τ) (allantools ``oadev``) on log-spaced τ;
* a fit of the model the filter uses (companion/estimator/models.py):
  white noise of density N plus a first-order Gauss–Markov process of stationary σ_m and time
  constant T_c, whose Allan variance has the closed form

      σ²_GM(τ) = (σ_m² T_c² / τ²) · (2τ/T_c − 3 + 4 e^{−τ/T_c} − e^{−2τ/T_c})

  (→ ⅔ σ_m² τ/T_c, a rate random walk, for τ ≪ T_c; → 2 σ_m² T_c/τ, white-like, for τ ≫ T_c),
  so σ²(τ) = N²/τ + σ²_GM(τ) + K²τ/3 with an extra rate random walk K ≥ 0 for what the
  Gauss–Markov process does not explain.  It starts from least squares in log σ (which gives K)
  and then maximises, for the filter's model (K = 0), the likelihood of the Allan-variance points,
  each a scaled χ² of ν ≈ T/τ − 1 degrees of freedom: at long τ, where σ_m and T_c are decided,
  only a few intervals remain and a point's spread is far from Gaussian in log σ (a seeded Monte
  Carlo in the tests: the median σ_m over 12 time constants is within 10 %);
* the conventional read-offs: N as the slope −½ line at τ = 1 s (the fitted white term), the bias
  instability as min σ(τ) / 0.664 (flicker floor convention; informative only), K.

N, σ_m and T_c are the config's ``noise_density_*``, ``markov_sigma_*`` and ``markov_tau_s``.
A recording that moved, or one too short to see the Gauss–Markov time constant, is refused with
InputDataError saying why.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from companion.errors import InputDataError
from companion.records import record

Array = NDArray[np.float64]

# Allan deviations are computed on means over blocks bringing the rate down to at most this (Hz):
# τ below 5 ms is not needed for any fit (white noise dominates from there to ~1 s), and an hour
# at 5 kHz then takes 5.8 MB per channel.
BASE_RATE_HZ = 200.0
# τ grid: this many points per decade, from one base sample to a third of the record (beyond,
# fewer than three independent intervals remain).
TAUS_PER_DECADE = 8
MAX_TAU_FRACTION = 1.0 / 3.0
# The recording must span this many Gauss–Markov time constants (the sensor's, median over its
# channels): the ADEV peaks at τ ≈ 1.9 T_c and is computed up to a third of the record, so with
# fewer the curve does not turn over and σ_m, T_c trade against each other.
MIN_SPAN_TIME_CONSTANTS = 8.0
# And at least this long: N is read at τ = 1 s and needs many independent seconds.
MIN_DURATION_S = 60.0
# A still recording's 1-s means stay within these peak-to-peak spreads; more is motion.  A
# MEMS gyro's drift moves its 1-s mean by ~0.1 deg/s over an hour; a tilt of 0.6 deg moves an
# accelerometer's by 0.1 m/s².
MAX_GYRO_SPREAD_RAD_S = math.radians(1.0)
MAX_ACCEL_SPREAD_M_S2 = 0.1
# Conventional ratio of the flicker floor to the bias instability (IEEE Std 952).
FLICKER_FLOOR_RATIO = 0.664


class BlockAverager:
    """Means over consecutive blocks of `block` samples, fed in chunks of any length (streaming)."""

    def __init__(self, block: int, channels: int) -> None:
        if block < 1:
            raise ValueError(f"block must be >= 1, got {block}")
        self.block = block
        self._rest = np.empty((0, channels))
        self._parts: list[Array] = []
        self.samples = 0

    def push(self, chunk: Array) -> None:
        x = np.asarray(chunk, dtype=float).reshape(-1, self._rest.shape[1])
        self.samples += x.shape[0]
        if self._rest.shape[0]:
            x = np.concatenate((self._rest, x))
        whole = (x.shape[0] // self.block) * self.block
        if whole:
            self._parts.append(x[:whole].reshape(-1, self.block, x.shape[1]).mean(axis=1))
        self._rest = x[whole:].copy()

    def means(self) -> Array:
        """(n // block, channels) block means so far."""
        if not self._parts:
            return np.empty((0, self._rest.shape[1]))
        if len(self._parts) > 1:
            self._parts = [np.concatenate(self._parts)]
        return self._parts[0]


def base_block(sample_rate_hz: float) -> int:
    """Samples per block for `BlockAverager` at this sample rate."""
    return max(1, math.floor(sample_rate_hz / BASE_RATE_HZ))


@record
class AllanCurve:
    tau_s: Array  # (p,)
    adev: Array  # (p,) overlapping Allan deviation, units of y
    duration_s: float


def allan_deviation(y: Array, rate_hz: float) -> AllanCurve:
    """Overlapping ADEV of rate data y (n,) at rate_hz on log-spaced τ (allantools)."""
    import allantools

    x = np.asarray(y, dtype=float)
    n = x.shape[0]
    duration = n / rate_hz
    m_max = max(1, int(n * MAX_TAU_FRACTION))
    m = np.unique(np.round(np.logspace(0.0, math.log10(m_max), max(2, int(TAUS_PER_DECADE * math.log10(m_max)) + 1))))
    taus, adev, _, _ = allantools.oadev(x, rate=rate_hz, data_type="freq", taus=m / rate_hz)
    keep = np.isfinite(adev) & (adev > 0)
    return AllanCurve(np.asarray(taus, dtype=float)[keep], np.asarray(adev, dtype=float)[keep], duration)


def gauss_markov_avar(tau_s: Array, sigma: float, tc_s: float) -> Array:
    """Allan variance of a first-order Gauss–Markov process (stationary σ, time constant T_c)."""
    t = np.asarray(tau_s, dtype=float)
    x = t / tc_s
    # 2x − 3 + 4e^{−x} − e^{−2x} loses all its digits for small x; use its series there (⅔x³ − ½x⁴ + …).
    small = x < 1e-2
    bracket = np.where(small, (2.0 / 3.0) * x**3 - 0.5 * x**4 + (7.0 / 30.0) * x**5,
                       2.0 * x - 3.0 + 4.0 * np.exp(-x) - np.exp(-2.0 * x))
    return np.asarray(sigma * sigma / (x * x) * bracket, dtype=float)


def model_avar(tau_s: Array, density: float, sigma: float, tc_s: float, rrw: float) -> Array:
    """N²/τ + σ²_GM(τ) + K²τ/3."""
    t = np.asarray(tau_s, dtype=float)
    return np.asarray(density**2 / t + gauss_markov_avar(t, sigma, tc_s) + rrw**2 * t / 3.0, dtype=float)


@record
class NoiseFit:
    density: float  # N, units/√Hz (= the slope −½ line at τ = 1 s)
    markov_sigma: float  # σ_m, units
    markov_tau_s: float  # T_c, s
    rate_random_walk: float  # K beyond the Gauss–Markov process, units/√s
    bias_instability: float  # min σ(τ) / 0.664, units
    bias_instability_tau_s: float  # where the minimum is
    rms_log_residual: float  # fit quality: rms of ln σ_fit − ln σ (the config's model, K = 0)


def fit_noise(curve: AllanCurve, what: str = "channel") -> NoiseFit:
    """Fit N, σ_m, T_c (and K) to one ADEV curve; InputDataError if the record is too short."""
    from scipy.optimize import least_squares

    if curve.duration_s < MIN_DURATION_S:
        raise InputDataError(f"{what}: the recording lasts {curve.duration_s:.0f} s; the fit needs at least "
                             f"{MIN_DURATION_S:.0f} s (better: 10 Gauss–Markov time constants)")
    tau, adev = curve.tau_s, curve.adev
    # Weights: an ADEV point at τ rests on about T/τ independent intervals, its relative error
    # is ~ 1/√(T/τ); in log space that is the residual's standard deviation.
    weight = np.sqrt(np.maximum(curve.duration_s / tau - 1.0, 1.0))
    # Start: N from the shortest τ, the GM from the curve's maximum above the white line.
    n0 = float(adev[0] * math.sqrt(tau[0]))
    excess = adev**2 - n0**2 / tau
    i_peak = int(np.argmax(excess))
    sigma0 = math.sqrt(max(float(excess[i_peak]), (0.1 * n0) ** 2)) / 0.62
    tc0 = max(float(tau[i_peak]) / 1.89, float(tau[0]))
    log_adev = np.log(adev)

    hi = math.log(10.0 * curve.duration_s)
    lo = math.log(0.5 * float(tau[0]))

    def residual(p: Array) -> Array:
        # T_c is clamped to [τ_min/2, 10 T] here rather than by bounds (bounded trust-region
        # solvers take hundreds of iterations on this problem; Levenberg–Marquardt a few dozen)
        density, sigma, tc = math.exp(p[0]), math.exp(p[1]), math.exp(min(max(p[2], lo), hi))
        rrw = p[3] * p[3] * n0
        return np.asarray(weight * (0.5 * np.log(model_avar(tau, density, sigma, tc, rrw)) - log_adev), dtype=float)

    start = np.array([math.log(n0), math.log(sigma0), math.log(tc0), 1e-3])
    sol = least_squares(residual, start, method="lm", max_nfev=2000)
    density, sigma = math.exp(sol.x[0]), math.exp(sol.x[1])
    tc = math.exp(min(max(sol.x[2], lo), hi))
    rrw = float(sol.x[3] ** 2 * n0)
    # K is read off the log fit (what a rate random walk would add); the config's figures come
    # from the likelihood fit of the filter's own model.
    density, sigma, tc = _refine_likelihood(curve, weight**2, (density, sigma, tc), (lo, hi))
    i_min = int(np.argmin(adev))
    fitted = 0.5 * np.log(model_avar(tau, density, sigma, tc, 0.0))
    return NoiseFit(density, sigma, tc, rrw, float(adev[i_min]) / FLICKER_FLOOR_RATIO, float(tau[i_min]),
                    float(np.sqrt(np.mean((fitted - log_adev) ** 2))))


def _refine_likelihood(curve: AllanCurve, dof: Array, start: tuple[float, float, float],
                       log_tc_bounds: tuple[float, float]) -> tuple[float, float, float]:
    """Maximum likelihood of N, σ_m, T_c: AVAR points s_i ~ m_i χ²_ν/ν, minimise Σ ν/2 (s/m + ln m).

    The filter's model has no rate random walk, so none is fitted here: a free K would take over
    part of the Gauss–Markov rise and pull σ_m down.
    """
    from scipy.optimize import minimize

    s = curve.adev**2
    tau = curve.tau_s
    lo, hi = log_tc_bounds

    def nll(p: Array) -> float:
        m = model_avar(tau, math.exp(p[0]), math.exp(p[1]), math.exp(min(max(p[2], lo), hi)), 0.0)
        return float(np.sum(0.5 * dof * (s / m + np.log(m))))

    p0 = np.log(np.asarray(start, dtype=float))
    sol = minimize(nll, p0, method="Nelder-Mead", options={"maxiter": 4000, "xatol": 1e-6, "fatol": 1e-9})
    p = sol.x if sol.fun < nll(p0) else p0
    return math.exp(p[0]), math.exp(p[1]), math.exp(min(max(p[2], lo), hi))


def check_still(base_means: Array, base_rate_hz: float, max_spread: float, what: str, unit: str) -> None:
    """Refuse a recording whose 1-s means (per channel) spread more than `max_spread` peak to peak."""
    per_s = max(1, round(base_rate_hz))
    x = np.asarray(base_means, dtype=float)
    whole = (x.shape[0] // per_s) * per_s
    if whole < 2 * per_s:
        return  # shorter than the fit needs anyway; fit_noise says so
    means = x[:whole].reshape(-1, per_s, x.shape[1]).mean(axis=1)
    spread = means.max(axis=0) - means.min(axis=0)
    worst = int(np.argmax(spread))
    if spread[worst] > max_spread:
        at = int(np.argmax(np.abs(means[:, worst] - np.median(means[:, worst]))))
        raise InputDataError(
            f"{what} channel {worst}: its 1-s means spread {spread[worst]:.4g} {unit} peak to peak (still: "
            f"< {max_spread:.4g}); the recording moved (around t = {at} s), record it standing still")


@record
class SensorFit:
    """Fits of every channel of one sensor and the figure for the config (median over channels)."""

    channels: tuple[NoiseFit, ...]
    curves: tuple[AllanCurve, ...]

    @property
    def density(self) -> float:
        return float(np.median([c.density for c in self.channels]))

    @property
    def markov_sigma(self) -> float:
        return float(np.median([c.markov_sigma for c in self.channels]))

    @property
    def markov_tau_s(self) -> float:
        return float(np.median([c.markov_tau_s for c in self.channels]))


def fit_sensor(base_means: Array, base_rate_hz: float, what: str, max_spread: float, unit: str) -> SensorFit:
    """Check stillness, then ADEV and fit for every column of `base_means` (n, c)."""
    x = np.asarray(base_means, dtype=float)
    if x.ndim != 2 or x.shape[0] < 8:
        raise InputDataError(f"{what}: {x.shape[0] if x.ndim else 0} samples are far too few for an Allan deviation")
    check_still(x, base_rate_hz, max_spread, what, unit)
    curves = tuple(allan_deviation(x[:, c], base_rate_hz) for c in range(x.shape[1]))
    fit = SensorFit(tuple(fit_noise(curve, f"{what} channel {c}") for c, curve in enumerate(curves)), curves)
    duration = curves[0].duration_s
    if MIN_SPAN_TIME_CONSTANTS * fit.markov_tau_s > duration:
        raise InputDataError(
            f"{what}: the recording ({duration:.0f} s) is too short to fit the Gauss–Markov drift: its time "
            f"constant looks like {fit.markov_tau_s:.0f} s, and the fit needs {MIN_SPAN_TIME_CONSTANTS:.0f}× that "
            f"({MIN_SPAN_TIME_CONSTANTS * fit.markov_tau_s:.0f} s)")
    return fit
