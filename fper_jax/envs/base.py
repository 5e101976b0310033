"""The functional environment interface shared by every environment in `fper_jax.envs`."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp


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

    `step_no_reset(env_state, action) -> (env_state, TimeStep)`, where an env has one, is
    `step` without the auto-reset: `TimeStep.obs == final_obs` and the state is left at the
    episode's end. Envs whose reset is costly (MJX) provide it, so that callers reset only
    where an episode ended (`step_reset_where_done`) and evaluation, which never needs a
    second episode, does not reset at all.
    """

    spec: EnvSpec
    reset: Callable
    step: Callable
    host_stepped: bool = False
    step_no_reset: Callable | None = None


def step_reset_where_done(
    env: Env, state, action: jax.Array, key: jax.Array, axis_name: str | None = None
):
    """`env.step` built from `step_no_reset` and `reset`, resetting only where needed.

    Runs that end an episode restart from ``env.reset(key)``, a fresh random state. The reset
    sits in a ``lax.cond`` on "this run's episode ended" or, with ``axis_name`` (the name of an
    enclosing ``vmap`` over runs), on "some run's episode ended on this step"; either predicate
    is unbatched there, so on a step where no episode ends the reset's physics does not run.
    (Under a ``vmap`` without ``axis_name`` the cond becomes a per-run select that computes
    the reset at every step.)

    Returns:
      (env_state, TimeStep) as `env.step` returns them.
    """
    stepped, ts = env.step_no_reset(state, action)
    done = ts.terminated | ts.truncated

    def reset_done(args):
        stepped, obs = args
        fresh, fresh_obs = env.reset(key)
        pick = lambda new, old: jnp.where(done, new, old)
        return jax.tree.map(pick, fresh, stepped), pick(fresh_obs, obs)

    any_done = done
    if axis_name is not None:
        any_done = jax.lax.psum(done.astype(jnp.int32), axis_name) > 0
    next_state, obs = jax.lax.cond(any_done, reset_done, lambda a: a, (stepped, ts.obs))
    return next_state, ts._replace(obs=obs)
