"""The sum tree's sample walk (`sum_tree.find_prefix_sum`) and batch write (`sum_tree.update`),
each as one Pallas kernel: the write one program for the whole batch, the walk one program per
block of draws.

The pure-JAX walk is ``depth`` gathers of [B, K] children plus a few small kernels per level,
and the write ``depth + 1`` scatters with a gather and a reduction before each; at one run on a
GPU each of those is a kernel launch. Here the walk of a batch (every level of every draw) is
one kernel, and the write (the B leaves and all their ancestors) another:

- walk: each level gathers the [B, K] children sums of the B current nodes and picks each
  draw's child by the reference's rule (first child whose inclusive prefix exceeds the target,
  never one of zero mass); draws are independent, so a grid of programs takes blocks of
  ``WALK_BLOCK`` draws, and the compiled program is the same for any B above that (one
  program's [B, K] tensors would grow its Triton compile with B);
- write: stores the B leaf rows (an entry that ``keep`` leaves stores its slot's row as it
  ends) and, at the same slots, the rows of any other slot arrays given (a buffer's priorities,
  counts and items: one kernel instead of a scatter each), then per level, bottom up,
  recomputes the parents of the nodes touched below from their K children, read back from
  memory after a barrier between a level's stores and the next level's loads ([B, K] tensors;
  duplicates carry equal values, so their stores are harmless). ``levels="match"`` instead
  takes a child touched at the level below from the values this program computed for it (the
  last of the B entries that touched it), with no barrier: a [B, K, B] tensor per level, a much
  larger program for Triton to compile (the same tree).

Same layout and float32 operations as the reference: in Pallas' interpreter (the CPU) the
walk's leaves are bit-equal to `sum_tree`'s, and a write's tree too but for the sums, which
XLA may add in another order (within depth * K ulps; tested). Compiled for a GPU (Triton) the
walk's sums may be added in another order as well, so a draw at a prefix-sum boundary can
land on the neighbouring leaf. B is padded to a power of two (Triton's tensor shapes):
padded draws are dropped, padded writes masked; a write of more than ``WRITE_BLOCK`` entries
runs in blocks of that many, one program after the other, so its [B, B] matching stays small.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pltriton

from fper_jax.replay.sum_tree import MIN, SUM, TD_ARGMIN, TD_MIN, TreeLayout


def _padded(n: int) -> int:
    return max(2, pl.next_power_of_2(n))


def layout_statics(tree_layout: TreeLayout) -> dict:
    """The layout's levels as a kernel's static arguments (offsets, depth, branching)."""
    return dict(
        offsets=tree_layout.offsets, depth=tree_layout.depth, branching=tree_layout.branching
    )


def entry_columns(batch: int, values) -> jax.Array:
    """A kernel's packed entries, [batch, columns] int32 (one input, so XLA packs them in one
    kernel): each ``(x, dtype)`` of ``values`` cast to ``dtype`` (float32, int32, uint32 or
    bool), a scalar broadcast to every entry, as int32 bits (bool as 0 or 1), one column per
    value of an entry's row ([batch, ...] or, for a batch of 1, the row itself)."""

    def bits(x, dtype):
        x = jnp.asarray(x).astype(dtype)
        x = (jnp.broadcast_to(x, (batch,)) if x.ndim == 0 else x).reshape(batch, -1)
        if x.dtype == jnp.bool_:
            return x.astype(jnp.int32)
        return jax.lax.bitcast_convert_type(x, jnp.int32)

    return jnp.concatenate([bits(x, dtype) for x, dtype in values], axis=1)


def flat_slots(arrays) -> tuple[tuple[int, ...], list[jax.Array]]:
    """The values per slot of slot arrays [N, ...] and their [N, width] views."""
    widths = tuple(math.prod(array.shape[1:]) for array in arrays)
    flat = [a.reshape(a.shape[0], width) for a, width in zip(arrays, widths, strict=True)]
    return widths, flat


# Triton, not Mosaic GPU (JAX's default for a GPU's Pallas kernels): Mosaic GPU copies each
# whole block into shared memory, which the tree does not fit (the write wants 373 kB at N 1e4,
# K 8; an H100 block has 227 kB), and refuses the walk's copy; Triton reads and writes the tree
# in place with [B, K] gathers and scatters. The write is one program (a grid of 1) per call.
def triton_params(tree_layout: TreeLayout) -> pltriton.CompilerParams:
    """The replay kernels' Triton settings: the layout's warps, one pipeline stage."""
    return pltriton.CompilerParams(num_warps=tree_layout.warps, num_stages=1)


WALK_BLOCK = 32
"""Draws per program of the walk (B of the paper's DQN): [32, K] tensors per level."""

WRITE_BLOCK = 128
"""Most entries one program of the write takes (its slot matching is [B, B]); a larger batch
is written in blocks of this many, one program after the other (the same tree)."""


