"""DDPG and TD3 through the compiled loop on brax/MJX halfcheetah: a short CPU run."""

import dataclasses

import jax
import numpy as np
import pytest

from fper_jax import loop, presets
from fper_jax.envs.brax import make_brax_env


@pytest.mark.usefixtures("fast_compile")
@pytest.mark.parametrize("agent", ["ddpg", "td3"])
def test_short_halfcheetah_run_is_finite_and_learns_on_its_batches(agent):
    config = dataclasses.replace(
        presets.HALFCHEETAH,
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
    keys, hps = loop.sweep_inputs(config, specs)
    short = dict(max_episode_steps=150)  # episodes end (truncated) inside the run
    env, eval_env = make_brax_env("halfcheetah", **short), make_brax_env("halfcheetah", **short)
    init, run = loop.make_sweep(config, env=env, eval_env=eval_env)
    states, metrics = jax.device_get(run(init(keys, hps), hps, config.total_steps))
    assert metrics.finite.all()
    assert np.isfinite(metrics.loss).all() and np.isfinite(metrics.eval_return).all()
    assert np.all(states.agent.update_count == config.total_steps - config.learning_starts + 1)
    # halfcheetah never terminates: every stored transition bootstraps
    assert not states.replay.items.terminated.any()
    assert np.all(np.abs(states.replay.items.action) <= 1.0)
    # every replayed slot holds Eq. (12)'s priority: mu^C |delta| + eps (mu = 1 for PER)
    for run_index, mu in enumerate([1.0, 0.98]):
        buffer = jax.tree.map(lambda x, i=run_index: x[i], states.replay)
        replayed = buffer.count > 0
        assert replayed.sum() > 500
        expected = mu ** buffer.count[replayed] * buffer.td_abs[replayed] + config.priority_eps
        np.testing.assert_allclose(buffer.priority[replayed], expected, rtol=1e-5)
