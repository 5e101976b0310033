"""Ablation (issue 18): freshness (mu) apart from the lifetime pointer and its eviction rule.

Cells, 20 seeds each, the paper's budgets and presets otherwise:

- cartpole (50k steps): ``per``, ``per_lp``, ``fper``, ``fper_lp``, ``fper_lpp`` × mu in
  {0.7, 0.8, 0.9, 0.95, 0.99}: ONE vmapped sweep of 340 runs (the variants without mu run once
  per seed), so the mu sweep of Figure 4 is repeated without the pointer (``fper``) and with
  each pointer rule;
- lunarlander (100k steps, bridged, seed groups of 5): the five variants at mu 0.9
  (``run_seeds*``) plus ``fper`` at the other four mu (``run_mu_seeds*``): a full grid would
  step 1.9x as many host envs;
- halfcheetah, ant (brax MJX, 150k steps): ``per``, ``fper``, ``fper_lp``, ``fper_lpp`` at the
  preset's mu (0.98 / 0.95).

``per_lp``: PER with the paper's lifetime pointer (mu = 1); ``fper_lpp``: FPER with the pointer
evicting the lowest current priority instead of the lowest stored |δ|. Comparisons per task:
the verdict rows (`stats.VERDICT_ROWS`, Holm across them) and each mu against 0.9 for ``fper``
(Holm across those). Writes ``experiments/results/ablation_freshness/<task>/run*/``,
``stats.json`` and ``ablation_freshness.png``; repeat the command until all is finished.

    python experiments/ablation_freshness.py --only cartpole
    python experiments/ablation_freshness.py --only cartpole --seeds 2 --total-steps 2000 \\
      --out /tmp/abl --set hidden=[32,32] --set eval_every=500 --set learning_starts=200
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

import stats as st
from common import Setting, run_experiment

NAME = "ablation_freshness"
DISCRETE = ("per", "per_lp", "fper", "fper_lp", "fper_lpp")
CONTINUOUS = ("per", "fper", "fper_lp", "fper_lpp")
MUS = (0.70, 0.80, 0.90, 0.95, 0.99)
TASK_MU = {"cartpole": 0.90, "lunarlander": 0.90, "halfcheetah": 0.98, "ant": 0.95}
CHUNK = 5000  # checkpoint_every  # as table2_mjx.py: a killed MJX job loses little


def make_settings(variants: Sequence[str] | None = None) -> tuple[Setting, ...]:
    """The four tasks' sweeps; ``variants`` (default all) leaves the others out (a test)."""

    def keep(names: Sequence[str]) -> list[str]:
        return [v for v in names if variants is None or v in variants]

    other_mus = [m for m in MUS if m != TASK_MU["lunarlander"]]
    return (
        Setting(
            key="cartpole",
            settings=dict(env="cartpole", variant=keep(DISCRETE), mu=list(MUS)),
            title="CartPole-v1 (native JAX, Dueling DQN)",
            total_steps=50_000,
        ),
        Setting(
            key="lunarlander",
            settings=dict(env="lunarlander", variant=keep(DISCRETE), mu=[0.9]),
            title="LunarLander-v3 (gymnasium bridge, Dueling DQN)",
            total_steps=100_000,
            bridged=True,
            extra=(("mu", dict(env="lunarlander", variant=["fper"], mu=other_mus)),),
        ),
        Setting(
            key="halfcheetah",
            settings=dict(
                env="halfcheetah",
                variant=keep(CONTINUOUS),
                mu=[0.98],
                mjx_ls_iterations=8,
                checkpoint_every=CHUNK,
            ),
            title="halfcheetah (brax MJX, DDPG)",
            total_steps=150_000,
        ),
        Setting(
            key="ant",
            settings=dict(env="ant", variant=keep(CONTINUOUS), mu=[0.95], checkpoint_every=CHUNK),
            title="ant (brax MJX, DDPG)",
            total_steps=150_000,
        ),
    )


def pairs_for(task: str):
    """The comparisons of one task: `stats.verdict_pairs` at the task's mu."""
    return lambda cells: st.verdict_pairs(cells, TASK_MU[task])


PAIRS = {task: pairs_for(task) for task in TASK_MU}


def main(argv: Sequence[str] | None = None) -> int:
    """Runs (or resumes) the sweeps, then statistics and the figure.

    ``--skip-missing`` leaves out variants `fper_jax.config.VARIANTS` does not have yet (to
    test the script before they exist); without it a missing variant is an error.
    """
    from fper_jax.config import VARIANTS

    argv = list(sys.argv[1:] if argv is None else argv)
    skip = "--skip-missing" in argv
    argv = [a for a in argv if a != "--skip-missing"]
    missing = [v for v in DISCRETE if v not in VARIANTS]
    if missing and not skip:
        print(
            f"error: variant(s) {', '.join(missing)} not in fper_jax.config.VARIANTS yet; "
            "--skip-missing runs without them (a test)",
            file=sys.stderr,
        )
        return 2
    settings = make_settings([v for v in DISCRETE if v in VARIANTS])
    return run_experiment(NAME, __doc__.splitlines()[0], settings, argv, pairs=PAIRS)


if __name__ == "__main__":
    sys.exit(main())
