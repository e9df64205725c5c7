"""The Wilson interval against independent references: the closed-form quadratic it solves and its
binomial coverage computed exactly."""

import math

import numpy as np
import pytest
from scipy.stats import binom, norm

from needle_opt import InvalidInputError
from needle_opt.experiments.odds import wilson_interval


@pytest.mark.parametrize("k, n", [(0, 10), (3, 10), (10, 10), (37, 40), (500, 1000)])
def test_wilson_ends_solve_the_score_equation(k, n):
    # the ends are the p with (k/n - p)^2 = z^2 p (1 - p) / n
    z = norm.ppf(0.975)
    for p in wilson_interval(k, n):
        if 0.0 < p < 1.0:
            assert (k / n - p) ** 2 == pytest.approx(z * z * p * (1 - p) / n, rel=1e-9, abs=1e-15)
    low, high = wilson_interval(k, n)
    assert low <= k / n <= high


def test_wilson_coverage_is_near_nominal():
    # exact coverage over k ~ Binomial(n, p), averaged over p: within 2 points of 95 %
    n = 40
    coverages = []
    for p in np.linspace(0.05, 0.95, 19):
        ks = np.arange(n + 1)
        covered = np.array([lo <= p <= hi for lo, hi in (wilson_interval(int(k), n) for k in ks)])
        coverages.append(float(binom.pmf(ks, n, p)[covered].sum()))
    assert abs(np.mean(coverages) - 0.95) < 0.02
    assert min(coverages) > 0.88


def test_bad_counts_raise():
    with pytest.raises(InvalidInputError, match="successes"):
        wilson_interval(11, 10)
    with pytest.raises(InvalidInputError, match="n"):
        wilson_interval(0, 0)
    assert math.isclose(wilson_interval(0, 10)[0], 0.0)
