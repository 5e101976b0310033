"""Brax environments (`halfcheetah`, `ant`) on the MJX backend, with our own auto-reset.

Brax's training wrappers are not used: `AutoResetWrapper` overwrites the final observation and
restarts every episode from the same cached state. Here each episode starts from a fresh
`env.reset(key)`, the episode counter lives in the env state, and the true final observation
is kept in `TimeStep.final_obs`.

`step` computes the fresh reset on every step and selects it per run. The training loop instead
calls `step_no_reset` through `envs.base.step_reset_where_done` with the sweep's runs axis, so the
reset's `mjx.forward` runs only on steps where some run's episode ended; evaluation never resets.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from fper_jax.envs.base import Env, EnvSpec, TimeStep, step_reset_where_done

BRAX_NAMES = ("halfcheetah", "ant")
MAX_EPISODE_STEPS = 1000


class BraxEnvState(NamedTuple):
    brax_state: Any  # brax.envs.base.State of the current episode
    episode_step: jax.Array  # [] int32: steps taken in the current episode


def make_brax_env(
    name: str,
    max_episode_steps: int = MAX_EPISODE_STEPS,
    backend: str = "mjx",
    ls_iterations: int | None = None,
    iterations: int | None = None,
) -> Env:
    """A brax environment behind the `Env` interface.

    Args:
      name: brax environment name, "halfcheetah" or "ant".
      max_episode_steps: time limit; reaching it sets `truncated` (unless also terminated).
      backend: brax physics backend.
      ls_iterations: MJX only: cap on the constraint solver's line-search iterations per Newton
        iteration (None: the env's own; brax sets 50 for halfcheetah, 4 for ant). MJX runs the
        line search as a scan of this fixed length, and under `vmap` every iteration executes.
        A cap the search never reaches leaves the physics as it was.
      iterations: MJX only: cap on the solver's Newton iterations per substep (None: the env's
        own; halfcheetah's XML sets 4, brax's ant 1). A cap the solver never reaches (it stops
        at its tolerance) leaves the physics as it was.
    Returns:
      Env with obs float32 [observation_size] and actions float32 [action_size] in [-1, 1].
    """
    import brax.envs

    if name not in BRAX_NAMES:
        raise ValueError(f"unknown brax env {name!r}; known: {', '.join(BRAX_NAMES)}")
    solver = {"opt.ls_iterations": ls_iterations, "opt.iterations": iterations}
    solver = {key: value for key, value in solver.items() if value is not None}
    for key, value in solver.items():
        arg = key.removeprefix("opt.")
        if backend != "mjx":
            raise ValueError(f"{arg} applies to the mjx backend only, not {backend!r}")
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{arg} must be an int >= 1 or None, got {value!r}")
    brax_env = brax.envs.get_environment(name, backend=backend)
    if solver:
        brax_env.unwrapped.sys = brax_env.sys.tree_replace(solver)
    ctrl_range = np.asarray(brax_env.sys.actuator_ctrlrange)
    if not (np.all(ctrl_range[:, 0] == -1.0) and np.all(ctrl_range[:, 1] == 1.0)):
        raise ValueError(f"brax env {name!r} has control range {ctrl_range.tolist()}, not [-1, 1]")
    spec = EnvSpec(
        name=name,
        # brax's observation_size runs a reset eagerly, op by op (~1000 small compiles)
        obs_shape=jax.eval_shape(brax_env.reset, jax.random.PRNGKey(0)).obs.shape,
        num_actions=None,
        action_shape=(brax_env.action_size,),
        action_low=-1.0,
        action_high=1.0,
        max_episode_steps=max_episode_steps,
    )

    def reset(key: jax.Array) -> tuple[BraxEnvState, jax.Array]:
        brax_state = brax_env.reset(key)
        obs = brax_state.obs.astype(jnp.float32)
        return BraxEnvState(brax_state, jnp.zeros((), jnp.int32)), obs

    def step_no_reset(state: BraxEnvState, action: jax.Array) -> tuple[BraxEnvState, TimeStep]:
        stepped = brax_env.step(state.brax_state, action)
        terminated = stepped.done > 0.5
        episode_step = state.episode_step + 1
        truncated = (episode_step >= max_episode_steps) & ~terminated
        obs = stepped.obs.astype(jnp.float32)
        timestep = TimeStep(
            obs=obs,
            reward=stepped.reward.astype(jnp.float32),
            terminated=terminated,
            truncated=truncated,
            final_obs=obs,
        )
        return BraxEnvState(stepped, episode_step), timestep

    env = Env(spec=spec, reset=reset, step=None, step_no_reset=step_no_reset)

    def step(
        state: BraxEnvState, action: jax.Array, key: jax.Array
    ) -> tuple[BraxEnvState, TimeStep]:
        return step_reset_where_done(env, state, action, key)

    return dataclasses.replace(env, step=step)
