"""Learning-curve pictures: mean ± std of the eval return per variant against env steps.

Uses `matplotlib.figure.Figure` directly (no pyplot), so nothing here depends on or changes
the global matplotlib backend; files are rendered with Agg.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Sequence

import numpy as np
from matplotlib.figure import Figure

from fper_jax.results import RunCurve, group_runs


def group_curve(
    runs: Sequence[RunCurve], values=lambda run: run.eval_return
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Steps, mean and std (ddof 0, over runs) of ``values(run)`` (the eval return) of a group.

    Runs of different lengths are cut to the shortest; non-finite values are left out.
    """
    n = min(len(run.step) for run in runs)
    returns = np.stack([np.asarray(values(run))[:n].astype(np.float64) for run in runs])
    returns = np.where(np.isfinite(returns), returns, np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # an all-nan column gives nan
        mean = np.nanmean(returns, axis=0)
        std = np.nanstd(returns, axis=0)
    return runs[0].step[:n], mean, std


def curves_figure(
    runs: Sequence[RunCurve], threshold: float | None = None, title: str | None = None
) -> Figure:
    """A figure with one mean ± std curve per variant group (see `results.group_runs`).

    Args:
      runs: any list of runs, e.g. from `results.runs_from_metrics` or `read_metrics_csv`.
      threshold: drawn as a dashed horizontal line when given.
      title: axes title.
    """
    fig = Figure(figsize=(7.0, 4.5), layout="constrained")
    ax = fig.add_subplot()
    for label, group in group_runs(runs).items():
        steps, mean, std = group_curve(group)
        (line,) = ax.plot(steps, mean, label=f"{label} (n={len(group)})")
        ax.fill_between(steps, mean - std, mean + std, color=line.get_color(), alpha=0.2)
    if threshold is not None:
        ax.axhline(threshold, color="grey", linestyle="--", linewidth=1, label="threshold")
    ax.set_xlabel("env steps")
    ax.set_ylabel("eval return (mean ± std over seeds)")
    if title:
        ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize="small")
    return fig


def save_curves(
    path: str | os.PathLike,
    runs: Sequence[RunCurve],
    threshold: float | None = None,
    title: str | None = None,
) -> None:
    """Renders `curves_figure` to ``path`` (format from the suffix, e.g. ``curves.png``)."""
    curves_figure(runs, threshold, title).savefig(path, dpi=120)


FRESHNESS_PANELS = (
    ("buffer_age", "mean age of the buffer (env steps)"),
    ("sampled_age", "mean age of replayed transitions"),
    ("newest_mass", "sampling mass on the newest 10%"),
)


def save_freshness(path: str | os.PathLike, runs: Sequence[RunCurve], title: str | None = None):
    """Renders the freshness diagnostics (mean ± std per variant group) to ``path``: one panel
    each for the buffer's age, the replayed transitions' age and the newest 10%'s mass."""
    fig = Figure(figsize=(12.0, 3.8), layout="constrained")
    axes = fig.subplots(1, len(FRESHNESS_PANELS))
    for ax, (name, ylabel) in zip(axes, FRESHNESS_PANELS, strict=True):
        for label, group in group_runs(runs).items():
            steps, mean, std = group_curve(group, lambda run, name=name: run.freshness[name])
            (line,) = ax.plot(steps, mean, label=label)
            ax.fill_between(steps, mean - std, mean + std, color=line.get_color(), alpha=0.2)
        ax.set_xlabel("env steps")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize="small")
    if title:
        fig.suptitle(title)
    fig.savefig(path, dpi=110)
