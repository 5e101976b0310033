"""results.py on hand-made metrics: steps to threshold, divergence, summaries, csv round trip."""

import json
import math

import numpy as np
import pytest

from fper_jax import plots, results
from fper_jax.loop import RunSpec


def curve(variant, mu, seed, returns, finite=None, steps=None):
    n = len(returns)
    return results.RunCurve(
        variant=variant,
        mu=mu,
        seed=seed,
        step=np.asarray(steps if steps is not None else [100 * (i + 1) for i in range(n)]),
        eval_return=np.asarray(returns, np.float32),
        train_return=np.full(n, np.nan, np.float32),
        loss=np.linspace(1.0, 0.1, n).astype(np.float32),
        finite=np.asarray(finite if finite is not None else [True] * n),
    )


def test_steps_to_threshold_is_first_eval_at_or_above():
    assert results.steps_to_threshold([10, 20, 30], [1.0, 5.0, 9.0], 5.0) == 20
    assert results.steps_to_threshold([10, 20, 30], [1.0, 4.9, 9.0], 5.0) == 30
    assert results.steps_to_threshold([10, 20, 30], [1.0, 2.0, 3.0], 5.0) is None
    assert results.steps_to_threshold([], [], 5.0) is None


def test_median_counts_unreached_runs_as_infinite():
    assert results.median_steps([100, 300, 200]) == 200
    assert results.median_steps([100, None, 200]) == 200
    assert results.median_steps([100, None]) is None  # median of 100 and inf
    assert results.median_steps([100, None, None]) is None
    assert results.median_steps([]) is None


def test_statuses_and_divergence():
    run = curve("per", 1.0, 0, [1.0, 400.0, 500.0, 0.0], finite=[True, True, False, False])
    assert results.statuses(run) == ["ok", "ok", "diverged", "diverged"]
    summary = results.run_summary(run, threshold=450.0)
    # the crossing at step 300 came after the divergence at step 300: not counted
    assert summary["status"] == "diverged"
    assert summary["diverged_at_step"] == 300
    assert summary["steps_to_threshold"] is None
    assert summary["final_return"] == 0.0
    assert results.run_summary(run, threshold=300.0)["steps_to_threshold"] == 200


def test_summary_numbers():
    runs = [
        curve("per", 1.0, 0, [10.0, 300.0, 200.0]),  # reaches 300 at step 200
        curve("per", 1.0, 1, [10.0, 20.0, 400.0]),  # at step 300
        curve("fper_lp", 0.9, 0, [350.0, 1.0, float("nan")]),  # at 100, final nan
        curve("fper_lp", 0.9, 1, [1.0, 2.0, 3.0], finite=[True, False, False]),
    ]
    s = results.summarize("cartpole", 300.0, runs)
    assert set(s) == {"env", "threshold", "runs", "variants"}
    assert s["env"] == "cartpole" and s["threshold"] == 300.0
    assert [r["steps_to_threshold"] for r in s["runs"]] == [200, 300, 100, None]
    assert [r["final_return"] for r in s["runs"]] == [200.0, 400.0, None, 3.0]
    assert [r["status"] for r in s["runs"]] == ["ok", "ok", "ok", "diverged"]
    per, fper = s["variants"]["per"], s["variants"]["fper_lp"]
    assert per["median_steps_to_threshold"] == 250.0
    assert per["mean_final_return"] == 300.0 and per["std_final_return"] == 100.0
    assert per["n"] == 2 and per["n_reached"] == 2 and per["n_diverged"] == 0
    assert fper["median_steps_to_threshold"] is None  # one of two reached
    assert fper["mean_final_return"] == 3.0 and fper["std_final_return"] == 0.0
    assert fper["n"] == 2 and fper["n_reached"] == 1 and fper["n_diverged"] == 1
    json.dumps(s, allow_nan=False)


def test_groups_split_by_mu_only_when_several():
    runs = [
        curve("fper", 0.8, 0, [1.0]),
        curve("fper", 0.9, 0, [2.0]),
        curve("per", 1.0, 0, [3.0]),
    ]
    assert list(results.group_runs(runs)) == ["fper(mu=0.8)", "fper(mu=0.9)", "per"]
    assert list(results.group_runs(runs[1:])) == ["fper", "per"]


def test_runs_from_metrics_shapes():
    class M:
        step = np.array([[5, 10], [5, 10]])
        eval_return = np.array([[1.0, 2.0], [3.0, 4.0]])
        train_return = np.zeros((2, 2))
        loss = np.zeros((2, 2))
        finite = np.ones((2, 2), bool)

    specs = [RunSpec("per", 1.0, 0), RunSpec("per", 1.0, 1)]
    runs = results.runs_from_metrics(specs, M)
    assert [r.seed for r in runs] == [0, 1]
    np.testing.assert_array_equal(runs[1].eval_return, [3.0, 4.0])
    with pytest.raises(ValueError, match="expected"):
        results.runs_from_metrics(specs[:1], M)


