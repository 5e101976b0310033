"""DDPG on brax/MJX halfcheetah and TD3 on gymnasium's Pendulum-v1 (through the bridge) through
the compiled loop: short CPU runs. MJX compiles slowly on CPU, so only one agent goes through it."""

import dataclasses

import jax
import numpy as np
import pytest

from fper_jax import loop, presets
from fper_jax.envs.brax import make_brax_env
from fper_jax.envs.gym_bridge import make_gym_env

ENVS = {"halfcheetah": make_brax_env, "Pendulum-v1": make_gym_env}


@pytest.mark.slow  # MJX compiles for minutes on 2 cores
@pytest.mark.usefixtures("fast_compile")
@pytest.mark.parametrize(("agent", "env_name"), [("ddpg", "halfcheetah"), ("td3", "Pendulum-v1")])
def test_short_continuous_run_is_finite_and_learns_on_its_batches(agent, env_name):
    config = dataclasses.replace(
        presets.HALFCHEETAH.config,
        agent=agent,
        hidden=(32, 32),
        total_steps=600,
        eval_every=300,
        eval_episodes=1,
        capacity=600,
        random_steps=100,
        learning_starts=100,
    )
    specs = loop.sweep_specs(["per", "fper"], [0.98], [0])
    keys, hps = loop.sweep_inputs(presets.HALFCHEETAH.traced, specs)
    short = dict(max_episode_steps=150)  # episodes end (truncated) inside the run
    env, eval_env = ENVS[env_name](env_name, **short), ENVS[env_name](env_name, **short)
    init, run = loop.make_sweep(config, env=env, eval_env=eval_env)
    states, metrics = jax.device_get(run(init(keys, hps), hps, config.total_steps))
    assert metrics.finite.all()
    assert np.isfinite(metrics.loss).all() and np.isfinite(metrics.eval_return).all()
    assert np.all(states.agent.update_count == config.total_steps - config.learning_starts + 1)
    # neither env terminates: every stored transition bootstraps
    assert not states.replay.items.terminated.any()
    assert np.all(np.abs(states.replay.items.action) <= env.spec.action_high)
    # every replayed slot holds Eq. (12)'s priority: mu^C |delta| + eps (mu = 1 for PER)
    for run_index, mu in enumerate([1.0, 0.98]):
        buffer = jax.tree.map(lambda x, i=run_index: x[i], states.replay)
        replayed = buffer.count > 0
        assert replayed.sum() > 500
        eps = presets.HALFCHEETAH.traced.priority_eps
        expected = mu ** buffer.count[replayed] * buffer.td_abs[replayed] + eps
        np.testing.assert_allclose(buffer.priority[replayed], expected, rtol=1e-5)
