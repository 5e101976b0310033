"""Hand-made cases for experiments/stats.py: bootstrap CI, censoring, Mann-Whitney, folders."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from experiments import stats


def test_bootstrap_ci_contains_median_and_narrows_with_more_samples():
    rng = np.random.default_rng(1)
    small = rng.normal(30_000, 5_000, size=10)
    large = rng.normal(30_000, 5_000, size=200)
    lo_s, hi_s = stats.bootstrap_median_ci(small, n_resamples=2_000)
    lo_l, hi_l = stats.bootstrap_median_ci(large, n_resamples=2_000)
    assert lo_s <= stats.median(small) <= hi_s
    assert lo_l <= stats.median(large) <= hi_l
    assert hi_l - lo_l < hi_s - lo_s


def test_bootstrap_is_reproducible_with_the_fixed_seed():
    x = [1.0, 5.0, 2.0, 8.0, 3.0]
    assert stats.bootstrap_median_ci(x, n_resamples=500) == stats.bootstrap_median_ci(
        x, n_resamples=500
    )


def test_all_censored_gives_inf_median_and_inf_ci():
    steps = stats.censored([None] * 5)
    assert math.isinf(stats.median(steps))
    assert stats.bootstrap_median_ci(steps, n_resamples=200) == (math.inf, math.inf)


def test_one_of_five_censored_gives_finite_median_and_an_inf_upper_bound():
    steps = stats.censored([10_000, 20_000, 30_000, 40_000, None])
    assert stats.median(steps) == 30_000
    lo, hi = stats.bootstrap_median_ci(steps, n_resamples=2_000)
    assert lo <= 30_000 <= hi
    assert math.isinf(hi)  # resamples with 3+ censored draws have an infinite median


def test_half_censored_even_count_is_inf_and_median_is_inf_safe():
    assert math.isinf(stats.median(stats.censored([1.0, 2.0, None, None])))
    assert stats.median([1.0, 3.0, math.inf]) == 3.0
    assert stats.median([1.0, 3.0]) == 2.0


def test_mann_whitney_separated_vs_identical():
    a = [10.0, 11.0, 12.0, 13.0, 14.0, 15.0, 16.0, 17.0]
    b = [30.0, 31.0, 32.0, 33.0, 34.0, 35.0, 36.0, 37.0]
    sep = stats.mann_whitney(a, b)
    assert sep["p"] < 0.01 and sep["auc"] == 0.0
    same = stats.mann_whitney(a, a)
    assert same["p"] > 0.9 and same["auc"] == 0.5


def test_mann_whitney_censored_rank_last_and_all_ties():
    reached = [1_000.0, 2_000.0, 3_000.0, 4_000.0, 5_000.0, 6_000.0]
    never = [math.inf] * 6
    test = stats.mann_whitney(reached, never)
    assert test["p"] < 0.01 and test["auc"] == 0.0
    assert stats.mann_whitney(never, never)["p"] == 1.0
    assert list(stats.rank_values([3.0, math.inf, 1.0])) == [3.0, 4.0, 1.0]


def _run(variant, seed, steps, final, mu=1.0):
    return {
        "variant": variant,
        "mu": mu,
        "seed": seed,
        "final_return": final,
        "steps_to_threshold": steps,
        "status": "ok",
    }


def test_cell_stats_and_sentence():
    fper = [_run("fper_lp", s, 10_000 + 1_000 * s, 400.0 + s, 0.9) for s in range(8)]
    per = [_run("per", s, 30_000 + 1_000 * s if s < 6 else None, 200.0) for s in range(8)]
    cells = {
        "fper_lp": stats.cell_stats(fper, 300.0, n_resamples=500),
        "per": stats.cell_stats(per, 300.0, n_resamples=500),
    }
    assert cells["per"]["n_censored"] == 2
    assert cells["per"]["steps_to_threshold"][-1] == "inf"
    assert cells["fper_lp"]["final_return_mean"] == pytest.approx(403.5)
    test = stats.compare_cells(cells["fper_lp"], cells["per"])
    sentence = stats.describe_comparison("fper_lp", "per", cells, test, 300.0)
    assert sentence.startswith("fper_lp reaches 300 earlier than per (median 13.5k vs 33.5k")
    json.dumps(cells, allow_nan=False)  # no NaN/inf leaks into stats.json


def test_mean_curve_steps():
    steps = np.array([1, 2, 3])
    returns = np.array([[0.0, 2.0, 4.0], [0.0, 0.0, 4.0]])
    assert stats.mean_curve_steps(steps, returns, 1.0)[0] == 2.0
    assert stats.mean_curve_steps(steps, returns, 5.0)[0] is None
