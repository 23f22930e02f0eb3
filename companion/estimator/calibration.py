"""Ground calibration of the array (and what it shows of the gyro) from still poses.

The vehicle is set down still in six or more orientations, turned by hand in between.  At rest
every rotation term of an accelerometer's reading vanishes (ω = ω̇ = 0, so where it sits does not
matter) and channel i reads

    a_i = s_i n_iᵀ f + b_i,

f the specific force at the flight controller's IMU (−g in body axes).  Per still segment k the
means of a_i and of the flight controller's accelerometer f_k give one equation per channel;
least squares over the segments gives the vector s_i n_i (its direction is the sensing axis, its
length the scale factor) and the offset b_i.  The flight controller's accelerometer is the
reference: its axes define the body frame and its scale is taken as exact.  A constant offset of
it cancels (n_iᵀ b_fc is folded into b_i), but its own scale and cross-axis errors pass one to one
into the fitted scales and axes.

The turns between poses show the gyro's scale and cross-axis errors K (ω_gyro = (I + K) ω + …):
integrating the gyro from one pose to the next must carry the first pose's gravity direction onto
the second's.  With C̃ the attitude integrated from the gyro, the true one is (I − [ε]×) C̃ with
ε = ∫ C̃ K ω̃ dt to first order, so each turn gives two equations (rotation about gravity is not
seen) linear in the nine entries of K; a few Gauss–Newton passes remove the linearisation error.
The rest means themselves show the g-sensitivity G (ω_gyro at rest = b + G f): fitted with a bias
linear in time, the Earth rate (7.3e-5 rad/s, its direction in body axes unknown without heading)
left in the residual.

Pure functions of numpy arrays (no files, no config objects).
"""

from __future__ import annotations

import itertools

import numpy as np
from numpy.typing import NDArray

from companion import STANDARD_GRAVITY_M_S2 as G0_M_S2  # normalises the coverage figure
from companion.estimator import attitude as att
from companion.estimator import quaternion as quat
from companion.records import record

Array = NDArray[np.float64]

# Still detection: means over blocks of this long, compared within sliding windows of this long.
STILL_BLOCK_S = 0.05
STILL_WINDOW_S = 0.5
# A block mean deviating from its window's mean by more than this many σ of the sensor's white
# noise (block mean σ = density / √block_s) is motion.
STILL_K_SIGMA = 6.0
# Floors for the thresholds (quantisation, vibration of a bench): rad/s and m/s².
STILL_GYRO_FLOOR_RAD_S = 2e-4
STILL_ACCEL_FLOOR_M_S2 = 2e-3
MIN_STILL_S = 1.5  # a still stretch shorter than this is not a pose
STILL_MARGIN_S = 0.2  # trimmed from each end of a still stretch (the start and end of a turn)
# Two segments whose gravity directions are closer than this are the same pose.
SAME_POSE_RAD = np.deg2rad(20.0)
MIN_POSES = 6
# Coverage: the smallest singular value of the design [f/g, 1]/√N.  The six faces give 1/√3.
MIN_COVERAGE = 0.25
# Samples per rotation increment when integrating the gyro through a turn.
TURN_SUBSTEPS = 10
GAUSS_NEWTON_PASSES = 3


@record
class Noise:
    """A sensor's noise as the config gives it: white density and first-order Gauss–Markov drift."""

    density: float  # unit/√Hz
    markov_sigma: float
    markov_tau_s: float


@record
class Segment:
    """One still stretch [start, stop) of the recording and its means."""

    start: int
    stop: int
    t_mid_s: float
    f_b_m_s2: Array  # (3,) mean flight-controller specific force
    accel_m_s2: Array  # (m,) mean of each array channel
    gyro_rad_s: Array  # (3,) mean gyro


@record
class Coverage:
    poses: int  # distinct gravity directions among the segments
    singular_values: Array  # (4,) of [f/g, 1]/√N, descending
    condition_number: float
    weakest_direction_b: Array  # (3,) unit body direction the poses see least of

    @property
    def min_singular_value(self) -> float:
        return float(self.singular_values[-1])


