"""DQN with ``fused_update``: the whole update in Pallas kernels (`fused_dqn`, Pallas'
interpreter on a CPU) equals optax's update within float rounding, per run under a named vmap,
for Double DQN and DQN, squared and Huber losses, odd observation and action counts, as one
kernel (``Kernel()``) and split in three (the default); the loop trains alike; lowered for a GPU
the update is one Triton kernel or three and no XLA product; the switch's checks."""

import dataclasses
import functools
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fper_jax import execution, loop
from fper_jax.agents import dueling_dqn, fused_dqn, fused_layers
from fper_jax.agents.base import AgentHParams
from fper_jax.config import TracedConfig
from tests.agents.sweeps import UPDATES, assert_states_equal, trained_agents
from tests.agents.transitions import random_transitions

BATCH = 16
TORSO = (64, 32)  # two chunks of 32 by default; one with Kernel(chunk=64)
AXIS = "runs"
# On a GPU the tests run at float32 products (``highest``: cuBLAS's and Triton's IEEE dots),
# except the one at the default precision, where both may use TF32 (10 mantissa bits).
GPU = jax.default_backend() != "cpu"
RTOL = 1e-4 if GPU else 1e-5
RTOL_TF32 = 3e-3


@pytest.fixture(autouse=True)
def float32_products():
    with jax.default_matmul_precision("highest"):
        yield


@pytest.fixture(
    params=[
        fused_dqn.Kernel(),
        fused_dqn.DEFAULT_KERNEL,
        dataclasses.replace(fused_dqn.NARROW_KERNEL, chunk=16),  # four chunks of TORSO's 64
    ],
    ids=["one", "split", "narrow"],
)
def one_or_split(request):
    """The agent's ``fused_update`` as one kernel, split in three (the default: one forward
    program), and split with four forward programs (the narrow default's)."""
    return request.param


def assert_close(actual, desired, rtol=RTOL, atol=1e-7):
    """allclose, with an absolute tolerance of at least rtol x the array's largest value: a
    sum's rounding error scales with its terms, so an element near 0 (δ = y - q) is off by
    rtol x |q|, not rtol x |δ|."""
    desired = np.asarray(desired)
    scale = float(np.max(np.abs(desired))) if desired.size else 0.0
    np.testing.assert_allclose(actual, desired, rtol=rtol, atol=max(atol, rtol * scale))


def assert_trees_close(a, b, rtol=RTOL, atol=1e-7):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        assert_close(x, y, rtol=rtol, atol=atol)


def two_runs(obs_shape, num_actions, huber_delta=None, kernel="auto"):
    """(optax agent, fused agent, their start, the runs' hps): two runs under a named vmap from
    the same `start_state`, the second Double DQN with its own learning rate and discount."""
    make = functools.partial(
        dueling_dqn.make_agent,
        obs_shape,
        num_actions,
        torso=TORSO,
        huber_delta=huber_delta,
        axis_name=AXIS,
    )
    optax_agent = make(fused_update=False)
    fused_agent = make(fused_update=True, update_kernel=kernel)
    hps = jax.tree.map(lambda x: jnp.stack([x, x]), AgentHParams.create())
    hps = hps.replace(
        lr=jnp.asarray([1e-3, 3e-3]),
        gamma=jnp.asarray([0.99, 0.9]),
        double=jnp.asarray([False, True]),
    )

    start = jax.vmap(lambda hp: start_state(jax.random.key(0), obs_shape, num_actions, hp=hp))
    return optax_agent, fused_agent, start(hps), hps


def batches(step, obs_shape, num_actions):
    keys = jax.random.split(jax.random.key(step + 10), 2)
    one = functools.partial(
        random_transitions,
        batch=BATCH,
        obs_shape=obs_shape,
        num_actions=num_actions,
        terminated_p=0.2,
    )
    return jax.vmap(lambda k: one(k))(keys)


