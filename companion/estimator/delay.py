"""Residual delay of the accelerometer array against the gyro (DESIGN §3 model, a time shift).

On the filter grid, the force-free combinations y = P a of the array obey

    y_j(t) = ω(t − δ)ᵀ S_j ω(t − δ) + c_j·ω̇(t − δ) + β_j

where ω is the true rate, β_j = (P b)_j the (slowly varying) accelerometer bias and δ the
delay of the array: a sample stamped t was taken at t − δ (δ > 0: the array's stamps are late,
e.g. a transport delay that the clock maps did not see).  The gyro reads ω_g = ω + b_g, so

    y_j − ω_gᵀ S_j ω_g = −2 (S_j ω_g)·b_g + const_j      (at the right shift of ω_g)

is linear in the unknown gyro bias b_g (shared by every row) and one constant per row.  Both
streams are first box-averaged over ``average_s`` (10 ms: the motion is below a few Hz, the
white noise of both sensors reaches the Nyquist frequency, and averaging both alike adds no
relative delay).  For each candidate shift of whole grid samples within ±max_delay, that
least-squares problem is solved and its residual sum of squares kept; the minimum is refined
with a parabola fitted to the costs around it (the cost is quadratic in δ over milliseconds, the
motion's time scale being seconds), whose curvature gives the 1σ (optimistic by the part the
gyro noise adds).  ω̇ (only for layouts where it leaks, c ≠ 0) is the centred difference of the
box-averaged gyro, which has no lag.

The least-squares problems only need sums over the boxes (a (3+k)² normal matrix, its
right-hand side and Σr² per shift), so ``DelayTracker`` accumulates them as grid samples come in
(exponentially forgotten over ``memory_s``) and ``estimate()`` solves the small systems at any
time: about 0.4 ms per push of 0.25 s of 5 kHz samples (the live loop pushes fixed pieces of
1,250; it was 0.7 ms with three-operand einsums) and 0.1 ms per estimate.
``estimate_delay`` is the same on a whole recording.

Accuracy (``paper`` profile, 30 s at 5 kHz, seed and misaligned layouts, 3 ms and −2 ms
delays): within 0.3 ms, 1σ 0.06–0.23 ms depending on how hard the drawn profile manoeuvres.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from companion.estimator import kernels
from companion.estimator.geometry import ArrayModel
from companion.records import record

Array = NDArray[np.float64]

DEFAULT_MAX_DELAY_S = 5e-3
# Box-mean length (s): the motion is below a few Hz, the sensors' white noise reaches the Nyquist
# frequency; averaging both streams alike (no relative delay) keeps the signal and drops the noise.
DEFAULT_AVERAGE_S = 10e-3
_LEAK_NEGLIGIBLE_M = 1e-9  # |c| below this: ω̇ does not enter y (radial pairs)
# Costs within this fraction of the residuals' square sum of each other are rounding (a few
# thousand boxes of ~1e-16 relative error each; a genuine motion moves them by 1e-3 and more).
_ROUNDING = 1e-9


@record
class DelayEstimate:
    delay_s: float  # the array's samples are stamped this much later than they were taken
    std_s: float  # 1σ from the cost's curvature and the residual scatter
    at_limit: bool  # the minimum is at ±max_delay: the true delay may be outside the range
    shifts_s: Array  # candidate delays
    cost: Array  # residual sum of squares per candidate
    samples: int  # grid samples used per candidate


class DelayTracker:
    """Accumulates the per-shift least-squares sums from grid samples pushed in order."""

    def __init__(self, model: ArrayModel, dt_s: float, *, max_delay_s: float = DEFAULT_MAX_DELAY_S,
                 average_s: float = DEFAULT_AVERAGE_S, memory_s: float = math.inf,
                 compiled: bool | None = None) -> None:
        if not (dt_s > 0 and max_delay_s >= 0 and average_s >= 0 and memory_s > 0):
            raise ValueError("dt_s and memory_s must be > 0, max_delay_s and average_s >= 0")
        self.model = model
        self.dt_s = float(dt_s)
        self.L = math.ceil(max_delay_s / dt_s - 1e-9)
        self.M = max(1, round(average_s / dt_s))
        self.shifts = np.arange(-self.L, self.L + 1)
        self.leaks = model.omega_dot_leak > _LEAK_NEGLIGIBLE_M
        # Forgetting per box: the sums decay with time constant memory_s.
        self.lam = math.exp(-self.M * self.dt_s / memory_s) if math.isfinite(memory_s) else 1.0
        # compiled: the sums in _kernels.delay_accumulate (None: where built; False: the numpy form).
        self.compiled = compiled
        self._shifts64 = np.ascontiguousarray(self.shifts, dtype=np.int64)
        self._S_flat = np.ascontiguousarray(model.S.reshape(model.rows, 9), dtype=float)
        self._c = np.ascontiguousarray(model.c, dtype=float)
        self.reset()

    def reset(self) -> None:
        """Forget everything (the grid restarted: samples are no longer contiguous)."""
        S, k = self.shifts.size, self.model.rows
        self._w = np.empty((0, 3))
        self._y = np.empty((0, k))
        self._buf0 = 0  # global grid index of the buffers' first sample
        self._n = 0  # grid samples pushed
        # First box starts where every shift (and the ω̇ neighbour box) has gyro before it.
        self._next_box = self.L + self.M
        self._A_bb = np.zeros((S, 3, 3))
        self._A_bc = np.zeros((S, 3, k))
        self._rhs_b = np.zeros((S, 3))
        self._rhs_c = np.zeros((S, k))
        self._rr = np.zeros(S)
        self._wsum = 0.0
        self.boxes = 0

    def push(self, gyro_rad_s: Array, accel_m_s2: Array) -> None:
        """Append consecutive grid samples: gyro (n, 3) and accel (n, m)."""
        w = np.asarray(gyro_rad_s, dtype=float).reshape(-1, 3)
        a = np.asarray(accel_m_s2, dtype=float)
        if a.shape != (w.shape[0], self.model.P.shape[1]):
            raise ValueError(f"gyro (n, 3) and accel (n, {self.model.P.shape[1]}), got {w.shape} and {a.shape}")
        if w.shape[0] == 0:
            return
        self._w = np.concatenate((self._w, w))
        self._y = np.concatenate((self._y, a @ self.model.P.T))
        self._n += w.shape[0]
        M, L = self.M, self.L
        # Box i (start b) is ready when the gyro reaches b + 2M + L (shift −L, next box for ω̇).
        n_ready = max(0, (self._n - (2 * M + L) - self._next_box) // M + 1)
        if n_ready == 0:
            return
        starts = self._next_box + M * np.arange(n_ready) - self._buf0  # buffer-relative
        self._accumulate(starts)
        self._next_box += M * n_ready
        keep_from = self._next_box - 2 * M - L - self._buf0  # earliest gyro a later box needs
        if keep_from > 0:
            self._w, self._y = self._w[keep_from:], self._y[keep_from:]
            self._buf0 += keep_from

    def _accumulate(self, starts: NDArray[np.int64]) -> None:
        nb = starts.shape[0]
        wts = self.lam ** np.arange(nb - 1, -1, -1, dtype=float)  # newest weighs 1
        decay = self.lam**nb
        k_mod = kernels.choose(self.compiled)
        if k_mod is not None:
            # The same sums in one compiled pass (no (shifts, boxes, rows, 3) temporaries).
            model = self.model
            k_mod.delay_accumulate(nb, self.shifts.size, model.rows, self.M, int(self.leaks), self.dt_s, decay,
                                   np.ascontiguousarray(self._w), np.ascontiguousarray(self._y),
                                   np.ascontiguousarray(starts, dtype=np.int64), self._shifts64,
                                   self._S_flat, self._c, wts, self._A_bb, self._A_bc, self._rhs_b, self._rhs_c,
                                   self._rr)
        else:
            self._accumulate_numpy(starts, wts, decay)
        self._wsum = decay * self._wsum + float(np.sum(wts))
        self.boxes += nb

    def _accumulate_numpy(self, starts: NDArray[np.int64], wts: Array, decay: float) -> None:
        M, model = self.M, self.model
        cs = np.concatenate((np.zeros((1, 3)), np.cumsum(self._w, axis=0)))
        cy = np.concatenate((np.zeros((1, model.rows)), np.cumsum(self._y, axis=0)))
        y = (cy[starts + M] - cy[starts]) / M  # (nb, k)
        g0 = starts[None, :] - self.shifts[:, None]  # (S, nb) gyro window starts

        def box(offset: int) -> Array:
            return np.asarray((cs[g0 + offset + M] - cs[g0 + offset]) / M, dtype=float)

        W = box(0)  # (S, nb, 3)
        Sw = np.einsum("jab,snb->snja", model.S, W)
        r = y[None, :, :] - np.einsum("sna,snja->snj", W, Sw)
        if self.leaks:
            wdot = (box(M) - box(-M)) / (2.0 * M * self.dt_s)  # centred: no lag
            r = r - wdot @ model.c.T
        G = -2.0 * Sw
        nb = starts.shape[0]
        k = model.rows
        S = G.shape[0]
        # The weighted sums over boxes n (and rows j) as batched matrix products over the shifts s
        # (three-operand einsums cost several times as much): with Gw = wts_n G_snja,
        # A_bb = Σ_nj Gw_snja G_snjb, A_bc = Σ_n Gw_snja, rhs_b = Σ_nj Gw_snja r_snj.
        Gw = G * wts[None, :, None, None]
        Gw_rows = Gw.reshape(S, nb * k, 3)
        self._A_bb = decay * self._A_bb + Gw_rows.transpose(0, 2, 1) @ G.reshape(S, nb * k, 3)
        self._A_bc = decay * self._A_bc + Gw.sum(axis=1).transpose(0, 2, 1)
        self._rhs_b = decay * self._rhs_b + (Gw_rows.transpose(0, 2, 1) @ r.reshape(S, nb * k, 1))[:, :, 0]
        self._rhs_c = decay * self._rhs_c + wts @ r
        self._rr = decay * self._rr + (r * r).sum(axis=2) @ wts

    def costs(self) -> Array:
        """Residual sum of squares per candidate shift (box units; weighted)."""
        k = self.model.rows
        S = self.shifts.size
        A = np.zeros((S, 3 + k, 3 + k))
        A[:, :3, :3] = self._A_bb
        A[:, :3, 3:] = self._A_bc
        A[:, 3:, :3] = np.transpose(self._A_bc, (0, 2, 1))
        A[:, 3:, 3:] = self._wsum * np.eye(k)
        rhs = np.concatenate((self._rhs_b, self._rhs_c), axis=1)
        # The pseudo-inverse: a motion that does not excite every rate (or a degenerate stream)
        # leaves A singular; the cost is then the best fit in the excited directions.
        theta = np.einsum("spq,sq->sp", np.linalg.pinv(A, hermitian=True), rhs)
        return np.asarray(self._rr - np.einsum("sp,sp->s", theta, rhs), dtype=float)

    def estimate(self) -> DelayEstimate | None:
        """The delay from what was pushed so far (None: fewer than 10 boxes per unknown)."""
        p = 3 + self.model.rows
        if self.boxes < 10 * p:
            return None
        cost = self.costs()
        shifts, M, L = self.shifts, self.M, self.L
        best = int(np.argmin(cost))
        # A parabola through the costs within ±M/2 shifts of the minimum (the box means make the
        # cost smooth over that scale; the motion makes it quadratic over milliseconds).
        half = max(1, M // 2)
        lo_i, hi_i = max(0, best - half), min(shifts.size, best + half + 1)
        if hi_i - lo_i < 3:
            lo_i, hi_i = max(0, min(best - 1, shifts.size - 3)), min(shifts.size, max(best + 2, 3))
        x = shifts[lo_i:hi_i].astype(float)
        if x.size >= 3:
            c2, c1, _ = np.polyfit(x, cost[lo_i:hi_i], 2)
        else:
            c2, c1 = 0.0, 0.0
        # Costs that differ by no more than rounding of the residuals' square sum (or a negative
        # one: a sum of squares) are a degenerate stream (a stuck sensor, nothing moving) whose
        # singular normal equations fit every shift alike, which says nothing of the delay.  Which
        # of the two shows depends on the order the sums were taken in (compiled or numpy).
        spread = float(np.max(cost) - np.min(cost))
        degenerate = bool(np.min(cost) < 0.0) or spread <= _ROUNDING * float(np.max(np.abs(self._rr)))
        if c2 > 0 and not degenerate:
            vertex = float(np.clip(-c1 / (2.0 * c2), -L, L))
            # max(·, 0): a noise-free stream's best cost is zero up to rounding, either sign.
            sigma2 = max(float(cost[best]), 0.0) / max(self._wsum * self.model.rows - p, 1.0)
            # SSR(δ) ≈ SSR_min + c2·(δ − δ̂)² in samples: var(δ̂) = σ² / c2.
            std = math.sqrt(sigma2 / c2) * self.dt_s
        else:
            vertex, std = float(shifts[best]), math.inf
        at_limit = best in (0, shifts.size - 1) or abs(vertex) >= L
        return DelayEstimate(vertex * self.dt_s, std, at_limit, shifts.astype(float) * self.dt_s, cost,
                             self.boxes * M)


def estimate_delay(gyro_rad_s: Array, accel_m_s2: Array, model: ArrayModel, dt_s: float, *,
                   max_delay_s: float = DEFAULT_MAX_DELAY_S, average_s: float = DEFAULT_AVERAGE_S
                   ) -> DelayEstimate:
    """The constant delay of `accel_m_s2` (n, m) against `gyro_rad_s` (n, 3), both on one grid."""
    w = np.asarray(gyro_rad_s, dtype=float)
    a = np.asarray(accel_m_s2, dtype=float)
    if w.ndim != 2 or w.shape[1] != 3 or a.shape != (w.shape[0], model.P.shape[1]):
        raise ValueError(f"gyro (n, 3) and accel (n, {model.P.shape[1]}) on one grid, got {w.shape} and {a.shape}")
    tracker = DelayTracker(model, dt_s, max_delay_s=max_delay_s, average_s=average_s)
    tracker.push(w, a)
    est = tracker.estimate()
    if est is None:
        raise ValueError(f"too few samples for a delay estimate: {w.shape[0]}")
    return est
