"""The Pallas sample walk and batch write (interpret mode) against the pure-JAX
`sum_tree.find_prefix_sum` and `sum_tree.update`: the same leaf for every target and the same
tree after a write with duplicates and kept entries (the sums within float32 rounding, the
other channels bit for bit), on random trees of several shapes, and the leaf of each
prefix-sum interval's midpoint."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from fper_jax.replay import sum_tree
from fper_jax.replay_kernels import find_prefix_sum, tree_walk
from fper_jax.replay_kernels import update as kernel_update

BATCH = 64


def random_tree(capacity, branching, seed, fill):
    """A tree with a random ``fill`` share of its slots holding positive masses."""
    rng = np.random.default_rng(seed)
    tree_layout = sum_tree.layout(capacity, branching)
    filled = np.flatnonzero(rng.random(capacity) < fill)
    if filled.size == 0:
        filled = np.array([rng.integers(capacity)])
    masses = rng.lognormal(0.0, 2.0, filled.size).astype(np.float32)
    tree = sum_tree.update(
        sum_tree.init(tree_layout),
        tree_layout,
        jnp.asarray(filled, jnp.int32),
        jnp.asarray(masses),
        jnp.asarray(masses),
    )
    return tree, tree_layout, filled, masses


def targets_of(tree, seed):
    """BATCH targets: uniform in [0, total), plus 0, the total itself and just below it."""
    total = float(sum_tree.root(tree)[sum_tree.SUM])
    uniform = np.random.default_rng(seed + 1).random(BATCH - 3) * total
    edges = [0.0, total, np.nextafter(np.float32(total), np.float32(0))]
    return jnp.asarray(np.concatenate([uniform, edges]), jnp.float32)


@settings(max_examples=5, deadline=None)
@given(
    capacity=st.sampled_from([1, 5, 37, 1000, 10_000]),
    branching=st.sampled_from([2, 4, 32]),
    fill=st.sampled_from([0.02, 0.5, 1.0]),
    seed=st.integers(0, 2**16),
)
@example(capacity=1, branching=2, fill=1.0, seed=0)  # a one-slot tree
@example(capacity=10_000, branching=2, fill=0.02, seed=1)  # the deepest tree, sparse
def test_kernel_walk_equals_the_reference_walk(capacity, branching, fill, seed):
    tree, tree_layout, filled, _ = random_tree(capacity, branching, seed, fill)
    target = targets_of(tree, seed)
    expected = jax.jit(sum_tree.find_prefix_sum, static_argnums=1)(tree, tree_layout, target)
    got = find_prefix_sum(tree, tree_layout, target)
    assert got.dtype == jnp.int32 and got.shape == (BATCH,)
    np.testing.assert_array_equal(got, expected)
    assert np.isin(np.asarray(got), filled).all()  # never an empty slot, even at the total


def test_kernel_walk_of_an_empty_tree_takes_the_references_path():
    """No mass anywhere (an empty buffer's tree): both walks end on the same leaf."""
    tree_layout = sum_tree.layout(37, 4)
    tree = sum_tree.init(tree_layout)
    target = jnp.zeros((BATCH,), jnp.float32)
    expected = jax.jit(sum_tree.find_prefix_sum, static_argnums=1)(tree, tree_layout, target)
    np.testing.assert_array_equal(find_prefix_sum(tree, tree_layout, target), expected)


def test_kernel_walk_follows_the_prefix_sums():
    # Targets at the midpoints of each filled leaf's interval [S(i-1), S(i)) land on leaf i.
    tree, tree_layout, filled, masses = random_tree(300, 4, 3, 0.3)
    leaf_sums = np.asarray(sum_tree.leaves(tree, tree_layout)[:, sum_tree.SUM], np.float64)
    inclusive = np.cumsum(leaf_sums)
    mid = inclusive[filled] - 0.5 * leaf_sums[filled]
    got = find_prefix_sum(tree, tree_layout, jnp.asarray(mid, jnp.float32))
    np.testing.assert_array_equal(got, filled)


def assert_same_tree(got, expected, tree_layout):
    """The min, key and slot channels bit-equal; the sums within float32 rounding (XLA may sum
    a node's K children in another order): depth * K ulps of each node's sum."""
    got, expected = np.asarray(got), np.asarray(expected)
    np.testing.assert_array_equal(got[:, sum_tree.MIN :], expected[:, sum_tree.MIN :])
    eps = float(np.finfo(np.float32).eps)
    rtol = tree_layout.depth * tree_layout.branching * eps
    np.testing.assert_allclose(got[:, sum_tree.SUM], expected[:, sum_tree.SUM], rtol=rtol, atol=0)


@settings(max_examples=5, deadline=None)
@given(
    capacity=st.sampled_from([1, 5, 37, 1000, 10_000]),
    branching=st.sampled_from([2, 4, 32]),
    fill=st.sampled_from([0.02, 0.5, 1.0]),
    seed=st.integers(0, 2**16),
)
@example(capacity=1, branching=2, fill=1.0, seed=0)
@example(capacity=10_000, branching=32, fill=0.5, seed=1)
@pytest.mark.parametrize("levels", ["match", "barrier"])
def test_kernel_update_equals_the_reference_update(levels, capacity, branching, fill, seed):
    """Then a sample from the written tree lands on the same leaves too."""
    tree, tree_layout, _, _ = random_tree(capacity, branching, seed, fill)
    rng = np.random.default_rng(seed + 2)
    index = rng.integers(0, capacity, BATCH)
    index[-4:] = index[0]  # duplicates
    # the slots' new values: duplicates carry equal values (the contract; which of unequal
    # ones a GPU's scatter keeps is unspecified)
    scaled = rng.lognormal(0.0, 2.0, capacity).astype(np.float32)[index]
    key = rng.random(capacity).astype(np.float32)[index]
    args = (jnp.asarray(index, jnp.int32), jnp.asarray(scaled), jnp.asarray(key))
    expected = jax.jit(sum_tree.update, static_argnums=1)(tree, tree_layout, *args)
    got = kernel_update(jnp.array(tree), tree_layout, *args, levels=levels)
    assert_same_tree(got, expected, tree_layout)
    target = targets_of(expected, seed)
    np.testing.assert_array_equal(
        find_prefix_sum(got, tree_layout, target),
        sum_tree.find_prefix_sum(expected, tree_layout, target),
    )


@settings(max_examples=4, deadline=None)
@given(
    capacity=st.sampled_from([5, 1000, 10_000]),
    branching=st.sampled_from([4, 32]),
    batch=st.sampled_from([1, 3, 32]),
    seed=st.integers(0, 2**16),
)
@example(capacity=10_000, branching=32, batch=32, seed=7)
@pytest.mark.parametrize("levels", ["match", "barrier"])
def test_kernel_update_with_kept_entries_equals_the_reference(
    levels, capacity, branching, batch, seed
):
    """A kept entry (``keep`` True) writes nothing, also where it shares a slot with a written
    one; any batch size (the kernel pads to a power of two)."""
    tree, tree_layout, _, _ = random_tree(capacity, branching, seed, 0.5)
    rng = np.random.default_rng(seed + 3)
    index = rng.choice(capacity, batch, replace=capacity < batch)
    keep = rng.random(batch) < 0.5
    if batch > 1:  # a kept entry before a written one of the same slot
        index[1], keep[0], keep[1] = index[0], True, False
    if batch > 3:  # and after one
        index[3], keep[2], keep[3] = index[2], False, True
    scaled = rng.lognormal(0.0, 2.0, batch).astype(np.float32)
    key = rng.random(batch).astype(np.float32)
    # written duplicates carry equal values
    for i in range(batch):
        first = np.flatnonzero(index == index[i])[0]
        scaled[i], key[i] = scaled[first], key[first]
    args = (
        jnp.asarray(index, jnp.int32),
        jnp.asarray(scaled),
        jnp.asarray(key),
        jnp.asarray(keep),
    )
    expected = jax.jit(sum_tree.update, static_argnums=1)(tree, tree_layout, *args)
    got = kernel_update(jnp.array(tree), tree_layout, *args, levels=levels)
    assert_same_tree(got, expected, tree_layout)


def test_an_unknown_levels_setting_is_refused():
    tree_layout = sum_tree.layout(8, 2)
    slots = jnp.zeros((2,), jnp.int32)
    ones = jnp.ones((2,), jnp.float32)
    with pytest.raises(ValueError) as refused:
        kernel_update(sum_tree.init(tree_layout), tree_layout, slots, ones, ones, levels="scan")
    first_line = str(refused.value).splitlines()[0]  # jax appends a note on its traceback
    assert first_line == "levels='scan' is not allowed; expected match or barrier"


@pytest.mark.parametrize("levels", ["match", "barrier"])
def test_kernel_update_keeps_denormal_keys_and_leaves_its_input_valid(levels):
    """Eviction keys down to float32's smallest denormal are stored bit for bit, in the leaves
    and in the (TD_MIN, TD_ARGMIN) of every ancestor, as the reference's scatter stores them (a
    masked float sum would flush them to 0); and the input tree is still readable afterwards."""
    tree_layout = sum_tree.layout(40, 4)
    tree = sum_tree.init(tree_layout)
    tiny = np.float32(1.4e-45)  # the smallest denormal
    index = jnp.asarray([3, 17, 38, 20], jnp.int32)
    scaled = jnp.asarray([1.0, 2.0, 0.5, 3.0], jnp.float32)
    key = jnp.asarray([tiny, 2 * tiny, 1e-39, 0.25], jnp.float32)
    expected = jax.jit(sum_tree.update, static_argnums=1)(tree, tree_layout, index, scaled, key)
    got = kernel_update(tree, tree_layout, index, scaled, key, levels=levels)
    assert_same_tree(got, expected, tree_layout)
    assert np.asarray(sum_tree.root(got))[sum_tree.TD_MIN] == tiny
    assert int(sum_tree.pointer(got)) == 3
    np.testing.assert_array_equal(np.asarray(tree), np.asarray(sum_tree.init(tree_layout)))


@pytest.mark.parametrize("levels", ["match", "barrier"])
def test_a_write_larger_than_a_block_runs_in_blocks_and_equals_the_reference(levels):
    """More entries than `WRITE_BLOCK`: written block after block, with duplicates and kept
    entries across blocks, the tree equals the reference's."""
    capacity, batch = 500, 2 * tree_walk.WRITE_BLOCK + 37
    tree, tree_layout, _, _ = random_tree(capacity, 8, 11, 0.5)
    rng = np.random.default_rng(12)
    index = rng.integers(0, capacity, batch)
    index[-1] = index[0]  # a duplicate in another block
    keep = rng.random(batch) < 0.2
    table = rng.lognormal(0.0, 2.0, capacity).astype(np.float32)  # duplicates: equal values
    args = (
        jnp.asarray(index, jnp.int32),
        jnp.asarray(table[index]),
        jnp.asarray(table[index] / 2),
        jnp.asarray(keep),
    )
    expected = jax.jit(sum_tree.update, static_argnums=1)(tree, tree_layout, *args)
    got = kernel_update(tree, tree_layout, *args, levels=levels)
    assert_same_tree(got, expected, tree_layout)


@settings(max_examples=4, deadline=None)
@given(
    capacity=st.sampled_from([1, 37, 1000]),
    batch=st.sampled_from([1, 5, 32, tree_walk.WRITE_BLOCK + 9]),
    seed=st.integers(0, 2**16),
)
@example(capacity=37, batch=tree_walk.WRITE_BLOCK + 9, seed=3)  # two blocks
@pytest.mark.parametrize("levels", ["match", "barrier"])
def test_kernel_update_writes_the_slot_arrays_rows(levels, capacity, batch, seed):
    """The rows of other slot arrays (float32 [N, 3], int32 [N], uint32 [N, 2], bool [N])
    written at the tree's slots in the same kernel: each array equals
    ``array.at[index].set(row)`` where not kept, bit for bit (a denormal and a NaN payload
    included), and the tree the reference's."""
    tree, tree_layout, _, _ = random_tree(capacity, 4, seed, 0.5)
    rng = np.random.default_rng(seed + 5)
    index = rng.integers(0, capacity, batch)
    keep = rng.random(batch) < 0.3
    scaled = rng.lognormal(0.0, 2.0, capacity).astype(np.float32)[index]
    arrays = (
        rng.normal(size=(capacity, 3)).astype(np.float32),
        rng.integers(-9, 9, capacity).astype(np.int32),
        rng.integers(0, 2**32, (capacity, 2), dtype=np.uint32),
        rng.random(capacity) < 0.5,
    )
    # duplicates carry equal rows: rows drawn per slot
    tables = (
        rng.normal(size=(capacity, 3)).astype(np.float32),
        rng.integers(-9, 9, capacity).astype(np.int32),
        rng.integers(0, 2**32, (capacity, 2), dtype=np.uint32),
        rng.random(capacity) < 0.5,
    )
    tables[0][0] = [np.float32(1.4e-45), np.float32(np.nan), -0.0]
    rows = tuple(table[index] for table in tables)
    args = (jnp.asarray(index, jnp.int32), jnp.asarray(scaled), jnp.asarray(scaled / 3))
    keep = jnp.asarray(keep)
    expected = jax.jit(sum_tree.update, static_argnums=1)(tree, tree_layout, *args, keep)
    got, written = kernel_update(
        jnp.array(tree),
        tree_layout,
        *args,
        keep,
        levels=levels,
        arrays=tuple(jnp.asarray(a) for a in arrays),
        rows=tuple(jnp.asarray(r) for r in rows),
    )
    assert_same_tree(got, expected, tree_layout)
    dropped = np.where(np.asarray(keep), capacity, index)
    for array, row, out in zip(arrays, rows, written, strict=True):
        want = jnp.asarray(array).at[dropped].set(jnp.asarray(row), mode="drop")
        assert out.dtype == array.dtype and out.shape == array.shape
        if out.dtype == jnp.bool_:
            np.testing.assert_array_equal(out, want)
        else:
            np.testing.assert_array_equal(
                jax.lax.bitcast_convert_type(out, jnp.int32),
                jax.lax.bitcast_convert_type(want, jnp.int32),
            )


def test_kernel_update_refuses_a_slot_array_it_cannot_write():
    tree_layout = sum_tree.layout(8, 2)
    slots = jnp.zeros((2,), jnp.int32)
    ones = jnp.ones((2,), jnp.float32)
    level = jnp.zeros((8,), jnp.int8)
    with pytest.raises(ValueError) as refused:
        kernel_update(
            sum_tree.init(tree_layout),
            tree_layout,
            slots,
            ones,
            ones,
            arrays=(level,),
            rows=(level[:2],),
        )
    assert str(refused.value).splitlines()[0] == (
        "a slot array of int8[8] is not written by the kernel: its dtype must be one of "
        "float32, int32, uint32, bool and a slot at most 64 values"
    )


def test_kernel_update_refuses_rows_of_another_shape():
    """Rows pack into the kernel's entries by their slot width: one of another shape would
    shift every later column, so it is refused."""
    tree_layout = sum_tree.layout(8, 2)
    slots = jnp.zeros((2,), jnp.int32)
    ones = jnp.ones((2,), jnp.float32)
    obs = jnp.zeros((8, 4), jnp.float32)
    with pytest.raises(ValueError) as refused:
        kernel_update(
            sum_tree.init(tree_layout), tree_layout, slots, ones, ones, arrays=(obs,), rows=(ones,)
        )
    assert str(refused.value) == (
        "rows of shape [2] for a slot array of shape [8, 4] and 2 entries; expected [2, 4]"
    )


@pytest.mark.parametrize("kernels", ["jax", "pallas"])
def test_update_with_rows_writes_every_array_on_either_path(kernels):
    """`sum_tree.update_with_rows`: the kernel's arrays and the ones XLA writes beside it
    (int8; more than MAX_ROW_WIDTH values a slot) end as ``array.at[index].set(row)``."""
    tree_layout = sum_tree.layout(20, 4, kernels)
    tree = sum_tree.init(tree_layout)
    index = jnp.asarray([3, 7, 3, 19], jnp.int32)
    keep = jnp.asarray([False, True, False, False])
    scaled = jnp.asarray([1.0, 2.0, 1.0, 4.0], jnp.float32)
    arrays = (jnp.zeros((20, 2)), jnp.zeros((20,), jnp.int8), jnp.zeros((20, 65), jnp.int32))
    rows = (
        jnp.asarray([[1.0, 2.0], [3.0, 4.0], [1.0, 2.0], [5.0, 6.0]]),
        jnp.asarray([7, -3, 7, 1], jnp.int8),
        jnp.arange(4 * 65, dtype=jnp.int32).reshape(4, 65).at[2].set(jnp.arange(65)),
    )
    rows = (rows[0], rows[1], rows[2].at[0].set(rows[2][2]))  # slot 3's duplicates equal
    got_tree, got = jax.jit(sum_tree.update_with_rows, static_argnums=1)(
        tree, tree_layout, index, scaled, scaled, keep, arrays, rows
    )
    want_tree = sum_tree.update(tree, sum_tree.layout(20, 4), index, scaled, scaled, keep)
    assert_same_tree(got_tree, want_tree, tree_layout)
    dropped = jnp.where(keep, 20, index)
    for array, row, out in zip(arrays, rows, got, strict=True):
        np.testing.assert_array_equal(out, array.at[dropped].set(row, mode="drop"))
