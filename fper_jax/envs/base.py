"""The functional environment interface shared by every environment in `fper_jax.envs`."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import NamedTuple

import jax


class TimeStep(NamedTuple):
    """What one environment step returns, for a single run (the loop vmaps it over runs)."""

    obs: jax.Array  # [*obs_shape] float32: obs to act on next (after an auto-reset: the new
    #                 episode's first obs)
    reward: jax.Array  # [] float32
    terminated: jax.Array  # [] bool: true terminal state (no bootstrap)
    truncated: jax.Array  # [] bool: time limit hit (bootstrap through it); False when terminated
    final_obs: jax.Array  # [*obs_shape] float32: the true s_{t+1} of this transition
    #                       (== obs unless the episode ended)


@dataclasses.dataclass(frozen=True)
class EnvSpec:
    """Static description of an environment.

    Continuous environments have a box `[action_low, action_high]` that is the same in every
    action dimension; discrete ones have `num_actions` and `action_shape == ()`.
    """

    name: str
    obs_shape: tuple[int, ...]
    num_actions: int | None  # discrete: number of actions; None for continuous
    action_shape: tuple[int, ...]  # () for discrete
    action_low: float | None  # continuous lower bound, same in every dimension
    action_high: float | None  # continuous upper bound, same in every dimension
    max_episode_steps: int

    @property
    def is_discrete(self) -> bool:
        return self.num_actions is not None


@dataclasses.dataclass(frozen=True)
class Env:
    """A pair of pure single-run functions plus the spec.

    `reset(key) -> (env_state, obs)` and `step(env_state, action, key) -> (env_state, TimeStep)`.
    `step` resets by itself when the episode ends (terminated or truncated): the returned
    `TimeStep.obs` is then the new episode's first observation and `final_obs` the last one of
    the old episode. Discrete actions are int32 scalars, continuous ones float32 `[action_dim]`.

    `host_stepped` envs (the gymnasium bridge) step host-side envs in lockstep: every row of a
    batch must be stepped at every call, so callers use fixed-length loops over them.
    """

    spec: EnvSpec
    reset: Callable
    step: Callable
    host_stepped: bool = False