@record
class ChannelFit:
    axis_b: Array  # (3,) unit
    scale: float
    bias_m_s2: float
    axis_sigma_rad: float  # 1σ tilt of the axis (both perpendicular directions together)
    scale_sigma: float
    bias_sigma_m_s2: float
    residual_rms_m_s2: float  # rms of a − (s n)ᵀ f − b over the segments (drift included)
    chi2_per_dof: float  # whitened residuals: ≈ 1 when the noise model holds


@record
class GyroFit:
    error_matrix: Array  # (3, 3) K: scale errors on the diagonal, cross-axis terms off it
    error_matrix_sigma: Array  # (3, 3) 1σ of each entry
    g_sensitivity: Array  # (3, 3) G, rad/s per m/s²
    g_sensitivity_sigma: Array  # (3, 3)
    bias_rad_s: Array  # (3,) bias at the middle of the recording
    turns: int
    turn_residual_rms_rad: float
    rest_residual_rms_rad_s: float


def correct_array(accel_m_s2: Array, scale: Array, bias_m_s2: Array) -> Array:
    """Readings (…, m) → unit-gain readings along the calibrated axes: (a − bias) / scale.

    After this the channels read n_iᵀ(f + ω×(ω×r_i) + ω̇×r_i) + turn-on bias, which is what the
    projector and the filter's model assume, with n_i the calibrated `axis_b`.
    """
    a = np.asarray(accel_m_s2, dtype=float)
    return np.asarray((a - np.asarray(bias_m_s2, dtype=float)) / np.asarray(scale, dtype=float), dtype=float)


# --------------------------------------------------------------------------------------------
# Still segments


def _block_means(x: Array, block: int) -> Array:
    """Means of whole blocks of `block` rows, (nb, columns); none (0 rows) for a shorter x."""
    nb = x.shape[0] // block
    return np.asarray(x[: nb * block].reshape(nb, block, x.shape[1]).mean(axis=1), dtype=float)


def _quiet_blocks(means: Array, window: int, threshold: float) -> NDArray[np.bool_]:
    """(nb,) True where some window of `window` blocks containing the block has every block mean
    within `threshold` of the window's mean, on every axis."""
    nb = means.shape[0]
    quiet = np.zeros(nb, dtype=bool)
    if nb < window:
        return quiet
    view = np.lib.stride_tricks.sliding_window_view(means, window, axis=0)  # (nb−w+1, d, w)
    dev = np.abs(view - view.mean(axis=2, keepdims=True)).max(axis=(1, 2))
    still = dev <= threshold
    # Union of the still windows: block j is covered by windows j−w+1 … j.
    cover = np.convolve(still.astype(float), np.ones(window), mode="full")[:nb]
    quiet[:] = cover > 0.5
    return quiet


def still_segments(gyro_rad_s: Array, fc_accel_m_s2: Array, sample_rate_hz: float, *,
                   gyro_noise_density: float, accel_noise_density: float,
                   gyro_bias_bound_rad_s: float = np.inf) -> list[tuple[int, int]]:
    """[start, stop) sample ranges where gyro and flight-controller accelerometer are both still.

    The spread thresholds follow from the sensors' white-noise densities (per-sample σ =
    density·√fs), so a rest is recognised whatever the bias; a steady rotation (no spread) is told
    apart by its rate exceeding ``gyro_bias_bound_rad_s`` on some axis.  Each stretch loses
    STILL_MARGIN_S at both ends.
    """
    fs = float(sample_rate_hz)
    block = max(1, round(STILL_BLOCK_S * fs))
    window = max(2, round(STILL_WINDOW_S / (block / fs)))
    block_s = block / fs
    thr_g = max(STILL_K_SIGMA * gyro_noise_density / np.sqrt(block_s), STILL_GYRO_FLOOR_RAD_S)
    thr_a = max(STILL_K_SIGMA * accel_noise_density / np.sqrt(block_s), STILL_ACCEL_FLOOR_M_S2)
    gyro_blocks = _block_means(gyro_rad_s, block)
    quiet = (_quiet_blocks(gyro_blocks, window, thr_g)
             & _quiet_blocks(_block_means(fc_accel_m_s2, block), window, thr_a)
             & np.all(np.abs(gyro_blocks) <= gyro_bias_bound_rad_s, axis=1))
    edges = np.diff(np.concatenate(([0], quiet.astype(np.int8), [0])))
    starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    margin = round(STILL_MARGIN_S * fs)
    out: list[tuple[int, int]] = []
    for b0, b1 in zip(starts, stops, strict=True):
        i0, i1 = int(b0) * block + margin, int(b1) * block - margin
        if (i1 - i0) >= MIN_STILL_S * fs:
            out.append((i0, i1))
    return out


