"""The sum tree's sample walk (`sum_tree.find_prefix_sum`) and batch write (`sum_tree.update`),
each as one Pallas kernel.

The pure-JAX walk is ``depth`` gathers of [B, K] children plus a handful of small kernels per
level; here the whole walk of a batch, every level of every draw, is one kernel: each draw
loads the K sums of the node it is in, picks the child by the same rule as the reference
(first child whose inclusive prefix exceeds the target, never one of zero mass) and moves
down. Same layout, same float32 operations in the same order, so the indices are bit-equal
to the reference's (tested in interpret mode on the CPU). The write takes the B entries in
order: each writes its leaf row and recomputes its ancestors from their K children, bottom up,
in place; the last entry below a node recomputes it after every write below it, so the tree
ends as the reference's (a node is the reduction of its children). Not wired into the buffer:
that, and the GPU lowering and timing, are for the lead (issue 22).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

from fper_jax.replay.sum_tree import MIN, SUM, TD_ARGMIN, TD_MIN, TreeLayout


def _walk_kernel(tree_ref, target_ref, out_ref, *, offsets, depth, branching):
    """tree_ref [size, 4] float32, target_ref [B] float32 -> out_ref [B] int32 leaf indices."""
    k = branching
    positions = jnp.arange(k)

    def draw(i, carry):
        remaining = target_ref[i]
        node = jnp.zeros((), jnp.int32)
        for level in range(depth):
            start = offsets[level + 1] + node * k
            child_mass = tree_ref[pl.ds(start, k), :][:, SUM]
            inclusive = jnp.cumsum(child_mass)
            below = jnp.sum((inclusive <= remaining).astype(jnp.int32))
            last_positive = k - 1 - jnp.argmax((child_mass > 0)[::-1])
            child = jnp.minimum(below, last_positive).astype(jnp.int32)
            # the exclusive prefix of the chosen child, as a masked sum (exact: one term)
            exclusive = jnp.sum(jnp.where(positions == child, inclusive - child_mass, 0.0))
            remaining = jnp.maximum(remaining - exclusive, 0.0)
            node = node * k + child
        out_ref[i] = node
        return carry

    jax.lax.fori_loop(0, target_ref.shape[0], draw, 0)


@functools.partial(jax.jit, static_argnames=("tree_layout", "interpret"))
def find_prefix_sum(
    tree: jax.Array, tree_layout: TreeLayout, target: jax.Array, interpret: bool = True
) -> jax.Array:
    """`sum_tree.find_prefix_sum` in one Pallas kernel: for each target u, the leaf i with
    S(i-1) <= u < S(i) (never a leaf of zero mass).

    Args:
      tree: [size, 4] float32 with a positive total.
      tree_layout: its static layout.
      target: [B] float32 targets in [0, total).
      interpret: run the kernel in Pallas' interpreter (the CPU; default) or compile it for
        the backend (GPU: untested here).

    Returns:
      [B] int32 leaf indices, equal to ``sum_tree.find_prefix_sum(tree, tree_layout, target)``.
    """
    kernel = functools.partial(
        _walk_kernel,
        offsets=tree_layout.offsets,
        depth=tree_layout.depth,
        branching=tree_layout.branching,
    )
    return pl.pallas_call(
        kernel,
        out_shape=jax.ShapeDtypeStruct(target.shape, jnp.int32),
        interpret=interpret,
    )(tree, target.astype(jnp.float32))


def _reduce_children(children: jax.Array) -> jax.Array:
    """[K, 4] children -> [4] parent: sum, min, and the (TD_MIN, TD_ARGMIN) of the child of
    lowest TD_MIN (first among ties), as `sum_tree`'s reduction."""
    best = jnp.argmin(children[:, TD_MIN])
    hit = (jnp.arange(children.shape[0]) == best)[:, None]
    best_row = jnp.sum(jnp.where(hit, children, 0.0), axis=0)  # exact: one nonzero term
    return jnp.stack(
        [
            jnp.sum(children[:, SUM]),
            jnp.min(children[:, MIN]),
            best_row[TD_MIN],
            best_row[TD_ARGMIN],
        ]
    )


def _update_kernel(
    tree_in_ref, index_ref, scaled_ref, key_ref, tree_ref, *, offsets, depth, branching
):
    """Writes B leaves of ``tree_ref`` (aliased to ``tree_in_ref``) and their ancestors."""
    del tree_in_ref  # the same buffer as tree_ref
    k = branching

    def write(i, carry):
        slot = index_ref[i]
        row = jnp.stack([scaled_ref[i], scaled_ref[i], key_ref[i], slot.astype(jnp.float32)])
        tree_ref[pl.ds(offsets[-1] + slot, 1), :] = row[None, :]
        node = slot
        for level in range(depth - 1, -1, -1):
            node = node // k
            children = tree_ref[pl.ds(offsets[level + 1] + node * k, k), :]
            tree_ref[pl.ds(offsets[level] + node, 1), :] = _reduce_children(children)[None, :]
        return carry

    jax.lax.fori_loop(0, index_ref.shape[0], write, 0)


@functools.partial(jax.jit, static_argnames=("tree_layout", "interpret"), donate_argnums=0)
def update(
    tree: jax.Array,
    tree_layout: TreeLayout,
    index: jax.Array,
    scaled: jax.Array,
    key: jax.Array,
    interpret: bool = True,
) -> jax.Array:
    """`sum_tree.update` in one Pallas kernel, in place (``tree`` is donated and aliased).

    Args:
      tree: [size, 4] float32.
      tree_layout: its static layout.
      index: [B] int slots in [0, capacity); duplicates must carry equal values.
      scaled: [B] p^alpha (> 0) of those slots.
      key: [B] eviction keys of those slots.
      interpret: the Pallas interpreter (CPU; default) or a compiled kernel (GPU: untested).

    Returns:
      The new tree, equal to ``sum_tree.update(tree, tree_layout, index, scaled, key)``.
    """
    kernel = functools.partial(
        _update_kernel,
        offsets=tree_layout.offsets,
        depth=tree_layout.depth,
        branching=tree_layout.branching,
    )
    return pl.pallas_call(
        kernel,
        out_shape=jax.ShapeDtypeStruct(tree.shape, tree.dtype),
        input_output_aliases={0: 0},
        interpret=interpret,
    )(
        tree,
        index.astype(jnp.int32),
        scaled.astype(tree.dtype),
        key.astype(tree.dtype),
    )
