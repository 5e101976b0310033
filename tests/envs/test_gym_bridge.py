"""The gymnasium bridge inside jit + vmap + scan against gymnasium envs stepped directly."""

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fper_jax import envs
from fper_jax.envs import gym_bridge, host_envs

NUM_RUNS = 3


def _random_actions(spec, num_steps, num_runs, seed):
    rng = np.random.default_rng(seed)
    if spec.is_discrete:
        return rng.integers(0, spec.num_actions, (num_steps, num_runs)).astype(np.int32)
    shape = (num_steps, num_runs, *spec.action_shape)
    return rng.uniform(spec.action_low, spec.action_high, shape).astype(np.float32)


def _bridged_rollout(env, keys, actions):
    @jax.jit
    def rollout(keys, actions):
        state, first_obs = jax.vmap(env.reset)(keys)

        def body(state, action_and_key):
            action, key = action_and_key
            step_keys = jax.random.split(key, keys.shape[0])
            return jax.vmap(env.step)(state, action, step_keys)

        scan_keys = jax.random.split(jax.random.key(99), actions.shape[0])
        _, timesteps = jax.lax.scan(body, state, (actions, scan_keys))
        return first_obs, timesteps

    return jax.tree.map(np.asarray, rollout(keys, actions))


def _direct_rollout(env_id, seeds, actions, **make_kwargs):
    gym_envs = [gym.make(env_id, **make_kwargs) for _ in seeds]
    first_obs = np.stack([e.reset(seed=int(s))[0] for e, s in zip(gym_envs, seeds, strict=True)])
    columns = {name: [] for name in ("obs", "reward", "terminated", "truncated", "final_obs")}
    for step_actions in actions:
        row = {name: [] for name in columns}
        for gym_env, action in zip(gym_envs, step_actions, strict=True):
            obs, reward, terminated, truncated, _ = gym_env.step(action)
            row["final_obs"].append(obs)
            row["reward"].append(reward)
            row["terminated"].append(terminated)
            row["truncated"].append(truncated and not terminated)
            row["obs"].append(gym_env.reset()[0] if terminated or truncated else obs)
        for name in columns:
            columns[name].append(row[name])
    direct = {name: np.asarray(value) for name, value in columns.items()}
    direct["obs"] = direct["obs"].astype(np.float32)
    direct["final_obs"] = direct["final_obs"].astype(np.float32)
    direct["reward"] = direct["reward"].astype(np.float32)
    return first_obs.astype(np.float32), direct


@pytest.mark.parametrize(
    ("name", "env_id", "num_steps", "max_episode_steps", "host_workers"),
    [
        ("gym:CartPole-v1", "CartPole-v1", 400, None, 0),
        ("lunarlander", "LunarLander-v3", 400, None, 0),
        ("truncated cartpole", "CartPole-v1", 200, 15, 0),
        # 3 runs over 2 worker processes: slots 0 and 2 in one, slot 1 in the other
        ("lunarlander in workers", "LunarLander-v3", 400, None, 2),
        ("truncated cartpole in workers", "CartPole-v1", 200, 15, 2),
    ],
)
def test_vmapped_scan_matches_gymnasium_stepped_directly(
    name, env_id, num_steps, max_episode_steps, host_workers
):
    if max_episode_steps is None and not host_workers:
        env = envs.make(name)
        make_kwargs = {}
    else:
        env = gym_bridge.make_gym_env(
            env_id, max_episode_steps=max_episode_steps, host_workers=host_workers
        )
        make_kwargs = {} if max_episode_steps is None else {"max_episode_steps": max_episode_steps}
    keys = jax.random.split(jax.random.key(7), NUM_RUNS)
    seeds = np.asarray(jax.vmap(gym_bridge.seed_from_key)(keys))
    assert len(set(seeds.tolist())) == NUM_RUNS
    actions = _random_actions(env.spec, num_steps, NUM_RUNS, seed=3)

    first_obs, timesteps = _bridged_rollout(env, keys, actions)
    direct_first_obs, direct = _direct_rollout(env_id, seeds, actions, **make_kwargs)

    np.testing.assert_array_equal(first_obs, direct_first_obs)
    for field in ("obs", "reward", "terminated", "truncated", "final_obs"):
        np.testing.assert_array_equal(getattr(timesteps, field), direct[field], err_msg=field)
    assert timesteps.obs.dtype == np.float32 and timesteps.obs.shape[:2] == (num_steps, NUM_RUNS)
    assert timesteps.terminated.sum() + timesteps.truncated.sum() >= 2 * NUM_RUNS
    if max_episode_steps is not None:
        assert timesteps.truncated.sum() >= NUM_RUNS
    assert not np.array_equal(first_obs[0], first_obs[1])
    assert not np.array_equal(timesteps.obs[:, 0], timesteps.obs[:, 1])


