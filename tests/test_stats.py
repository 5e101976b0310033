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


def test_holm_on_a_known_list():
    # sorted: 0.005*4=0.02, 0.01*3=0.03, 0.03*2=0.06, 0.04*1=0.04 -> max so far 0.06
    assert stats.holm([0.01, 0.04, 0.03, 0.005]) == pytest.approx([0.03, 0.06, 0.06, 0.02])
    assert stats.holm([0.2, None, 0.9]) == [pytest.approx(0.4), None, pytest.approx(0.9)]
    assert stats.holm([0.4, 0.3]) == [0.6, 0.6]  # capped at 1 before the running max: 0.6
    assert stats.holm([0.7, 0.8]) == [1.0, 1.0]
    assert stats.holm([]) == []


def test_holm_is_monotone_in_the_raw_order_and_never_below_raw():
    rng = np.random.default_rng(3)
    p = rng.uniform(0, 0.2, size=12)
    adj = np.array(stats.holm(list(p)))
    order = np.argsort(p)
    assert np.all(np.diff(adj[order]) >= 0) and np.all(adj >= p) and np.all(adj <= 1)
    assert adj[order[0]] == pytest.approx(min(1.0, 12 * p[order[0]]))


def test_curve_auc_on_a_known_curve():
    assert stats.curve_auc([0.0, 100.0, 200.0, 300.0]) == 150.0
    assert stats.curve_auc([10.0, math.nan, 30.0]) == 20.0
    assert math.isnan(stats.curve_auc([math.nan]))


def test_bootstrap_mean_and_difference_ci():
    assert stats.bootstrap_mean_ci([3.0] * 6, n_resamples=200) == (3.0, 3.0)
    assert stats.bootstrap_diff_ci([3.0] * 5, [1.0] * 4, n_resamples=200) == (2.0, 2.0, 2.0)
    rng = np.random.default_rng(2)
    a, b = rng.normal(10.0, 1.0, size=40), rng.normal(7.0, 1.0, size=40)
    diff, lo, hi = stats.bootstrap_diff_ci(a, b, n_resamples=2_000)
    assert diff == pytest.approx(a.mean() - b.mean()) and lo < diff < hi
    assert lo > 2.0 and hi < 4.0  # the true difference 3 with 40 runs of sd 1 per side
    assert stats.bootstrap_diff_ci(a, b, n_resamples=500) == stats.bootstrap_diff_ci(
        a, b, n_resamples=500
    )


def test_crossing_order_deterministic_cases():
    # a's every run crosses at evaluation 1, b's at evaluation 2: a is always first
    a = np.array([[0.0, 5.0, 5.0]] * 6)
    b = np.array([[0.0, 0.0, 5.0]] * 6)
    r = stats.crossing_order(a, b, 1.0, n_resamples=300)
    assert (r["a_first"], r["b_first"], r["tie"], r["neither"]) == (1.0, 0.0, 0.0, 0.0)
    assert stats.crossing_order(b, a, 1.0, n_resamples=300)["b_first"] == 1.0
    assert stats.crossing_order(a, a, 1.0, n_resamples=300)["tie"] == 1.0
    low = np.zeros((6, 3))
    assert stats.crossing_order(low, low, 1.0, n_resamples=300)["neither"] == 1.0
    assert stats.crossing_order(a, low, 1.0, n_resamples=300)["a_first"] == 1.0  # b never
    assert stats.crossing_order(a[:3], b, 1.0, n_resamples=10)["k"] == 3