def segment_means(t_s: Array, gyro_rad_s: Array, accel_m_s2: Array, fc_accel_m_s2: Array,
                  ranges: list[tuple[int, int]]) -> list[Segment]:
    return [Segment(i0, i1, float(0.5 * (t_s[i0] + t_s[i1 - 1])), fc_accel_m_s2[i0:i1].mean(axis=0),
                    accel_m_s2[i0:i1].mean(axis=0), gyro_rad_s[i0:i1].mean(axis=0)) for i0, i1 in ranges]


# --------------------------------------------------------------------------------------------
# Coverage and the array fit


def distinct_poses(f_b_m_s2: Array) -> int:
    """Greedy count of gravity directions more than SAME_POSE_RAD apart."""
    units = f_b_m_s2 / np.linalg.norm(f_b_m_s2, axis=1, keepdims=True)
    centres: list[Array] = []
    for u in units:
        if all(float(np.dot(u, c)) < np.cos(SAME_POSE_RAD) for c in centres):
            centres.append(u)
    return len(centres)


def coverage(f_b_m_s2: Array) -> Coverage:
    """How well the poses determine s n and b: singular values of [f/g, 1]/√N."""
    f = np.asarray(f_b_m_s2, dtype=float)
    n = f.shape[0]
    X = np.hstack((f / G0_M_S2, np.ones((n, 1)))) / np.sqrt(n)
    _, s, vt = np.linalg.svd(X, full_matrices=False)
    s_full = np.zeros(4)
    s_full[: s.shape[0]] = s
    weak = vt[-1, :3] if s.shape[0] == 4 else np.eye(4)[s.shape[0], :3]
    norm = float(np.linalg.norm(weak))
    weak = weak / norm if norm > 1e-12 else np.array([0.0, 0.0, 1.0])
    cond = float(s_full[0] / s_full[-1]) if s_full[-1] > 0 else float("inf")
    return Coverage(distinct_poses(f), s_full, cond, np.asarray(weak, dtype=float))


def segment_covariance(t_mid_s: Array, duration_s: Array, noise: Noise, extra_white_var: float = 0.0) -> Array:
    """(N, N) covariance of the segments' mean errors: the Gauss–Markov drift is shared between
    segments (σ² e^{−|Δt|/τ}), the white noise averages down to density²/T in each."""
    t = np.asarray(t_mid_s, dtype=float)
    cov = noise.markov_sigma**2 * np.exp(-np.abs(t[:, None] - t[None, :]) / noise.markov_tau_s)
    cov[np.diag_indices_from(cov)] += noise.density**2 / np.asarray(duration_s, dtype=float) + extra_white_var
    return np.asarray(cov, dtype=float)


def _gls(X: Array, Y: Array, cov: Array) -> tuple[Array, Array, Array, Array]:
    """Generalised least squares Y = X θ + e, e ~ N(0, cov) for each column of Y.

    Returns (θ (p, c), (XᵀΣ⁻¹X)⁻¹ (p, p), residuals Y − Xθ, whitened residuals (N, c)).
    """
    L = np.linalg.cholesky(cov)
    Xw = np.linalg.solve(L, X)
    Yw = np.linalg.solve(L, Y)
    theta, *_ = np.linalg.lstsq(Xw, Yw, rcond=None)
    info_inv = np.linalg.inv(Xw.T @ Xw)
    return (np.asarray(theta, dtype=float), np.asarray(info_inv, dtype=float), np.asarray(Y - X @ theta, dtype=float),
            np.asarray(Yw - Xw @ theta, dtype=float))


