"""The JAX CartPole against gymnasium's CartPole-v1 on the same states and actions."""

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fper_jax import envs
from fper_jax.envs import cartpole

BALANCING_GAINS = np.array([0.0, 0.0, 1.0, 0.5])  # push toward where the pole falls


def _run_against_gymnasium(num_steps, resync_every_step, seed):
    """Steps both envs with the same actions; gymnasium's state is set to ours at each episode
    start (and, if `resync_every_step`, before every step). With `resync_every_step` the first
    episode is balanced by a heuristic so that it reaches the 500-step truncation; all other
    actions are random."""
    step = jax.jit(cartpole.step)
    rng = np.random.default_rng(seed)
    gym_env = gym.make("CartPole-v1")
    gym_env.reset(seed=seed)
    state, obs = jax.jit(cartpole.reset)(jax.random.key(seed))
    gym_env.unwrapped.state = np.asarray(state.physics, np.float64)
    step_keys = jax.random.split(jax.random.key(seed + 1), num_steps)
    max_obs_error = 0.0
    num_truncations = num_terminations = 0
    for t in range(num_steps):
        if resync_every_step:
            gym_env.unwrapped.state = np.asarray(state.physics, np.float64)
        balancing = resync_every_step and num_truncations + num_terminations == 0
        action = int(BALANCING_GAINS @ np.asarray(obs) > 0) if balancing else int(rng.integers(2))
        state, ts = step(state, jnp.int32(action), step_keys[t])
        gym_obs, gym_reward, gym_terminated, gym_truncated, _ = gym_env.step(action)
        max_obs_error = max(max_obs_error, float(np.abs(gym_obs - np.asarray(ts.final_obs)).max()))
        assert float(ts.reward) == gym_reward
        assert bool(ts.terminated) == gym_terminated, t
        assert bool(ts.truncated) == (gym_truncated and not gym_terminated), t
        obs = ts.obs
        if gym_terminated or gym_truncated:
            num_terminations += int(gym_terminated)
            num_truncations += int(gym_truncated and not gym_terminated)
            assert int(state.episode_step) == 0
            assert not np.array_equal(np.asarray(ts.obs), np.asarray(ts.final_obs))
            gym_env.reset()
            gym_env.unwrapped.state = np.asarray(state.physics, np.float64)
        else:
            np.testing.assert_array_equal(np.asarray(ts.obs), np.asarray(ts.final_obs))
    return max_obs_error, num_terminations, num_truncations


def test_one_step_parity_over_many_episodes_including_truncation():
    max_obs_error, num_terminations, num_truncations = _run_against_gymnasium(
        num_steps=2500, resync_every_step=True, seed=0
    )
    assert max_obs_error <= 1e-6
    assert num_truncations >= 1
    assert num_terminations >= 50


def test_trajectories_stay_close_when_synced_only_at_episode_start():
    # float32 here vs float64 in gymnasium: the unstable pole mode amplifies rounding, so over
    # whole random episodes the gap grows to a few 1e-6 (over 500 open-loop balanced steps it
    # would grow to O(1), hence the per-step resync in the test above).
    max_obs_error, num_terminations, _ = _run_against_gymnasium(
        num_steps=1500, resync_every_step=False, seed=1
    )
    assert max_obs_error <= 2e-5
    assert num_terminations >= 40


def test_reset_is_uniform_in_the_start_box_and_differs_by_key():
    states, obs = jax.vmap(cartpole.reset)(jax.random.split(jax.random.key(0), 4096))
    assert obs.dtype == jnp.float32 and obs.shape == (4096, 4)
    assert float(jnp.abs(obs).max()) <= 0.05
    np.testing.assert_allclose(np.asarray(obs).mean(0), 0.0, atol=3e-3)
    np.testing.assert_allclose(np.asarray(obs).std(0), 0.1 / np.sqrt(12), rtol=0.05)
    assert np.all(np.asarray(states.episode_step) == 0)


def test_make_cartpole_spec():
    env = envs.make("cartpole")
    assert env.spec.obs_shape == (4,) and env.spec.num_actions == 2
    assert env.spec.action_shape == () and env.spec.max_episode_steps == 500


@pytest.mark.parametrize("num_runs", [1, 3])
def test_vmapped_scan_runs_and_second_call_does_not_recompile(num_runs):
    env = envs.make("cartpole")

    @jax.jit
    def rollout(key):
        reset_key, scan_key = jax.random.split(key)
        state, _ = jax.vmap(env.reset)(jax.random.split(reset_key, num_runs))

        def body(state, key):
            action_key, step_key = jax.random.split(key)
            actions = jax.random.randint(action_key, (num_runs,), 0, 2)
            state, ts = jax.vmap(env.step)(state, actions, jax.random.split(step_key, num_runs))
            return state, ts

        return jax.lax.scan(body, state, jax.random.split(scan_key, 300))

    _, ts = rollout(jax.random.key(0))
    assert ts.obs.shape == (300, num_runs, 4)
    assert int(ts.terminated.sum()) >= 5 * num_runs
    assert not bool((ts.terminated & ts.truncated).any())
    rollout(jax.random.key(1))
    assert rollout._cache_size() == 1
