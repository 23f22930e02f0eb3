"""χ² quantiles for the NIS gates, without scipy.special (whose import costs more start-up time
than the whole short replay it would serve).

P(a, x) is the regularised lower incomplete gamma function (series for x < a + 1, Lentz's
continued fraction otherwise: Numerical Recipes §6.2); the quantile solves P(ν/2, q/2) = p by
bisection on a bracket followed by Newton steps, to full double precision.
"""

from __future__ import annotations

import math

_EPS = 1e-15
_TINY = 1e-300


def _gamma_p(a: float, x: float) -> float:
    """Regularised lower incomplete gamma P(a, x), a > 0, x ≥ 0."""
    if x <= 0.0:
        return 0.0
    log_prefactor = a * math.log(x) - x - math.lgamma(a)
    if x < a + 1.0:
        term = 1.0 / a
        total = term
        ap = a
        for _ in range(100_000):
            ap += 1.0
            term *= x / ap
            total += term
            if abs(term) < abs(total) * _EPS:
                break
        return min(1.0, total * math.exp(log_prefactor))
    # Continued fraction for Q = 1 − P (modified Lentz).
    b = x + 1.0 - a
    c = 1.0 / _TINY
    d = 1.0 / b
    h = d
    for i in range(1, 100_000):
        an = -i * (i - a)
        b += 2.0
        d = an * d + b
        d = _TINY if abs(d) < _TINY else d
        c = b + an / c
        c = _TINY if abs(c) < _TINY else c
        d = 1.0 / d
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < _EPS:
            break
    return max(0.0, 1.0 - math.exp(log_prefactor) * h)


def chi2_cdf(q: float, dof: float) -> float:
    return _gamma_p(0.5 * dof, 0.5 * q)


def chi2_quantile(p: float, dof: float) -> float:
    """q with P(χ²_dof ≤ q) = p, for 0 < p < 1 and dof > 0."""
    if not (0.0 < p < 1.0) or not dof > 0:
        raise ValueError(f"need 0 < p < 1 and dof > 0, got p={p}, dof={dof}")
    lo, hi = 0.0, max(1.0, dof)
    while chi2_cdf(hi, dof) < p:
        lo, hi = hi, 2.0 * hi
    for _ in range(200):  # bisection to a tight bracket
        mid = 0.5 * (lo + hi)
        if chi2_cdf(mid, dof) < p:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-12 * hi:
            break
    q = 0.5 * (lo + hi)
    k = 0.5 * dof
    for _ in range(5):  # Newton on the cdf: its density is x^{k−1} e^{−x/2} / (2^k Γ(k))
        dens = math.exp((k - 1.0) * math.log(q) - 0.5 * q - k * math.log(2.0) - math.lgamma(k))
        if dens <= 0.0:
            break
        step = (chi2_cdf(q, dof) - p) / dens
        q_new = q - step
        if not lo <= q_new <= hi:
            break
        q = q_new
        if abs(step) <= 1e-15 * q:
            break
    return q
