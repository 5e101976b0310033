"""Figure 4: the effect of the freshness factor mu on FPER (+ lifetime pointer), CartPole-v1.

Dueling DQN with the CartPole preset (50k env steps, threshold 300), fper_lp at
mu in {0.70, 0.80, 0.90, 0.95, 0.99} x 20 seeds: 100 runs in ONE vmapped, compiled sweep (mu is
a traced hyperparameter). The paper reports the best performance at mu = 0.90, so every mu is
compared with 0.90 (Mann-Whitney on steps to threshold and on final return). Writes
``experiments/results/figure4_mu/``: ``cartpole/run/``, ``stats.json``, ``figure4_mu.png``
(curves per mu; final return and median steps to threshold against mu).

    python experiments/figure4_mu.py
    python experiments/figure4_mu.py --seeds 2 --total-steps 2000 --out /tmp/f4
"""

from __future__ import annotations

import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from common import Setting, curves_axes, finite_or_nan, load_runs, run_experiment

MUS = (0.70, 0.80, 0.90, 0.95, 0.99)
REFERENCE_MU = 0.90  # the paper's best
SETTINGS = (
    Setting(
        key="cartpole",
        settings=dict(env="cartpole", variant=["fper_lp"], mu=list(MUS)),
        title="CartPole-v1: FPER + lifetime pointer at several μ",
        total_steps=50_000,
    ),
)


def mu_pairs(cells: dict[str, Any]) -> list[tuple[str, str]]:
    """Every mu's cell against the reference mu's cell."""
    ref = next(label for label, c in cells.items() if math.isclose(c["mu"], REFERENCE_MU))
    return [(label, ref) for label in cells if label != ref]


def figure(settings: Sequence[Setting], out: Path, stats: dict[str, Any], path: Path):
    """(a) curves per mu, (b) final return vs mu, (c) median steps to threshold vs mu."""
    from matplotlib.figure import Figure

    setting = settings[0]
    s = stats["settings"].get(setting.key)
    if s is None:
        return None
    fig = Figure(figsize=(16.0, 4.5), layout="constrained")
    ax_c, ax_f, ax_s = fig.subplots(1, 3)
    curves_axes(ax_c, load_runs(out / setting.key), s["threshold"], f"(a) {setting.title}")
    cells = sorted(s["cells"].values(), key=lambda c: c["mu"])
    mus = [c["mu"] for c in cells]
    mean = [finite_or_nan(c["final_return_mean"]) for c in cells]
    std = [finite_or_nan(c["final_return_std"]) for c in cells]
    ax_f.errorbar(mus, mean, yerr=std, marker="o", capsize=4)
    ax_f.axhline(s["threshold"], color="grey", ls="--", lw=1)
    ax_f.set(xlabel="μ", ylabel="final eval return (mean ± std)", title="(b) final return")
    budget = s["steps_done"]
    for c, mu in zip(cells, mus, strict=True):
        med = finite_or_nan(c["median_steps"])
        lo, hi = (finite_or_nan(v) for v in c["ci95"])
        shown_hi = min(hi, budget)
        if math.isinf(med):
            ax_s.plot([mu], [budget], marker="^", color="C3", ls="none")
            ax_s.annotate("never", (mu, budget), textcoords="offset points", xytext=(4, -12))
        else:
            ax_s.errorbar(
                [mu], [med], yerr=[[med - lo], [shown_hi - med]], marker="o", color="C0", capsize=4
            )
            if math.isinf(hi):
                ax_s.annotate("CI to ∞", (mu, shown_hi), textcoords="offset points", xytext=(4, 0))
    ax_s.axhline(budget, color="grey", ls=":", lw=1, label="budget")
    ax_s.set(
        xlabel="μ",
        ylabel=f"median steps to {s['threshold']:g} (95% bootstrap CI)",
        title="(c) steps to threshold (censored: never)",
    )
    for ax in (ax_f, ax_s):
        ax.set_xticks(mus)
        ax.grid(alpha=0.3)
    fig.savefig(path, dpi=130)
    return path


def main(argv=None) -> int:
    """Runs (or resumes) the mu sweep, then statistics and the figure."""
    return run_experiment(
        "figure4_mu", __doc__.splitlines()[0], SETTINGS, argv, pairs=mu_pairs, figure=figure
    )


if __name__ == "__main__":
    sys.exit(main())