def test_csv_round_trip_and_plot(tmp_path):
    runs = [
        curve("per", 1.0, 0, [1.5, 2.25, 1e-7]),
        curve("fper_lp", 0.9, 3, [0.1, 123.4, 5.0], finite=[True, False, False]),
    ]
    path = tmp_path / "metrics.csv"
    results.write_metrics_csv(path, runs)
    lines = path.read_text().splitlines()
    assert lines[0] == ",".join(results.METRICS_COLUMNS)
    assert len(lines) == 1 + 6
    assert lines[-1].endswith(",diverged")
    back = results.read_metrics_csv(path)
    for a, b in zip(runs, back, strict=True):
        assert (a.variant, a.mu, a.seed) == (b.variant, pytest.approx(b.mu), b.seed)
        np.testing.assert_array_equal(a.step, b.step)
        np.testing.assert_array_equal(a.eval_return, b.eval_return)  # float32-exact
        np.testing.assert_array_equal(a.loss, b.loss)
        np.testing.assert_array_equal(a.finite, b.finite)
        assert math.isnan(b.train_return[0])
    png = tmp_path / "curves.png"
    plots.save_curves(png, back, threshold=100.0, title="t")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_freshness_columns_round_trip_and_legacy_files_still_read(tmp_path):
    run = curve("fper", 0.9, 1, [1.0, 2.0])
    fresh = {
        name: np.asarray([0.5 + i, np.nan], np.float32)
        for i, name in enumerate(results.FRESHNESS_COLUMNS)
    }
    run = results.RunCurve(**{**run.__dict__, "freshness": fresh})
    path = tmp_path / "metrics.csv"
    results.write_metrics_csv(path, [run])
    header = path.read_text().splitlines()[0].split(",")
    assert header[-2:] == ["nonfinite_td", "status"]
    assert header[-6:-2] == list(results.FRESHNESS_COLUMNS)
    (back,) = results.read_metrics_csv(path)
    assert back.nonfinite_td is None  # a curve without the counter: empty cells
    for name in results.FRESHNESS_COLUMNS:
        np.testing.assert_array_equal(back.freshness[name], fresh[name])
    summary = results.run_summary(back, threshold=1.5)
    assert summary["final_freshness"] == dict.fromkeys(results.FRESHNESS_COLUMNS)  # NaN: None

    legacy = tmp_path / "legacy.csv"
    legacy.write_text(",".join(results.LEGACY_METRICS_COLUMNS) + "\nper,1.0,0,100,5.0,nan,0.1,ok\n")
    (old,) = results.read_metrics_csv(legacy)
    assert old.freshness is None and "final_freshness" not in results.run_summary(old, 1.0)


def test_nonfinite_td_counts_round_trip_and_files_without_them_still_read(tmp_path):
    run = curve("per", 1.0, 0, [1.0, 2.0])
    fresh = {name: np.asarray([1.0, 2.0], np.float32) for name in results.FRESHNESS_COLUMNS}
    counted = results.RunCurve(
        **{**run.__dict__, "freshness": fresh, "nonfinite_td": np.asarray([0, 3])}
    )
    path = tmp_path / "metrics.csv"
    results.write_metrics_csv(path, [counted])
    assert path.read_text().splitlines()[2].endswith(",3,ok")
    (back,) = results.read_metrics_csv(path)
    np.testing.assert_array_equal(back.nonfinite_td, [0, 3])
    assert results.run_summary(back, 1.5)["nonfinite_td"] == 3
    # a file from before the counter (freshness columns, no nonfinite_td)
    older = tmp_path / "older.csv"
    header = ",".join(results.FRESHNESS_METRICS_COLUMNS)
    older.write_text(header + "\nper,1.0,0,100,5.0,nan,0.1,1.0,nan,0.5,1.0,ok\n")
    (old,) = results.read_metrics_csv(older)
    assert old.freshness is not None and old.nonfinite_td is None


def test_summary_floats_are_written_at_float32_precision(tmp_path):
    summary = {"mean": 161.72500610351562, "runs": [{"x": 0.8999999761581421, "n": 3}], "no": None}
    results.write_summary(tmp_path / "s.json", summary)
    assert json.loads((tmp_path / "s.json").read_text()) == {
        "mean": 161.725,
        "runs": [{"x": 0.9, "n": 3}],
        "no": None,
    }
