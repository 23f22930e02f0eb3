"""Is the array calibrated as the config says?  A χ² test of the innovations against specific force.

The projector P cancels the specific force f only for the configured sensing axes and unit scale
factors.  A channel whose true axis is off by δn (rad) or whose scale is off by s adds to y = P a a
leak L f with L = P (diag(s) N + δN): about 1e-3 · 10 m/s² for 1 mrad in manoeuvring flight, the
size of the array's own rotation signal at 0.1 rad/s.  The filter does not notice on its own: the
constant part of L f goes into the accelerometer-bias states, and in a fixed wing ω × v makes f
linear in ω, like the gyro-bias term J ε, so part of the leak becomes gyro bias (the NIS moves by
1–2 %).  What remains in the innovations correlates with f, and nothing else does.

Per window w (already formed by the filter, companion.estimator.ekf.window_innovations): the mean
innovation ē_w (k) at the predicted state, its covariance S_w = R/M + H̄ P⁻ H̄ᵀ, and the window
mean of the array's own specific-force estimate f̄_w (3).  Model ē_w = L f̄_w + c + noise(S_w)
with c a constant (what the bias states have not absorbed yet).  Generalised least squares over
the windows of a sliding span, with x_w = [f̄_w, 1] and B = [L, c]:

    A = Σ (x_w x_wᵀ) ⊗ S_w⁻¹,   b = Σ x_w ⊗ S_w⁻¹ ē_w,
    χ² = b̃ᵀ Ã⁻¹ b̃,   Ã = A_LL − A_Lc A_cc⁻¹ A_cL,   b̃ = b_L − A_Lc A_cc⁻¹ b_c

(the score test for L = 0 with c free).  Innovations of a consistent filter are white, so under
L = 0 this is χ² with 3k degrees of freedom (fewer when f does not vary in every direction: only
the excited directions count).  The sums are kept cumulatively and snapshotted once per block
(1 s), so the cost is a few small matrix products per window and one small solve per block.

``f̄_w`` is the least-squares specific force at O from the configured axes, A⁺ (ā − S-terms − c·ω̇):
its accelerometer noise is uncorrelated with that of y (P N = 0), and its own calibration error is
second order.
"""

from __future__ import annotations

from collections import deque

import numpy as np
from numpy.typing import NDArray

from companion.estimator import kernels
from companion.estimator.chi2 import chi2_quantile
from companion.estimator.geometry import angular_acceleration_gain, quadratic_form
from companion.records import record

Array = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]

# Directions of the centred specific-force information below this fraction of the largest carry
# too little excitation to test (they would only add noise to χ²).
_EXCITATION_FLOOR = 1e-8


@record
class LeakCheckSettings:
    block_windows: int  # windows per evaluation (about 1 s)
    span_blocks: int  # blocks in the sliding span tested
    false_alarm_probability: float  # per evaluation, of χ² above its threshold when calibrated


def settings_for(window_s: float, *, span_s: float = 20.0, block_s: float = 1.0,
                 false_alarm_probability: float = 1e-9) -> LeakCheckSettings:
    """Blocks of about `block_s`, a sliding span of about `span_s`.

    The default rate, 1e-9 per evaluation, is one false alarm per 30 years of flight at one test a
    second for a filter whose innovations are as it thinks; the test is made that strict because a
    real leak of 1 mrad gives a χ² in the thousands within 20 s (see the tests).
    """
    block = max(1, round(block_s / window_s))
    return LeakCheckSettings(block, max(1, round(span_s / (block * window_s))), false_alarm_probability)