def test_crossing_order_matches_the_hypergeometric_share():
    # a: 6 runs, one scores 10 at evaluation 0, the others 0; a 5-run mean reaches 2 there
    # exactly when that run is drawn: P = C(5,4)/C(6,5) = 5/6. Otherwise a crosses at
    # evaluation 1, with b: a tie.
    a = np.zeros((6, 3))
    a[0, 0] = 10.0
    a[:, 1:] = 5.0
    b = np.array([[0.0, 5.0, 5.0]] * 8)
    r = stats.crossing_order(a, b, 2.0, n_resamples=10_000)
    assert r["a_first"] == pytest.approx(5 / 6, abs=0.02)  # 5 binomial sd is 0.019
    assert r["tie"] == pytest.approx(1 / 6, abs=0.02)
    assert r["a_first"] + r["b_first"] + r["tie"] + r["neither"] == pytest.approx(1.0)
    assert r["b_first"] == 0.0


def test_compare_cells_auc_and_holm_families():
    runs = [_run("per", s, 1_000, 1.0) for s in range(5)]
    steps = np.arange(1, 4)
    cell_a = stats.cell_stats(runs, 1.0, (steps, np.array([[1.0, 2.0, 3.0]] * 5)), 200)
    cell_b = stats.cell_stats(runs, 1.0, (steps, np.array([[0.0, 1.0, 2.0]] * 5)), 200)
    assert cell_a["auc_return_mean"] == 2.0 and cell_a["auc_return_ci95"] == [2.0, 2.0]
    test = stats.compare_cells(cell_a, cell_b, n_resamples=200)
    assert test["auc_return"]["diff"] == 1.0 and test["auc_return"]["ci95"] == [1.0, 1.0]
    comps = [
        {"family": "x", "auc_return": {"p": 0.01}, "final_return": {"p": 0.2}},
        {"family": "x", "auc_return": {"p": 0.02}, "final_return": {"p": None}},
        {"family": "y", "auc_return": {"p": 0.02}, "final_return": {"p": 0.2}},
    ]
    stats.add_holm(comps)
    assert [c["auc_return"]["p_holm"] for c in comps] == pytest.approx([0.02, 0.02, 0.02])
    assert [c["final_return"]["p_holm"] for c in comps] == [0.2, None, 0.2]


def _synthetic_cell(variant, mu, level, n=8):
    """A cell of n runs whose curves rise to ``level`` (plus a small per-seed offset)."""
    steps = np.arange(1, 6) * 1_000
    curves = np.array([np.linspace(0.0, level, 5) + s for s in range(n)])
    runs = [_run(variant, s, None, float(curves[s, -1]), mu) for s in range(n)]
    return stats.cell_stats(runs, 1e9, (steps, curves), n_resamples=300), curves


def test_verdict_rows_on_synthetic_stats():
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))  # as the scripts
    from experiments import report

    assert report.VERDICT_ROWS == stats.VERDICT_ROWS
    assert report.ABLATION_TASKS["cartpole"] == 0.9
    levels = {"per": 100.0, "per_lp": 100.0, "fper": 200.0, "fper_lp": 200.0, "fper_lpp": 20.0}
    cells = {}
    for variant, level in levels.items():
        mu = 1.0 if variant.startswith("per") else 0.9
        cells[variant], _ = _synthetic_cell(variant, mu, level)
    cells["fper"]["diagnostics_final"] = {"buffer_age": 1234.0, "sampled_age": 50.0}
    pairs = stats.verdict_pairs(cells, 0.9)
    assert [p[:2] for p in pairs] == [
        ("fper", "per"),
        ("per_lp", "per"),
        ("fper_lp", "fper"),
        ("fper_lpp", "fper_lp"),
        ("fper_lp", "per"),
    ]
    comps = [
        {"a": a, "b": b, "family": f, **stats.compare_cells(cells[a], cells[b], 300)}
        for a, b, f in pairs
    ]
    stats.add_holm(comps)
    s = {"cells": cells, "comparisons": comps, "threshold": 1e9}
    table = report.verdict_rows(s, 0.9)
    rows = {line.split(" | ")[0].lstrip("| "): line for line in table if line.startswith("| ")}
    assert rows["μ"].endswith("| helps |") and "1.23e+03 / -" in rows["μ"]
    assert rows["pointer"].endswith("| indistinguishable here |")
    assert rows["pointer rule"].endswith("| hurts |")
    assert rows["combination"].endswith("| helps |")
    assert "- pointer rule: fper_lpp against fper_lp hurts (AUC -90.0" in "\n".join(table)
    # a row whose cells were not run
    del cells["per_lp"]
    s["comparisons"] = [c for c in comps if c["a"] != "per_lp"]
    assert "| pointer | per_lp vs per | not run |" in "\n".join(report.verdict_rows(s, 0.9))