@pytest.mark.parametrize(
    "obs_shape, num_actions, huber_delta, chunk, branch, split",
    [
        ((4,), 2, None, 64, True, 0),
        ((4,), 2, 0.5, 32, True, 0),
        ((2, 3), 3, None, 32, True, 0),
        ((4,), 2, None, 32, False, 0),
        ((4,), 2, None, 16, True, 2),  # three kernels: 2 forward programs, 4 torso programs
        ((4,), 2, 0.5, 16, True, 4),  # one chunk per forward program
        ((2, 3), 3, 0.5, 32, False, 1),
    ],
)
def test_three_updates_of_a_vmapped_sweep_equal_optax_within_rounding(
    monkeypatch, obs_shape, num_actions, huber_delta, chunk, branch, split
):
    """δ, the metrics, the parameters, the target net, RMSprop's ν and the step count after
    each of three updates match optax's, with Double DQN's forward in a branch or a select, in
    one kernel or split in three (``split`` forward programs); the Double DQN run's δ differs
    from the DQN run's on the same data."""
    kernel = fused_dqn.Kernel(
        chunk=chunk, branch=branch, split=split > 0, forward_programs=max(split, 1)
    )
    optax_agent, fused_agent, start, hps = two_runs(obs_shape, num_actions, huber_delta, kernel)
    weights = jnp.linspace(0.5, 1.0, BATCH)[None].repeat(2, 0)
    learn = [jax.jit(jax.vmap(a.learn, axis_name=AXIS)) for a in (optax_agent, fused_agent)]
    states = [start, start]
    for step in range(3):
        batch = batches(step, obs_shape, num_actions)
        (states[0], td_a, info_a), (states[1], td_b, info_b) = (
            f(s, batch, weights, hps) for f, s in zip(learn, states, strict=True)
        )
        assert_close(td_b, td_a, atol=1e-6)
        for name in info_a:
            assert_close(info_b[name], info_a[name])
        assert_trees_close(states[1].params, states[0].params)
        assert_trees_close(states[1].target_params, states[0].target_params)
        assert_trees_close(states[1].opt_state, states[0].opt_state, atol=1e-12)
    np.testing.assert_array_equal(states[1].opt_state.count, [3, 3])
    np.testing.assert_array_equal(states[1].opt_state.hyperparams["learning_rate"], hps.lr)
    # same init and data, the second run Double DQN: its targets differ
    same = start.replace(params=jax.tree.map(lambda x: jnp.stack([x[0]] * 2), start.params))
    same = same.replace(
        target_params=jax.tree.map(lambda x: jnp.stack([x[0]] * 2), start.target_params)
    )
    one_batch = jax.tree.map(lambda x: jnp.stack([x[0]] * 2), batches(0, obs_shape, num_actions))
    same_hps = hps.replace(lr=jnp.asarray([1e-3, 1e-3]), gamma=jnp.asarray([0.99, 0.99]))
    _, td, _ = learn[1](same, one_batch, weights, same_hps)
    assert float(jnp.max(jnp.abs(td[0] - td[1]))) > 1e-3


def one_update(state, batch, hp, torso=TORSO, kernel="auto"):
    """(optax's (state, δ, metrics), the fused update's, in ``kernel``) of one unbatched run."""
    num_actions = state.params["params"]["advantage"]["bias"].shape[0]
    obs_shape = batch.obs.shape[1:]
    weights = jnp.linspace(0.5, 1.0, batch.action.shape[0])
    return [
        jax.jit(
            dueling_dqn.make_agent(
                obs_shape, num_actions, torso=torso, fused_update=f, update_kernel=kernel
            ).learn
        )(state, batch, weights, hp)
        for f in (False, True)
    ]


def start_state(key, obs_shape=(4,), num_actions=2, torso=TORSO, hp=None):
    """A DQN state with a target net of its own and ν = 1e-4 everywhere (RMSprop's first step
    from ν = 0 is g / (0.1 |g| + ε), ill-conditioned for tiny g)."""
    agent = dueling_dqn.make_agent(obs_shape, num_actions, torso=torso)
    hp = AgentHParams.create() if hp is None else hp
    state = agent.init(key, jnp.zeros(obs_shape), hp)
    other = agent.init(jax.random.fold_in(key, 1), jnp.zeros(obs_shape), hp)
    moments = jax.tree.map(lambda x: jnp.full_like(x, 1e-4), state.params)
    return state.replace(
        target_params=other.params,
        opt_state=fused_layers.with_rmsprop_nu(state.opt_state, moments),
    )


def assert_updates_close(reference, fused, rtol=RTOL):
    (state_a, td_a, info_a), (state_b, td_b, info_b) = reference, fused
    assert_close(td_b, td_a, rtol=rtol, atol=1e-6)
    for name in info_a:
        assert_close(info_b[name], info_a[name], rtol=rtol)
    assert_trees_close(state_b.params, state_a.params, rtol=rtol)
    assert_trees_close(state_b.opt_state, state_a.opt_state, rtol=rtol, atol=1e-12)


