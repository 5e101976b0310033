"""The paper's settings (Ma et al. 2022, Section 5): only what differs from the defaults of
`fper_jax.config.TrainConfig` (CartPole's) and `TracedConfig`."""

from __future__ import annotations

import dataclasses

from fper_jax.config import TracedConfig, TrainConfig


@dataclasses.dataclass(frozen=True)
class Preset:
    """One task's static setting, traced defaults and the variants the paper compares."""

    config: TrainConfig
    traced: TracedConfig
    variants: tuple[str, ...]


CARTPOLE = Preset(TrainConfig(env="cartpole"), TracedConfig(), ("per", "cer", "fper_lp"))
"""Dueling DQN on CartPole-v1 (paper Section 5.1, Table 1 threshold 300)."""

LUNARLANDER = Preset(
    TrainConfig(env="lunarlander", total_steps=100_000, eval_every=2_500, threshold=-100.0),
    TracedConfig(),
    ("per", "cer", "fper_lp"),
)
"""Dueling DQN on LunarLander-v3 through the gymnasium bridge (paper: v2; threshold -100)."""

_MJX_DDPG = dict(
    agent="ddpg",
    total_steps=150_000,
    eval_every=5_000,
    hidden=(256, 256),
    optimizer="adam",
    threshold=500.0,
    # Not in the paper: learning begins when the purely exploratory phase (10k steps) ends.
    learning_starts=10_000,
)

HALFCHEETAH = Preset(
    # The constraint solver's line search capped at 4 of brax's 50 iterations: the cap is
    # never reached (float64 trajectories equal to the stock solver's), and under vmap MJX
    # runs every iteration. mjx_ls_iterations=None restores brax's stock solver. (The
    # experiments' Table 2 and ablation runs pin the cap of 8 they were run with.)
    TrainConfig(env="halfcheetah", mjx_ls_iterations=4, **_MJX_DDPG),
    TracedConfig(lr=3e-4, mu=0.98),
    ("per", "fper"),
)
"""DDPG on brax/MJX halfcheetah (paper: HalfCheetah-v1, mu .98, threshold 500)."""

ANT = Preset(
    TrainConfig(env="ant", **_MJX_DDPG),
    TracedConfig(lr=3e-4, mu=0.95),
    ("per", "fper"),
)
"""DDPG on brax/MJX ant (paper: Ant-v1, mu .95, threshold 500)."""

PRESETS: dict[str, Preset] = {
    "cartpole": CARTPOLE,
    "lunarlander": LUNARLANDER,
    "halfcheetah": HALFCHEETAH,
    "ant": ANT,
}


def preset(name: str) -> Preset:
    """The preset for ``name``; a ``gym:<id>`` name gets the CartPole (discrete) or HalfCheetah
    (continuous) preset with that env, decided by the caller from the env's spec."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; known: {', '.join(PRESETS)}")
    return PRESETS[name]