def _walk_kernel(tree_ref, target_ref, out_ref, *, offsets, depth, branching):
    """tree_ref [size, 4] float32, target_ref [B] float32 -> out_ref [B] int32 leaf indices."""
    out_ref[...] = walk(
        tree_ref, target_ref[...], offsets=offsets, depth=depth, branching=branching
    )


def walk(tree_ref, remaining, *, offsets, depth, branching):
    """The walk's body, inside a kernel: the [B] int32 leaves of the [B] float32 targets
    ``remaining`` (`find_prefix_sum`)."""
    k = branching
    positions = jnp.arange(k, dtype=jnp.int32)[None, :]
    node = jnp.zeros(remaining.shape, jnp.int32)
    for level in range(depth):
        child_mass = tree_ref[offsets[level + 1] + node[:, None] * k + positions, SUM]  # [B, K]
        inclusive = jnp.cumsum(child_mass, axis=1)
        below = jnp.sum((inclusive <= remaining[:, None]).astype(jnp.int32), axis=1)
        # the last child of positive mass; K - 1 where none has mass, as the reference (only
        # in an empty tree: the walk never enters a zero-mass child of a positive root)
        last_positive = jnp.max(jnp.where(child_mass > 0, positions, -1), axis=1)
        last_positive = jnp.where(last_positive < 0, k - 1, last_positive)
        child = jnp.minimum(below, last_positive)
        hit = positions == child[:, None]
        # the exclusive prefix of the chosen child, as a masked sum (exact: one term)
        exclusive = jnp.sum(jnp.where(hit, inclusive - child_mass, 0.0), axis=1)
        remaining = jnp.maximum(remaining - exclusive, 0.0)
        node = node * k + child
    return node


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
      interpret: run the kernel in Pallas' interpreter (the CPU; default) or compile it
        (a GPU, through Triton).

    Returns:
      [B] int32 leaf indices, equal to ``sum_tree.find_prefix_sum(tree, tree_layout, target)``.
    """
    batch = target.shape[0]
    padded = _padded(batch)
    block = min(padded, WALK_BLOCK)
    target = jnp.pad(target.astype(jnp.float32), (0, padded - batch))
    kernel = functools.partial(_walk_kernel, **layout_statics(tree_layout))
    draws = pl.BlockSpec((block,), lambda i: (i,))
    leaf = pl.pallas_call(
        kernel,
        out_shape=jax.ShapeDtypeStruct((padded,), jnp.int32),
        grid=(padded // block,),
        in_specs=[pl.BlockSpec(tree.shape, lambda i: (0, 0)), draws],
        out_specs=draws,
        interpret=interpret,
        compiler_params=triton_params(tree_layout),
    )(tree, target)
    return leaf[:batch]


def _pick(mask: jax.Array, values: jax.Array, axis: int) -> jax.Array:
    """The value of ``values`` (4-byte dtype) where ``mask`` holds along ``axis`` (at most one;
    0 where none), moved as int32 bits: float arithmetic (a masked float sum) would flush a
    denormal to 0."""
    bits = jax.lax.bitcast_convert_type(values, jnp.int32)
    picked = jnp.sum(jnp.where(mask, bits, 0), axis=axis)
    return jax.lax.bitcast_convert_type(picked, values.dtype)


def _reduce_children(children: list[jax.Array], positions: jax.Array) -> list[jax.Array]:
    """Four [B, K] channels of children -> four [B] channels of parents: sum, min, and the
    (TD_MIN, TD_ARGMIN) of the child of lowest TD_MIN (first among ties), as `sum_tree`."""
    best = jnp.argmin(children[TD_MIN], axis=1).astype(jnp.int32)
    hit = positions == best[:, None]
    return [
        jnp.sum(children[SUM], axis=1),
        jnp.min(children[MIN], axis=1),
        _pick(hit, children[TD_MIN], axis=1),
        _pick(hit, children[TD_ARGMIN], axis=1),
    ]


def _update_kernel(*refs, offsets, depth, branching, levels, interpret, widths):
    """Writes B leaves of the tree and their ancestors, and the B rows of ``len(widths)`` slot
    arrays at the same slots.

    refs: the tree [size, 4] and the slot arrays [N, width] (inputs, aliased to the outputs);
    the entries [B, 4 + sum(widths)] int32 (index, scaled and key as bits, write, then each
    array's new row as bits: one input, so XLA pads and packs them in one kernel); then the
    outputs. ``levels``: "match" takes the children this program wrote from its own values
    ([B, K, B] matching, no barrier); "barrier" reads them back from memory after a barrier
    between levels ([B, K] tensors only; the interpreter runs the program in order and needs
    none)."""
    entries_ref = refs[1 + len(widths)]
    tree_ref, *array_refs = refs[2 + len(widths) :]  # the inputs' buffers
    index = entries_ref[:, 0]
    columns = []
    column = 4
    for width in widths:
        columns.append([entries_ref[:, column + position] for position in range(width)])
        column += width
    write_slots(
        tree_ref,
        index,
        entries_ref[:, 3] != 0,
        entries_ref[:, 1],
        entries_ref[:, 2],
        array_refs,
        columns,
        offsets=offsets,
        depth=depth,
        branching=branching,
        levels=levels,
        interpret=interpret,
    )


def write_slots(
    tree_ref,
    index,
    write,
    scaled_bits,
    key_bits,
    array_refs,
    columns,
    *,
    offsets,
    depth,
    branching,
    levels,
    interpret,
):
    """The write's body, inside a kernel: stores the leaves at ``index`` [B] (int32 slots)
    where ``write`` [B] (bool; ``scaled_bits`` and ``key_bits`` [B] the new p^alpha and key as
    int32 bits) and the rows of ``array_refs`` [N, width] (``columns``: per array, its row's
    values as [B] int32 bits, one per position), then every ancestor, level by level (see
    `_update_kernel` for ``levels``).

    Returns:
      The [B] lane of the entry whose values each entry's slot ends with (-1: the slot is not
      written) and the root's four channels, each [B] (equal lanes).
    """
    k = branching
    positions = jnp.arange(k, dtype=jnp.int32)[None, :]
    lanes = jnp.arange(index.shape[0], dtype=jnp.int32)[None, None, :]
    index_bits = jax.lax.bitcast_convert_type(index.astype(jnp.float32), jnp.int32)
    written = [scaled_bits, scaled_bits, key_bits, index_bits]
    leaf = offsets[-1] + index
    # Every entry stores the row its slot ends with: that of the last written entry of the same
    # slot (as the reference's scatter), else the slot's old row. Entries of one slot then store
    # equal values (no masked store, which the interpreter would turn into a write of the old
    # row that can land after the new one).
    same_slot = (index[:, None] == index[None, :]) & write[None, :]  # [B, B]
    writer = jnp.max(jnp.where(same_slot, lanes[0], -1), axis=1)  # [B], -1: slot not written
    pick = lanes[0] == writer[:, None]

    def stored_row(bits, old):
        new = _pick(pick, bits[None, :], axis=1)
        new = new != 0 if old.dtype == jnp.bool_ else jax.lax.bitcast_convert_type(new, old.dtype)
        return jnp.where(writer >= 0, new, old)

    values = [stored_row(bits, tree_ref[leaf, channel]) for channel, bits in enumerate(written)]
    for channel, value in enumerate(values):
        tree_ref[leaf, channel] = value
    for array_ref, bits in zip(array_refs, columns, strict=True):
        for position, row_bits in enumerate(bits):
            array_ref[index, position] = stored_row(row_bits, array_ref[index, position])
    # touched[b]: the node of the level below whose new values this program holds (-1: none)
    touched = jnp.where(writer >= 0, index, -1)
    node = index
    for level in range(depth - 1, -1, -1):
        node = node // k
        child = node[:, None] * k + positions  # [B, K] within level + 1
        if levels == "barrier":
            if not interpret:
                pltriton.debug_barrier()  # the level below's stores, seen by every thread
            children = [tree_ref[offsets[level + 1] + child, channel] for channel in range(4)]
        else:
            match = child[:, :, None] == touched[None, None, :]  # [B, K, B]
            # the last entry that touched the child, as the reference's scatter keeps the last
            # write (written duplicates carry equal values anyway)
            last = jnp.max(jnp.where(match, lanes, -1), axis=2)  # [B, K], -1: not touched
            pick_child = lanes == last[:, :, None]
            children = []
            for channel in range(4):
                stored = tree_ref[offsets[level + 1] + child, channel]
                mine = _pick(pick_child, values[channel][None, None, :], axis=2)
                children.append(jnp.where(last >= 0, mine, stored))
        values = _reduce_children(children, positions)
        for channel, value in enumerate(values):
            tree_ref[offsets[level] + node, channel] = value
        touched = node
    return writer, values


ROW_DTYPES = (jnp.float32, jnp.int32, jnp.uint32, jnp.bool_)
"""Dtypes of the slot arrays the write takes (moved as int32 bits; bool as 0 or 1, which Triton
loads and stores as bytes)."""

MAX_ROW_WIDTH = 64
"""Most values per slot of a slot array the write takes (one gather and scatter each)."""


def writes_rows(array: jax.Array) -> bool:
    """Whether `update` takes ``array`` [N, ...] among its slot arrays (`ROW_DTYPES`, 1 to
    `MAX_ROW_WIDTH` values per slot)."""
    width = math.prod(array.shape[1:])
    return array.dtype in ROW_DTYPES and array.ndim >= 1 and 1 <= width <= MAX_ROW_WIDTH


@functools.partial(jax.jit, static_argnames=("tree_layout", "interpret", "levels"))
def update(
    tree: jax.Array,
    tree_layout: TreeLayout,
    index: jax.Array,
    scaled: jax.Array,
    key: jax.Array,
    keep: jax.Array | None = None,
    interpret: bool = True,
    levels: str = "barrier",
    arrays: tuple[jax.Array, ...] = (),
    rows: tuple[jax.Array, ...] = (),
) -> jax.Array | tuple[jax.Array, tuple[jax.Array, ...]]:
    """`sum_tree.update` in one Pallas kernel, its output aliased to ``tree``: in place within
    a jitted program that does not read ``tree`` after it (``tree`` is not donated: a call on
    its own leaves it valid, as the reference's does). The same kernel can write rows of other
    slot arrays at the same slots (a replay buffer's priorities, counts and items).

    Args:
      tree: [size, 4] float32.
      tree_layout: its static layout.
      index: [B] int slots in [0, capacity); written duplicates must carry equal values.
      scaled: [B] p^alpha (> 0) of those slots.
      key: [B] eviction keys of those slots.
      keep: optional [B] bool; where True that leaf is not written (its ancestors are
        recomputed, which leaves them as they are) nor the arrays' rows.
      interpret: the Pallas interpreter (CPU; default) or a compiled kernel (a GPU, Triton).
      levels: how a level reads the children written below it: "barrier" (default) from
        memory after a barrier, "match" from the program's own values ([B, K, B] tensors, a
        slow Triton compile; the same tree).
      arrays: slot arrays [N, ...] (`writes_rows`), each aliased to its output.
      rows: their new rows at ``index``, [B, ...] each (duplicates equal, as for the tree).

    Returns:
      The new tree, equal to ``sum_tree.update(tree, tree_layout, index, scaled, key, keep)``;
      with ``arrays``, the tree and the arrays, each ``array.at[index].set(row)`` where not
      ``keep``.
    """
    if levels not in ("match", "barrier"):
        raise ValueError(f"levels={levels!r} is not allowed; expected match or barrier")
    if len(arrays) != len(rows):
        raise ValueError(f"{len(arrays)} arrays but {len(rows)} rows")
    for array in arrays:
        if not writes_rows(array):
            raise ValueError(
                f"a slot array of {array.dtype}{list(array.shape)} is not written by the kernel:"
                f" its dtype must be one of float32, int32, uint32, bool and a slot at most "
                f"{MAX_ROW_WIDTH} values"
            )
    batch = index.shape[0]
    for row, array in zip(rows, arrays, strict=True):
        if row.shape != (batch, *array.shape[1:]):
            raise ValueError(
                f"rows of shape {list(row.shape)} for a slot array of shape {list(array.shape)}"
                f" and {batch} entries; expected {[batch, *array.shape[1:]]}"
            )
    padded = _padded(batch)
    write = jnp.ones((batch,), jnp.int32) if keep is None else (~keep).astype(jnp.int32)
    widths, flat_arrays = flat_slots(arrays)
    kernel = functools.partial(
        _update_kernel,
        **layout_statics(tree_layout),
        levels=levels,
        interpret=interpret,
        widths=widths,
    )
    call = pl.pallas_call(
        kernel,
        out_shape=[jax.ShapeDtypeStruct(x.shape, x.dtype) for x in (tree, *flat_arrays)],
        input_output_aliases={i: i for i in range(1 + len(arrays))},
        interpret=interpret,
        compiler_params=triton_params(tree_layout),
    )

    columns = [
        (index, jnp.int32),
        (scaled, tree.dtype),
        (key, tree.dtype),
        (write, jnp.int32),
        *((row, array.dtype) for row, array in zip(rows, arrays, strict=True)),
    ]
    # padded entries: index 0, not written
    block = min(padded, WRITE_BLOCK)
    blocks = -(-batch // block)
    entries = jnp.pad(entry_columns(batch, columns), ((0, blocks * block - batch), (0, 0)))
    entries = entries.reshape(blocks, block, entries.shape[1])

    def one_block(i, buffers):
        return tuple(call(*buffers, entries[i]))

    if blocks == 1:
        buffers = one_block(0, (tree, *flat_arrays))
    else:
        # block after block: each recomputes its leaves' ancestors from the children as they
        # are then, so every ancestor is recomputed after its last change (written duplicates
        # carry equal values, so the blocks' order does not matter)
        buffers = jax.lax.fori_loop(0, blocks, one_block, (tree, *flat_arrays))
    tree, *flat_arrays = buffers
    if not arrays:
        return tree
    return tree, tuple(x.reshape(a.shape) for x, a in zip(flat_arrays, arrays, strict=True))
