"""Table 2 / Figure 6 (MJX): DDPG with PER vs FPER on brax/MJX halfcheetah and ant.

The paper's settings (`fper_jax.presets.HALFCHEETAH` / `ANT`: 150k env steps, 10k random
steps, mu 0.98 / 0.95, no lifetime pointer, threshold 500), 20 seeds per cell: two sweeps (one
per env) of 40 runs each, each one vmapped program that checkpoints every chunk, so repeating
the command continues where a killed job stopped (``--only ant`` runs one env). Writes
``experiments/results/table2_mjx/{halfcheetah,ant}/run/``, ``stats.json``, ``table2_mjx.png``.

Brax's MJX halfcheetah/ant (episode limit 1000) stand in for the paper's MuJoCo
HalfCheetah-v1 / Ant-v1: dynamics, observations and rewards differ, so returns are not
directly comparable with the paper's.

    python experiments/table2_mjx.py --only halfcheetah
    python experiments/table2_mjx.py --seeds 2 --total-steps 2000 --out /tmp/t2m
"""

from __future__ import annotations

import sys

from common import Setting, run_experiment

# A checkpoint every evaluation (5k steps: ~1 min halfcheetah, ~15 s ant on an H100, measured
# env cost) so a job killed at its time limit loses little; the CLI's default (a tenth of the
# run, 15k steps) would lose ~3 min of halfcheetah.
CHUNK = 5000  # checkpoint_every
SETTINGS = (
    Setting(
        key="halfcheetah",
        # brax's halfcheetah runs its line search as a 50-step scan; 8 sufficed in a float64
        # check (64 envs x 1000 bang-bang steps, trajectories equal to 50's; tests/envs/
        # test_brax.py repeats a short one). The partial run of 2026-12-12 used 50.
        settings=dict(
            env="halfcheetah",
            variant=["per", "fper"],
            mu=[0.98],
            mjx_ls_iterations=8,
            checkpoint_every=CHUNK,
        ),
        title="halfcheetah (brax MJX, DDPG)",
        total_steps=150_000,
    ),
    Setting(
        key="ant",
        settings=dict(env="ant", variant=["per", "fper"], mu=[0.95], checkpoint_every=CHUNK),
        title="ant (brax MJX, DDPG)",
        total_steps=150_000,
    ),
)


def main(argv=None) -> int:
    """Runs (or resumes) both sweeps, then statistics and the two-panel figure."""
    return run_experiment("table2_mjx", __doc__.splitlines()[0], SETTINGS, argv)


if __name__ == "__main__":
    sys.exit(main())
