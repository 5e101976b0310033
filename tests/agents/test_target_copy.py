"""DQN's hard target copy as a branch (`base.copy_when_due`): exact copies when due, nothing
otherwise, per run under a named ``vmap``, in the compiled loop at run widths 0 and 1, and a
real ``conditional`` (not a per-update select) in the compiled vmapped ``learn``."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fper_jax import execution, loop
from fper_jax.agents import dueling_dqn
from fper_jax.agents.base import AgentHParams, copy_when_due
from fper_jax.config import TracedConfig, TrainConfig
from fper_jax.envs.cartpole import make_cartpole
from tests.agents.transitions import random_transitions

OBS_SHAPE = (4,)
BATCH = 8
PERIOD = 3
AXIS = "runs_under_test"


def random_batch(key):
    return random_transitions(key, BATCH, OBS_SHAPE, num_actions=2)


def leaves_equal(a, b) -> np.ndarray:
    """[R] bool: run r's leaves of ``a`` and ``b`` are bit-equal (leading runs axis)."""
    per_leaf = [
        np.all(np.asarray(x).reshape(len(x), -1) == np.asarray(y).reshape(len(y), -1), axis=1)
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
    ]
    return np.all(np.stack(per_leaf), axis=0)


def stacked_states(agent, n_runs, update_counts):
    hp = AgentHParams.create(lr=1e-2)
    keys = jax.random.split(jax.random.key(0), n_runs)
    states = jax.vmap(lambda k: agent.init(k, jnp.zeros(OBS_SHAPE), hp))(keys)
    # Make the target differ from the online params, so that a copy is visible.
    states = states.replace(
        target_params=jax.tree.map(lambda x: x + 1.0, states.target_params),
        update_count=jnp.asarray(update_counts, jnp.int32),
    )
    hps = jax.tree.map(lambda x: jnp.stack([x] * n_runs), hp)
    batches = jax.vmap(random_batch)(jax.random.split(jax.random.key(1), n_runs))
    return states, hps, batches


@pytest.mark.parametrize("axis_name", [AXIS, None])
def test_runs_of_one_batch_copy_exactly_when_each_is_due(axis_name):
    agent = dueling_dqn.make_agent(
        OBS_SHAPE, 2, torso=(16, 8), target_period=PERIOD, axis_name=axis_name
    )
    # After this update the counts are 3, 4, 6, 7: runs 0 and 2 are due, 1 and 3 are not.
    states, hps, batches = stacked_states(agent, 4, [2, 3, 5, 6])
    weights = jnp.ones((4, BATCH))
    learn = jax.jit(jax.vmap(agent.learn, axis_name=axis_name))
    new, _, _ = learn(states, batches, weights, hps)
    np.testing.assert_array_equal(new.update_count, [3, 4, 6, 7])
    np.testing.assert_array_equal(leaves_equal(new.target_params, new.params), [1, 0, 1, 0])
    np.testing.assert_array_equal(
        leaves_equal(new.target_params, states.target_params), [0, 1, 0, 1]
    )
    # No run due: every target stays as it was.
    states, hps, batches = stacked_states(agent, 4, [0, 3, 4, 6])
    new, _, _ = learn(states, batches, weights, hps)
    assert leaves_equal(new.target_params, states.target_params).all()
    assert not leaves_equal(new.target_params, new.params).any()


def test_copy_when_due_unbatched_takes_the_branch_it_says():
    source, current = {"w": jnp.arange(3.0)}, {"w": jnp.full(3, 7.0)}
    copy = jax.jit(copy_when_due)
    np.testing.assert_array_equal(copy(jnp.bool_(True), source, current)["w"], [0, 1, 2])
    np.testing.assert_array_equal(copy(jnp.bool_(False), source, current)["w"], [7, 7, 7])


def hlo_of_vmapped_learn(axis_name, joint_forward=False):
    agent = dueling_dqn.make_agent(
        OBS_SHAPE,
        2,
        torso=(16, 8),
        target_period=PERIOD,
        axis_name=axis_name,
        joint_forward=joint_forward,
    )
    states, hps, batches = stacked_states(agent, 4, [0, 0, 0, 0])
    learn = jax.jit(jax.vmap(agent.learn, axis_name=axis_name))
    return learn.lower(states, batches, jnp.ones((4, BATCH)), hps).compile().as_text()


