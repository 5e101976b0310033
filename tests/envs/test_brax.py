"""Brax halfcheetah and ant on MJX: a short vmapped rollout with auto-reset and a time limit."""

import jax
import numpy as np
import pytest

from fper_jax import envs
from fper_jax.envs.brax import make_brax_env

pytestmark = pytest.mark.usefixtures("fast_compile")

NUM_RUNS = 2
LIMIT = 40
NUM_STEPS = 100


@pytest.mark.parametrize(
    ("name", "obs_dim", "action_dim"), [("halfcheetah", 17, 6), ("ant", 27, 8)]
)
def test_short_vmapped_rollout_truncates_at_the_limit(name, obs_dim, action_dim):
    env = make_brax_env(name, max_episode_steps=LIMIT)
    assert env.spec.obs_shape == (obs_dim,) and env.spec.action_shape == (action_dim,)
    assert (env.spec.action_low, env.spec.action_high, env.spec.num_actions) == (-1.0, 1.0, None)

    @jax.jit
    def rollout(key):
        reset_key, scan_key = jax.random.split(key)
        state, first_obs = jax.vmap(env.reset)(jax.random.split(reset_key, NUM_RUNS))

        def body(state, key):
            action_key, step_key = jax.random.split(key)
            actions = jax.random.uniform(action_key, (NUM_RUNS, action_dim), minval=-1, maxval=1)
            state, ts = jax.vmap(env.step)(state, actions, jax.random.split(step_key, NUM_RUNS))
            return state, (ts, state.episode_step)

        _, (timesteps, episode_steps) = jax.lax.scan(
            body, state, jax.random.split(scan_key, NUM_STEPS)
        )
        return first_obs, timesteps, episode_steps

    first_obs, ts, episode_steps = jax.tree.map(np.asarray, rollout(jax.random.key(0)))
    assert ts.obs.shape == (NUM_STEPS, NUM_RUNS, obs_dim) and ts.obs.dtype == np.float32
    assert np.isfinite(ts.obs).all() and np.isfinite(ts.final_obs).all()
    assert np.isfinite(ts.reward).all()
    assert not (ts.terminated & ts.truncated).any()
    assert not np.array_equal(first_obs[0], first_obs[1])
    done = ts.terminated | ts.truncated
    np.testing.assert_array_equal(ts.obs[~done], ts.final_obs[~done])
    assert (ts.obs[done] != ts.final_obs[done]).any(axis=-1).all()  # a fresh episode started
    np.testing.assert_array_equal(episode_steps[done], 0)
    for run in range(NUM_RUNS):
        # An episode is truncated exactly when its length reaches LIMIT without terminating.
        length = 0
        for t in range(NUM_STEPS):
            length += 1
            assert ts.truncated[t, run] == (length == LIMIT and not ts.terminated[t, run])
            if done[t, run]:
                length = 0
    if name == "halfcheetah":
        assert not ts.terminated.any()
        assert ts.truncated[LIMIT - 1].all() and ts.truncated[2 * LIMIT - 1].all()
        assert ts.truncated.sum() == NUM_RUNS * (NUM_STEPS // LIMIT)


def test_make_uses_the_1000_step_limit():
    assert envs.make("halfcheetah").spec.max_episode_steps == 1000
