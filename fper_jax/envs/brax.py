"""Brax environments (`halfcheetah`, `ant`) on the MJX backend, with our own auto-reset.

Brax's training wrappers are not used: `AutoResetWrapper` overwrites the final observation and
restarts every episode from the same cached state. Here each episode starts from a fresh
`env.reset(key)`, the episode counter lives in the env state, and the true final observation
is kept in `TimeStep.final_obs`.

Cost note: the fresh reset is computed on every step and selected with `jnp.where` (under the
loop's vmap a `lax.cond` would compute both branches anyway). It is one `mjx.forward`, small next
to the `n_frames` physics substeps of a step.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from fper_jax.envs.base import Env, EnvSpec, TimeStep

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
) -> Env:
    """A brax environment behind the `Env` interface.

    Args:
      name: brax environment name, "halfcheetah" or "ant".
      max_episode_steps: time limit; reaching it sets `truncated` (unless also terminated).
      backend: brax physics backend.
      ls_iterations: MJX only: cap on the constraint solver's line-search iterations per Newton
        iteration (None: the env's own; brax sets 50 for halfcheetah, 4 for ant). MJX runs the
        line search as a scan of this fixed length, and under `vmap` every iteration executes,
        so on a GPU the cap sets most of halfcheetah's step latency. A cap the search never
        reaches leaves the physics as it was (halfcheetah at 8: float64 trajectories equal to
        50's; float32 ones differ by the rounding of the differently compiled program).
    Returns:
      Env with obs float32 [observation_size] and actions float32 [action_size] in [-1, 1].
    """
    import brax.envs

    if name not in BRAX_NAMES:
        raise ValueError(f"unknown brax env {name!r}; known: {', '.join(BRAX_NAMES)}")
    if ls_iterations is not None:
        if backend != "mjx":
            raise ValueError(f"ls_iterations applies to the mjx backend only, not {backend!r}")
        if (
            isinstance(ls_iterations, bool)
            or not isinstance(ls_iterations, int)
            or ls_iterations < 1
        ):
            raise ValueError(f"ls_iterations must be an int >= 1 or None, got {ls_iterations!r}")
    brax_env = brax.envs.get_environment(name, backend=backend)
    if ls_iterations is not None:
        brax_env.unwrapped.sys = brax_env.sys.tree_replace({"opt.ls_iterations": ls_iterations})
    ctrl_range = np.asarray(brax_env.sys.actuator_ctrlrange)
    if not (np.all(ctrl_range[:, 0] == -1.0) and np.all(ctrl_range[:, 1] == 1.0)):
        raise ValueError(f"brax env {name!r} has control range {ctrl_range.tolist()}, not [-1, 1]")
    spec = EnvSpec(
        name=name,
        obs_shape=(brax_env.observation_size,),
        num_actions=None,
        action_shape=(brax_env.action_size,),
        action_low=-1.0,
        action_high=1.0,
        max_episode_steps=max_episode_steps,
    )

    def reset(key: jax.Array) -> tuple[BraxEnvState, jax.Array]:
        brax_state = brax_env.reset(key)
        return BraxEnvState(brax_state, jnp.zeros((), jnp.int32)), brax_state.obs

    def step(
        state: BraxEnvState, action: jax.Array, key: jax.Array
    ) -> tuple[BraxEnvState, TimeStep]:
        stepped = brax_env.step(state.brax_state, action)
        terminated = stepped.done > 0.5
        episode_step = state.episode_step + 1
        truncated = (episode_step >= max_episode_steps) & ~terminated
        done = terminated | truncated
        fresh = brax_env.reset(key)
        next_brax_state = jax.tree.map(lambda new, old: jnp.where(done, new, old), fresh, stepped)
        next_state = BraxEnvState(
            next_brax_state, jnp.where(done, 0, episode_step).astype(jnp.int32)
        )
        timestep = TimeStep(
            obs=next_brax_state.obs.astype(jnp.float32),
            reward=stepped.reward.astype(jnp.float32),
            terminated=terminated,
            truncated=truncated,
            final_obs=stepped.obs.astype(jnp.float32),
        )
        return next_state, timestep

    return Env(spec=spec, reset=reset, step=step)
