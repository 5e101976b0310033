"""`step_reset_where_done`: the reset runs only on steps where some run's episode ends, and every
episode still starts from a fresh random state."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fper_jax import envs
from fper_jax.envs.base import Env, EnvSpec, TimeStep, step_reset_where_done

NUM_RUNS, NUM_STEPS = 3, 40
LENGTHS = np.array([5, 8, 40])  # run r's episodes end every LENGTHS[r] steps


def _counting_env(calls: list) -> Env:
    """Obs = a random start value + steps taken; run r's episodes last LENGTHS[r] steps.

    Its reset reports to ``calls`` (from the host) each time it actually executes."""
    spec = EnvSpec("count", (1,), None, (1,), -1.0, 1.0, max_episode_steps=100)

    def reset(key):
        jax.debug.callback(lambda: calls.append(1))
        start = jax.random.uniform(key, (1,))
        return (start, jnp.zeros((), jnp.int32)), start

    def step_no_reset(state, action):
        start, t = state
        length, t = action[0].astype(jnp.int32), t + 1
        obs = start + t.astype(jnp.float32)
        ts = TimeStep(obs, jnp.ones(()), t >= length, jnp.zeros((), bool), obs)
        return (start, t), ts

    return Env(spec, reset, step=None, step_no_reset=step_no_reset)


def _rollout(env, axis_name):
    """[runs, steps] TimeSteps of NUM_RUNS runs vmapped over an axis named "runs"."""

    def one_run(key, length):
        k_reset, k_steps = jax.random.split(key)
        state, _ = env.reset(k_reset)

        def body(state, key):
            return step_reset_where_done(env, state, length, key, axis_name)

        return jax.lax.scan(body, state, jax.random.split(k_steps, NUM_STEPS))[1]

    keys = jax.random.split(jax.random.key(0), NUM_RUNS)
    lengths = jnp.asarray(LENGTHS, jnp.float32)[:, None]
    return jax.jit(jax.vmap(one_run, axis_name="runs"))(keys, lengths)


@pytest.mark.parametrize("axis_name", ["runs", None])
def test_reset_executes_only_on_steps_where_an_episode_ends(axis_name):
    calls = []
    env = _counting_env(calls)
    ts = jax.tree.map(np.asarray, _rollout(env, axis_name))
    jax.effects_barrier()
    done = ts.terminated  # [runs, steps]
    steps_with_an_end = int(done.any(axis=0).sum())
    assert steps_with_an_end == len(set().union(*[range(n - 1, NUM_STEPS, n) for n in LENGTHS]))
    # a callback without batched arguments runs once per execution of the vmapped reset: the
    # initial one, then one per step that resets (with the cond) or every step (select)
    per_step = steps_with_an_end if axis_name else NUM_STEPS
    assert len(calls) == 1 + per_step


def test_same_trajectories_with_and_without_the_cond_and_fresh_starts():
    with_cond = jax.tree.map(np.asarray, _rollout(_counting_env([]), "runs"))
    selected = jax.tree.map(np.asarray, _rollout(_counting_env([]), None))
    for a, b in zip(with_cond, selected, strict=True):
        np.testing.assert_array_equal(a, b)
    ts = with_cond
    for run, length in enumerate(LENGTHS):
        ended = np.flatnonzero(ts.terminated[run])
        np.testing.assert_array_equal(ended, np.arange(length - 1, NUM_STEPS, length))
        # the obs after an end is a new episode's first obs: a fresh uniform start in [0, 1)
        starts = ts.obs[run, ended, 0]
        assert ((starts >= 0) & (starts < 1)).all()
        assert len(np.unique(starts)) == len(starts)  # each episode its own random start
        # an episode's last obs is its own start + length: the start the reset gave it
        np.testing.assert_allclose(ts.final_obs[run, ended[1:], 0] - length, starts[:-1], atol=1e-5)


def test_brax_envs_provide_step_without_reset():
    for name in envs.brax.BRAX_NAMES:
        assert envs.brax.make_brax_env(name).step_no_reset is not None
    assert envs.make("cartpole").step_no_reset is None


def test_a_single_unbatched_run_resets_only_when_its_episode_ends():
    calls = []
    env = _counting_env(calls)

    def one_run(key):
        state, _ = env.reset(key)
        body = lambda state, key: step_reset_where_done(env, state, jnp.full(1, 7.0), key)
        return jax.lax.scan(body, state, jax.random.split(key, NUM_STEPS))[1]

    ts = jax.jit(one_run)(jax.random.key(3))
    jax.effects_barrier()
    assert int(ts.terminated.sum()) == NUM_STEPS // 7
    assert len(calls) == 1 + NUM_STEPS // 7