@pytest.mark.parametrize("precision", ["highest", "default"])
def test_the_paper_s_network_at_batch_32_one_unbatched_run(one_or_split, precision):
    """obs 4 -> 512 -> 128 -> 2 actions, batch 32 (sixteen chunks of 32), no vmap; at float32
    products and at the default precision (TF32 on a GPU, for XLA's products and Triton's)."""
    state = start_state(jax.random.key(3), torso=(512, 128))
    batch = random_transitions(jax.random.key(4), 32, (4,), num_actions=2, terminated_p=0.2)
    hp = AgentHParams.create()
    rtol = RTOL_TF32 if GPU and precision == "default" else RTOL
    with jax.default_matmul_precision(precision):
        updates = one_update(state, batch, hp, torso=(512, 128), kernel=one_or_split)
        assert_updates_close(*updates, rtol=rtol)


def test_double_dqn_argmax_ties_take_the_first_action(one_or_split):
    """The online advantage head's columns are equal, so Double DQN's argmax over Q(s_t, ·) is
    a tie on every transition: the first action's target value, as jnp.argmax; the target
    net's values differ across actions, so another pick would change δ."""
    state = start_state(jax.random.key(5), num_actions=3)
    heads = state.params["params"]["advantage"]
    tied = {
        "kernel": jnp.repeat(heads["kernel"][:, :1], 3, axis=1),
        "bias": jnp.zeros(3),
    }
    params = {"params": {**state.params["params"], "advantage": tied}}
    state = state.replace(params=params)
    batch = random_transitions(jax.random.key(6), BATCH, (4,), num_actions=3)
    hp = AgentHParams.create().replace(double=jnp.asarray(True))
    reference, fused = one_update(state, batch, hp, kernel=one_or_split)
    assert_updates_close(reference, fused)
    last_pick = hp.replace(double=jnp.asarray(False))  # the target's own argmax: other δ
    other = one_update(state, batch, last_pick, kernel=one_or_split)[1][1]
    assert float(jnp.max(jnp.abs(other - fused[1]))) > 1e-3


def test_relu_at_exactly_zero_passes_no_gradient(one_or_split):
    """Half the batch's observations are zeros and b1 is 0 or negative, so those rows' z1 is
    exactly b1 (0 at half the units) and z2 exactly b2 (0 at half the units): the backward's
    masks must be z > 0, as jax.nn.relu's gradient, for b1, b2 and W2 to equal optax's."""
    state = start_state(jax.random.key(7))
    torso = state.params["params"]["MLP_0"]
    units = jnp.arange(TORSO[0])
    b1 = jnp.where(units % 2 == 0, 0.0, -0.1)
    b2 = jnp.where(jnp.arange(TORSO[1]) % 2 == 0, 0.0, 0.1)
    torso = {
        "Dense_0": {**torso["Dense_0"], "bias": b1},
        "Dense_1": {**torso["Dense_1"], "bias": b2},
    }
    state = state.replace(params={"params": {**state.params["params"], "MLP_0": torso}})
    batch = random_transitions(jax.random.key(8), BATCH, (4,), num_actions=2)
    batch = batch._replace(obs=batch.obs.at[::2].set(0.0))
    assert_updates_close(*one_update(state, batch, AgentHParams.create(), kernel=one_or_split))


def test_the_loop_trains_as_with_optax_within_rounding(monkeypatch):
    """The compiled loop (scan, vmap over PER and FPER runs) with the fused update: after 21
    learner updates the agents' parameters and optimizer states equal optax's."""
    specs = [loop.RunSpec("per", 1.0, 0), loop.RunSpec("fper", 0.9, 1)]
    variants = [{"update": "xla"}, {"update": "fused"}]
    agents = trained_agents(variants, specs, TORSO, BATCH)
    optax_states, fused_states = agents
    np.testing.assert_array_equal(fused_states.update_count, UPDATES)
    rtol = max(RTOL, 1e-4)
    assert_trees_close(fused_states.params, optax_states.params, rtol=rtol, atol=1e-6)
    assert_trees_close(fused_states.opt_state, optax_states.opt_state, rtol=rtol, atol=1e-10)


