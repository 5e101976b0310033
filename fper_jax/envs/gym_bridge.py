"""Any gymnasium environment behind the `Env` interface, stepped from compiled code.

How it works
------------
`make_gym_env(env_id)` builds a host-side *pool*: plain `gymnasium.make(env_id)` environments,
with gymnasium's usual `TimeLimit` and no vector-env autoreset, so the final observation is
exact (`host_envs`: stepped in this process, or in worker processes with ``host_workers``).
`reset` and `step` are pure JAX functions whose only real work is one `jax.pure_callback` into
that pool, with `vmap_method="broadcast_all"`:

* Under `jax.vmap` (any number of nested vmaps) the callback is called ONCE per step with the
  whole batch: every input carries the full batch shape, the pool steps each run's env and
  returns numpy batch arrays.
* The pool is sized by the batch that `reset` sees: `reset` with batch shape `[*B]` (re)uses
  envs `0 .. prod(B)-1` of the pool (creating missing ones), reseeds env `i` from run `i`'s key
  (`seed_from_key`), and gives each run its slot `i` in the env state. Later steps must use the
  env state of that latest reset: each reset starts a new *generation* and the host checks the
  generation and a per-slot step counter on every step, so a stale or replayed env state fails
  loudly instead of silently stepping the wrong env.
* Ordering: each step's callback takes the previous callback's outputs (`slot`, `generation`,
  `tick`) as inputs, so XLA can neither reorder nor merge the calls of one env, and a call is
  kept whenever its outputs are used (the loop carries the env state and obs); inside
  `lax.scan` every iteration calls the host once. No `ordered` effect is needed.
* One pool per `make_gym_env` call: make one `Env` for training and another for evaluation, and
  keep at most one live batch of env states per `Env`.
* After an episode ends the host env is reset without a seed, continuing its own generator, as
  a plain gymnasium env would be; the `key` given to `step` is not used.
* Cost per step: one callback (~50-300 us of fixed JAX overhead on a loaded 2-core CPU, paid
  once for the whole batch; see experiments/benchmarks/envs.py) plus a Python loop of
  `env.step` over the runs, or, with ``host_workers=N``, N such loops in worker processes
  running at the same time (`host_envs`). Inside a `lax.cond` whose predicate is batched by
  vmap, both branches run, so keep evaluation under an unbatched predicate (e.g. a step count).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from fper_jax.envs import host_envs
from fper_jax.envs.base import Env, EnvSpec, TimeStep


class GymBridgeState(NamedTuple):
    slot: jax.Array  # [] int32: index of this run's env in the host pool
    generation: jax.Array  # [] int32: which reset of the pool this state belongs to
    tick: jax.Array  # [] int32: steps taken since that reset (checked by the host)


def seed_from_key(key: jax.Array) -> jax.Array:
    """The gymnasium seed for a run's env at reset. Args: key. Returns [] uint32."""
    return jax.random.bits(key, (), jnp.uint32)


def spec_from_gym_env(name: str, gym_env, max_episode_steps: int | None) -> EnvSpec:
    """The `EnvSpec` of a gymnasium env (Box observations; Discrete or one symmetric Box of
    actions); ValueError for other spaces or no time limit."""
    from gymnasium import spaces

    obs_space = gym_env.observation_space
    if not isinstance(obs_space, spaces.Box):
        raise ValueError(f"{name}: observation space {obs_space} is not a Box")
    limit = max_episode_steps or (gym_env.spec.max_episode_steps if gym_env.spec else None)
    if limit is None:
        raise ValueError(f"{name}: gymnasium sets no time limit; pass max_episode_steps")
    action_space = gym_env.action_space
    if isinstance(action_space, spaces.Discrete):
        if int(action_space.start) != 0:
            raise ValueError(f"{name}: discrete actions start at {action_space.start}, not 0")
        return EnvSpec(name, tuple(obs_space.shape), int(action_space.n), (), None, None, limit)
    if isinstance(action_space, spaces.Box):
        low, high = np.unique(action_space.low), np.unique(action_space.high)
        if low.size != 1 or high.size != 1 or low[0] != -high[0]:
            raise ValueError(
                f"{name}: action box [{action_space.low}, {action_space.high}] is not one "
                "symmetric scalar range"
            )
        return EnvSpec(
            name,
            tuple(obs_space.shape),
            None,
            tuple(action_space.shape),
            float(low[0]),
            float(high[0]),
            limit,
        )
    raise ValueError(f"{name}: action space {action_space} is neither Discrete nor Box")


