"""Flat-array K-ary segment trees: sum of p^alpha, min of p^alpha, argmin of |td|.

A tree over ``capacity`` leaves is one flat array holding its levels top to bottom. Level 0 is
the root; the nodes of level ``l + 1`` are the children of level ``l``, ``branching`` per parent,
so node ``j`` of level ``l`` owns children ``j * K .. j * K + K - 1`` of level ``l + 1``. Slots
past ``capacity`` hold the reduction's identity (0 for sums, +inf for minima) and never change.

Every write recomputes each touched ancestor from its ``K`` children, level by level, so a node
always equals the reduction of its children: duplicates in a batch write identical values and
float32 sums never drift (flashbax #51, #52). With the static depth unrolled in Python and
``jnp.where`` for every choice, one call is ``depth`` gathers and scatters of ``B`` rows and no
control flow, which is what a scanned GPU step wants (see PERF_FACTS.md): O(B K log_K N).

A wide tree (K = 32 by default) is three levels deep at N = 1e4 and four at N = 1e6, instead of
14 and 20 for a binary one. ``branching=2`` gives the classic binary sum-tree.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

DEFAULT_BRANCHING = 32


@dataclasses.dataclass(frozen=True)
class TreeLayout:
    """Static shape of a K-ary tree over ``capacity`` leaves (hashable, never traced).

    Attributes:
      capacity: number of real leaves N.
      branching: children per internal node K (>= 2).
      level_sizes: number of stored nodes per level, root first; the last is the leaf level.
      offsets: start of each level in the flat array.
    """

    capacity: int
    branching: int
    level_sizes: tuple[int, ...]
    offsets: tuple[int, ...]

    @property
    def depth(self) -> int:
        """Number of parent-child steps between the root and the leaves."""
        return len(self.level_sizes) - 1

    @property
    def size(self) -> int:
        """Length of the flat array."""
        return self.offsets[-1] + self.level_sizes[-1]

    @property
    def leaf_offset(self) -> int:
        return self.offsets[-1]


def layout(capacity: int, branching: int = DEFAULT_BRANCHING) -> TreeLayout:
    """Computes the static layout of a tree over ``capacity`` leaves.

    Args:
      capacity: number of leaves, any integer >= 1 (not only powers of ``branching``).
      branching: children per node, >= 2.

    Returns:
      The ``TreeLayout``; level ``l`` stores ``K`` slots for each node of level ``l - 1``.
    """
    if not isinstance(capacity, int) or capacity < 1:
        raise ValueError(f"capacity must be a positive int, got {capacity!r}")
    if not isinstance(branching, int) or branching < 2:
        raise ValueError(f"branching must be an int >= 2, got {branching!r}")
    depth = max(1, math.ceil(math.log(capacity, branching) - 1e-9))
    while branching**depth < capacity:
        depth += 1
    # nodes[l]: how many nodes of level l cover a real leaf.
    nodes = [math.ceil(capacity / branching ** (depth - level)) for level in range(depth + 1)]
    level_sizes = (1,) + tuple(nodes[level - 1] * branching for level in range(1, depth + 1))
    offsets = tuple(int(sum(level_sizes[:level])) for level in range(depth + 1))
    return TreeLayout(capacity, branching, level_sizes, offsets)


def init(tree_layout: TreeLayout, identity: float, dtype=jnp.float32) -> jax.Array:
    """An empty tree: every node holds ``identity`` (0.0 for a sum-tree, inf for a min-tree).

    Returns:
      [tree_layout.size] array.
    """
    return jnp.full((tree_layout.size,), identity, dtype)


def _children(tree_layout: TreeLayout, level: int, node: jax.Array) -> jax.Array:
    """Flat positions [B, K] of the children (at ``level + 1``) of ``node`` [B] (at ``level``)."""
    k = tree_layout.branching
    return tree_layout.offsets[level + 1] + node[:, None] * k + jnp.arange(k)


def leaves(tree: jax.Array, tree_layout: TreeLayout) -> jax.Array:
    """The N real leaves, [capacity]."""
    start = tree_layout.leaf_offset
    return tree[start : start + tree_layout.capacity]


def root(tree: jax.Array) -> jax.Array:
    """The reduction over all leaves, a scalar."""
    return tree[0]


def _at_least_two_rows(index, value):
    """A one-row scatter lowers to a dynamic-update-slice, after which XLA copies the whole
    array at every level; a duplicated row (equal values, so harmless) keeps it in place."""
    if index.shape[0] == 1:
        return jnp.concatenate([index, index]), jnp.concatenate([value, value])
    return index, value


def _update(tree, tree_layout, index, value, reduce_children):
    index, value = _at_least_two_rows(index, value)
    tree = tree.at[tree_layout.leaf_offset + index].set(value)
    node = index
    for level in range(tree_layout.depth - 1, -1, -1):
        node = node // tree_layout.branching
        reduced = reduce_children(tree[_children(tree_layout, level, node)])
        tree = tree.at[tree_layout.offsets[level] + node].set(reduced)
    return tree


def update_sum(
    tree: jax.Array, tree_layout: TreeLayout, index: jax.Array, value: jax.Array
) -> jax.Array:
    """Writes ``value`` at leaves ``index`` and recomputes every touched ancestor as a sum.

    Args:
      tree: [tree_layout.size] float array.
      tree_layout: its static layout.
      index: [B] int leaf indices in [0, capacity); duplicates must carry equal values.
      value: [B] new leaf values (>= 0).

    Returns:
      The new tree; each touched internal node is the float sum of its children.
    """
    return _update(tree, tree_layout, index, value, lambda c: jnp.sum(c, axis=-1))


def update_min(
    tree: jax.Array, tree_layout: TreeLayout, index: jax.Array, value: jax.Array
) -> jax.Array:
    """As ``update_sum``, with each touched ancestor the minimum of its children."""
    return _update(tree, tree_layout, index, value, lambda c: jnp.min(c, axis=-1))


def init_argmin(tree_layout: TreeLayout) -> tuple[jax.Array, jax.Array]:
    """An empty argmin tree: (values [size] all +inf, leaf index [size] int32 all 0)."""
    return init(tree_layout, jnp.inf), jnp.zeros((tree_layout.size,), jnp.int32)


def update_argmin(
    values: jax.Array,
    argmins: jax.Array,
    tree_layout: TreeLayout,
    index: jax.Array,
    value: jax.Array,
) -> tuple[jax.Array, jax.Array]:
    """Writes ``value`` at leaves ``index`` of a min-tree that also tracks where the min is.

    Args:
      values: [size] float, each node the minimum over its subtree's leaves.
      argmins: [size] int32, each node the leaf index holding that minimum (the lowest index
        among ties).
      tree_layout: static layout.
      index: [B] leaf indices; duplicates must carry equal values.
      value: [B] new leaf values.

    Returns:
      (values, argmins) with every touched ancestor recomputed from its children.
    """
    index, value = _at_least_two_rows(index, value)
    values = values.at[tree_layout.leaf_offset + index].set(value)
    argmins = argmins.at[tree_layout.leaf_offset + index].set(index.astype(jnp.int32))
    node = index
    for level in range(tree_layout.depth - 1, -1, -1):
        node = node // tree_layout.branching
        children = _children(tree_layout, level, node)
        child_values = values[children]
        best = jnp.argmin(child_values, axis=-1)
        best_pos = jnp.take_along_axis(children, best[:, None], axis=-1)[:, 0]
        parent = tree_layout.offsets[level] + node
        values = values.at[parent].set(values[best_pos])
        argmins = argmins.at[parent].set(argmins[best_pos])
    return values, argmins


def find_prefix_sum(tree: jax.Array, tree_layout: TreeLayout, target: jax.Array) -> jax.Array:
    """Batched prefix-sum descent: for each target u, the leaf i with S(i-1) <= u < S(i).

    S(i) is the inclusive prefix sum of the leaves. Each draw only enters children of positive
    mass, so a target at or past the total (float rounding) still lands on the last leaf of
    positive mass, never on an empty or zero leaf; for u uniform in [0, total) the leaf is i with
    probability leaf_i / total.

    Args:
      tree: [size] sum-tree with a positive root.
      tree_layout: static layout.
      target: [B] float targets in [0, root).

    Returns:
      [B] int32 leaf indices.
    """
    node = jnp.zeros(target.shape, jnp.int32)
    remaining = target
    for level in range(tree_layout.depth):
        child_mass = tree[_children(tree_layout, level, node)]
        inclusive = jnp.cumsum(child_mass, axis=-1)
        # first child whose inclusive prefix exceeds the target, but never one of zero mass
        below = jnp.sum(inclusive <= remaining[:, None], axis=-1)
        k = tree_layout.branching
        last_positive = k - 1 - jnp.argmax((child_mass > 0)[:, ::-1], axis=-1)
        child = jnp.minimum(below, last_positive)
        exclusive = jnp.take_along_axis(inclusive - child_mass, child[:, None], axis=-1)[:, 0]
        remaining = jnp.maximum(remaining - exclusive, 0.0)
        node = node * k + child.astype(jnp.int32)
    return node