class SpecificForce:
    """Window means of the array's specific-force estimate at O (configured axes)."""

    def __init__(self, positions_b_m: Array, axes_b: Array) -> None:
        N = np.asarray(axes_b, dtype=float)
        pinv = np.linalg.pinv(N)  # (3, m) least squares A⁺
        S_i = quadratic_form(positions_b_m, N)  # (m, 3, 3)
        c_i = angular_acceleration_gain(positions_b_m, N)  # (m, 3)
        self._pinv_t = np.ascontiguousarray(pinv.T)
        self._S_flat_t = np.ascontiguousarray((pinv @ S_i.reshape(-1, 9)).T)  # (9, 3)
        self._c_t = np.ascontiguousarray((pinv @ c_i).T)  # (3, 3)

    def window_means(self, accel_m_s2: Array, rate_square_sums: Array, omega_dot_rad_s2: Array | None,
                     samples_per_window: int) -> Array:
        """(W, 3) f̄ per window from the readings (W·M, m), Σ ω̂ω̂ᵀ per window (W, 3, 3) and ω̇
        (W·M, 3) or None."""
        M = samples_per_window
        a = np.asarray(accel_m_s2, dtype=float)
        nw = a.shape[0] // M
        # Window sums as a product with ones: several times faster than .sum(axis=1) on (W, M, m).
        ones = np.ones(M)
        a_sum = ones @ a[:nw * M].reshape(nw, M, -1)
        f_sum = a_sum @ self._pinv_t - rate_square_sums.reshape(nw, 9) @ self._S_flat_t
        if omega_dot_rad_s2 is not None:
            f_sum -= (ones @ np.asarray(omega_dot_rad_s2)[:nw * M].reshape(nw, M, 3)) @ self._c_t
        return np.asarray(f_sum / M, dtype=float)


@record
class LeakTest:
    window: int  # windows processed when the test was made
    chi2: float
    dof: int
    threshold: float

    @property
    def suspect(self) -> bool:
        return self.chi2 > self.threshold


def segment_sums(x: Array, S_inv: Array, u: Array, bounds: IntArray, *,
                 compiled: bool | None = None) -> tuple[Array, Array]:
    """Σ (x_w x_wᵀ) ⊗ S_w⁻¹ (4k × 4k) and Σ x_w ⊗ u_w (4k) over each segment of consecutive windows,
    segment j the windows ``bounds[j] ≤ w < bounds[j + 1]`` (bounds from 0 to W, increasing, none
    empty): x (W, 4), S_inv (W, k, k), u (W, k).  Compiled (``_kernels.leak_sums``) where built: it
    keeps no per-window term, where this numpy form holds W·16k² floats (~50 MB for a 10-minute
    replay) and reduces them; `compiled` as in ``kernels.choose``."""
    nw, k = u.shape
    nseg = bounds.shape[0] - 1
    k_mod = kernels.choose(compiled)
    if k_mod is not None:
        seg_A, seg_b = np.empty((nseg, 4 * k, 4 * k)), np.empty((nseg, 4 * k))
        k_mod.leak_sums(nw, k, nseg, *(np.ascontiguousarray(a, dtype=float) for a in (x, S_inv, u)),
                        np.ascontiguousarray(bounds, dtype=np.int64), seg_A, seg_b)
        return seg_A, seg_b
    # A_w = (x xᵀ) ⊗ S⁻¹ and b_w = x ⊗ u, as broadcast products (a three-operand einsum is
    # several times slower).
    xx = x[:, :, None] * x[:, None, :]
    A_w = (xx[:, :, None, :, None] * S_inv[:, None, :, None, :]).reshape(nw, 4 * k, 4 * k)
    b_w = (x[:, :, None] * u[:, None, :]).reshape(nw, 4 * k)
    return np.add.reduceat(A_w, bounds[:-1], axis=0), np.add.reduceat(b_w, bounds[:-1], axis=0)


def span_statistic(A0: Array, A1: Array, b0: Array, b1: Array, kk: int, *,
                   compiled: bool | None = None) -> tuple[float, int] | None:
    """(χ², dof) of the score test on a span (the module docstring), from the cumulative sums at
    its two ends: A = A1 − A0, b = b1 − b0, the first kk = 3k rows L's; None when there is nothing
    to test (A not finite, no accepted window, no direction excited).  Compiled
    (``_kernels.leak_statistic``: Cholesky for the c block, Householder reduction and QL for Ã)
    where built; this numpy form where not, or where the compiled one cannot decide; `compiled`
    as in ``kernels.choose``."""
    k_mod = kernels.choose(compiled)
    if k_mod is not None:
        got = k_mod.leak_statistic(A0.shape[0], kk, _EXCITATION_FLOOR, *(np.ascontiguousarray(a, dtype=float)
                                                                          for a in (A0, A1, b0, b1)))
        if got is None or isinstance(got, tuple):
            return got
    A, b = A1 - A0, b1 - b0
    A_cc = A[kk:, kk:]
    if not (np.all(np.isfinite(A)) and np.trace(A_cc) > 0.0):
        return None
    G = np.linalg.solve(A_cc, np.column_stack((A[kk:, :kk], b[kk:])))
    A_t = A[:kk, :kk] - A[:kk, kk:] @ G[:, :kk]
    b_t = b[:kk] - A[:kk, kk:] @ G[:, kk]
    vals, vecs = np.linalg.eigh(0.5 * (A_t + A_t.T))
    keep = vals > _EXCITATION_FLOOR * max(float(vals[-1]), 0.0)
    dof = int(np.count_nonzero(keep))
    if dof == 0:
        return None
    proj = vecs[:, keep].T @ b_t
    return float(np.sum(proj * proj / vals[keep])), dof