def fit_channels(f_b_m_s2: Array, accel_m_s2: Array, cov: Array) -> list[ChannelFit]:
    """Per channel a = (s n)ᵀ f + b over the segments (N, 3), (N, m), by generalised least squares
    with `cov` (N, N) the covariance of a channel's segment-mean errors (`segment_covariance`:
    the reference's noise adds in through |s n| ≈ 1).

    The σ are the model's, inflated by √(χ²/dof) when the residuals are larger than it says.
    """
    f = np.asarray(f_b_m_s2, dtype=float)
    a = np.asarray(accel_m_s2, dtype=float)
    n = f.shape[0]
    X = np.hstack((f, np.ones((n, 1))))
    theta, info_inv, resid, white = _gls(X, a, cov)
    dof = max(n - 4, 1)
    fits: list[ChannelFit] = []
    for i in range(a.shape[1]):
        sn = theta[:3, i]
        scale = float(np.linalg.norm(sn))
        axis = sn / scale
        chi2 = float(np.sum(white[:, i] ** 2)) / dof
        cov_theta = max(1.0, chi2) * info_inv
        perp = np.eye(3) - np.outer(axis, axis)
        tilt = float(np.sqrt(max(np.trace(perp @ cov_theta[:3, :3] @ perp), 0.0))) / scale
        fits.append(ChannelFit(np.asarray(axis, dtype=float), scale, float(theta[3, i]), tilt,
                               float(np.sqrt(max(axis @ cov_theta[:3, :3] @ axis, 0.0))),
                               float(np.sqrt(cov_theta[3, 3])), float(np.sqrt(np.mean(resid[:, i] ** 2))),
                               chi2))
    return fits


# --------------------------------------------------------------------------------------------
# Gyro


def fit_rest_gyro(segments: list[Segment], cov: Array) -> tuple[Array, Array, Array, float]:
    """(b (3,), G (3,3), σ_G (3,3), rms residual) from the rest means ω_k = b + G f_k + e_k by
    generalised least squares, `cov` (N, N) the covariance of e_k on each axis (drift, white noise,
    and the Earth rate, whose direction in body axes changes from pose to pose)."""
    f = np.array([s.f_b_m_s2 for s in segments])
    w = np.array([s.gyro_rad_s for s in segments])
    n = f.shape[0]
    Z = np.hstack((np.ones((n, 1)), f))
    coef, info_inv, resid, white = _gls(Z, w, cov)  # coef (4, 3)
    dof = max(n - 4, 1)
    chi2 = np.maximum(np.sum(white**2, axis=0) / dof, 1.0)  # (3,) per gyro axis
    g_sigma = np.sqrt(np.outer(chi2, np.diag(info_inv)[1:]))
    return np.asarray(coef[0]), np.asarray(coef[1:].T), np.asarray(g_sigma), float(np.sqrt(np.mean(resid**2)))


