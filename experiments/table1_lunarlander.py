"""Table 1 / Figure 3a: PER vs CER vs FPER (+ lifetime pointer) on LunarLander.

Dueling DQN, the paper's settings (`fper_jax.presets.LUNARLANDER`: mu 0.90, threshold -100,
evaluation every 2,500 steps), 20 seeds per cell. The paper's text does not state Figure 3's
x-axis range, so the budget is the preset's 100k env steps per run (the paper's slowest
reported crossing, PER at 3.5e4, is well inside it).

LunarLander-v3 (paper: v2, no longer in gymnasium) is a gymnasium env stepped on the host
through the bridge; the seeds run in groups (``--group-size``, default 5: 15 runs per folder
``lunarlander/run_seeds<a>-<b>/``), each one vmapped sweep; repeating the command skips finished
groups and resumes an unfinished one from its checkpoint (with new training episodes: the host
envs do not survive a job). Statistics pool all groups.

    python experiments/table1_lunarlander.py
    python experiments/table1_lunarlander.py --seeds 2 --total-steps 2000 --out /tmp/t1l
"""

from __future__ import annotations

import sys

from common import Setting, run_experiment

SETTINGS = (
    Setting(
        key="lunarlander",
        settings=dict(env="lunarlander", variant=["per", "cer", "fper_lp"], mu=[0.9]),
        title="LunarLander-v3 (gymnasium bridge, Dueling DQN)",
        total_steps=100_000,
        bridged=True,
    ),
)


def main(argv=None) -> int:
    """Runs the seed groups not yet finished, then statistics and the figure."""
    return run_experiment("table1_lunarlander", __doc__.splitlines()[0], SETTINGS, argv)


if __name__ == "__main__":
    sys.exit(main())
