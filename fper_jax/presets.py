"""One `TrainConfig` per paper setting (Ma et al. 2022, Section 5).

Where the paper is silent we choose, and say why next to the choice.
"""

from __future__ import annotations

import dataclasses

from fper_jax.config import TrainConfig

CARTPOLE = TrainConfig(
    env="cartpole",
    agent="dueling_dqn",
    total_steps=50_000,
    eval_every=1_000,
    batch_size=32,
    capacity=10_000,
    hidden=(512, 128),
    optimizer="rmsprop",
    lr=5e-4,
    gamma=0.99,
    eps_start=1.0,
    eps_end=0.1,
    eps_decay_steps=20_000,
    mu=0.90,
    threshold=300.0,
    # Not in the paper. Learning from step 1,000 (not from a full buffer, Algorithm 1's
    # "t > N"), because with N = 1e4 and a 50k budget a full-buffer start leaves CartPole too
    # few updates; a hard target copy every 500 updates is the common CartPole choice.
    learning_starts=1_000,
    target_period=500,
    # alpha / beta0: Schaul et al.'s proportional-PER values; the paper gives none.
    alpha=0.6,
    beta0=0.4,
)
"""Dueling DQN on CartPole-v1 (paper Section 5.1, Table 1 threshold 300)."""

LUNARLANDER = dataclasses.replace(
    CARTPOLE,
    env="lunarlander",
    total_steps=100_000,
    eval_every=2_500,
    threshold=-100.0,
)
"""Dueling DQN on LunarLander-v3 through the gymnasium bridge (paper: v2; threshold -100)."""

HALFCHEETAH = TrainConfig(
    env="halfcheetah",
    agent="ddpg",
    total_steps=150_000,
    eval_every=5_000,
    batch_size=32,
    capacity=10_000,
    hidden=(256, 256),
    optimizer="adam",
    lr=3e-4,
    gamma=0.99,
    tau=0.005,
    noise=0.1,
    random_steps=10_000,
    mu=0.98,
    threshold=500.0,
    # Not in the paper: learning begins when the purely exploratory phase ends.
    learning_starts=10_000,
    alpha=0.6,
    beta0=0.4,
    # The constraint solver's line search capped at 8 of brax's 50 iterations: the cap is
    # never reached (float64 trajectories equal to the stock solver's), and under vmap MJX
    # runs every iteration. mjx_ls_iterations=None restores brax's stock solver.
    mjx_ls_iterations=8,
)
"""DDPG on brax/MJX halfcheetah (paper: HalfCheetah-v1, mu .98, threshold 500)."""

ANT = dataclasses.replace(HALFCHEETAH, env="ant", mu=0.95, mjx_ls_iterations=None)
"""DDPG on brax/MJX ant (paper: Ant-v1, mu .95, threshold 500)."""

PRESETS: dict[str, TrainConfig] = {
    "cartpole": CARTPOLE,
    "lunarlander": LUNARLANDER,
    "halfcheetah": HALFCHEETAH,
    "ant": ANT,
}

# The variants each paper experiment compares.
PAPER_VARIANTS: dict[str, tuple[str, ...]] = {
    "cartpole": ("per", "cer", "fper_lp"),
    "lunarlander": ("per", "cer", "fper_lp"),
    "halfcheetah": ("per", "fper"),
    "ant": ("per", "fper"),
}


def preset(name: str) -> TrainConfig:
    """The preset for ``name``; a ``gym:<id>`` name gets the CartPole (discrete) or HalfCheetah
    (continuous) preset with that env, decided by the caller from the env's spec."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; known: {', '.join(PRESETS)}")
    return PRESETS[name]