def test_named_vmap_compiles_the_copy_as_a_branch_not_a_select():
    # With the axis name the predicate is unbatched: XLA keeps a conditional, and the
    # per-update program has no select over the [4, 16, 8] torso kernel.
    assert " conditional(" in hlo_of_vmapped_learn(AXIS)
    # Without it the cond is batched and becomes a select (the old, every-update copy).
    assert " conditional(" not in hlo_of_vmapped_learn(None)


@pytest.mark.parametrize("run_width", [0, 1])
def test_sweep_target_equals_online_at_due_updates_and_holds_otherwise(run_width):
    config = TrainConfig(
        env="cartpole",
        hidden=(16, 8),
        batch_size=BATCH,
        capacity=32,
        learning_starts=3,
        target_period=PERIOD,
        total_steps=20,
        eval_every=1,
        eval_episodes=1,
        run_width=run_width,
    )
    env = make_cartpole()
    init, run = loop.make_sweep(config, env=env, eval_env=env)
    specs = [loop.RunSpec("per", 1.0, seed) for seed in (0, 1, 2)]
    keys, hps = loop.sweep_inputs(TracedConfig(), specs)
    states = init(keys, hps)
    previous = jax.device_get(states.agent)
    assert leaves_equal(previous.target_params, previous.params).all()
    copies = 0
    for _ in range(12):
        states, _ = run(states, hps, 1)
        agent = jax.device_get(states.agent)
        count = int(agent.update_count[0])
        np.testing.assert_array_equal(agent.update_count, count)  # lockstep
        if count > 0 and count % PERIOD == 0 and count != previous.update_count[0]:
            copies += 1
            assert leaves_equal(agent.target_params, agent.params).all()
        else:
            assert leaves_equal(agent.target_params, previous.target_params).all()
        if count > 0:  # the online net has moved since the last copy
            assert not leaves_equal(agent.params, previous.params).any()
        previous = agent
    assert copies == 3  # updates 3, 6 and 9 of the 10 done by step 12


@pytest.mark.parametrize("joint_forward", [False, True])
@pytest.mark.parametrize("doubles", [(True, False, True), (False, False, False)])
def test_double_dqn_branch_gives_equation_8_per_run_under_a_named_vmap(doubles, joint_forward):
    """The online forward pass on s_t runs only where some run of the batch is Double DQN
    (`base.computed_where_any`), or with s_{t-1}'s as one forward (``joint_forward``); each
    run's δ is still its own Eq. (8), plain or Double."""
    agent = dueling_dqn.make_agent(
        OBS_SHAPE,
        2,
        torso=(16, 8),
        target_period=PERIOD,
        axis_name=AXIS,
        joint_forward=joint_forward,
    )
    n_runs = len(doubles)
    states, hps, batches = stacked_states(agent, n_runs, [0] * n_runs)
    # Target nets unlike the online nets (scaled, not shifted, so argmaxes differ).
    states = states.replace(target_params=jax.tree.map(lambda x: -2.0 * x, states.params))
    hps = hps.replace(double=jnp.asarray(doubles), gamma=jnp.full(n_runs, 0.9))
    learn = jax.jit(jax.vmap(agent.learn, axis_name=AXIS))
    _, td, _ = learn(states, batches, jnp.ones((n_runs, BATCH)), hps)
    net = dueling_dqn.DuelingQNetwork((16, 8), 2, 1)
    rows = np.arange(BATCH)
    for r, double in enumerate(doubles):
        params = jax.tree.map(lambda x, r=r: x[r], states.params)
        target = jax.tree.map(lambda x, r=r: x[r], states.target_params)
        obs, next_obs = batches.obs[r], batches.next_obs[r]
        q_tm1 = np.asarray(net.apply(params, obs))
        q_t_target = np.asarray(net.apply(target, next_obs))
        pick = np.asarray(net.apply(params if double else target, next_obs)).argmax(-1)
        expected = (
            np.asarray(batches.reward[r])
            + 0.9 * q_t_target[rows, pick]
            - q_tm1[rows, np.asarray(batches.action[r])]
        )
        np.testing.assert_allclose(td[r], expected, rtol=1e-5, atol=1e-6)
    if any(doubles):  # the Double and plain targets differ on this batch
        plain = np.asarray(net.apply(target, next_obs)).max(-1)
        assert not np.allclose(q_t_target[rows, pick], plain)


