"""Brax halfcheetah and ant on MJX: a short vmapped rollout with auto-reset and a time limit."""

import jax
import numpy as np
import pytest

from fper_jax import envs, presets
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


def _halfcheetah_bang_bang_qpos(ls_iterations, num_runs=2, num_steps=60):
    env = make_brax_env("halfcheetah", ls_iterations=ls_iterations)
    actions = jax.numpy.sign(
        jax.random.uniform(jax.random.key(1), (num_steps, num_runs, 6), minval=-1, maxval=1)
    )

    @jax.jit
    def rollout(key):
        state, _ = jax.vmap(env.reset)(jax.random.split(key, num_runs))
        step_keys = jax.random.split(jax.random.key(2), (num_steps, num_runs))

        def body(state, xs):
            action, keys = xs
            state, _ = jax.vmap(env.step)(state, action, keys)
            return state, state.brax_state.pipeline_state.qpos

        return jax.lax.scan(body, state, (actions, step_keys))[1]

    return np.asarray(rollout(jax.random.key(0)))


def test_the_presets_line_search_cap_leaves_halfcheetah_physics_unchanged_in_float64():
    """The cap (4) binds only if a line search needs more iterations; in float64 (no f32
    rounding differences between the two compiled programs) the trajectories are identical."""
    cap = presets.HALFCHEETAH.config.mjx_ls_iterations
    assert cap == 4
    enable_x64 = jax.enable_x64 if hasattr(jax, "enable_x64") else jax.experimental.enable_x64
    with enable_x64(True):
        stock = _halfcheetah_bang_bang_qpos(None)
        capped = _halfcheetah_bang_bang_qpos(cap)
    assert stock.dtype == np.float64
    assert np.isfinite(stock).all() and np.ptp(stock[:, :, 1]) > 0.1  # it fell and moved
    np.testing.assert_array_equal(capped, stock)


def test_line_search_cap_reaches_the_mjx_model(monkeypatch):
    import brax.envs

    made = []
    get_environment = brax.envs.get_environment
    monkeypatch.setattr(
        brax.envs,
        "get_environment",
        lambda *a, **k: made.append(get_environment(*a, **k)) or made[-1],
    )
    make_brax_env("halfcheetah")
    make_brax_env("halfcheetah", ls_iterations=8)
    make_brax_env("ant", ls_iterations=3)
    assert [int(env.sys.opt.ls_iterations) for env in made] == [50, 8, 3]


def test_bad_line_search_caps_are_refused():
    for bad in (0, -1, 2.0, True):
        with pytest.raises(ValueError, match="ls_iterations must be an int >= 1"):
            make_brax_env("halfcheetah", ls_iterations=bad)
    with pytest.raises(ValueError, match="mjx backend only"):
        make_brax_env("halfcheetah", backend="generalized", ls_iterations=8)
    with pytest.raises(ValueError, match="halfcheetah and ant only"):
        envs.make("cartpole", mjx_ls_iterations=8)
