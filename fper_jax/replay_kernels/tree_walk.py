"""The sum tree's sample walk (`sum_tree.find_prefix_sum`) as one Pallas kernel.

The pure-JAX walk is ``depth`` gathers of [B, K] children plus a handful of small kernels per
level; here the whole walk of a batch, every level of every draw, is one kernel: each draw
loads the K sums of the node it is in, picks the child by the same rule as the reference
(first child whose inclusive prefix exceeds the target, never one of zero mass) and moves
down. Same layout, same float32 operations in the same order, so the indices are bit-equal
to the reference's (tested in interpret mode on the CPU). Not wired into the buffer: that, and
the GPU lowering and timing, are for the lead (issue 22).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

from fper_jax.replay.sum_tree import SUM, TreeLayout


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
