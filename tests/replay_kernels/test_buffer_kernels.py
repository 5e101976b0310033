"""The replay buffer with ``kernels="pallas"`` (interpret mode) against the pure-JAX buffer:
vmapped runs (FPER + lifetime pointer under either rule, CER, uniform) of adds, samples and
priority updates past the fill, with a non-finite TD error now and then, sample the same slots
with the same weights and items (the probabilities within rounding) at every step and end with
the same state (tree sums within float32 rounding)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fper_jax import config, replay, replay_kernels
from fper_jax.replay import sum_tree

CAPACITY, BATCH, STEPS, RUNS = 128, 16, 400, 4


def run(kernels, capacity, batch_size, steps, fused=False, with_update=False):
    # runs: FPER + lifetime pointer evicting by |delta| (the paper) and by priority, CER, and
    # uniform sampling
    hp = replay.make_hparams(
        mu=0.9,
        alpha=0.6,
        eps=1e-6,
        prioritized=jnp.asarray([True, True, True, False]),
        combined=jnp.asarray([False, False, True, False]),
        lifetime_pointer=jnp.asarray([True, True, False, False]),
        pointer_rule=jnp.asarray([0, 1, 0, 0]),
    )
    hp = jax.tree.map(lambda x: jnp.broadcast_to(x, (RUNS,)), hp)
    # obs, action, scale, done (bool): written in the tree's kernel; level (int8) and image
    # (more than MAX_ROW_WIDTH values a slot): by XLA beside it. An item may give a leaf in
    # another dtype (action: bool) or a shape that broadcasts to its slot (scale, image: a
    # scalar)
    example = dict(
        obs=jnp.zeros(4),
        action=jnp.zeros((), jnp.int32),
        scale=jnp.zeros(3),
        done=jnp.zeros((), bool),
        level=jnp.zeros((), jnp.int8),
        image=jnp.zeros((9, 9)),
    )

    def one(key, hp):
        def body(carry, key):
            state, pending, apply = carry
            k_obs, k_sample, k_td = jax.random.split(key, 3)
            obs = jax.random.normal(k_obs, (4,))
            item = dict(
                obs=obs,
                action=obs[0] > 0,
                scale=obs[3],
                done=obs[1] > 0,
                level=(obs[1] * 10).astype(jnp.int8),
                image=obs[2],
            )
            if with_update:  # the last step's update with this add and sample: one kernel
                state, batch = replay.update_add_and_sample(
                    state, *pending, item, k_sample, batch_size, hp, 0.4, apply=apply
                )
            elif fused:  # one kernel with kernels="pallas" and B <= 32
                state, batch = replay.add_and_sample(state, item, k_sample, batch_size, hp, 0.4)
            else:
                state = replay.add(state, item, hp)
                batch = replay.sample(state, k_sample, batch_size, hp, 0.4)
            td = jax.random.normal(k_td, (batch_size,))
            td = td.at[0].set(jnp.where(jax.random.uniform(k_td) < 0.05, jnp.nan, td[0]))
            if not with_update:
                state = replay.update(state, batch.indices, td, hp)
            return (state, (batch.indices, td), True), batch

        state = replay.init(capacity, example, 8, kernels)
        # the first step's update has no batch: apply False, a no-op
        nothing = (jnp.zeros(batch_size, jnp.int32), jnp.full(batch_size, jnp.nan))
        (state, pending, _), batches = jax.lax.scan(
            body, (state, nothing, jnp.asarray(False)), jax.random.split(key, steps)
        )
        if with_update:
            state = replay.update(state, *pending, hp)
        return state, batches

    return jax.jit(jax.vmap(one))(jax.random.split(jax.random.key(0), RUNS), hp)


@pytest.mark.parametrize(
    "capacity, batch_size, steps",
    # one kernel each; the blocked write and a sample of 5 programs, past the fill
    [(CAPACITY, BATCH, STEPS), (48, replay_kernels.WRITE_BLOCK + 3, 60)],
)
def test_pallas_buffer_samples_what_the_jax_buffer_samples(capacity, batch_size, steps):
    assert_same(run("jax", capacity, batch_size, steps), run("pallas", capacity, batch_size, steps))


@pytest.mark.parametrize("batch_size", [BATCH, replay_kernels.WALK_BLOCK + 1])
def test_add_and_sample_is_an_add_then_a_sample(batch_size):
    """`replay.add_and_sample` on the Pallas path (one kernel for B <= 32; the two kernels
    above that) against the pure-JAX buffer's add and then sample."""
    steps = 200 if batch_size == BATCH else 40
    assert_same(
        run("jax", CAPACITY, batch_size, steps),
        run("pallas", CAPACITY, batch_size, steps, fused=True),
    )


