"""DDPG and TD3 on a HalfCheetah-shaped fixed batch (obs 17, action 6) with tiny networks."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fper_jax.agents import ddpg, td3
from fper_jax.agents.base import Agent, AgentHParams
from tests.agents.transitions import random_transitions

OBS_DIM, ACTION_DIM, BATCH = 17, 6, 32
LOW = np.array([-1.0, -1.0, -0.5, 0.0, -2.0, -1.0], np.float32)
HIGH = np.array([1.0, 1.0, 0.5, 1.0, 2.0, 3.0], np.float32)
MODULES = {"ddpg": ddpg, "td3": td3}


def jit_agent(agent: Agent) -> Agent:
    """The same agent with its three functions jitted (one compile per shape, not per op)."""
    act = jax.jit(agent.act, static_argnames="explore")
    return Agent(init=jax.jit(agent.init), act=act, learn=jax.jit(agent.learn))


def tree_equal(a, b) -> bool:
    return all(jax.tree.leaves(jax.tree.map(lambda x, y: bool(jnp.array_equal(x, y)), a, b)))


@jax.jit
def random_batch(key):
    return random_transitions(
        key, BATCH, (OBS_DIM,), action_low=LOW, action_high=HIGH, terminated_p=0.1
    )


def make(name, **kwargs):
    """A jitted agent with tiny 32 x 32 networks."""
    return jit_agent(
        MODULES[name].make_agent((OBS_DIM,), ACTION_DIM, LOW, HIGH, hidden=(32, 32), **kwargs)
    )


@pytest.mark.parametrize("name", ["ddpg", "td3"])
def test_critic_loss_falls_on_fixed_batch(name):
    agent = make(name)
    hp = AgentHParams.create(lr=1e-3)
    state = agent.init(jax.random.key(0), jnp.zeros(OBS_DIM), hp)
    batch, weights = random_batch(jax.random.key(1)), jnp.ones(BATCH)

    def learn_steps(state):
        def body(state, _):
            state, td_error, metrics = agent.learn(state, batch, weights, hp)
            return state, (metrics, td_error)

        return jax.lax.scan(body, state, None, length=200)

    state, (metrics, td_error) = jax.jit(learn_steps)(state)
    critic_loss = np.asarray(metrics["loss/critic"])
    assert td_error.shape == (200, BATCH)
    for value in metrics.values():
        assert np.all(np.isfinite(value))
    assert critic_loss[-10:].mean() < 0.5 * critic_loss[:10].mean()
    assert int(state.update_count) == 200


@pytest.mark.parametrize("name", ["ddpg", "td3"])
def test_actions_within_bounds(name):
    agent = make(name, random_steps=100)
    hp = AgentHParams.create(noise=5.0)  # large noise, so the clip is exercised
    state = agent.init(jax.random.key(0), jnp.zeros(OBS_DIM), hp)
    obs = 3.0 * jax.random.normal(jax.random.key(1), (500, OBS_DIM))
    act = jax.jit(agent.act, static_argnums=5)
    greedy = act(state, obs, jax.random.key(2), 0, hp, False)
    uniform = act(state, obs, jax.random.key(2), 99, hp, True)
    noisy = act(state, obs, jax.random.key(2), 100, hp, True)
    for actions in (greedy, uniform, noisy):
        assert actions.shape == (500, ACTION_DIM) and actions.dtype == jnp.float32
        assert np.all(actions >= LOW) and np.all(actions <= HIGH)
    # Before random_steps the actions are uniform over the box (mean near the centre).
    assert np.all(np.abs(np.mean(uniform, 0) - (LOW + HIGH) / 2) < 0.1 * (HIGH - LOW))
    # Exploration off is deterministic; a single observation gives one action.
    np.testing.assert_array_equal(greedy, act(state, obs, jax.random.key(9), 0, hp, False))
    assert act(state, obs[0], jax.random.key(3), 200, hp, True).shape == (ACTION_DIM,)
    # Zero noise after random_steps is the actor's action.
    quiet = hp.replace(noise=jnp.float32(0.0))
    np.testing.assert_allclose(act(state, obs, jax.random.key(4), 100, quiet, True), greedy)


def test_ddpg_soft_target_update():
    agent = make("ddpg")
    hp = AgentHParams.create(lr=1e-3, tau=0.25)
    state = agent.init(jax.random.key(0), jnp.zeros(OBS_DIM), hp)
    new_state, _, _ = jax.jit(agent.learn)(
        state, random_batch(jax.random.key(1)), jnp.ones(BATCH), hp
    )
    expected = jax.tree.map(
        lambda p, t: 0.25 * p + 0.75 * t, new_state.critic_params, state.target_critic_params
    )
    assert jax.tree.all(
        jax.tree.map(
            lambda a, b: jnp.allclose(a, b, atol=1e-7), new_state.target_critic_params, expected
        )
    )
    assert not tree_equal(new_state.actor_params, state.actor_params)


def test_td3_actor_and_targets_change_only_every_policy_delay():
    agent = make("td3", policy_delay=3)
    hp = AgentHParams.create(lr=1e-3)
    state = agent.init(jax.random.key(0), jnp.zeros(OBS_DIM), hp)
    batch, weights = random_batch(jax.random.key(1)), jnp.ones(BATCH)
    learn = jax.jit(agent.learn)
    for update in range(1, 7):
        previous = state
        state, _, _ = learn(state, batch, weights, hp)
        policy_update = update % 3 == 0
        assert not tree_equal(state.critic_params, previous.critic_params)
        assert tree_equal(state.actor_params, previous.actor_params) != policy_update, update
        assert tree_equal(state.target_actor_params, previous.target_actor_params) != policy_update
        assert tree_equal(state.target_critic_params, previous.target_critic_params) != (
            policy_update
        )
        assert not jnp.array_equal(
            jax.random.key_data(state.key), jax.random.key_data(previous.key)
        )


@pytest.mark.parametrize("name", ["ddpg", "td3"])
def test_vmap_over_runs_with_different_lr(name):
    agent = make(name)
    learning_rates = jnp.array([0.0, 1e-4, 1e-2])
    hp = jax.vmap(lambda lr: AgentHParams.create(lr=lr))(learning_rates)
    keys = jax.random.split(jax.random.key(0), 3)
    states = jax.jit(jax.vmap(agent.init, in_axes=(0, None, 0)))(keys, jnp.zeros(OBS_DIM), hp)
    batches = jax.tree.map(
        lambda *x: jnp.stack(x), *[random_batch(jax.random.key(i)) for i in range(3)]
    )
    learn = jax.jit(jax.vmap(agent.learn))
    new_states, td_error, metrics = learn(states, batches, jnp.ones((3, BATCH)), hp)
    assert td_error.shape == (3, BATCH) and metrics["loss/actor"].shape == (3,)
    change = jax.tree.map(
        lambda a, b: jnp.max(jnp.abs(a - b), axis=tuple(range(1, a.ndim))),
        new_states.critic_params,
        states.critic_params,
    )
    largest_change = np.max(np.stack(jax.tree.leaves(change)), axis=0)
    assert largest_change[0] == 0.0 and 0.0 < largest_change[1] < largest_change[2]
    act = jax.jit(jax.vmap(agent.act, in_axes=(0, None, 0, None, 0, None)), static_argnums=5)
    actions = act(new_states, jnp.zeros(OBS_DIM), keys, jnp.int32(20_000), hp, True)
    assert actions.shape == (3, ACTION_DIM)


@pytest.mark.parametrize("name", ["ddpg", "td3"])
@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"action_dim": 0}, "action_dim"),
        ({"action_low": np.zeros(3)}, "action_low"),
        ({"action_high": -2.0}, "action_low must be < action_high"),
        ({"action_high": np.inf}, "finite"),
        ({"hidden": ()}, "hidden"),
        ({"random_steps": -1}, "random_steps"),
        ({"optimizer": "sgd"}, "optimizer"),
    ],
)
def test_make_agent_rejects_bad_static_args(name, kwargs, message):
    args = {
        "obs_shape": (OBS_DIM,),
        "action_dim": ACTION_DIM,
        "action_low": -1.0,
        "action_high": 1.0,
        **kwargs,
    }
    with pytest.raises(ValueError, match=message):
        MODULES[name].make_agent(**args)


def test_td3_rejects_bad_policy_delay():
    with pytest.raises(ValueError, match="policy_delay"):
        td3.make_agent((OBS_DIM,), ACTION_DIM, -1.0, 1.0, policy_delay=0)