def test_verdict_pairs_find_cells_at_the_task_mu_and_the_mu_sweep():
    cells = {"per": {"variant": "per", "mu": 1.0}}
    for mu in (0.7, 0.9, 0.99):
        cells[f"fper(mu={mu:g})"] = {"variant": "fper", "mu": mu}
        cells[f"fper_lp(mu={mu:g})"] = {"variant": "fper_lp", "mu": mu}
    pairs = stats.verdict_pairs(cells, 0.9)
    assert pairs == [
        ("fper(mu=0.9)", "per", "verdict"),
        ("fper_lp(mu=0.9)", "fper(mu=0.9)", "verdict"),
        ("fper_lp(mu=0.9)", "per", "verdict"),
        ("fper(mu=0.7)", "fper(mu=0.9)", "mu"),
        ("fper(mu=0.99)", "fper(mu=0.9)", "mu"),
    ]


def test_final_diagnostics_read_the_last_evaluation_and_tolerate_absent_columns(tmp_path):
    with_cols = tmp_path / "a.csv"
    with_cols.write_text(
        "variant,mu,seed,step,eval_return,buffer_age,sampled_age\n"
        "fper,0.9,0,2000,1.0,300.0,20.0\n"
        "fper,0.9,0,1000,1.0,100.0,10.0\n"
        "per,1.0,0,1000,1.0,,\n"
    )
    got = stats.final_diagnostics(with_cols)
    assert got[("fper", 0.9, 0)] == {"buffer_age": 300.0, "sampled_age": 20.0}
    assert got[("per", 1.0, 0)] == {}
    without = tmp_path / "b.csv"
    without.write_text("variant,mu,seed,step,eval_return\nper,1.0,0,1000,1.0\n")
    assert stats.final_diagnostics(without) == {("per", 1.0, 0): {}}


def test_ablation_lunarlander_runs_the_mu_sweep_as_a_second_folder_set(tmp_path, monkeypatch):
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
    import ablation_freshness
    import common

    calls = []
    monkeypatch.setattr(common, "_train", lambda folder, job, *_: calls.append(job) or 0)
    (setting,) = [s for s in ablation_freshness.make_settings() if s.key == "lunarlander"]
    argv = ["--seeds", "10", "--out", str(tmp_path), "--set", "host_workers=2"]
    args = common.parse_args("x", argv, [setting], "a")
    assert common.train_setting(setting, args, tmp_path, ["a"]) == 0
    assert [Path(job["out"]).name for job in calls] == [
        "run_seeds0-4",
        "run_seeds5-9",
        "run_mu_seeds0-4",
        "run_mu_seeds5-9",
    ]
    assert calls[0]["variant"] == ["per", "per_lp", "fper", "fper_lp", "fper_lpp"]
    assert calls[0]["mu"] == [0.9] and calls[0]["host_workers"] == 2
    assert (calls[0]["seed"], calls[0]["seeds"], calls[0]["total_steps"]) == (0, 5, 100_000)
    assert {k: calls[2][k] for k in ("env", "variant", "mu")} == dict(
        env="lunarlander", variant=["fper"], mu=[0.7, 0.8, 0.95, 0.99]
    )
    (cartpole,) = [
        s for s in ablation_freshness.make_settings(["per", "fper"]) if s.key == "cartpole"
    ]
    assert cartpole.settings == dict(
        env="cartpole", variant=["per", "fper"], mu=[0.7, 0.8, 0.9, 0.95, 0.99]
    )
