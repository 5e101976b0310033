"""Statistics of a sweep: steps to threshold with censoring, final returns, rank tests.

A run that never reaches the threshold within its budget is *censored*: its steps to threshold
is taken as ``+inf`` (somewhere beyond the budget). Everything here is a pure function of plain
lists; `folder_stats` reads run folders written by ``python -m fper_jax.train`` and `main`
writes ``stats.json``::

    python experiments/stats.py RUN_FOLDER [RUN_FOLDER ...] --out stats.json

Several folders of one setting (e.g. seed groups of a bridged env, which cannot resume) are
pooled into one set of cells.

Definitions (per cell = one variant at one mu):

- ``median_steps``: median of the steps to threshold, censored runs as ``inf``; so it is
  ``inf`` when at least half the runs are censored (and, for an even count, when exactly half
  are: the mean of a finite value and ``inf``).
- ``ci95``: percentile bootstrap of that median, `N_RESAMPLES` resamples of the runs with
  replacement (censored runs included), numpy ``default_rng(BOOTSTRAP_SEED)``; bounds are the
  order statistics at 2.5 % and 97.5 % (no interpolation, so ``inf`` bounds stay ``inf``).
- ``mean_curve_steps``: the first evaluation at which the mean curve over seeds reaches the
  threshold (what a table read off the paper's mean curves would give), or None.
- final return: mean ± std (ddof 0) of the last evaluation's return over the runs where it is
  finite.
- ``auc_return``: area under the evaluation curve, i.e. the mean eval return over a run's
  evaluations (the primary learning-speed measure); per cell the mean over runs with a
  percentile bootstrap CI, per comparison the difference of the two cells' means with a
  bootstrap CI (each cell resampled on its own).
- comparisons: two-sided Mann-Whitney U (scipy) of FPER against PER and CER on steps to
  threshold (censored runs tie for last), on final return and on ``auc_return``; each p also
  Holm-Bonferroni corrected (``p_holm``) across the comparisons of one family (one table) of
  a setting, per measure.
- ``paper_reading``: the paper reports five seeds; 5 of each cell's seeds are drawn without
  replacement, `N_RESAMPLES` times, and the 5-seed mean curves' first threshold crossings
  compared: the shares where ``a`` crosses first, ``b`` first, both at the same evaluation
  (tie), neither within the budget.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from fper_jax.results import FRESHNESS_COLUMNS

BOOTSTRAP_SEED = 0
N_RESAMPLES = 10_000
CI_LEVEL = 0.95
ALPHA = 0.05  # significance level used in the sentences of `describe_comparison`
PAPER_SEEDS = 5  # seeds per cell in the paper, for `crossing_order`
MEASURES = ("steps_to_threshold", "final_return", "auc_return")
# metrics.csv columns of the replay's freshness (`fper_jax.results.FRESHNESS_COLUMNS`),
# averaged over a cell's runs at the last evaluation where present.
DIAGNOSTICS = FRESHNESS_COLUMNS
# The ablation's verdict rows: (name, cell a, cell b); a and b are variants, FPER ones at the
# task's mu. "pointer with freshness" stands in for "pointer" where per_lp was not run.
VERDICT_ROWS = (
    ("μ", "fper", "per"),
    ("pointer", "per_lp", "per"),
    ("pointer with freshness", "fper_lp", "fper"),
    ("pointer rule", "fper_lpp", "fper_lp"),
    ("combination", "fper_lp", "per"),
)
FPER_VARIANTS = ("fper", "fper_lp")
BASELINES = ("per", "cer")


def censored(values: Sequence[float | None]) -> np.ndarray:
    """Steps to threshold as float64, None (never reached) as ``+inf``."""
    return np.array([math.inf if v is None else float(v) for v in values], np.float64)


def median_sorted(sorted_values: np.ndarray) -> np.ndarray:
    """Median along the last axis of already sorted values; ``inf``-safe (no ``inf - inf``)."""
    n = sorted_values.shape[-1]
    if n == 0:
        raise ValueError("median of no values")
    lo, hi = sorted_values[..., (n - 1) // 2], sorted_values[..., n // 2]
    with np.errstate(invalid="ignore"):
        return np.where(lo == hi, lo, 0.5 * lo + 0.5 * hi)


def median(values: Sequence[float]) -> float:
    """Median of values that may contain ``+inf`` (censored)."""
    return float(median_sorted(np.sort(np.asarray(values, np.float64))))


def bootstrap_median_ci(
    values: Sequence[float],
    n_resamples: int = N_RESAMPLES,
    level: float = CI_LEVEL,
    seed: int = BOOTSTRAP_SEED,
) -> tuple[float, float]:
    """Percentile bootstrap CI of the median; values may contain ``+inf`` (censored runs).

    Resamples the values with replacement (``numpy.random.default_rng(seed)``), takes each
    resample's median and returns the order statistics at ``(1 - level) / 2`` and
    ``(1 + level) / 2`` of the sorted medians (lower: floor index, upper: ceil index), so no
    interpolation mixes ``inf`` with a finite value.
    """
    x = np.asarray(values, np.float64)
    if x.size == 0:
        raise ValueError("bootstrap of no values")
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, x.size, size=(n_resamples, x.size))
    medians = np.sort(median_sorted(np.sort(x[idx], axis=1)))
    tail = (1.0 - level) / 2.0
    lo = int(math.floor(tail * (n_resamples - 1)))
    hi = int(math.ceil((1.0 - tail) * (n_resamples - 1)))
    return float(medians[lo]), float(medians[hi])


def rank_values(values: Sequence[float]) -> np.ndarray:
    """Values for a rank test: ``inf`` (censored) replaced by one value above every finite one,
    so censored runs tie with each other and rank after every run that reached the threshold."""
    x = np.asarray(values, np.float64)
    finite = x[np.isfinite(x)]
    top = (finite.max() if finite.size else 0.0) + 1.0
    return np.where(np.isinf(x), top, x)


def mann_whitney(a: Sequence[float], b: Sequence[float]) -> dict[str, Any]:
    """Two-sided Mann-Whitney U test of ``a`` against ``b``; ``inf`` entries rank last (ties).

    Returns ``{"u": U of a, "p": p-value, "auc": U / (n_a n_b)}`` (auc: probability that a
    value of ``a`` exceeds one of ``b``, ties counting half), or p None if a side is empty.
    When every value is tied the samples are indistinguishable and p is 1.
    """
    from scipy.stats import mannwhitneyu

    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.size == 0 or b.size == 0:
        return {"u": None, "p": None, "auc": None}
    both = rank_values(np.concatenate([a, b]))
    ra, rb = both[: a.size], both[a.size :]
    if np.all(both == both[0]):
        u = 0.5 * a.size * b.size
        return {"u": u, "p": 1.0, "auc": 0.5}
    result = mannwhitneyu(ra, rb, alternative="two-sided")
    u = float(result.statistic)
    return {"u": u, "p": float(result.pvalue), "auc": u / (a.size * b.size)}


def _json_number(value: float | None) -> float | str | None:
    """JSON has no inf: ``inf`` is written as the string "inf"."""
    if value is None:
        return None
    value = float(value)
    if math.isinf(value):
        return "inf" if value > 0 else "-inf"
    return None if math.isnan(value) else value


def from_json_number(value: float | str | None) -> float | None:
    """Inverse of the ``inf`` encoding of stats.json."""
    return float(value) if isinstance(value, str) else value


def mean_curve_steps(
    steps: np.ndarray, returns: np.ndarray, threshold: float
) -> tuple[float | None, np.ndarray]:
    """(first step where the mean over runs of ``returns`` [R, E] reaches ``threshold`` or
    None, the mean curve [E]); non-finite returns are left out of the mean."""
    r = np.where(np.isfinite(returns), returns, np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # an all-nan column gives nan
        mean = np.nanmean(r, axis=0)
    hit = np.flatnonzero(mean >= threshold)
    return (float(steps[hit[0]]) if hit.size else None), mean


def _order_statistic_ci(sorted_values: np.ndarray, level: float) -> tuple[float, float]:
    """Percentile bounds of sorted resampled values (floor / ceil order statistics)."""
    n = sorted_values.size
    tail = (1.0 - level) / 2.0
    lo = int(math.floor(tail * (n - 1)))
    hi = int(math.ceil((1.0 - tail) * (n - 1)))
    return float(sorted_values[lo]), float(sorted_values[hi])


def curve_auc(returns: Sequence[float]) -> float:
    """Area under one run's evaluation curve [E]: its mean eval return over the evaluations
    (non-finite evaluations left out; nan if none is finite)."""
    r = np.asarray(returns, np.float64)
    r = r[np.isfinite(r)]
    return float(r.mean()) if r.size else math.nan


def bootstrap_mean_ci(
    values: Sequence[float],
    n_resamples: int = N_RESAMPLES,
    level: float = CI_LEVEL,
    seed: int = BOOTSTRAP_SEED,
) -> tuple[float, float]:
    """Percentile bootstrap CI of the mean of finite ``values`` (resampled with replacement,
    ``numpy.random.default_rng(seed)``; bounds as in `bootstrap_median_ci`)."""
    x = np.asarray(values, np.float64)
    if x.size == 0:
        raise ValueError("bootstrap of no values")
    rng = np.random.default_rng(seed)
    means = np.sort(x[rng.integers(0, x.size, size=(n_resamples, x.size))].mean(axis=1))
    return _order_statistic_ci(means, level)


def bootstrap_diff_ci(
    a: Sequence[float],
    b: Sequence[float],
    n_resamples: int = N_RESAMPLES,
    level: float = CI_LEVEL,
    seed: int = BOOTSTRAP_SEED,
) -> tuple[float, float, float]:
    """(mean(a) - mean(b), CI low, CI high): percentile bootstrap of the difference of means,
    ``a`` and ``b`` resampled with replacement each on its own (``default_rng(seed)``, a's
    draws first)."""
    x, y = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if x.size == 0 or y.size == 0:
        raise ValueError("bootstrap of no values")
    rng = np.random.default_rng(seed)
    ia = rng.integers(0, x.size, size=(n_resamples, x.size))
    ib = rng.integers(0, y.size, size=(n_resamples, y.size))
    diffs = np.sort(x[ia].mean(axis=1) - y[ib].mean(axis=1))
    return (float(x.mean() - y.mean()), *_order_statistic_ci(diffs, level))


def holm(pvalues: Sequence[float | None]) -> list[float | None]:
    """Holm-Bonferroni adjusted p-values, in the input order; None entries stay None and do
    not count as tests. With the m p-values sorted, p_(1) <= ... <= p_(m), the adjusted
    p_(i) is ``min(1, max_{j <= i} (m - j + 1) p_(j))``; reject where it is below alpha."""
    tested = [(p, i) for i, p in enumerate(pvalues) if p is not None]
    out: list[float | None] = [None] * len(pvalues)
    m, running = len(tested), 0.0
    for rank, (p, i) in enumerate(sorted(tested)):
        running = max(running, min(1.0, (m - rank) * float(p)))
        out[i] = running
    return out


def _first_crossing(mean_curves: np.ndarray, threshold: float) -> np.ndarray:
    """Index of the first evaluation of each row [K, E] at or above ``threshold``; E if none."""
    hit = mean_curves >= threshold
    return np.where(hit.any(axis=-1), hit.argmax(axis=-1), mean_curves.shape[-1])


def crossing_order(
    a: np.ndarray,
    b: np.ndarray,
    threshold: float,
    k: int = PAPER_SEEDS,
    n_resamples: int = N_RESAMPLES,
    seed: int = BOOTSTRAP_SEED,
) -> dict[str, Any]:
    """The paper's reading of two cells: which k-seed mean curve crosses the threshold first.

    Args:
      a, b: eval returns [R_a, E] and [R_b, E] of two cells at the same evaluations.
      threshold: the eval return to reach.
      k: seeds per draw (the paper's five; at most the smaller R).

    Each of ``n_resamples`` draws takes k runs of ``a`` and k of ``b`` without replacement
    (``default_rng(seed)``, a's draw first), averages each draw's curves (non-finite returns
    left out) and compares the first evaluations where the means reach ``threshold``.

    Returns:
      ``{"k", "resamples", "a_first", "b_first", "tie", "neither"}``: shares of the draws where
      a crosses first (b crossing later or never), b first, both at the same evaluation, and
      neither within the budget; they sum to 1.
    """
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[1]:
        raise ValueError(f"curves must be [R, E] at the same evaluations, got {a.shape}, {b.shape}")
    k = min(k, a.shape[0], b.shape[0])
    if k < 1:
        raise ValueError("crossing order of an empty cell")
    rng = np.random.default_rng(seed)

    def draw_means(x: np.ndarray) -> np.ndarray:  # [n_resamples, E]
        idx = np.argsort(rng.random((n_resamples, x.shape[0])), axis=1)[:, :k]
        runs = np.where(np.isfinite(x), x, np.nan)[idx]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # an all-nan evaluation gives nan
            return np.nanmean(runs, axis=1)

    first_a = _first_crossing(draw_means(a), threshold)
    first_b = _first_crossing(draw_means(b), threshold)
    never = a.shape[1]
    neither = (first_a == never) & (first_b == never)
    return {
        "k": int(k),
        "resamples": int(n_resamples),
        "a_first": float(np.mean(first_a < first_b)),
        "b_first": float(np.mean(first_b < first_a)),
        "tie": float(np.mean((first_a == first_b) & ~neither)),
        "neither": float(np.mean(neither)),
    }


def cell_stats(
    run_summaries: Sequence[dict[str, Any]],
    threshold: float,
    curves: tuple[np.ndarray, np.ndarray] | None = None,
    n_resamples: int = N_RESAMPLES,
) -> dict[str, Any]:
    """Statistics of one cell from its runs' ``summary.json`` entries.

    Args:
      run_summaries: dicts with ``steps_to_threshold`` (None: never) and ``final_return``
        (None: not finite), one per seed.
      threshold: the eval return defining steps to threshold.
      curves: optional (steps [E], eval returns [R, E]) for ``mean_curve_steps`` and the
        per-run ``auc_return`` (rows in the order of the runs' seeds).
    """
    steps = censored([r["steps_to_threshold"] for r in run_summaries])
    finals = np.array(
        [r["final_return"] for r in run_summaries if r["final_return"] is not None], np.float64
    )
    lo, hi = bootstrap_median_ci(steps, n_resamples=n_resamples)
    out: dict[str, Any] = {
        "variant": run_summaries[0]["variant"],
        "mu": run_summaries[0]["mu"],
        "n": len(run_summaries),
        "seeds": sorted(int(r["seed"]) for r in run_summaries),
        "n_censored": int(np.isinf(steps).sum()),
        "median_steps": _json_number(median(steps)),
        "ci95": [_json_number(lo), _json_number(hi)],
        "steps_to_threshold": [_json_number(s) for s in steps],
        "final_return_mean": _json_number(finals.mean()) if finals.size else None,
        "final_return_std": _json_number(finals.std()) if finals.size else None,
        "final_returns": [float(f) for f in finals],
        "n_final_nonfinite": int(len(run_summaries) - finals.size),
        "n_diverged": sum(r.get("status") == "diverged" for r in run_summaries),
        "mean_curve_steps": None,
    }
    if curves is not None:
        out["mean_curve_steps"] = mean_curve_steps(curves[0], curves[1], threshold)[0]
        aucs = [curve_auc(r) for r in curves[1]]
        finite = [v for v in aucs if math.isfinite(v)]
        out["auc_evaluations"] = int(curves[1].shape[1])
        out["auc_return_runs"] = [_json_number(v) for v in aucs]
        out["auc_return_mean"] = _json_number(np.mean(finite)) if finite else None
        out["auc_return_ci95"] = (
            [_json_number(v) for v in bootstrap_mean_ci(finite, n_resamples=n_resamples)]
            if finite
            else [None, None]
        )
    return out


def compare_cells(
    a: dict[str, Any], b: dict[str, Any], n_resamples: int = N_RESAMPLES
) -> dict[str, Any]:
    """Mann-Whitney tests of cell ``a`` against cell ``b`` (both from `cell_stats`); with
    curves, also ``auc_return``: the difference of mean AUC ``diff`` (a - b) with its bootstrap
    ``ci95`` and the Mann-Whitney test of the per-run AUCs."""
    sa = [from_json_number(v) for v in a["steps_to_threshold"]]
    sb = [from_json_number(v) for v in b["steps_to_threshold"]]
    out = {
        "steps_to_threshold": mann_whitney(sa, sb),
        "final_return": mann_whitney(a["final_returns"], b["final_returns"]),
    }
    auc_a = [v for v in a.get("auc_return_runs", []) if isinstance(v, float | int)]
    auc_b = [v for v in b.get("auc_return_runs", []) if isinstance(v, float | int)]
    if auc_a and auc_b:
        diff, lo, hi = bootstrap_diff_ci(auc_a, auc_b, n_resamples=n_resamples)
        out["auc_return"] = {"diff": diff, "ci95": [lo, hi], **mann_whitney(auc_a, auc_b)}
    return out


def add_holm(comparisons: Sequence[dict[str, Any]]) -> None:
    """Adds ``p_holm`` to every measure of ``comparisons`` (in place): Holm-Bonferroni across
    the comparisons of the same ``family`` (default one family), measure by measure."""
    families: dict[str, list[dict[str, Any]]] = {}
    for comp in comparisons:
        families.setdefault(comp.get("family", "main"), []).append(comp)
    for members in families.values():
        for measure in MEASURES:
            tests = [c[measure] for c in members if measure in c]
            for test, p in zip(tests, holm([t["p"] for t in tests]), strict=True):
                test["p_holm"] = p


def default_pairs(labels: Sequence[str], variants: dict[str, str]) -> list[tuple[str, str]]:
    """(FPER cell, baseline cell) for every fper/fper_lp cell against every per/cer cell."""
    fper = [label for label in labels if variants[label] in FPER_VARIANTS]
    base = [label for label in labels if variants[label] in BASELINES]
    return [(f, b) for f in fper for b in base]


def find_cell(cells: dict[str, Any], variant: str, mu: float | None = None) -> str | None:
    """Label of the cell of ``variant`` (at ``mu`` where the variant ran at several), or None."""
    found = [label for label, c in cells.items() if c["variant"] == variant]
    if len(found) > 1 and mu is not None:
        found = [label for label in found if math.isclose(cells[label]["mu"], mu)]
    return found[0] if len(found) == 1 else None


def verdict_pairs(cells: dict[str, Any], mu: float) -> list[tuple[str, str, str]]:
    """(a, b, "verdict") for each `VERDICT_ROWS` row whose two cells exist (FPER cells at ``mu``),
    then (fper at every other mu, fper at ``mu``, "mu") for the mu sweep."""
    pairs = []
    for _, va, vb in VERDICT_ROWS:
        a, b = find_cell(cells, va, mu), find_cell(cells, vb, mu)
        if a is not None and b is not None:
            pairs.append((a, b, "verdict"))
    ref = find_cell(cells, "fper", mu)
    others = [lbl for lbl, c in cells.items() if c["variant"] == "fper" and lbl != ref]
    pairs += [(lbl, ref, "mu") for lbl in sorted(others, key=lambda x: cells[x]["mu"])]
    return pairs


def final_diagnostics(path: str | Path) -> dict[tuple[str, float, int], dict[str, float]]:
    """{(variant, mu, seed): {column: value}} of the `DIAGNOSTICS` columns a metrics.csv has, at
    each run's last evaluation (empty dicts where it has none of them)."""
    import csv

    last: dict[tuple[str, float, int], dict[str, str]] = {}
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            key = (row["variant"], float(row["mu"]), int(row["seed"]))
            if key not in last or int(row["step"]) >= int(last[key]["step"]):
                last[key] = row
    out = {}
    for key, row in last.items():
        values = {}
        for col in DIAGNOSTICS:
            try:
                values[col] = float(row[col])
            except (KeyError, TypeError, ValueError):  # absent or empty column
                continue
        out[key] = values
    return out


def fmt_steps(value: float | str | None) -> str:
    """Steps as "35k" / "7.5k", inf as "never", None as "-" (the tables' format)."""
    value = from_json_number(value)
    if value is None:
        return "-"
    if math.isinf(value):
        return "never"
    return f"{value / 1000:.1f}k" if value % 1000 else f"{value / 1000:.0f}k"


def describe_comparison(
    a_label: str, b_label: str, cells: dict[str, Any], test: dict[str, Any], threshold: float
) -> str:
    """One sentence on steps to threshold of ``a`` vs ``b``, e.g. "fper_lp reaches 300 earlier
    than per (median 31k vs 37k, p=0.01, Holm p=0.02)" or "... no significant difference
    (p=0.6)"; significance is read from the Holm p where the test has one."""
    a, b = cells[a_label], cells[b_label]
    p = test["steps_to_threshold"]["p"]
    p_holm = test["steps_to_threshold"].get("p_holm")
    ma, mb = fmt_steps(a["median_steps"]), fmt_steps(b["median_steps"])
    medians = f"median {ma} vs {mb}"
    if p is None:
        return f"{a_label} vs {b_label}: no test ({medians})"
    ps = f"p={p:.2g}" + ("" if p_holm is None else f", Holm p={p_holm:.2g}")
    if (p if p_holm is None else p_holm) >= ALPHA:
        return (
            f"{a_label} vs {b_label} on steps to {threshold:g}: no significant difference "
            f"({medians}, {ps})"
        )
    earlier = test["steps_to_threshold"]["auc"] < 0.5  # a's steps tend to be smaller
    word = "earlier" if earlier else "later"
    return f"{a_label} reaches {threshold:g} {word} than {b_label} ({medians}, {ps})"


def pooled_runs(folders: Sequence[Path]) -> tuple[dict[str, Any], list[dict], list]:
    """Reads run folders of one setting: (their config.yaml settings, pooled run summaries,
    pooled `fper_jax.results.RunCurve`s). Raises ValueError when the folders differ in env,
    threshold or budget, or repeat a (variant, mu, seed)."""
    from omegaconf import OmegaConf

    from fper_jax.results import read_metrics_csv

    settings, runs, curves, seen = None, [], [], set()
    for folder in folders:
        cfg = OmegaConf.to_container(OmegaConf.load(Path(folder) / "config.yaml"))
        summary = json.loads((Path(folder) / "summary.json").read_text())
        key = (cfg["env"], cfg["threshold"], cfg["total_steps"], cfg["eval_every"])
        if settings is None:
            settings = dict(cfg, folders=[str(f) for f in folders])
            first_key = key
        elif key != first_key:
            raise ValueError(f"{folder}: (env, threshold, budget, eval_every) {key} != {first_key}")
        for r in summary["runs"]:
            ident = (r["variant"], float(r["mu"]), int(r["seed"]))
            if ident in seen:
                raise ValueError(f"{folder}: run {ident} appears in two folders")
            seen.add(ident)
            runs.append(r)
        curves.extend(read_metrics_csv(Path(folder) / "metrics.csv"))
    if settings is None:
        raise ValueError("no run folders given")
    return settings, runs, curves


def folder_stats(
    folders: Sequence[str | Path],
    pairs: Sequence[tuple[str, str]] | None = None,
    n_resamples: int = N_RESAMPLES,
) -> dict[str, Any]:
    """Statistics of the pooled runs of ``folders`` (one setting).

    Args:
      folders: run folders of ``python -m fper_jax.train`` (config.yaml, summary.json,
        metrics.csv), e.g. one per seed group.
      pairs: (a, b) or (a, b, family) cell labels to compare; default `default_pairs`.
        Labels are ``variant`` or ``variant(mu=0.9)`` where a variant ran at several mu
        (`fper_jax.results.group_label`). Holm's correction runs within a family (default
        "main": all of them).

    Returns:
      ``{"env", "threshold", "total_steps", "steps_done", "complete", "folders", "cells":
      {label: cell_stats}, "comparisons": [{"a", "b", "family", "steps_to_threshold": {u, p,
      auc, p_holm}, "final_return": {...}, "auc_return": {diff, ci95, u, p, auc, p_holm},
      "paper_reading": `crossing_order`, "sentence"}]}``; ``inf`` is written as "inf". (The
      Mann-Whitney ``auc`` is P(a's value > b's), not the curve's area.)
    """
    from fper_jax.results import group_label

    settings, runs, curves = pooled_runs([Path(f) for f in folders])
    diagnostics = {}
    for folder in folders:
        diagnostics.update(final_diagnostics(Path(folder) / "metrics.csv"))
    threshold = float(settings["threshold"])
    mus: dict[str, set[float]] = {}
    for r in runs:
        mus.setdefault(r["variant"], set()).add(float(r["mu"]))
    groups: dict[str, list[dict]] = {}
    curve_groups: dict[str, list] = {}
    for r in runs:
        label = group_label(r["variant"], float(r["mu"]), len(mus[r["variant"]]) > 1)
        groups.setdefault(label, []).append(r)
    for c in curves:
        label = group_label(c.variant, c.mu, len(mus[c.variant]) > 1)
        curve_groups.setdefault(label, []).append(c)
    cells, curve_arrays = {}, {}
    steps_done = min((int(c.step[-1]) if len(c.step) else 0) for c in curves) if curves else 0
    for label, group in groups.items():
        cg = sorted(curve_groups.get(label, []), key=lambda c: c.seed)
        n = min((len(c.step) for c in cg), default=0)
        curve = None
        if n:
            curve = (cg[0].step[:n], np.stack([c.eval_return[:n] for c in cg]).astype(np.float64))
            curve_arrays[label] = curve[1]
        cells[label] = cell_stats(group, threshold, curve, n_resamples=n_resamples)
        finals = [
            diagnostics.get((r["variant"], float(r["mu"]), int(r["seed"])), {}) for r in group
        ]
        means = {
            col: float(np.mean(v))
            for col in DIAGNOSTICS
            if (v := [d[col] for d in finals if col in d and math.isfinite(d[col])])
        }
        if means:
            cells[label]["diagnostics_final"] = means
    variants = {label: cell["variant"] for label, cell in cells.items()}
    pairs = default_pairs(list(cells), variants) if pairs is None else list(pairs)
    comparisons = []
    for a, b, *family in pairs:
        if a not in cells or b not in cells:
            raise ValueError(f"comparison ({a}, {b}): cells are {list(cells)}")
        comp = {"a": a, "b": b, "family": family[0] if family else "main"}
        comp.update(compare_cells(cells[a], cells[b], n_resamples=n_resamples))
        if a in curve_arrays and b in curve_arrays:
            e = min(curve_arrays[a].shape[1], curve_arrays[b].shape[1])
            comp["paper_reading"] = crossing_order(
                curve_arrays[a][:, :e], curve_arrays[b][:, :e], threshold, n_resamples=n_resamples
            )
        comparisons.append(comp)
    add_holm(comparisons)
    for comp in comparisons:
        comp["sentence"] = describe_comparison(comp["a"], comp["b"], cells, comp, threshold)
    return {
        "env": settings["env"],
        "threshold": threshold,
        "total_steps": int(settings["total_steps"]),
        "eval_every": int(settings["eval_every"]),
        "steps_done": steps_done,
        "complete": steps_done >= int(settings["total_steps"]),
        "folders": settings["folders"],
        "bootstrap": {"resamples": n_resamples, "seed": BOOTSTRAP_SEED, "level": CI_LEVEL},
        "cells": cells,
        "comparisons": comparisons,
    }


def format_table(stats: dict[str, Any]) -> str:
    """A plain-text table of one setting's cells and its comparison sentences."""
    rows = [
        f"{stats['env']}: threshold {stats['threshold']:g}, {stats['steps_done']:,} of "
        f"{stats['total_steps']:,} steps",
        f"{'cell':<22}{'n':>4}{'cens.':>6}{'median steps [95% CI]':>28}{'final return':>20}"
        f"{'AUC [95% CI]':>26}",
    ]
    for label, c in stats["cells"].items():
        lo, hi = c["ci95"]
        med = f"{fmt_steps(c['median_steps'])} [{fmt_steps(lo)}, {fmt_steps(hi)}]"
        final = (
            "-"
            if c["final_return_mean"] is None
            else f"{c['final_return_mean']:.1f} ± {c['final_return_std']:.1f}"
        )
        auc = "-"
        if c.get("auc_return_mean") is not None:
            a_lo, a_hi = c["auc_return_ci95"]
            auc = f"{c['auc_return_mean']:.1f} [{a_lo:.1f}, {a_hi:.1f}]"
        rows.append(f"{label:<22}{c['n']:>4}{c['n_censored']:>6}{med:>28}{final:>20}{auc:>26}")
    for comp in stats["comparisons"]:
        p_final = comp["final_return"]["p"]
        extra = "" if p_final is None else f"; final return p={p_final:.2g}"
        if "auc_return" in comp:
            t = comp["auc_return"]
            extra += (
                f"; AUC {t['diff']:+.1f} [{t['ci95'][0]:+.1f}, {t['ci95'][1]:+.1f}], "
                f"p={t['p']:.2g}, Holm p={t['p_holm']:.2g}"
            )
        if "paper_reading" in comp:
            r = comp["paper_reading"]
            extra += (
                f"; {r['k']}-seed draws: {comp['a']} first {r['a_first']:.2f}, "
                f"{comp['b']} first {r['b_first']:.2f}, tie {r['tie']:.2f}, "
                f"neither {r['neither']:.2f}"
            )
        rows.append("  " + comp["sentence"] + extra)
    return "\n".join(rows)


def write_json(path: str | Path, data: Any) -> None:
    """Writes ``data`` as indented JSON (no NaN/inf: use `_json_number` first)."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(data, indent=2, allow_nan=False) + "\n")


def main(argv: Sequence[str] | None = None) -> int:
    """``python experiments/stats.py RUN_FOLDER [...] [--out stats.json]``: prints a table and
    writes the statistics of the pooled folders (default: ``<first folder>/stats.json``)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folders", nargs="+", help="run folders of one setting (pooled)")
    parser.add_argument("--out", help="stats.json path (default: in the first folder)")
    parser.add_argument("--resamples", type=int, default=N_RESAMPLES)
    args = parser.parse_args(argv)
    stats = folder_stats(args.folders, n_resamples=args.resamples)
    out = Path(args.out) if args.out else Path(args.folders[0]) / "stats.json"
    write_json(out, stats)
    print(format_table(stats))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