@pytest.mark.parametrize("batch_size", [BATCH, replay_kernels.WALK_BLOCK + 1])
def test_update_add_and_sample_is_an_update_then_an_add_then_a_sample(batch_size):
    """`replay.update_add_and_sample` on the Pallas path (one kernel for B <= 32: the last
    step's update, this step's add and sample; the calls above that), each step's update
    carried to the next and the last one applied after the scan, against the pure-JAX buffer's
    add, sample and update in each step. The first step's update has apply False and NaN
    errors: it counts nothing."""
    steps = 200 if batch_size == BATCH else 40
    assert_same(
        run("jax", CAPACITY, batch_size, steps),
        run("pallas", CAPACITY, batch_size, steps, with_update=True),
    )


@pytest.mark.parametrize(
    "updates, draws, apply", [(100, 4, True), (3, 17, True), (0, 8, True), (20, 8, False)]
)
def test_update_add_and_sample_of_other_sizes_is_the_three_calls(updates, draws, apply):
    """One `replay.update_add_and_sample` past the fill, its update's batch padded to more rows
    than the sample's and fewer (one kernel), empty (the calls) or not applied, with an index
    outside [0, size) and an infinite error: the pure-JAX buffer's update, add and sample."""
    hp = replay.make_hparams(mu=0.9, prioritized=True, lifetime_pointer=True)
    example = dict(obs=jnp.zeros(3), done=jnp.zeros((), bool))
    capacity = 24

    def filled(kernels):
        def add(state, key):
            obs = jax.random.normal(key, (3,))
            item = dict(obs=obs, done=obs[0] > 0)
            state, batch = replay.add_and_sample(state, item, key, 8, hp, 0.4)
            td = jax.random.normal(jax.random.fold_in(key, 1), (8,))
            return replay.update(state, batch.indices, td, hp), None

        state = replay.init(capacity, example, 8, kernels)
        return jax.lax.scan(add, state, jax.random.split(jax.random.key(1), capacity + 8))[0]

    key = jax.random.key(2)
    index = jax.random.randint(key, (updates,), 0, capacity).at[:1].set(-3)
    td = jax.random.normal(jax.random.fold_in(key, 1), (updates,)).at[1:2].set(jnp.inf)
    item = dict(obs=jnp.arange(3.0), done=jnp.asarray(True))

    def step(kernels):
        state = filled(kernels)
        if kernels == "jax":
            state = replay.update(state, index, td, hp, apply=apply)
            return replay.add_and_sample(state, item, key, draws, hp, 0.4)
        return replay.update_add_and_sample(
            state, index, td, item, key, draws, hp, 0.4, apply=apply
        )

    run = jax.jit(step, static_argnums=0)
    assert_same(run("jax"), run("pallas"), nonfinite=apply and updates > 1)


