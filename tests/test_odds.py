"""The odds of a plan: estimate_success on the experiment runner, validated against fresh seeds."""

import numpy as np
import pytest

from mpc import LookAheadController
from needle_opt import InvalidInputError, OptionsError
from needle_opt.experiments.odds import estimate_success
from needle_opt.reference_paths import dbs_plan
from needle_opt.loop.simulate import SimConfig


def test_estimate_success_reports_rate_interval_and_quantiles():
    plan = dbs_plan("A")
    odds = estimate_success(plan, plan.scene, LookAheadController(), SimConfig(), 3, np.random.default_rng(0))
    assert odds.n == 3 and len(odds.records) == 3 and odds.reached <= 3
    assert odds.probability == odds.reached / 3
    low, high = odds.interval
    assert 0.0 <= low <= odds.probability <= high <= 1.0
    q = odds.final_error_quantiles
    assert q["q05"] <= q["q50"] <= q["q95"] <= q["max"]
    again = estimate_success(plan, plan.scene, LookAheadController, SimConfig(), 3, np.random.default_rng(0))  # a factory
    assert [r["final_error"] for r in again.records] == [r["final_error"] for r in odds.records]
    with pytest.raises(OptionsError, match="n"):
        estimate_success(plan, plan.scene, LookAheadController(), SimConfig(), 0, np.random.default_rng(0))
    with pytest.raises(InvalidInputError, match="controller"):
        estimate_success(plan, plan.scene, 3.0, SimConfig(), 2, np.random.default_rng(0))


@pytest.mark.slow
def test_predicted_success_rate_holds_on_fresh_seeds():
    """A 0.45 mm tolerance puts the plan's odds in the middle, where a wrong estimate would show:
    the rate observed on 60 fresh insertions lies inside the 95 % interval predicted from 40."""
    plan = dbs_plan("A")
    config = SimConfig(target_tolerance=0.45)
    predicted = estimate_success(plan, plan.scene, LookAheadController(), config, 40, np.random.default_rng(101))
    observed = estimate_success(plan, plan.scene, LookAheadController(), config, 60, np.random.default_rng(202))
    assert 0.2 < predicted.probability < 0.8, predicted.probability  # not a trivially certain plan
    low, high = predicted.interval
    assert low <= observed.probability <= high, (predicted.probability, predicted.interval, observed.probability)
