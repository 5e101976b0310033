"""Dueling DQN: ε schedule, greedy action, learning, hard target copies, jit + vmap over runs."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fper_jax.agents import dueling_dqn
from fper_jax.agents.base import Agent, AgentHParams
from tests.agents.transitions import random_transitions

OBS_SHAPE = (4,)
NUM_ACTIONS = 3
BATCH = 16


def jit_agent(agent: Agent) -> Agent:
    """The same agent with its three functions jitted (one compile per shape, not per op)."""
    act = jax.jit(agent.act, static_argnames="explore")
    return Agent(init=jax.jit(agent.init), act=act, learn=jax.jit(agent.learn))


def tree_equal(a, b) -> bool:
    return all(jax.tree.leaves(jax.tree.map(lambda x, y: bool(jnp.array_equal(x, y)), a, b)))


@jax.jit
def random_batch(key):
    return random_transitions(key, BATCH, OBS_SHAPE, num_actions=NUM_ACTIONS, terminated_p=0.2)


@pytest.fixture(scope="module")
def small_agent():
    return jit_agent(
        dueling_dqn.make_agent(OBS_SHAPE, NUM_ACTIONS, torso=(32, 16), target_period=3)
    )


def test_epsilon_schedule_paper_values():
    hp = AgentHParams.create(eps_start=1.0, eps_end=0.1)
    eps = [
        float(dueling_dqn.linear_epsilon(jnp.int32(s), hp.eps_start, hp.eps_end, 20_000))
        for s in (0, 10_000, 20_000, 30_000)
    ]
    np.testing.assert_allclose(eps, [1.0, 0.55, 0.1, 0.1], rtol=1e-6)


def test_greedy_act_is_argmax(small_agent):
    hp = AgentHParams.create()
    state = small_agent.init(jax.random.key(0), jnp.zeros(OBS_SHAPE), hp)
    obs = jax.random.normal(jax.random.key(1), (64, *OBS_SHAPE))
    q = dueling_dqn.DuelingQNetwork((32, 16), NUM_ACTIONS, 1).apply(state.params, obs)
    expected = np.argmax(np.asarray(q), axis=-1)
    greedy = small_agent.act(state, obs, jax.random.key(2), 0, hp, explore=False)
    assert greedy.dtype == jnp.int32 and greedy.shape == (64,)
    np.testing.assert_array_equal(greedy, expected)
    # ε = 0 after the decay: exploring acts greedily; ε = 1 at step 0: uniform random actions.
    no_eps = AgentHParams.create(eps_start=1.0, eps_end=0.0)
    explored = small_agent.act(state, obs, jax.random.key(3), 50_000, no_eps, explore=True)
    np.testing.assert_array_equal(explored, expected)
    many_obs = jnp.zeros((3000, *OBS_SHAPE))
    random_actions = small_agent.act(state, many_obs, jax.random.key(4), 0, no_eps, explore=True)
    counts = np.bincount(np.asarray(random_actions), minlength=NUM_ACTIONS)
    assert np.all(np.abs(counts / 3000 - 1 / NUM_ACTIONS) < 0.05), counts
    # A single observation gives a scalar action.
    single = small_agent.act(state, obs[0], jax.random.key(5), 0, hp, explore=True)
    assert single.shape == () and single.dtype == jnp.int32


def test_learn_reduces_loss_on_fixed_batch():
    agent = jit_agent(
        dueling_dqn.make_agent(OBS_SHAPE, NUM_ACTIONS, torso=(32, 16), target_period=10**6)
    )
    hp = AgentHParams.create(lr=1e-3)
    state = agent.init(jax.random.key(0), jnp.zeros(OBS_SHAPE), hp)
    batch, weights = random_batch(jax.random.key(1)), jnp.ones(BATCH)
    learn = jax.jit(agent.learn)
    losses = []
    for _ in range(100):
        state, td_error, metrics = learn(state, batch, weights, hp)
        losses.append(float(metrics["loss/critic"]))
    assert td_error.shape == (BATCH,)
    assert np.all(np.isfinite(losses))
    assert losses[-1] < 0.2 * losses[0], (losses[0], losses[-1])


def test_td_error_matches_equation_8_and_double_flag(small_agent):
    hp = AgentHParams.create(gamma=0.9)
    state = small_agent.init(jax.random.key(0), jnp.zeros(OBS_SHAPE), hp)
    # A target net unlike the online net, so plain and Double targets differ.
    target = small_agent.init(jax.random.key(7), jnp.zeros(OBS_SHAPE), hp).params
    state = state.replace(target_params=target)
    batch = random_batch(jax.random.key(1))
    net = dueling_dqn.DuelingQNetwork((32, 16), NUM_ACTIONS, 1)
    q_tm1 = np.asarray(net.apply(state.params, batch.obs))
    q_t_online = np.asarray(net.apply(state.params, batch.next_obs))
    q_t_target = np.asarray(net.apply(target, batch.next_obs))
    rows = np.arange(BATCH)
    not_done = 1.0 - np.asarray(batch.terminated, np.float32)
    taken = q_tm1[rows, np.asarray(batch.action)]
    plain = batch.reward + 0.9 * not_done * q_t_target.max(-1) - taken
    double = batch.reward + 0.9 * not_done * q_t_target[rows, q_t_online.argmax(-1)] - taken
    _, td_plain, _ = small_agent.learn(state, batch, jnp.ones(BATCH), hp)
    _, td_double, _ = small_agent.learn(state, batch, jnp.ones(BATCH), hp.replace(double=True))
    np.testing.assert_allclose(td_plain, plain, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(td_double, double, rtol=1e-5, atol=1e-6)
    assert not np.allclose(plain, double)


def test_target_copies_exactly_at_target_period(small_agent):
    hp = AgentHParams.create(lr=1e-3)
    state = small_agent.init(jax.random.key(0), jnp.zeros(OBS_SHAPE), hp)
    initial = state.params
    batch, weights = random_batch(jax.random.key(1)), jnp.ones(BATCH)
    learn = jax.jit(small_agent.learn)
    for _ in range(2):
        state, _, _ = learn(state, batch, weights, hp)
        assert tree_equal(state.target_params, initial)
        assert not tree_equal(state.params, initial)
    state, _, _ = learn(state, batch, weights, hp)  # update 3 = target_period
    assert tree_equal(state.target_params, state.params)
    copied = state.params
    state, _, _ = learn(state, batch, weights, hp)
    assert tree_equal(state.target_params, copied)
    assert not tree_equal(state.target_params, state.params)
    assert int(state.update_count) == 4


def test_jit_vmap_over_runs_with_different_hparams_and_no_recompile(small_agent):
    learning_rates = jnp.array([0.0, 1e-4, 1e-2])
    hp = jax.vmap(lambda lr, double: AgentHParams.create(lr=lr, double=double))(
        learning_rates, jnp.array([False, True, False])
    )
    keys = jax.random.split(jax.random.key(0), 3)
    init = jax.jit(jax.vmap(small_agent.init, in_axes=(0, None, 0)))
    states = init(keys, jnp.zeros(OBS_SHAPE), hp)
    np.testing.assert_allclose(states.opt_state.hyperparams["learning_rate"], learning_rates)

    traces = []

    def counted_learn(state, batch, weights, hp):
        traces.append(1)
        return small_agent.learn(state, batch, weights, hp)

    learn = jax.jit(jax.vmap(counted_learn))
    batches = jax.tree.map(
        lambda *x: jnp.stack(x), *[random_batch(jax.random.key(i)) for i in range(3)]
    )
    weights = jnp.ones((3, BATCH))
    new_states, td_error, metrics = learn(states, batches, weights, hp)
    new_states, td_error, metrics = learn(new_states, batches, weights, hp)
    assert len(traces) == 1
    assert td_error.shape == (3, BATCH) and metrics["loss/critic"].shape == (3,)
    change = jax.tree.map(
        lambda a, b: jnp.max(jnp.abs(a - b), axis=tuple(range(1, a.ndim))),
        new_states.params,
        states.params,
    )
    largest_change = np.max(np.stack(jax.tree.leaves(change)), axis=0)
    assert largest_change[0] == 0.0 and 0.0 < largest_change[1] < largest_change[2]

    act = jax.jit(jax.vmap(small_agent.act, in_axes=(0, None, 0, None, 0, None)), static_argnums=5)
    actions = act(states, jnp.zeros(OBS_SHAPE), keys, jnp.int32(5), hp, True)
    assert actions.shape == (3,) and actions.dtype == jnp.int32


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"obs_shape": ()}, "obs_shape"),
        ({"num_actions": 1}, "num_actions"),
        ({"torso": (512, 0)}, "torso"),
        ({"target_period": 0}, "target_period"),
        ({"eps_decay_steps": 0}, "eps_decay_steps"),
        ({"optimizer": "sgd"}, "optimizer"),
        ({"huber_delta": -1.0}, "huber_delta"),
    ],
)
def test_make_agent_rejects_bad_static_args(kwargs, message):
    args = {"obs_shape": OBS_SHAPE, "num_actions": 2, **kwargs}
    with pytest.raises(ValueError, match=message):
        dueling_dqn.make_agent(**args)