def test_no_double_run_skips_the_online_forward_on_s_t():
    # Two conditionals under the named vmap: the target copy and the Double DQN forward.
    assert hlo_of_vmapped_learn(AXIS).count(" conditional(") == 2
    # With the joint forward, Q(s_t, ·) comes from the loss's forward: the copy's only.
    assert hlo_of_vmapped_learn(AXIS, joint_forward=True).count(" conditional(") == 1


@pytest.mark.parametrize("double", [False, True])
def test_joint_forward_learns_as_two_forwards_within_rounding(double):
    """The joint forward of s_{t-1} and s_t gives the same update as the two forwards (the
    s_t half carries no gradient): δ, loss and new parameters equal within float32 rounding,
    since the two programs round the same sums in another order."""
    results = []
    for joint in (False, True):
        agent = dueling_dqn.make_agent(
            OBS_SHAPE, 2, torso=(32, 16), target_period=PERIOD, joint_forward=joint
        )
        states, hps, batches = stacked_states(agent, 2, [0, 0])
        hps = hps.replace(double=jnp.full(2, double))
        results.append(jax.jit(jax.vmap(agent.learn))(states, batches, jnp.ones((2, BATCH)), hps))
    (state_a, td_a, info_a), (state_b, td_b, info_b) = results
    np.testing.assert_allclose(td_a, td_b, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(info_a["loss/critic"], info_b["loss/critic"], rtol=1e-5)
    for a, b in zip(jax.tree.leaves(state_a.params), jax.tree.leaves(state_b.params), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    # the update moved the parameters (so equal results are not two no-ops)
    before = jax.tree.leaves(states.params)
    after = jax.tree.leaves(state_b.params)
    assert any(not np.allclose(a, b) for a, b in zip(after, before, strict=True))


def test_joint_forward_defaults_off_on_the_cpu():
    """Unless asked, the CPU keeps the two forwards (bit-equal to earlier results): the
    resolved setting there is off at any width, and so is the agent's default."""
    assert jax.default_backend() == "cpu"
    for runs in (1, 2, execution.JOINT_FORWARD_MAX_RUNS):
        facts = execution.Facts("cpu", runs, True, True, "rmsprop", "jax", BATCH, (), True)
        assert execution.resolve(execution.Execution(update="xla"), facts).joint_forward is False
    hlo = hlo_of_vmapped_learn(AXIS)
    assert hlo.count(" conditional(") == 2


@pytest.mark.parametrize(
    "runs, axis_name, joint",
    [
        (execution.JOINT_FORWARD_MAX_RUNS, AXIS, True),
        (execution.JOINT_FORWARD_MAX_RUNS + 1, AXIS, False),
        (1, AXIS, True),
        (2, None, False),  # an unnamed vmap: its width is unknown, so two forwards
    ],
)
def test_joint_forward_by_the_vmap_width_follows_it(runs, axis_name, joint):
    """``joint_forward=None`` (what `execution.resolve` leaves off a CPU where the width is
    not known): the joint forward up to `execution.JOINT_FORWARD_MAX_RUNS` runs of the named
    vmap (one conditional fewer: no Double DQN branch), two forwards above."""
    # widths unlike 2B = 16, so that only the joint batch has the shape [runs, 16, 4]
    agent = dueling_dqn.make_agent(
        OBS_SHAPE, 2, torso=(24, 12), target_period=PERIOD, axis_name=axis_name, joint_forward=None
    )
    states, hps, batches = stacked_states(agent, runs, [0] * runs)
    learn = jax.jit(jax.vmap(agent.learn, axis_name=axis_name))
    jaxpr = str(jax.make_jaxpr(learn)(states, batches, jnp.ones((runs, BATCH)), hps))
    # the joint forward's batch: a [2B, 4] concatenation of s_{t-1} and s_t, per run
    assert (f"f32[{runs},{2 * BATCH},4]" in jaxpr) == joint
