"""The K-ary sum / min / argmin trees against numpy."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fper_jax.replay import sum_tree
from fper_jax.replay.sum_tree import MIN, SUM, TD_ARGMIN, TD_MIN
from tests.replay.kernels import KERNELS, supported

LAYOUTS = [
    (c, k)
    for c, k in [(1, 2), (5, 2), (7, 3), (10, 32), (33, 4), (1000, 32), (1024, 2)]
    if supported(k)
]


def assert_invariants(tree, tree_layout):
    """Every internal node is the reduction of its K children in every channel; padding holds
    the identities."""
    tree = np.asarray(tree, np.float64)
    k = tree_layout.branching
    identity = np.asarray(sum_tree.IDENTITY)
    for level in range(tree_layout.depth):
        start = tree_layout.offsets[level + 1]
        children = tree[start : start + tree_layout.level_sizes[level + 1]].reshape(-1, k, 4)
        level_nodes = tree[tree_layout.offsets[level] :][: tree_layout.level_sizes[level]]
        parents, padding = level_nodes[: len(children)], level_nodes[len(children) :]
        assert np.all(padding == identity)
        np.testing.assert_allclose(parents[:, SUM], children[:, :, SUM].sum(1), rtol=1e-6)
        np.testing.assert_array_equal(parents[:, MIN], children[:, :, MIN].min(1))
        best = np.argmin(children[:, :, TD_MIN], axis=1)
        rows = np.arange(len(children))
        np.testing.assert_array_equal(parents[:, TD_MIN], children[rows, best, TD_MIN])
        np.testing.assert_array_equal(parents[:, TD_ARGMIN], children[rows, best, TD_ARGMIN])


@pytest.mark.parametrize(("capacity", "branching"), LAYOUTS)
def test_layout_covers_capacity(capacity, branching):
    tree_layout = sum_tree.layout(capacity, branching, kernels=KERNELS)
    assert tree_layout.level_sizes[0] == 1
    assert tree_layout.level_sizes[-1] >= capacity
    assert tree_layout.level_sizes[-1] - capacity < branching
    assert tree_layout.size == tree_layout.offsets[-1] + tree_layout.level_sizes[-1]
    for level in range(1, tree_layout.depth + 1):
        # K stored children for each parent that covers a real leaf
        assert tree_layout.level_sizes[level] % branching == 0
        assert tree_layout.level_sizes[level] // branching <= tree_layout.level_sizes[level - 1]
        assert (tree_layout.level_sizes[level] // branching - 1) * branching ** (
            tree_layout.depth - level + 1
        ) < capacity


@pytest.mark.parametrize("bad", [0, -3, 2.5])
def test_layout_rejects_bad_capacity(bad):
    with pytest.raises(ValueError, match="capacity"):
        sum_tree.layout(bad)


def test_layout_rejects_bad_branching():
    with pytest.raises(ValueError, match="branching"):
        sum_tree.layout(10, 1)


@pytest.mark.parametrize(("capacity", "branching"), LAYOUTS)
def test_batched_updates_match_numpy(capacity, branching):
    tree_layout = sum_tree.layout(capacity, branching, kernels=KERNELS)
    rng = np.random.default_rng(capacity * 31 + branching)
    tree = sum_tree.init(tree_layout)
    scaled_ref = np.zeros(capacity)
    td_ref = np.full(capacity, np.inf)
    update = jax.jit(lambda t, i, p, d: sum_tree.update(t, tree_layout, i, p, d))
    for _ in range(20):
        index = rng.integers(0, capacity, size=8)  # duplicates are frequent
        # duplicates must carry equal values: the values are a function of the index here
        scaled = (rng.random(capacity).astype(np.float32) + 0.01)[index]
        td_abs = rng.choice([0.5, 1.0, 2.0], capacity).astype(np.float32)[index]  # many ties
        tree = update(tree, index, scaled, td_abs)
        scaled_ref[index] = scaled
        td_ref[index] = td_abs
        assert_invariants(tree, tree_layout)
        got = np.asarray(sum_tree.leaves(tree, tree_layout))
        np.testing.assert_array_equal(got[:, SUM], scaled_ref.astype(np.float32))
        top = np.asarray(sum_tree.root(tree))
        np.testing.assert_allclose(top[SUM], scaled_ref.sum(), rtol=1e-6)
        filled = scaled_ref > 0
        assert top[MIN] == np.float32(scaled_ref[filled].min())
        assert top[TD_MIN] == td_ref.min()
        assert int(sum_tree.pointer(tree)) == int(np.argmin(td_ref))  # lowest slot among ties


def test_pointer_breaks_ties_at_lowest_index():
    tree_layout = sum_tree.layout(20, 4, kernels=KERNELS)
    ones = jnp.ones(20)
    tree = sum_tree.update(sum_tree.init(tree_layout), tree_layout, jnp.arange(20), ones, ones * 3)
    assert int(sum_tree.pointer(tree)) == 0
    tree = sum_tree.update(tree, tree_layout, jnp.array([17, 6]), jnp.ones(2), jnp.ones(2))
    assert int(sum_tree.pointer(tree)) == 6
    assert float(sum_tree.root(tree)[TD_MIN]) == 1.0


def test_root_does_not_drift_after_a_million_updates():
    """10^6 random float32 leaf writes; the root stays the float64 sum of the leaves."""
    capacity, batch, n_batches = 10_000, 250, 4_000
    tree_layout = sum_tree.layout(capacity, kernels=KERNELS)

    def body(tree, key):
        k_idx, k_val, k_scale = jax.random.split(key, 3)
        index = jax.random.randint(k_idx, (batch,), 0, capacity)
        # values over many orders of magnitude; duplicates get equal values via a per-slot table
        table = jax.random.uniform(k_val, (capacity,)) * 10.0 ** jax.random.uniform(
            k_scale, (capacity,), minval=-4.0, maxval=4.0
        )
        return sum_tree.update(tree, tree_layout, index, table[index], table[index]), None

    keys = jax.random.split(jax.random.PRNGKey(0), n_batches)
    tree, _ = jax.jit(lambda t: jax.lax.scan(body, t, keys))(sum_tree.init(tree_layout))
    leaves = np.asarray(sum_tree.leaves(tree, tree_layout)[:, SUM], np.float64)
    np.testing.assert_allclose(float(sum_tree.root(tree)[SUM]), leaves.sum(), rtol=1e-5)
    assert_invariants(tree, tree_layout)


def filled_tree(tree_layout, scaled):
    index = jnp.arange(tree_layout.capacity)
    values = jnp.asarray(scaled, jnp.float32)
    return sum_tree.update(sum_tree.init(tree_layout), tree_layout, index, values, values)


@pytest.mark.parametrize(("capacity", "branching"), [(7, 2), (100, 32), (1000, 8)])
def test_prefix_sum_matches_searchsorted(capacity, branching):
    tree_layout = sum_tree.layout(capacity, branching, kernels=KERNELS)
    rng = np.random.default_rng(7)
    leaves = rng.random(capacity).astype(np.float32)
    leaves[rng.random(capacity) < 0.3] = 0.0  # zero-mass slots must never be returned
    leaves[0] = 0.0
    tree = filled_tree(tree_layout, leaves)
    cumulative = np.cumsum(leaves.astype(np.float64))
    # targets away from the float32 boundaries, where rounding may decide either way
    targets = rng.random(2000) * cumulative[-1]
    gaps = np.abs(targets[:, None] - cumulative[None, :]).min(axis=1)
    targets = targets[gaps > 1e-4 * cumulative[-1]]
    found = np.asarray(
        sum_tree.find_prefix_sum(tree, tree_layout, jnp.asarray(targets, jnp.float32))
    )
    expected = np.searchsorted(cumulative, targets, side="right")
    np.testing.assert_array_equal(found, expected)
    assert np.all(leaves[found] > 0)


def test_prefix_sum_at_or_past_total_lands_on_last_positive_leaf():
    tree_layout = sum_tree.layout(10, 4, kernels=KERNELS)
    leaves = jnp.array([0.5, 0.0, 2.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    tree = filled_tree(tree_layout, leaves)
    total = float(sum_tree.root(tree)[SUM])
    found = sum_tree.find_prefix_sum(tree, tree_layout, jnp.array([total, total * 1.01, 0.0]))
    np.testing.assert_array_equal(np.asarray(found), [4, 4, 0])
