"""A small compiled CartPole sweep for the agents' tests: the DQN states after 25 env steps
(21 learner updates) with each variant of `fper_jax.execution.Execution`."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from fper_jax import loop
from fper_jax.config import TracedConfig, TrainConfig
from fper_jax.envs.cartpole import make_cartpole
from fper_jax.execution import Execution

STEPS = 25
UPDATES = 21  # learning starts after 5 steps, one update per step from the 5th


def trained_agents(variants, specs, torso, batch_size, run_width=0, traced=None, whole=False):
    """[the runs' DQN states after `STEPS` steps of `loop.make_sweep`] for each dict of
    `Execution` fields in ``variants``, the sweep of ``specs`` (`loop.RunSpec`)
    at run width ``run_width`` with ``traced`` (default ``TracedConfig(lr=1e-3)``); with
    ``whole`` the runs' whole `loop.TrainState`s."""
    config = TrainConfig(
        env="cartpole",
        hidden=torso,
        batch_size=batch_size,
        capacity=64,
        learning_starts=5,
        total_steps=STEPS,
        eval_every=STEPS,
        eval_episodes=1,
        run_width=run_width,
    )
    env = make_cartpole()
    keys, hps = loop.sweep_inputs(TracedConfig(lr=1e-3) if traced is None else traced, specs)
    states = []
    for fields in variants:
        how = dataclasses.replace(config, execution=Execution(**fields))
        init, run = loop.make_sweep(how, env=env, eval_env=env)
        final, _ = run(init(keys, hps), hps, STEPS)
        states.append(jax.device_get(final if whole else final.agent))
    return states


def assert_states_equal(a, b):
    """Two pytrees (training states) bit for bit; PRNG keys compared by their data."""

    def key_data(x):
        return jax.random.key_data(x) if jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else x

    leaves = [jax.tree.leaves(jax.tree.map(key_data, tree)) for tree in (a, b)]
    for x, y in zip(*leaves, strict=True):
        np.testing.assert_array_equal(x, y)