class _HostPool:
    """The host side of one bridged env: its envs (`host_envs`) and the staleness bookkeeping.

    Mutable by nature (it wraps stateful simulators); only the bridge's callbacks touch it.
    """

    def __init__(self, spec: EnvSpec, envs: host_envs.LocalEnvs | host_envs.ProcessEnvs):
        self.spec = spec
        self.envs = envs
        self.generation = 0
        self.ticks = np.zeros(0, np.int32)  # [num_live_slots]

    def reset(self, seeds: np.ndarray):
        seeds = np.asarray(seeds)  # the callback receives jax Arrays
        batch_shape = seeds.shape
        obs = self.envs.reset(seeds.reshape(-1))
        self.generation += 1
        self.ticks = np.zeros(obs.shape[0], np.int32)
        slots = np.arange(obs.shape[0], dtype=np.int32).reshape(batch_shape)
        generation = np.full(batch_shape, self.generation, np.int32)
        return obs.reshape(*batch_shape, *self.spec.obs_shape), slots, generation

    def step(self, state_ints, continuous_actions=None):
        """Steps every run of the batch once.

        Args:
          state_ints: [*B, 3] int32 (slot, generation, tick), or [*B, 4] with the discrete
            action appended.
          continuous_actions: [*B, action_dim] float32 for continuous envs, else None.
        Returns:
          obs_pair [*B, 2, *obs_shape] float32 (obs, final_obs), reward [*B] float32,
          flags [*B, 3] int32 (terminated, truncated, tick after this step).
        """
        state_ints = np.asarray(state_ints)  # the callback receives jax Arrays
        batch_shape = state_ints.shape[:-1]
        state_ints = state_ints.reshape(-1, state_ints.shape[-1])
        slots, generation, ticks = state_ints[:, 0], state_ints[:, 1], state_ints[:, 2]
        if continuous_actions is None:
            actions = state_ints[:, 3]
        else:
            actions = np.asarray(continuous_actions).reshape(slots.size, *self.spec.action_shape)
        if np.any(generation != self.generation) or np.any(ticks != self.ticks[slots]):
            raise RuntimeError(
                f"{self.spec.name}: stepped with a stale env state (pool generation "
                f"{self.generation}, state generation {np.unique(generation).tolist()}); keep one "
                "live batch of env states per Env and make a separate Env for evaluation"
            )
        obs_pair, reward, ended = self.envs.step(slots, actions)
        self.ticks[slots] += 1
        flags = np.concatenate([ended, (ticks + 1)[:, None].astype(np.int32)], axis=1)
        return (
            obs_pair.reshape(*batch_shape, *obs_pair.shape[1:]),
            reward.reshape(batch_shape),
            flags.reshape(*batch_shape, 3),
        )


def make_gym_env(
    env_id: str,
    name: str | None = None,
    max_episode_steps: int | None = None,
    host_workers: int = 0,
    **make_kwargs: Any,
) -> Env:
    """A gymnasium environment stepped from compiled code through a host-side pool.

    Args:
      env_id: gymnasium id, e.g. "CartPole-v1", "LunarLander-v3", "HalfCheetah-v5".
      name: name for the spec; defaults to "gym:<env_id>".
      max_episode_steps: overrides gymnasium's registered time limit.
      host_workers: 0 steps the host envs in this process; N >= 1 spreads them over N worker
        processes that step at the same time (`host_envs.ProcessEnvs`; same trajectories).
      **make_kwargs: passed to `gymnasium.make`.
    Returns:
      Env whose `reset`/`step` call the host once per call for a whole vmapped batch; obs are
      float32 [*observation_space.shape]; actions int32 [] (Discrete) or float32 [action_dim].
    Raises:
      ValueError: the id does not exist, needs a missing extra, or has unsupported spaces.
    """
    name = name or f"gym:{env_id}"
    if max_episode_steps is not None:
        make_kwargs = {**make_kwargs, "max_episode_steps": max_episode_steps}
    if isinstance(host_workers, bool) or not isinstance(host_workers, int) or host_workers < 0:
        raise ValueError(f"host_workers must be an int >= 0, got {host_workers!r}")
    first_env = host_envs.make_host_env(env_id, make_kwargs)
    spec = spec_from_gym_env(name, first_env, max_episode_steps)
    if host_workers:
        first_env.close()
        pool_envs = host_envs.ProcessEnvs(env_id, make_kwargs, spec.obs_shape, host_workers)
    else:
        pool_envs = host_envs.LocalEnvs(env_id, make_kwargs, spec.obs_shape, first_env)
    pool = _HostPool(spec, pool_envs)
    obs_struct = jax.ShapeDtypeStruct(spec.obs_shape, jnp.float32)
    int_struct = jax.ShapeDtypeStruct((), jnp.int32)

    def reset(key: jax.Array) -> tuple[GymBridgeState, jax.Array]:
        obs, slot, generation = jax.pure_callback(
            pool.reset,
            (obs_struct, int_struct, int_struct),
            seed_from_key(key),
            vmap_method="broadcast_all",
        )
        return GymBridgeState(slot, generation, jnp.zeros((), jnp.int32)), obs

    def step(
        state: GymBridgeState, action: jax.Array, key: jax.Array
    ) -> tuple[GymBridgeState, TimeStep]:
        del key  # host envs draw their next start states from their own seeded generators
        # Inputs are packed into as few arrays as possible: pure_callback copies each input to
        # a fresh CPU jax Array, about 20 us apiece on a 2-core CPU.
        state_ints = jnp.stack([state.slot, state.generation, state.tick])
        if spec.is_discrete:
            callback_args = (jnp.append(state_ints, jnp.asarray(action, jnp.int32)),)
        else:
            callback_args = (state_ints, jnp.asarray(action, jnp.float32))
        obs_pair, reward, flags = jax.pure_callback(
            pool.step,
            (
                jax.ShapeDtypeStruct((2, *spec.obs_shape), jnp.float32),
                jax.ShapeDtypeStruct((), jnp.float32),
                jax.ShapeDtypeStruct((3,), jnp.int32),
            ),
            *callback_args,
            vmap_method="broadcast_all",
        )
        next_state = GymBridgeState(state.slot, state.generation, flags[2])
        timestep = TimeStep(
            obs=obs_pair[0],
            reward=reward,
            terminated=flags[0].astype(jnp.bool_),
            truncated=flags[1].astype(jnp.bool_),
            final_obs=obs_pair[1],
        )
        return next_state, timestep

    return Env(spec=spec, reset=reset, step=step, host_stepped=True)