def assert_same(jax_run, pallas_run, nonfinite=True):
    (state_jax, batch_jax), (state_pallas, batch_pallas) = jax_run, pallas_run
    # probs divide by the root's sum, within rounding; the rest bit for bit
    np.testing.assert_allclose(batch_pallas.probs, batch_jax.probs, rtol=1e-5)
    batch_pallas, batch_jax = batch_pallas._replace(probs=0), batch_jax._replace(probs=0)
    for sampled, want in zip(
        jax.tree.leaves(batch_pallas), jax.tree.leaves(batch_jax), strict=True
    ):
        np.testing.assert_array_equal(sampled, want)
    tree_jax, tree_pallas = np.asarray(state_jax.tree), np.asarray(state_pallas.tree)
    np.testing.assert_array_equal(tree_pallas[..., sum_tree.MIN :], tree_jax[..., sum_tree.MIN :])
    np.testing.assert_allclose(
        tree_pallas[..., sum_tree.SUM], tree_jax[..., sum_tree.SUM], rtol=1e-5
    )
    for name in (
        "priority",
        "td_abs",
        "count",
        "inserted",
        "pointer",
        "cursor",
        "size",
        "newest",
        "added",
        "max_priority",
        "max_td_abs",
        "nonfinite_td",
    ):
        np.testing.assert_array_equal(getattr(state_pallas, name), getattr(state_jax, name), name)
    for name, stored in state_jax.items.items():
        np.testing.assert_array_equal(state_pallas.items[name], stored, name)
    # the guard was exercised (or, with ``nonfinite`` False, nothing was counted)
    assert (int(np.asarray(state_jax.nonfinite_td).sum()) > 0) == nonfinite


@pytest.mark.parametrize("kernels", ["jax", "pallas"])
def test_an_update_of_no_entries_changes_nothing(kernels):
    """B = 0: no count, priority, maximum or counter moves (the kernel's scalars would come
    from a padding row)."""
    hp = replay.make_hparams(mu=0.9)
    state = replay.init(8, dict(obs=jnp.zeros(2), empty=jnp.zeros((0,))), kernels=kernels)
    state = replay.add(state, dict(obs=jnp.ones(2), empty=jnp.zeros((0,))), hp)
    state = jax.jit(replay.update)(state, jnp.asarray([0]), jnp.asarray([5.0]), hp)
    after = jax.jit(replay.update)(state, jnp.zeros((0,), jnp.int32), jnp.zeros((0,)), hp)
    for got, want in zip(jax.tree.leaves(after), jax.tree.leaves(state), strict=True):
        np.testing.assert_array_equal(got, want)
    assert float(after.max_priority) == pytest.approx(0.9 * 5.0 + 1e-6)  # Eq. 12, C = 1
    # a leaf of no values a slot is gathered beside the kernels
    batch = jax.jit(replay.sample, static_argnums=2)(after, jax.random.key(1), 3, hp, 0.4)
    assert batch.items["empty"].shape == (3, 0)
    np.testing.assert_array_equal(batch.items["obs"], np.ones((3, 2)))


def test_the_kernels_refuse_a_branching_that_is_not_a_power_of_two():
    """Triton's tensors ([B, K] per level) must have power-of-two shapes: refused at the
    layout, with a line that says so, not deep in the kernels' GPU lowering."""
    with pytest.raises(ValueError) as refused:
        sum_tree.layout(10, 3, "pallas")
    assert str(refused.value) == (
        "kernels='pallas' needs a power-of-two branching (Triton's tensor shapes), got 3"
    )
    assert sum_tree.layout(10, 3).branching == 3  # the pure-JAX tree takes any K >= 2
    assert sum_tree.layout(10, 4, "pallas").branching == 4


def test_unknown_kernels_are_refused():
    with pytest.raises(ValueError, match="kernels must be one of jax, pallas, got 'triton'"):
        sum_tree.layout(10, 4, "triton")


def test_the_config_key_takes_the_trees_kernels():
    assert config.REPLAY_KERNELS == sum_tree.KERNELS
    with pytest.raises(
        ValueError, match="replay_kernels='triton' is not allowed; expected jax or pallas"
    ):
        config.TrainConfig(replay_kernels="triton")