def test_one_host_call_per_step_for_the_whole_batch(monkeypatch):
    calls = []
    original_step = gym_bridge._HostPool.step

    def counting_step(pool, state_ints, *args):
        calls.append(np.shape(state_ints)[:-1])
        return original_step(pool, state_ints, *args)

    monkeypatch.setattr(gym_bridge._HostPool, "step", counting_step)
    env = envs.make("gym:CartPole-v1")
    keys = jax.random.split(jax.random.key(0), 6).reshape(2, 3)  # nested vmap: batch [2, 3]

    @jax.jit
    def rollout(keys):
        state, _ = jax.vmap(jax.vmap(env.reset))(keys)

        def body(state, _):
            actions = jnp.zeros(keys.shape, jnp.int32)
            return jax.vmap(jax.vmap(env.step))(state, actions, keys)

        return jax.lax.scan(body, state, None, length=25)

    _, timesteps = rollout(keys)
    assert timesteps.obs.shape == (25, 2, 3, 4)
    assert calls == [(2, 3)] * 25


def test_stepping_a_stale_state_fails():
    env = envs.make("gym:CartPole-v1")
    keys = jax.random.split(jax.random.key(0), 2)
    stale_state, _ = jax.vmap(env.reset)(keys)
    jax.vmap(env.reset)(keys)
    with pytest.raises(Exception, match="stale env state"):
        jax.block_until_ready(jax.vmap(env.step)(stale_state, jnp.zeros(2, jnp.int32), keys))


def test_each_make_has_its_own_pool():
    train_env, eval_env = envs.make("gym:CartPole-v1"), envs.make("gym:CartPole-v1")
    keys = jax.random.split(jax.random.key(0), 2)
    train_state, _ = jax.vmap(train_env.reset)(keys)
    eval_state, _ = jax.vmap(eval_env.reset)(keys)
    actions = jnp.ones(2, jnp.int32)
    train_state, train_ts = jax.vmap(train_env.step)(train_state, actions, keys)
    eval_state, eval_ts = jax.vmap(eval_env.step)(eval_state, actions, keys)
    np.testing.assert_array_equal(np.asarray(train_ts.obs), np.asarray(eval_ts.obs))
    jax.vmap(train_env.step)(train_state, actions, keys)  # not stale after the eval reset


@pytest.mark.parametrize(("env_id", "action_dim"), [("HalfCheetah-v5", 6), ("Ant-v5", 8)])
def test_mujoco_envs_through_the_bridge(env_id, action_dim):
    env = envs.make(f"gym:{env_id}")
    assert env.spec.num_actions is None and env.spec.action_shape == (action_dim,)
    assert (env.spec.action_low, env.spec.action_high) == (-1.0, 1.0)
    assert env.spec.max_episode_steps == 1000
    keys = jax.random.split(jax.random.key(1), 2)
    actions = _random_actions(env.spec, 50, 2, seed=0)
    first_obs, timesteps = _bridged_rollout(env, keys, actions)
    seeds = np.asarray(jax.vmap(gym_bridge.seed_from_key)(keys))
    direct_first_obs, direct = _direct_rollout(env_id, seeds, actions)
    np.testing.assert_array_equal(first_obs, direct_first_obs)
    np.testing.assert_array_equal(timesteps.final_obs, direct["final_obs"])
    np.testing.assert_array_equal(timesteps.reward, direct["reward"])
    assert np.isfinite(timesteps.obs).all()


def test_a_worker_error_is_raised_with_its_traceback():
    env = gym_bridge.make_gym_env("CartPole-v1", host_workers=2)
    keys = jax.random.split(jax.random.key(0), 2)
    state, _ = jax.vmap(env.reset)(keys)
    bad_actions = jnp.array([0, 7], jnp.int32)  # CartPole has actions 0 and 1
    with pytest.raises(Exception, match="host env worker 1 failed") as error:
        jax.block_until_ready(jax.vmap(env.step)(state, bad_actions, keys))
    assert "Traceback" in str(error.value)


def test_host_workers_must_be_a_nonnegative_int_for_gym_envs_only():
    with pytest.raises(ValueError, match="host_workers"):
        gym_bridge.make_gym_env("CartPole-v1", host_workers=-1)
    with pytest.raises(ValueError, match="gym:<id> envs only"):
        envs.make("cartpole", host_workers=2)


def test_process_envs_reset_in_slot_order_and_close_their_workers():
    pool = host_envs.ProcessEnvs("CartPole-v1", {}, (4,), workers=2)
    seeds = np.array([3, 4, 5])
    expected = [gym.make("CartPole-v1").reset(seed=int(s))[0] for s in seeds]
    np.testing.assert_array_equal(pool.reset(seeds), np.stack(expected).astype(np.float32))
    assert all(p.is_alive() for p in pool.processes)
    pool.close()
    assert not any(p.is_alive() for p in pool.processes)
