"""Table 2 / Figure 6 (gymnasium): DDPG with PER vs FPER on HalfCheetah-v5 and Ant-v5.

The paper's settings (the HalfCheetah preset for both: 150k env steps, 10k random steps,
no lifetime pointer, threshold 500; mu 0.98 HalfCheetah, 0.95 Ant), 20 seeds per cell, the
gymnasium MuJoCo envs (v5; the paper's v1 no longer exist) stepped on the host through the
bridge. The seeds run in groups (``--group-size``, default 5: 10 runs per folder
``<env>/run_seeds<a>-<b>/``), each checkpointed every evaluation; repeating the command skips
finished groups and resumes an unfinished one (with new training episodes: the host envs do not
survive a job). ``--only halfcheetah`` / ``--only ant`` runs one env.

    python experiments/table2_gym.py --only halfcheetah
    python experiments/table2_gym.py --seeds 2 --total-steps 2000 --out /tmp/t2g
"""

from __future__ import annotations

import sys

from common import Setting, run_experiment

# A checkpoint every evaluation (5k steps), so a job killed at its time limit loses little.
CHUNK = 5000  # checkpoint_every
SETTINGS = (
    Setting(
        key="halfcheetah",
        settings=dict(
            env="gym:HalfCheetah-v5", variant=["per", "fper"], mu=[0.98], checkpoint_every=CHUNK
        ),
        title="HalfCheetah-v5 (gymnasium bridge, DDPG)",
        total_steps=150_000,
        bridged=True,
    ),
    Setting(
        key="ant",
        settings=dict(env="gym:Ant-v5", variant=["per", "fper"], mu=[0.95], checkpoint_every=CHUNK),
        title="Ant-v5 (gymnasium bridge, DDPG)",
        total_steps=150_000,
        bridged=True,
    ),
)


def main(argv=None) -> int:
    """Runs the seed groups not yet finished, then statistics and the two-panel figure."""
    return run_experiment("table2_gym", __doc__.splitlines()[0], SETTINGS, argv)


if __name__ == "__main__":
    sys.exit(main())