@pytest.mark.parametrize(
    "kernel",
    [
        fused_dqn.Kernel(chunk=16),
        fused_dqn.Kernel(chunk=16, split=True),
        fused_dqn.Kernel(chunk=16, split=True, forward_programs=2),
    ],
    ids=["one", "split", "split2"],
)
def test_the_update_s_sums_on_the_next_observation_are_a_forward_of_the_new_weights(kernel):
    """With ``act_obs`` the update's other outputs are bit-equal to those without it, and
    `fused_dqn.q_values` of its sums is the new online net's Q(s, ·), per run under a vmap
    (the old net's Q(s, ·) is far from it: the check can fail)."""
    stack = lambda trees: jax.tree.map(lambda *x: jnp.stack(x), *trees)  # noqa: E731
    args = stack([update_args(seed) for seed in (3, 5)])
    act_obs = jax.random.normal(jax.random.key(7), (2, 4))
    update = functools.partial(fused_dqn.update, kernel=kernel)
    with_sums = jax.jit(jax.vmap(update))(*args, act_obs=act_obs)
    without = jax.jit(jax.vmap(update))(*args)
    assert with_sums.act_sums.shape == (2, 1 if not kernel.split else TORSO[0] // 16, TORSO[1])
    for a, b in zip(jax.tree.leaves(with_sums[:5]), jax.tree.leaves(without[:5]), strict=True):
        np.testing.assert_array_equal(a, b)
    network = dueling_dqn.DuelingQNetwork(torso=TORSO, num_actions=3, obs_ndim=1)
    q = jax.vmap(fused_dqn.q_values)(with_sums.params, with_sums.act_sums)
    assert q.shape == (2, 3)
    assert_close(q, jax.vmap(network.apply)(with_sums.params, act_obs))
    stale = jax.vmap(network.apply)(args[0], act_obs)
    assert float(jnp.max(jnp.abs(q - stale))) > 1e-3


@pytest.mark.parametrize("fused", [True, False])
def test_lookahead_learn_is_learn_and_the_new_net_s_values_of_the_next_observation(fused):
    """`Lookahead.learn` returns ``learn``'s state, δ and metrics (bit-equal), with the fused
    update and without it; with it, its values are the new online net's Q(next_obs, ·) from
    the update's sums (without it they are that forward itself); its ``act`` on those values
    is ``act``'s."""
    agent = dueling_dqn.make_agent((2, 3), 3, torso=TORSO, fused_update=fused, act_ahead=True)
    hps = jax.tree.map(lambda x: jnp.stack([x, x]), AgentHParams.create())
    hps = hps.replace(lr=jnp.asarray([1e-3, 3e-3]), double=jnp.asarray([False, True]))
    start = jax.vmap(lambda hp: start_state(jax.random.key(2), (2, 3), 3, hp=hp))(hps)
    batch = batches(0, (2, 3), 3)
    weights = jnp.ones((2, BATCH))
    next_obs = jax.random.normal(jax.random.key(4), (2, 2, 3))
    ahead = jax.jit(jax.vmap(agent.lookahead.learn, axis_name=AXIS))
    state, td, info, q = ahead(start, batch, weights, hps, next_obs)
    reference = jax.jit(jax.vmap(agent.learn, axis_name=AXIS))(start, batch, weights, hps)
    for a, b in zip(jax.tree.leaves((state, td, info)), jax.tree.leaves(reference), strict=True):
        np.testing.assert_array_equal(a, b)
    assert_close(q, jax.vmap(agent.lookahead.values)(state, next_obs))
    keys = jax.random.split(jax.random.key(6), 2)
    for explore in (True, False):
        on_values = functools.partial(agent.lookahead.act, step=0, explore=explore)
        on_obs = functools.partial(agent.act, step=0, explore=explore)
        np.testing.assert_array_equal(
            jax.vmap(lambda q, k, hp: on_values(q, k, hp=hp))(q, keys, hps),  # noqa: B023
            jax.vmap(lambda s, o, k, hp: on_obs(s, o, k, hp=hp))(state, next_obs, keys, hps),  # noqa: B023
        )


def test_the_loop_acting_on_the_update_s_values_takes_the_same_steps(monkeypatch):
    """With ``act_ahead`` the loop acts on Q(s_t, ·) from the fused update's sums (a forward
    before learning starts) instead of a forward: greedy (ε = 0), after 25 steps every run's
    state (the replay's actions included) is bit-equal to acting on a forward."""
    specs = [loop.RunSpec("per", 1.0, 0), loop.RunSpec("fper", 0.9, 1)]
    variants = [{"update": "fused", "act_ahead": a} for a in (False, True)]
    calls = []
    q_values = fused_dqn.q_values
    monkeypatch.setattr(fused_dqn, "q_values", lambda *a: calls.append(1) or q_values(*a))
    greedy = TracedConfig(lr=3e-2, eps_start=0.0, eps_end=0.0)
    on_forward, on_sums = trained_agents(variants, specs, TORSO, BATCH, traced=greedy, whole=True)
    assert calls  # the second sweep acted on the update's sums
    np.testing.assert_array_equal(on_sums.agent.update_count, UPDATES)
    assert_states_equal(on_sums, on_forward)


def lowered_learn(kernel="auto", runs=3, torso=(512, 128)) -> str:
    """The vmapped learn (``runs`` runs, batch 32; the paper's network by default) lowered for
    a GPU, with ``kernel`` or the agent's choice at that width."""
    agent = dueling_dqn.make_agent(
        (4,), 2, torso=torso, fused_update=True, axis_name=AXIS, update_kernel=kernel
    )
    hp = AgentHParams.create()
    state = agent.init(jax.random.key(0), jnp.zeros(4), hp)
    stack = lambda tree: jax.tree.map(lambda x: jnp.stack([x] * runs), tree)  # noqa: E731
    batch = random_transitions(jax.random.key(1), 32, (4,), num_actions=2)
    args = stack(state), stack(batch), jnp.ones((runs, 32)), stack(hp)
    learn = jax.jit(jax.vmap(agent.learn, axis_name=AXIS))
    return learn.trace(*args).lower(lowering_platforms=("cuda",)).as_text()


def test_lowered_for_a_gpu_the_update_is_one_triton_kernel_or_three_and_no_xla_product(
    monkeypatch,
):
    """One kernel (``Kernel()``), the agent's default (split, one forward program) and split
    with four forward programs."""
    default = lowered_learn()
    assert re.findall(r"custom_call @(\S+?)\(", default) == ["__gpu$xla.gpu.triton"] * 3
    assert not re.search(r"stablehlo\.dot_general", default)
    text = lowered_learn(fused_dqn.Kernel())
    assert re.findall(r"custom_call @(\S+?)\(", text) == ["__gpu$xla.gpu.triton"]
    assert not re.search(r"stablehlo\.dot_general", text)
    split = lowered_learn(fused_dqn.Kernel(split=True, forward_programs=4))
    assert re.findall(r"custom_call @(\S+?)\(", split) == ["__gpu$xla.gpu.triton"] * 3
    assert not re.search(r"stablehlo\.dot_general", split)
    # the heads' kernel aliases b2, wv, bv, wa, ba and their ν; the torso's W1, b1, W2 and ν
    aliases = re.findall(r"operand_index = (\d+)", split)
    assert aliases == [str(i) for i in (*range(8, 13), *range(18, 23), *range(3, 9))]


def grids(text: str) -> tuple[list[tuple[int, int]], list[str]]:
    """(grid_x, grid_y) of each Triton call of a lowered program, and its pipelining stages."""
    found = re.findall(r"grid_x = (\d+) : i32, grid_y = (\d+)", text)
    return [(int(x), int(y)) for x, y in found], re.findall(r"num_stages = (\d+)", text)


def test_the_default_kernel_is_the_narrow_one_up_to_eight_runs_and_the_wide_one_above():
    """Lowered for a GPU, the forwards run on four programs a run at 3 and 8 runs (the narrow
    kernel) and one at 9 and 16 (the wide one); heads one a run, torso sixteen chunks; every
    call pipelined in three stages."""
    for runs, forward_programs in ((3, 4), (8, 4), (9, 1), (16, 1)):
        calls, stages = grids(lowered_learn(runs=runs))
        assert calls == [(forward_programs, runs), (runs, 1), (512 // 32, runs)], runs
        assert stages == ["3"] * 3


def test_the_narrow_kernel_gives_way_where_it_does_not_take_the_network():
    """`execution.update_kernel_for`: the narrow kernel up to `NARROW_MAX_RUNS` runs where it
    takes the network, else the wide one; the agent applies it at its vmap's width."""
    pick = execution.update_kernel_for
    both = ("wide", "narrow")
    assert [pick(r, both) for r in (1, 8, 9)] == ["narrow", "narrow", "wide"]
    assert pick(1, ("wide",)) == "wide"
    # TORSO's two chunks of 32 cannot feed four forward programs: the agent takes the wide one
    assert dueling_dqn.kernels_fitting((4,), 2, TORSO, 32) == ("wide",)
    calls, _ = grids(lowered_learn(runs=2, torso=TORSO))
    assert calls == [(1, 2), (2, 1), (TORSO[0] // 32, 2)]


def facts(backend="gpu", runs=1, optimizer="rmsprop", fitting=("wide", "narrow"), **kw):
    """`execution.Facts` of a CartPole DQN sweep (keyword overrides for the others)."""
    base = dict(vmapped=True, dqn=True, replay_kernels="jax", batch_size=32, short_step=True)
    return execution.Facts(backend, runs, optimizer=optimizer, kernels_fitting=fitting, **base | kw)


@pytest.mark.parametrize(
    "backend, update, act_ahead, used",
    [
        ("cpu", "auto", None, False),
        ("gpu", "auto", None, True),
        ("cpu", "fused", None, True),
        ("cpu", "fused", False, False),
        ("gpu", "xla", None, False),
    ],
)
def test_the_lookahead_is_used_where_the_update_is_fused_and_act_ahead_is_on(
    backend, update, act_ahead, used
):
    """The resolved update is XLA's on a CPU and fused on a GPU; act-ahead follows a fused
    update unless turned off, and `Lookahead.used` follows the agent built from it."""
    how = execution.resolve(execution.Execution(update=update, act_ahead=act_ahead), facts(backend))
    assert how.act_ahead is used
    agent = dueling_dqn.make_agent(
        (4,), 2, torso=TORSO, fused_update=how.update == "fused", act_ahead=how.act_ahead
    )
    assert agent.lookahead.used(BATCH) is used
    with pytest.raises(ValueError, match="act_ahead=true needs update=fused"):
        execution.resolve(execution.Execution(update="xla", act_ahead=True), facts(backend))


@pytest.mark.parametrize("split", [False, True])
def test_in_place_aliases_the_weights_and_nu_and_fresh_outputs_are_the_same(monkeypatch, split):
    """The update in place equals the fresh one (no aliases) bit for bit, compiled: on a GPU
    Triton's in-place kernels, and with ``split`` the torso's programs writing their rows."""
    one, three = fused_dqn.Kernel(), fused_dqn.Kernel(chunk=16, split=True, forward_programs=2)
    kernel = three if split else one
    fresh_kernel = dataclasses.replace(kernel, in_place=False)
    aliases = lambda text: re.findall(r"operand_index = (\d+)", text)  # noqa: E731
    if not split:
        assert aliases(lowered_learn(one)) == [str(i) for i in (*range(7, 15), *range(23, 31))]
    assert aliases(lowered_learn(fresh_kernel)) == []
    _, fused_agent, start, hps = two_runs((4,), 2, kernel=kernel)
    batch = batches(0, (4,), 2)
    weights = jnp.ones((2, BATCH))
    in_place = jax.jit(jax.vmap(fused_agent.learn, axis_name=AXIS))(start, batch, weights, hps)
    fresh_agent = dueling_dqn.make_agent(
        (4,), 2, torso=TORSO, fused_update=True, axis_name=AXIS, update_kernel=fresh_kernel
    )
    fresh = jax.jit(jax.vmap(fresh_agent.learn, axis_name=AXIS))(start, batch, weights, hps)
    for a, b in zip(jax.tree.leaves(in_place), jax.tree.leaves(fresh), strict=True):
        np.testing.assert_array_equal(a, b)


def update_args(seed: int, num_actions: int = 3) -> tuple:
    """`fused_dqn.update`'s positional arguments for one run: a `start_state` and a batch."""
    state = start_state(jax.random.key(seed), num_actions=num_actions)
    batch = random_transitions(jax.random.key(seed + 1), BATCH, (4,), num_actions=num_actions)
    return (
        state.params,
        state.target_params,
        fused_layers.rmsprop_nu(state.opt_state),
        batch.obs,
        batch.next_obs,
        batch.action,
        batch.reward,
        jnp.full(BATCH, 0.99),
        jnp.ones(BATCH),
        1e-2,
        True,
    )


def assert_reads_before_writes(monkeypatch, settings: dict, moves: dict, seed: int) -> None:
    """The interpreter keeps inputs and outputs apart; here each kernel of ``moves`` (its name
    in `fused_dqn` -> [(inputs' slice, outputs' slice)]) reads its weights and ν through the
    aliased outputs, as a GPU's in-place kernel does: the in-place update must be bit-equal to
    the fresh one, so each old value is read before it is overwritten. Without the aliases the
    same reads see uninitialised outputs and differ (the check can fail)."""
    args = update_args(seed)

    def run(in_place):
        jax.clear_caches()
        kernel = fused_dqn.Kernel(in_place=in_place, **settings)
        return jax.tree.leaves(fused_dqn.update(*args, kernel=kernel, interpret=True))

    def through_outputs(kernel, pairs):
        def wrapped(*refs, **statics):
            refs = list(refs)
            for inputs, outputs in pairs:
                refs[inputs] = refs[outputs]
            return kernel(*refs, **statics)

        return wrapped

    fresh = run(False)
    for name, pairs in moves.items():
        monkeypatch.setattr(fused_dqn, name, through_outputs(getattr(fused_dqn, name), pairs))
    for a, b in zip(fresh, run(True), strict=True):
        np.testing.assert_array_equal(a, b)
    unaliased = run(False)
    assert not all(np.array_equal(a, b) for a, b in zip(fresh, unaliased, strict=True))
    jax.clear_caches()


def test_in_place_every_old_value_is_read_before_its_write(monkeypatch):
    """`assert_reads_before_writes` for the one kernel: the online weights and ν read through
    the new weights' and new ν's buffers."""
    moves = {"_kernel": [(slice(7, 15), slice(31, 39)), (slice(23, 31), slice(39, 47))]}
    assert_reads_before_writes(monkeypatch, {"chunk": 32}, moves, seed=9)


def test_split_kernels_read_every_old_value_before_its_write(monkeypatch):
    """As the test above, for ``Kernel(split=True)``'s heads kernel (online b2, wv, bv, wa, ba
    and their ν) and torso kernel (W1, b1, W2 and their ν). (The interpreter runs the torso's
    programs in order, so this does not show that a program reads only its own rows; the
    comparisons with optax and the one kernel do.)"""
    moves = {
        "_heads_kernel": [(slice(8, 13), slice(23, 28)), (slice(18, 23), slice(28, 33))],
        "_torso_kernel": [(slice(3, 9), slice(9, 15))],
    }
    settings = {"chunk": 16, "split": True, "forward_programs": 2}
    assert_reads_before_writes(monkeypatch, settings, moves, seed=11)


def test_split_kernels_equal_the_one_kernel_within_rounding(monkeypatch):
    """``Kernel(split=True)`` with one or two forward programs: the one kernel's operations,
    with the sums and dL/dz2 through memory (and with two programs the sums added in another
    order), so the same update within float rounding (XLA fuses the interpreter's operations
    around three calls apart from those around one)."""
    results = []
    for split, programs in ((False, 1), (True, 1), (True, 2)):
        kernel = fused_dqn.Kernel(chunk=16, split=split, forward_programs=programs)
        _, fused_agent, start, hps = two_runs((4,), 2, kernel=kernel)
        learn = jax.jit(jax.vmap(fused_agent.learn, axis_name=AXIS))
        result = learn(start, batches(0, (4,), 2), jnp.ones((2, BATCH)), hps)
        results.append(jax.tree.leaves(result))
    one, split_one, split_two = results
    for a, b, c in zip(one, split_one, split_two, strict=True):
        assert_close(b, a)
        assert_close(c, a)


def test_double_dqn_by_select_is_the_branch_s_update_bit_for_bit(monkeypatch):
    """``Kernel(branch=False)`` computes the online forward on s_t for every run and selects:
    the same operations where it is used, so the same floats."""
    results = []
    for branch in (True, False):
        _, fused_agent, start, hps = two_runs(
            (4,), 2, kernel=fused_dqn.Kernel(chunk=32, branch=branch)
        )
        learn = jax.jit(jax.vmap(fused_agent.learn, axis_name=AXIS))
        results.append(learn(start, batches(0, (4,), 2), jnp.ones((2, BATCH)), hps))
    for a, b in zip(*(jax.tree.leaves(r) for r in results), strict=True):
        np.testing.assert_array_equal(a, b)


def uses_the_kernel(agent, obs_shape=(4,), runs=None) -> bool:
    """Whether the agent's ``learn`` (unbatched, or vmapped over ``runs`` runs) calls Pallas."""
    hp = AgentHParams.create()
    state = agent.init(jax.random.key(0), jnp.zeros(obs_shape), hp)
    batch = random_transitions(jax.random.key(1), BATCH, obs_shape, num_actions=2)
    args = (state, batch, jnp.ones(BATCH), hp)
    learn = agent.learn
    if runs is not None:
        args = jax.tree.map(lambda x: jnp.stack([x] * runs), args)
        learn = jax.vmap(learn, axis_name=AXIS)
    return "pallas_call" in str(jax.make_jaxpr(learn)(*args))


@pytest.mark.parametrize(
    "backend, optimizer, torso, runs, expected",
    [
        ("cpu", "rmsprop", TORSO, 4, "xla"),
        ("gpu", "rmsprop", TORSO, 4, "fused"),
        ("gpu", "rmsprop", TORSO, 1, "fused"),
        ("gpu", "adam", TORSO, 4, "xla"),
        ("gpu", "rmsprop", (64, 32, 32), 4, "xla"),  # three torso layers: optax
    ],
)
def test_auto_update_follows_the_backend_the_optimizer_and_the_network(
    backend, optimizer, torso, runs, expected
):
    """``update=auto``: fused on a GPU with RMSprop where a kernel takes the network, at any
    width; the agent built from the choice calls Pallas exactly then."""
    fitting = dueling_dqn.kernels_fitting((4,), 2, torso, BATCH)
    how = execution.resolve(execution.Execution(), facts(backend, runs, optimizer, fitting))
    assert how.update == expected
    agent = dueling_dqn.make_agent(
        (4,), 2, torso=torso, optimizer=optimizer, axis_name=AXIS, fused_update=expected == "fused"
    )
    assert uses_the_kernel(agent, runs=runs) == (expected == "fused")


def test_fused_update_needs_rmsprop_and_a_network_it_takes():
    with pytest.raises(
        ValueError, match=re.escape("fused_update needs optimizer 'rmsprop', got 'adam'")
    ):
        dueling_dqn.make_agent((4,), 2, optimizer="adam", fused_update=True)
    agent = dueling_dqn.make_agent((4,), 2, torso=(48, 32), fused_update=True)
    message = (
        "fused_update takes two torso layers (H1 a multiple of 32, H2 a power of two >= 16), "
        "a power-of-two batch >= 16, observations of at most 32 values, 2 to 16 actions and "
        "H2 x max(chunk, batch) <= 8192; got torso (48, 32), batch 16, observation (4,), 2 actions"
    )
    with pytest.raises(ValueError, match=re.escape(message)):
        uses_the_kernel(agent)


@pytest.mark.parametrize(
    "settings, message",
    [
        ({"chunk": 48}, "Kernel.chunk must be a power of two >= 16; got 48"),
        ({"num_warps": 0}, "Kernel.num_warps and num_stages must be >= 1; got 0, 1"),
        (
            {"forward_programs": 2},
            "Kernel.forward_programs must be a power of two, and 1 without split; got 2 "
            "(split False)",
        ),
        (
            {"forward_programs": 0, "split": True},
            "Kernel.forward_programs must be a power of two, and 1 without split; got 0 "
            "(split True)",
        ),
        (
            {"forward_programs": 3, "split": True},
            "Kernel.forward_programs must be a power of two, and 1 without split; got 3 "
            "(split True)",
        ),
    ],
)
def test_kernel_refuses_bad_settings(settings, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        fused_dqn.Kernel(**settings)


def test_split_needs_the_forward_programs_to_divide_the_chunks():
    two = fused_dqn.Kernel(chunk=32, split=True, forward_programs=2)
    four = fused_dqn.Kernel(chunk=32, split=True, forward_programs=4)
    assert fused_dqn.supports(4, (64, 32), 2, 16, two)
    assert not fused_dqn.supports(4, (64, 32), 2, 16, four)  # two chunks of 32, four programs
    assert fused_dqn.requirements(four).startswith("two torso layers (H1 a multiple of 128,")
    message = f"fused_dqn.update takes {fused_dqn.requirements(four)}; got obs [16, 4], W1 (4, 64)"
    with pytest.raises(ValueError, match=re.escape(message)):
        fused_dqn.update(*update_args(0, num_actions=2), kernel=four)


def test_update_refuses_a_batch_it_does_not_take():
    agent = dueling_dqn.make_agent((4,), 2, torso=TORSO)
    state = agent.init(jax.random.key(0), jnp.zeros(4), AgentHParams.create())
    nu = fused_layers.rmsprop_nu(state.opt_state)
    obs, column = jnp.zeros((12, 4)), jnp.zeros(12)
    message = (
        "fused_dqn.update takes two torso layers (H1 a multiple of 32, H2 a power of two >= "
        "16), a power-of-two batch >= 16, observations of at most 32 values, 2 to 16 actions and "
        "H2 x max(chunk, batch) <= 8192; got obs [12, 4], W1 (4, 64), torso (64, 32), 2 actions"
    )
    with pytest.raises(ValueError, match=re.escape(message)):
        fused_dqn.update(
            state.params, state.params, nu, obs, obs, column, column, column, column, 1e-3, False
        )