class LeakCheck:
    """The sliding χ² test of the module docstring, fed with every chunk of filtered windows."""

    def __init__(self, rows: int, settings: LeakCheckSettings) -> None:
        self.rows = rows
        self.settings = settings
        n = 4 * rows
        self._cum_A = np.zeros((n, n))
        self._cum_b = np.zeros(n)
        self._windows = 0
        self._snapshots: deque[tuple[Array, Array]] = deque(maxlen=settings.span_blocks + 1)
        self._snapshots.append((self._cum_A.copy(), self._cum_b.copy()))
        self._thresholds: dict[int, float] = {}
        self.last: LeakTest | None = None
        self.first_suspect: LeakTest | None = None  # the first test that failed
        self.worst: LeakTest | None = None  # the test with the largest χ²/threshold
        self.tests = 0

    @property
    def windows(self) -> int:
        """Windows added so far."""
        return self._windows

    @property
    def suspect(self) -> bool:
        """The newest test found a residual that correlates with the specific force."""
        return self.last is not None and self.last.suspect

    def _threshold(self, dof: int) -> float:
        if dof not in self._thresholds:
            self._thresholds[dof] = chi2_quantile(1.0 - self.settings.false_alarm_probability, dof)
        return self._thresholds[dof]

    def update(self, innovation_mean: Array, innovation_cov: Array, f_mean: Array,
               accepted: Array | BoolArray) -> None:
        """Add W windows: ē (W, k), S (W, k, k), f̄ (W, 3), accepted (W,) (rejected ones are left out)."""
        nw = innovation_mean.shape[0]
        if nw == 0:
            return
        S_inv = np.linalg.inv(innovation_cov) * np.asarray(accepted, dtype=float)[:, None, None]
        x = np.empty((nw, 4))
        x[:, :3] = f_mean
        x[:, 3] = 1.0
        u = np.einsum("wjl,wl->wj", S_inv, innovation_mean)
        B = self.settings.block_windows
        # Windows (0-based within this chunk) that close a block; the sums up to each of them are
        # the running sums of the segments between them, and the windows after the last one are
        # the rest (added, not snapshotted).
        ends = np.flatnonzero((self._windows + np.arange(1, nw + 1)) % B == 0)
        rest = int(ends[-1]) + 1 if ends.size else 0
        bounds = np.array([0, *(ends + 1).tolist(), *([nw] if rest < nw else [])], dtype=np.int64)
        seg_A, seg_b = segment_sums(x, S_inv, u, bounds)
        for j, i in enumerate(ends):
            self._cum_A = self._cum_A + seg_A[j]
            self._cum_b = self._cum_b + seg_b[j]
            self._snapshots.append((self._cum_A, self._cum_b))
            if len(self._snapshots) == self._snapshots.maxlen:
                self._evaluate(self._windows + int(i) + 1)
        if rest < nw:
            self._cum_A = self._cum_A + seg_A[-1]
            self._cum_b = self._cum_b + seg_b[-1]
        self._windows += nw

    def _evaluate(self, window: int) -> None:
        (A0, b0), (A1, b1) = self._snapshots[0], self._snapshots[-1]
        found = span_statistic(A0, A1, b0, b1, 3 * self.rows)
        if found is None:
            return  # no accepted window in the span, or no excited direction
        chi2, dof = found
        test = LeakTest(window, chi2, dof, self._threshold(dof))
        self.last = test
        self.tests += 1
        if test.suspect and self.first_suspect is None:
            self.first_suspect = test
        if self.worst is None or chi2 / test.threshold > self.worst.chi2 / self.worst.threshold:
            self.worst = test
