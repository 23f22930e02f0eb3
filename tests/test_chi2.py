from __future__ import annotations

import pytest
from scipy.stats import chi2

from companion.estimator.chi2 import chi2_cdf, chi2_quantile


@pytest.mark.parametrize("dof", [1, 2, 3, 6, 15, 150, 750, 3000, 12_500])
@pytest.mark.parametrize("p", [0.001, 0.05, 0.5, 0.95, 0.999, 0.999999])
def test_quantile_matches_scipy(p: float, dof: int) -> None:
    assert chi2_quantile(p, dof) == pytest.approx(chi2.ppf(p, dof), rel=1e-10)


def test_cdf_matches_scipy() -> None:
    for dof, q in ((1, 0.5), (3, 7.8), (750, 700.0), (750, 900.0), (6, 0.01)):
        assert chi2_cdf(q, dof) == pytest.approx(chi2.cdf(q, dof), rel=1e-11, abs=1e-14)


def test_bad_arguments() -> None:
    with pytest.raises(ValueError):
        chi2_quantile(1.0, 3)
    with pytest.raises(ValueError):
        chi2_quantile(0.5, 0)
