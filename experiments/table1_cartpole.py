"""Table 1 / Figure 3b: PER vs CER vs FPER (+ lifetime pointer) on CartPole-v1.

Dueling DQN, the paper's settings (`fper_jax.presets.CARTPOLE`: 50k env steps, mu 0.90,
threshold 300), 20 seeds per cell, all 60 runs in one vmapped sweep (native JAX CartPole, so
the sweep checkpoints and resumes). Writes ``experiments/results/table1_cartpole/``:
``cartpole/run/`` (the CLI run folder), ``stats.json`` and ``table1_cartpole.png``.

    python experiments/table1_cartpole.py                  # paper budget, 20 seeds
    python experiments/table1_cartpole.py --seeds 2 --total-steps 2000 --out /tmp/t1c
"""

from __future__ import annotations

import sys

from common import Setting, run_experiment

SETTINGS = (
    Setting(
        key="cartpole",
        settings=dict(env="cartpole", variant=["per", "cer", "fper_lp"], mu=[0.9]),
        title="CartPole-v1 (native JAX, Dueling DQN)",
        total_steps=50_000,
    ),
)


def main(argv=None) -> int:
    """Runs the sweep (or resumes it), then statistics and the figure."""
    return run_experiment("table1_cartpole", __doc__.splitlines()[0], SETTINGS, argv)


if __name__ == "__main__":
    sys.exit(main())