def _turn_terms(rate: Array, dt_s: float, u_start: Array, u_end: Array) -> tuple[Array, Array]:
    """(H (3, 9), r (3,)) of one turn for rates ω̃ (n, 3) already corrected for bias.

    r = u_start − C̃ u_end and H θ its first-order model with θ = K row-major: r = [C̃ u_end]× ε,
    ε = Σ_ab K_ab ∫ C̃[:, a] ω̃_b dt (the integral as a sum over increments of TURN_SUBSTEPS
    samples, C̃ taken at the middle of each).
    """
    M = TURN_SUBSTEPS
    n = (rate.shape[0] // M) * M
    inc = att.window_increments(rate[:n], dt_s, M)
    phi = att.all_window_rotations(inc, np.zeros((inc.s.shape[0], 3)), dt_s)
    sums = inc.s
    if rate.shape[0] > n:  # the last < M samples as one more small increment
        tail = rate[n:].sum(axis=0, keepdims=True) * dt_s
        phi, sums = np.vstack((phi, tail)), np.vstack((sums, tail))
    starts = np.empty((phi.shape[0], 4))
    q: quat.Quat = (1.0, 0.0, 0.0, 0.0)
    for k in range(phi.shape[0]):  # sequential by nature; scalar quaternions are ~20× faster here
        starts[k] = q
        q = quat.propagate_tuple(q, *phi[k])
    mids = quat.multiply(starts, quat.from_rotation_vector(0.5 * phi))
    J = np.einsum("kia,kb->iab", quat.to_dcm(mids), sums)  # J[:, a, b] = ∫ C̃[:, a] ω̃_b dt
    v = quat.to_dcm(np.array(q)) @ u_end  # the end pose's gravity direction carried back by the gyro
    H = quat.skew(v) @ J.reshape(3, 9)
    return np.asarray(H, dtype=float), np.asarray(u_start - v, dtype=float)


def fit_turn_gyro(gyro_rad_s: Array, fc_accel_m_s2: Array, sample_rate_hz: float, segments: list[Segment],
                  g_sensitivity: Array) -> tuple[Array, Array, int, float]:
    """(K (3,3), σ_K (3,3), turns used, rms residual rad) from the turns between successive poses.

    The rate in a turn is corrected by the rest offsets (bias, Earth rate, G f at each pose)
    interpolated in time between the two poses, plus G (f(t) − interpolated f) inside the turn.
    """
    dt = 1.0 / float(sample_rate_hz)
    pieces = []
    for s0, s1 in itertools.pairwise(segments):
        i0, i1 = s0.stop, s1.start
        if i1 <= i0:
            continue
        o0 = s0.gyro_rad_s - g_sensitivity @ s0.f_b_m_s2
        o1 = s1.gyro_rad_s - g_sensitivity @ s1.f_b_m_s2
        idx = np.arange(i0, i1)
        x = ((idx - 0.5 * (s0.start + s0.stop)) / (0.5 * (s1.start + s1.stop) - 0.5 * (s0.start + s0.stop)))[:, None]
        rate = gyro_rad_s[i0:i1] - (o0 + x * (o1 - o0)) - fc_accel_m_s2[i0:i1] @ g_sensitivity.T
        u0 = s0.f_b_m_s2 / np.linalg.norm(s0.f_b_m_s2)
        u1 = s1.f_b_m_s2 / np.linalg.norm(s1.f_b_m_s2)
        pieces.append((rate, u0, u1))
    K = np.zeros((3, 3))
    H_all, r_all = np.zeros((0, 9)), np.zeros(0)
    for _ in range(GAUSS_NEWTON_PASSES):
        correction = np.linalg.inv(np.eye(3) + K).T  # ω = (I + K)⁻¹ ω̃, row vectors
        rows = [_turn_terms(rate @ correction, dt, u0, u1) for rate, u0, u1 in pieces]
        H_all = np.vstack([h for h, _ in rows]) if rows else np.zeros((0, 9))
        r_all = np.concatenate([r for _, r in rows]) if rows else np.zeros(0)
        if H_all.shape[0] < 9:
            break
        step, *_ = np.linalg.lstsq(H_all, r_all, rcond=None)
        # ω = (I + K)⁻¹ ω̃ with the step dK acting on the corrected rate: (I + K) ← (I + K)(I + dK)
        K = (np.eye(3) + K) @ (np.eye(3) + step.reshape(3, 3)) - np.eye(3)
    turns = len(pieces)
    if H_all.shape[0] < 9:
        return K, np.full((3, 3), np.inf), turns, float("nan")
    step, *_ = np.linalg.lstsq(H_all, r_all, rcond=None)
    final = r_all - H_all @ step
    dof = max(2 * turns - 9, 1)  # each turn sees two of its three components
    var = float(np.sum(final**2)) / dof
    hth = H_all.T @ H_all
    try:
        cov = var * np.linalg.inv(hth)
        sigma = np.sqrt(np.maximum(np.diag(cov), 0.0)).reshape(3, 3)
    except np.linalg.LinAlgError:
        sigma = np.full((3, 3), np.inf)
    return K, sigma, turns, float(np.sqrt(np.mean(final**2)))


def fit_gyro(gyro_rad_s: Array, fc_accel_m_s2: Array, sample_rate_hz: float, segments: list[Segment],
             cov: Array) -> GyroFit:
    """Rest fit (b, G) then turn fit (K); `cov` as for fit_rest_gyro."""
    b0, G, g_sigma, rest_rms = fit_rest_gyro(segments, cov)
    K, k_sigma, turns, turn_rms = fit_turn_gyro(gyro_rad_s, fc_accel_m_s2, sample_rate_hz, segments, G)
    return GyroFit(K, k_sigma, G, g_sigma, b0, turns, turn_rms, rest_rms)
