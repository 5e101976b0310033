"""A replay buffer's add, sample and update, each as one Pallas kernel: `fper_jax.replay.add`
(Algorithm 1, lines 8-11), `fper_jax.replay.sample` (Eq. 10-11) and `fper_jax.replay.update`
(lines 14-16), with their bookkeeping.

Around the tree's kernels (`tree_walk`) the pure-JAX add, sample and update are a handful of
small XLA kernels each (the cursor, size and slot; packing the entries; the probabilities and
weights; the item gathers; the running maxima; the pointer read); at one run on a GPU each is a
launch of about the cost of its work. Here one program takes the entries (an update's slots and
TD errors, an add's transition or a sample's random draws, with the buffer's scalars, packed as
int32 columns: one XLA fusion; `add_and_sample` packs its draws and transition in one array)
and does it all.

`add_item`: the slot (the cursor, or the pointer once full with the lifetime pointer on), the
transition's leaves, count 0, the insertion stamp, the running maxima as priority and |delta|,
the tree, and the new cursor, size, newest slot, add count and pointer.

`sample_batch` (one program per `tree_walk.WALK_BLOCK` draws): the strata of the total mass and
the walk, the uniform draw where not prioritized, CER's newest slot as the last draw, the leaf
reads, probabilities and weights, the guard against unfilled slots, and the item gathers.

`add_and_sample`: `add_item` and then `sample_batch` of the new state in one program (at most
`tree_walk.WALK_BLOCK` draws), a barrier between the add's stores and the walk: a train step's
two operations before learning as one kernel.

`update_priorities` (at most `tree_walk.WRITE_BLOCK` entries, one program; the buffer takes its
other path for more):

- ignores an entry outside [0, size) or of non-finite |delta| (as the reference), and counts
  the non-finite ones where ``apply``;
- C(j) = the slot's count plus the valid entries of its slot (the scatter-add, as [B, B]
  matching), p_j = mu^C(j) |delta_j| + eps (Eq. 12), the leaf's mass and eviction key;
- writes, as `tree_walk.write_slots`, the values of each slot's last valid entry, then every
  ancestor;
- the running maxima of the written priorities and the valid |delta|, and the root's slot
  of lowest key (the pointer).

`update_add_and_sample`: `update_priorities`, then `add_and_sample` of the new state, in one
program (the update's entries packed with the draws and the transition; a barrier after the
update's stores and after the add's): a step's update with the next step's add and sample.

Same float32 operations as the reference: in Pallas' interpreter (the CPU), within a jitted
program, every field but the tree's sums (and the probabilities divided by the root's sum) is
bit-equal to the pure-JAX buffer's, and those within rounding (`tree_walk`). (Run op by op,
the pure-JAX update rounds mu^C |delta| and eps apart where the compiled kernel fuses them into
one multiply-add: an ulp apart.) A sample's program is compiled for its batch size (its strata
and CER's last draw).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pltriton

from fper_jax.replay.sum_tree import MIN, MIN_MASS, SUM, TD_ARGMIN, TreeLayout, max_mass
from fper_jax.replay_kernels.tree_walk import (
    WALK_BLOCK,
    WRITE_BLOCK,
    _padded,
    _pick,
    entry_columns,
    flat_slots,
    layout_statics,
    triton_params,
    walk,
    write_slots,
)

# the entries' int32 columns (floats as bits); a scalar's column holds it in every real row
INDEX, TD, APPLY, SIZE, MU, ALPHA, EPS, BY_PRIORITY, MAX_PRIORITY, MAX_TD_ABS, NONFINITE = range(11)
COLUMNS = 11

_INT32_MAX = int(jnp.iinfo(jnp.int32).max)


def _as_float(bits: jax.Array) -> jax.Array:
    return jax.lax.bitcast_convert_type(bits, jnp.float32)


def _as_bits(x: jax.Array) -> jax.Array:
    return jax.lax.bitcast_convert_type(x, jnp.int32)


def _priorities_kernel(*refs, **statics):
    """refs: the inputs tree [size, 4], priority, td_abs [N, 1] float32 and count [N, 1]
    int32 (aliased to the first four outputs) and the entries [B, COLUMNS] int32; then the
    outputs: those four, and max_priority, max_td_abs [1] float32, nonfinite_td and pointer
    [1] int32. ``statics``: `_update`'s."""
    totals = _update(refs[4], 0, refs[5:9], **statics)
    _store_scalars(refs[9:], totals)


def _update(
    entries_ref, first, slot_refs, *, offsets, depth, branching, levels, interpret, largest_mass
):
    """The update's body, inside a kernel: the entries of ``entries_ref`` (`_priorities_kernel`'s
    [B, COLUMNS], its columns from ``first`` on) written into the slot arrays' refs
    ``slot_refs`` (tree, priority, td_abs, count).

    Returns:
      The new max_priority, max_td_abs ([] float32), nonfinite_td and pointer ([] int32).
    """
    tree_ref, priority_ref, td_abs_ref, count_ref = slot_refs

    def scalar(column):
        return entries_ref[0, first + column]  # row 0 is a real entry (B >= 1)

    def entries(column):
        return entries_ref[:, first + column]

    index = entries(INDEX)
    td_abs = jnp.abs(_as_float(entries(TD)))
    apply = entries(APPLY) != 0  # 0 in the padding rows
    finite = jnp.isfinite(td_abs)
    in_range = (index >= 0) & (index < scalar(SIZE))
    valid = apply & in_range & finite
    slot = jnp.where(in_range, index, 0)  # an ignored entry's slot only feeds dropped writes
    td_abs = jnp.where(valid, td_abs, 0.0)
    same = (slot[:, None] == slot[None, :]) & valid[None, :]  # [B, B]
    count = count_ref[slot, 0] + jnp.sum(same.astype(jnp.int32), axis=1)
    mu = _as_float(entries(MU))
    priority = mu ** count.astype(jnp.float32) * td_abs + _as_float(entries(EPS))
    scaled = jnp.clip(priority ** _as_float(entries(ALPHA)), MIN_MASS, largest_mass)
    key = jnp.where(entries(BY_PRIORITY) != 0, priority, td_abs)
    writer, root = write_slots(
        tree_ref,
        slot,
        valid,
        _as_bits(scaled),
        _as_bits(key),
        (priority_ref, td_abs_ref, count_ref),
        ([_as_bits(priority)], [_as_bits(td_abs)], [count]),
        offsets=offsets,
        depth=depth,
        branching=branching,
        levels=levels,
        interpret=interpret,
    )
    # a valid entry's slot holds the priority of the slot's last valid entry
    lanes = jnp.arange(index.shape[0], dtype=jnp.int32)
    stored = _as_float(_pick(lanes[None, :] == writer[:, None], _as_bits(priority)[None, :], 1))
    old_max_priority = _as_float(scalar(MAX_PRIORITY))
    max_priority = jnp.maximum(old_max_priority, jnp.max(jnp.where(valid, stored, 0.0)))
    max_td_abs = jnp.maximum(_as_float(scalar(MAX_TD_ABS)), jnp.max(td_abs))
    bad = jnp.sum((apply & ~finite).astype(jnp.int32))
    old_bad = scalar(NONFINITE)
    nonfinite = old_bad + jnp.minimum(bad, _INT32_MAX - old_bad)  # saturating, no select
    # every lane holds the root (all B entries descend to it)
    pointer = jnp.max(root[TD_ARGMIN]).astype(jnp.int32)
    return max_priority, max_td_abs, nonfinite, pointer


@functools.partial(jax.jit, static_argnames=("tree_layout", "interpret", "levels"))
def update_priorities(
    tree_layout: TreeLayout,
    arrays: tuple[jax.Array, jax.Array, jax.Array, jax.Array],
    index: jax.Array,
    td: jax.Array,
    settings: tuple[jax.Array, ...],
    totals: tuple[jax.Array, jax.Array, jax.Array],
    interpret: bool = True,
    levels: str = "barrier",
) -> tuple[tuple[jax.Array, ...], tuple[jax.Array, ...], jax.Array]:
    """`fper_jax.replay.update`'s writes in one kernel, its slot arrays aliased to the outputs.

    Args:
      tree_layout: the tree's static layout.
      arrays: the buffer's tree [size, 4] float32, priority [N] float32, td_abs [N] float32 and
        count [N] int32.
      index: [B] int slots (any value: those outside [0, size) are ignored), B <=
        `tree_walk.WRITE_BLOCK`.
      td: [B] TD errors (any sign; non-finite ones are ignored and counted).
      settings: [] scalars apply (bool), size (int32), mu, alpha, eps (float32) and
        by_priority (bool: the eviction key is p, else |delta|).
      totals: [] max_priority, max_td_abs (float32) and nonfinite_td (int32) before the batch.
      interpret: the Pallas interpreter (CPU; default) or the compiled kernel (a GPU, Triton).
      levels: the write's ``levels`` (`tree_walk.update`).

    Returns:
      The new (tree, priority, td_abs, count), (max_priority, max_td_abs, nonfinite_td) and
      the pointer, [] int32.
    """
    batch = index.shape[0]
    if not 1 <= batch <= WRITE_BLOCK:
        raise ValueError(f"a batch of {batch} entries; the kernel takes 1 to {WRITE_BLOCK}")
    tree, priority, td_abs, count = arrays
    entries = _update_entries(index, td, settings, totals, _padded(batch))
    slot_arrays = (tree, priority[:, None], td_abs[:, None], count[:, None])
    kernel = functools.partial(
        _priorities_kernel, **_update_statics(tree_layout, levels, interpret)
    )
    scalar = [jax.ShapeDtypeStruct((1,), dtype) for dtype in (jnp.float32,) * 2 + (jnp.int32,) * 2]
    outputs = pl.pallas_call(
        kernel,
        out_shape=[jax.ShapeDtypeStruct(x.shape, x.dtype) for x in slot_arrays] + scalar,
        input_output_aliases={i: i for i in range(4)},
        interpret=interpret,
        compiler_params=triton_params(tree_layout),
    )(*slot_arrays, entries)
    tree, priority, td_abs, count, max_priority, max_td_abs, nonfinite_td, pointer = outputs
    return (
        (tree, priority[:, 0], td_abs[:, 0], count[:, 0]),
        (max_priority[0], max_td_abs[0], nonfinite_td[0]),
        pointer[0],
    )


def _update_statics(tree_layout: TreeLayout, levels: str, interpret: bool) -> dict:
    """The update's static arguments (`_update`)."""
    return dict(
        **layout_statics(tree_layout),
        levels=levels,
        interpret=interpret,
        largest_mass=max_mass(tree_layout),
    )


def _update_entries(index, td, settings, totals, padded: int) -> jax.Array:
    """`_priorities_kernel`'s entries [padded, COLUMNS] int32 (`update_priorities`'
    arguments; the padding rows have apply 0, so they are ignored)."""
    apply, size, mu, alpha, eps, by_priority = settings
    max_priority, max_td_abs, nonfinite_td = totals
    columns = [
        (index, jnp.int32),
        (td, jnp.float32),
        (apply, jnp.bool_),
        (size, jnp.int32),
        (mu, jnp.float32),
        (alpha, jnp.float32),
        (eps, jnp.float32),
        (by_priority, jnp.bool_),
        (max_priority, jnp.float32),
        (max_td_abs, jnp.float32),
        (nonfinite_td, jnp.int32),
    ]
    batch = index.shape[0]
    return jnp.pad(entry_columns(batch, columns), ((0, padded - batch), (0, 0)))


# an add's columns, then the transition's leaves' bits
(
    ADD_WRITE,
    ADD_CURSOR,
    ADD_SIZE,
    ADD_POINTER,
    ADD_ADDED,
    ADD_LIFETIME_POINTER,
    ADD_MAX_PRIORITY,
    ADD_MAX_TD_ABS,
    ADD_ALPHA,
    ADD_BY_PRIORITY,
) = range(10)
ADD_COLUMNS = 10

BOOKKEEPING = 5
"""The add's slot arrays before the item leaves: tree, priority, td_abs, count, inserted."""


def _add_kernel(*refs, **statics):
    """refs: the inputs tree [size, 4], priority, td_abs [N, 1] float32, count, inserted
    [N, 1] int32 and the leaves [N, width] (aliased to the first outputs), the entries
    [2, ADD_COLUMNS + sum(widths)] int32 (row 0 the transition, row 1 padding); then the
    outputs: the slot arrays, and cursor, size, newest, added and pointer, [1] int32 each.
    ``statics``: `_add_statics`."""
    arrays = BOOKKEEPING + len(statics["widths"])
    counters = _add(refs[arrays], slice(None), 0, refs[arrays + 1 : 2 * arrays + 1], **statics)
    _store_scalars(refs[2 * arrays + 1 :], counters)


def _store_scalars(refs, values) -> None:
    """Each [] value into its [1] output ref."""
    for ref, value in zip(refs, values, strict=True):
        ref[...] = jnp.broadcast_to(value, (1,))


def _add_statics(tree_layout: TreeLayout, widths: tuple[int, ...], interpret: bool) -> dict:
    """The add's static arguments (`_add`)."""
    return dict(
        **layout_statics(tree_layout),
        interpret=interpret,
        largest_mass=max_mass(tree_layout),
        capacity=tree_layout.capacity,
        widths=widths,
    )


def _add(
    entries_ref,
    rows,
    first,
    slot_refs,
    *,
    offsets,
    depth,
    branching,
    interpret,
    largest_mass,
    capacity,
    widths,
    given=None,
):
    """The add's body, inside a kernel: writes the transition of ``entries_ref`` (`_add_kernel`'s
    two rows ``rows`` of its columns from ``first`` on) into the slot arrays' refs ``slot_refs``
    (tree, priority, td_abs, count, inserted, leaves). ``given``: {column: [] int32 value}
    read in place of those columns (the values an update before it in the kernel computed).

    Returns:
      The new cursor, size, newest slot, add count and pointer, [] int32 each.
    """
    tree_ref, *array_refs = slot_refs
    given = given or {}

    def scalar(column):
        return given[column] if column in given else entries_ref[0, first + column]

    def entries(column):  # [2]: the transition, then padding
        if column in given:
            return jnp.broadcast_to(given[column], (2,))
        return entries_ref[rows, first + column]

    cursor, size, added = scalar(ADD_CURSOR), scalar(ADD_SIZE), scalar(ADD_ADDED)
    at_pointer = (size == capacity) & (scalar(ADD_LIFETIME_POINTER) != 0)
    slot = jnp.where(at_pointer, scalar(ADD_POINTER), cursor)
    write = entries(ADD_WRITE) != 0
    index = jnp.broadcast_to(slot, write.shape)  # [2]: the padding row has it too, unwritten
    priority = _as_float(entries(ADD_MAX_PRIORITY))
    td_abs = _as_float(entries(ADD_MAX_TD_ABS))
    scaled = jnp.clip(priority ** _as_float(entries(ADD_ALPHA)), MIN_MASS, largest_mass)
    key = jnp.where(entries(ADD_BY_PRIORITY) != 0, priority, td_abs)
    columns = [
        [_as_bits(priority)],
        [_as_bits(td_abs)],
        [jnp.zeros_like(index)],
        [jnp.where(write, added + 1, 0)],
    ]
    column = ADD_COLUMNS
    for width in widths:
        columns.append([entries(column + position) for position in range(width)])
        column += width
    _, root = write_slots(
        tree_ref,
        index,
        write,
        _as_bits(scaled),
        _as_bits(key),
        array_refs,
        columns,
        offsets=offsets,
        depth=depth,
        branching=branching,
        levels="barrier",
        interpret=interpret,
    )
    return (
        jnp.where(at_pointer, cursor, (cursor + 1) % capacity),
        jnp.minimum(size + 1, capacity),
        slot,
        added + 1,
        jnp.max(root[TD_ARGMIN]).astype(jnp.int32),
    )


def _add_entries(leaves, rows, settings, counters, padded: int = 2) -> jax.Array:
    """`_add_kernel`'s entries [padded, ADD_COLUMNS + sum(widths)] int32 (`add_item`'s
    arguments; row 0 the transition, the rest padding)."""
    lifetime_pointer, max_priority, max_td_abs, alpha, by_priority = settings
    cursor, size, pointer, added = counters
    columns = [
        (True, jnp.bool_),
        (cursor, jnp.int32),
        (size, jnp.int32),
        (pointer, jnp.int32),
        (added, jnp.int32),
        (lifetime_pointer, jnp.bool_),
        (max_priority, jnp.float32),
        (max_td_abs, jnp.float32),
        (alpha, jnp.float32),
        (by_priority, jnp.bool_),
        *((row, leaf.dtype) for row, leaf in zip(rows, leaves, strict=True)),
    ]
    return jnp.pad(entry_columns(1, columns), ((0, padded - 1), (0, 0)))


def _add_slot_arrays(arrays, leaves) -> tuple[tuple[int, ...], list[jax.Array]]:
    """The add kernel's slot arrays (tree [size, 4], the rest as [N, width]) and the leaves'
    widths, from `add_item`'s ``arrays`` and ``leaves``."""
    widths, flat_leaves = flat_slots(leaves)
    tree, *bookkeeping = arrays
    return widths, [tree, *(x[:, None] for x in bookkeeping), *flat_leaves]


def _add_results(outputs, leaves):
    """`add_item`'s results from the add kernel's first outputs (the slot arrays, then the
    five counters)."""
    n = BOOKKEEPING + len(leaves)
    tree, priority, td_abs, count, inserted, *written = outputs[:n]
    written = tuple(x.reshape(leaf.shape) for x, leaf in zip(written, leaves, strict=True))
    counters = tuple(x[0] for x in outputs[n : n + 5])
    return (tree, priority[:, 0], td_abs[:, 0], count[:, 0], inserted[:, 0]), written, counters


@functools.partial(jax.jit, static_argnames=("tree_layout", "interpret"))
def add_item(
    tree_layout: TreeLayout,
    arrays: tuple[jax.Array, ...],
    leaves: tuple[jax.Array, ...],
    rows: tuple[jax.Array, ...],
    settings: tuple[jax.Array, ...],
    counters: tuple[jax.Array, ...],
    interpret: bool = True,
) -> tuple[tuple[jax.Array, ...], tuple[jax.Array, ...], tuple[jax.Array, ...]]:
    """`fper_jax.replay.add`'s writes in one kernel, its slot arrays aliased to the outputs.

    Args:
      tree_layout: the tree's static layout.
      arrays: the buffer's tree [size, 4] float32, priority, td_abs [N] float32, count and
        inserted [N] int32.
      leaves: the transition's slot arrays [N, ...] (`tree_walk.writes_rows` each).
      rows: their new rows, [...] each (the slot's shape and dtype).
      settings: [] scalars lifetime_pointer (bool), max_priority, max_td_abs, alpha (float32)
        and by_priority (bool: the eviction key is p, else |delta|).
      counters: [] int32 cursor, size, pointer and added before the add.
      interpret: the Pallas interpreter (CPU; default) or the compiled kernel (a GPU, Triton).

    Returns:
      The new arrays and leaves, and (cursor, size, newest, added, pointer), [] int32 each.
    """
    entries = _add_entries(leaves, rows, settings, counters)
    widths, slot_arrays = _add_slot_arrays(arrays, leaves)
    kernel = functools.partial(_add_kernel, **_add_statics(tree_layout, widths, interpret))
    counters = [jax.ShapeDtypeStruct((1,), jnp.int32)] * 5
    outputs = _aliased_call(kernel, slot_arrays, entries, counters, interpret, tree_layout)
    return _add_results(outputs, leaves)


def _aliased_call(kernel, slot_arrays, packed, more_shapes, interpret: bool, tree_layout):
    """``kernel`` of the slot arrays (aliased to its first outputs) and one packed input,
    with ``more_shapes`` after the slot arrays' outputs: one program (``tree_layout``'s
    Triton warps)."""
    return pl.pallas_call(
        kernel,
        out_shape=[jax.ShapeDtypeStruct(x.shape, x.dtype) for x in slot_arrays] + more_shapes,
        input_output_aliases={i: i for i in range(len(slot_arrays))},
        interpret=interpret,
        compiler_params=triton_params(tree_layout),
    )(*slot_arrays, packed)


# a sample's columns (floats as bits)
(
    DRAW_OFFSET,
    DRAW_UNIFORM,
    DRAW_PRIORITIZED,
    DRAW_COMBINED,
    DRAW_NEWEST,
    DRAW_SIZE,
    DRAW_BETA,
) = range(7)
DRAW_COLUMNS = 7


def _sample_kernel(*refs, offsets, depth, branching, leaf_offset, batch, widths):
    """refs: the tree [size, 4] float32, the leaves [N, width] and the draws
    [B_padded, DRAW_COLUMNS] int32; then the outputs: this program's block of indices [block]
    int32, probs and weights [block] float32, and the leaves' rows [B_padded, width] (whole
    arrays, as the draws: a program reads and stores its block's rows)."""
    leaves = len(widths)
    tree_ref, leaf_refs, draws_ref = refs[0], refs[1 : 1 + leaves], refs[1 + leaves]
    outputs = refs[2 + leaves :]
    size, newest = draws_ref[0, DRAW_SIZE], draws_ref[0, DRAW_NEWEST]  # row 0: a real draw
    block = outputs[0].shape[0]
    position = pl.program_id(0) * block + jnp.arange(block, dtype=jnp.int32)  # [block]
    _sample(
        tree_ref,
        leaf_refs,
        draws_ref,
        outputs,
        position,
        size,
        newest,
        offsets=offsets,
        depth=depth,
        branching=branching,
        leaf_offset=leaf_offset,
        batch=batch,
    )


def _sample(
    tree_ref,
    leaf_refs,
    draws_ref,
    outputs,
    position,
    size,
    newest,
    *,
    offsets,
    depth,
    branching,
    leaf_offset,
    batch,
):
    """The sample's body, inside a kernel: the draws ``position`` [block] of ``draws_ref``
    (`_sample_kernel`) from the buffer of ``size`` filled slots and ``newest`` slot ([] int32),
    stored in ``outputs`` (indices, probs, weights, then each leaf's rows)."""
    indices_ref, probs_ref, weights_ref, *row_refs = outputs

    def scalar(column):
        return draws_ref[0, column]  # row 0 is a real draw (B >= 1)

    prioritized = scalar(DRAW_PRIORITIZED) != 0
    combined = scalar(DRAW_COMBINED) != 0
    total = tree_ref[0, SUM]
    # CER's last draw is the newest slot, so the other B - 1 draws split the whole mass
    # (arithmetic, not a select: Triton compiles a scalar ``where`` of two constants to the
    # condition itself, 0 or 1)
    strata = batch - combined.astype(jnp.int32) * (batch - max(batch - 1, 1))
    segment = total / strata
    targets = (position.astype(jnp.float32) + _as_float(draws_ref[position, DRAW_OFFSET])) * segment
    by_priority = walk(tree_ref, targets, offsets=offsets, depth=depth, branching=branching)
    indices = jnp.where(prioritized, by_priority, draws_ref[position, DRAW_UNIFORM])
    indices = jnp.where(combined & (position == batch - 1), newest, indices)
    min_scaled = tree_ref[0, MIN]
    scaled = tree_ref[leaf_offset + indices, SUM]
    indices = tree_ref[leaf_offset + indices, TD_ARGMIN].astype(jnp.int32)
    filled_size = jnp.maximum(size, 1).astype(jnp.float32)
    probs = jnp.where(prioritized, jnp.minimum(scaled / total, 1.0), 1.0 / filled_size)
    beta = _as_float(scalar(DRAW_BETA))
    weights = jnp.where(prioritized, jnp.minimum((min_scaled / scaled) ** beta, 1.0), 1.0)
    filled = indices < size  # readback of an unfilled or padding leaf gives slot 0
    indices = jnp.where(filled, indices, 0)
    indices_ref[...] = indices
    probs_ref[...] = jnp.where(filled, probs, 0.0)
    weights_ref[...] = jnp.where(filled, weights, 0.0)
    for leaf_ref, row_ref in zip(leaf_refs, row_refs, strict=True):
        for column in range(leaf_ref.shape[1]):
            row_ref[position, column] = leaf_ref[indices, column]


def _draws(offset, uniform, settings, padded: int) -> jax.Array:
    """`_sample_kernel`'s draws [padded, DRAW_COLUMNS] int32 (`sample_batch`'s arguments; the
    padding rows are dropped)."""
    prioritized, combined, newest, size, beta = settings
    columns = [
        (offset, jnp.float32),
        (uniform, jnp.int32),
        (prioritized, jnp.bool_),
        (combined, jnp.bool_),
        (newest, jnp.int32),
        (size, jnp.int32),
        (beta, jnp.float32),
    ]
    batch = offset.shape[0]
    return jnp.pad(entry_columns(batch, columns), ((0, padded - batch), (0, 0)))


@functools.partial(jax.jit, static_argnames=("tree_layout", "interpret"))
def sample_batch(
    tree_layout: TreeLayout,
    tree: jax.Array,
    leaves: tuple[jax.Array, ...],
    offset: jax.Array,
    uniform: jax.Array,
    settings: tuple[jax.Array, ...],
    interpret: bool = True,
) -> tuple[jax.Array, jax.Array, jax.Array, tuple[jax.Array, ...]]:
    """`fper_jax.replay.sample`'s draws, reads and gathers in one kernel (one program per
    `tree_walk.WALK_BLOCK` draws).

    Args:
      tree_layout: the tree's static layout.
      tree: [size, 4] float32.
      leaves: the transitions' slot arrays [N, ...] (`tree_walk.writes_rows` each).
      offset: [B] float32 in [0, 1), each draw's place in its stratum.
      uniform: [B] int32 slots in [0, max(size, 1)), the draws without priorities.
      settings: [] scalars prioritized, combined (bool), newest, size (int32), beta (float32).
      interpret: the Pallas interpreter (CPU; default) or the compiled kernel (a GPU, Triton).

    Returns:
      [B] indices (int32), probs and weights (float32), and each leaf's [B, ...] rows.
    """
    batch = offset.shape[0]
    padded = _padded(batch)
    block = min(padded, WALK_BLOCK)
    draws = _draws(offset, uniform, settings, padded)
    widths, flat = flat_slots(leaves)
    kernel = functools.partial(
        _sample_kernel,
        **layout_statics(tree_layout),
        leaf_offset=tree_layout.leaf_offset,
        batch=batch,
        widths=widths,
    )

    def whole(shape):
        return pl.BlockSpec(shape, lambda i: (0,) * len(shape))

    per_draw = pl.BlockSpec((block,), lambda i: (i,))
    outputs = pl.pallas_call(
        kernel,
        out_shape=_sample_shapes(flat, padded),
        grid=(padded // block,),
        in_specs=[
            whole(tree.shape),
            *(whole(x.shape) for x in flat),
            whole(draws.shape),
        ],
        out_specs=[per_draw, per_draw, per_draw, *(whole((padded, x.shape[1])) for x in flat)],
        interpret=interpret,
        compiler_params=triton_params(tree_layout),
    )(tree, *flat, draws)
    return _sample_results(outputs, leaves, batch)


def _sample_shapes(flat_leaves, padded: int) -> list[jax.ShapeDtypeStruct]:
    """The sample kernel's outputs: [padded] indices, probs and weights, each leaf's rows."""
    return [
        jax.ShapeDtypeStruct((padded,), jnp.int32),
        jax.ShapeDtypeStruct((padded,), jnp.float32),
        jax.ShapeDtypeStruct((padded,), jnp.float32),
        *(jax.ShapeDtypeStruct((padded, x.shape[1]), x.dtype) for x in flat_leaves),
    ]


def _sample_results(outputs, leaves, batch: int):
    """`sample_batch`'s results from the sample kernel's outputs (`_sample_shapes`)."""
    indices, probs, weights, *rows = (x[:batch] for x in outputs)
    rows = tuple(x.reshape(batch, *leaf.shape[1:]) for x, leaf in zip(rows, leaves, strict=True))
    return indices, probs, weights, rows


def _add_sample_kernel(*refs, leaf_offset, batch, **statics):
    """refs: `_add_kernel`'s slot arrays, then the draws and entries [B_padded, DRAW_COLUMNS +
    ADD_COLUMNS + sum(widths)] int32 (the draws' columns, then the add's: its rows 0 and 1 the
    add's entries); then `_add_kernel`'s outputs, then `_sample_kernel`'s (one program:
    B_padded <= WALK_BLOCK). ``statics``: `_add_statics`."""
    arrays = BOOKKEEPING + len(statics["widths"])
    slot_refs = refs[arrays + 1 : 2 * arrays + 1]
    _add_then_sample(refs[arrays], slot_refs, refs[2 * arrays + 1 :], leaf_offset, batch, statics)


def _add_then_sample(packed_ref, slot_refs, refs, leaf_offset, batch, statics, given=None):
    """The add of ``packed_ref``'s rows 0 and 1 of its columns after the draws' (`_add`, with
    ``given``), its five counters stored in ``refs``' first five, a barrier, and the sample of
    the new state into the rest of ``refs`` (`_sample`), inside a kernel."""
    counters = _add(packed_ref, pl.ds(0, 2), DRAW_COLUMNS, slot_refs, given=given, **statics)
    _store_scalars(refs[:5], counters)
    if not statics["interpret"]:
        pltriton.debug_barrier()  # the add's stores, seen by every thread of the walk
    _, size, newest, _, _ = counters
    sample_outputs = refs[5:]
    _sample(
        slot_refs[0],
        slot_refs[BOOKKEEPING:],
        packed_ref,
        sample_outputs,
        jnp.arange(sample_outputs[0].shape[0], dtype=jnp.int32),
        size,
        newest,
        offsets=statics["offsets"],
        depth=statics["depth"],
        branching=statics["branching"],
        leaf_offset=leaf_offset,
        batch=batch,
    )


@functools.partial(jax.jit, static_argnames=("tree_layout", "interpret"))
def add_and_sample(
    tree_layout: TreeLayout,
    arrays: tuple[jax.Array, ...],
    leaves: tuple[jax.Array, ...],
    rows: tuple[jax.Array, ...],
    settings: tuple[jax.Array, ...],
    counters: tuple[jax.Array, ...],
    offset: jax.Array,
    uniform: jax.Array,
    sample_settings: tuple[jax.Array, ...],
    interpret: bool = True,
):
    """`add_item` and then `sample_batch` of the new state, in one kernel (one program: at most
    `tree_walk.WALK_BLOCK` draws); the same values as the two kernels one after the other.

    Args:
      tree_layout, arrays, leaves, rows, settings, counters: as `add_item`.
      offset, uniform: [B] the sample's draws, as `sample_batch` (``uniform`` in
        [0, max(size after the add, 1))).
      sample_settings: [] scalars prioritized, combined (bool) and beta (float32).
      interpret: the Pallas interpreter (CPU; default) or the compiled kernel (a GPU, Triton).

    Returns:
      `add_item`'s three outputs (arrays, leaves, counters), then `sample_batch`'s four
      (indices, probs, weights, rows) as one tuple.
    """
    batch = offset.shape[0]
    padded = _padded(batch)
    if padded > WALK_BLOCK:
        raise ValueError(f"add_and_sample takes at most {WALK_BLOCK} draws, got {batch}")
    prioritized, combined, beta = sample_settings
    # newest and size: the add's, inside the kernel; one input, so XLA packs it in one kernel
    draws = jnp.concatenate(
        [
            _draws(offset, uniform, (prioritized, combined, 0, 0, beta), padded),
            _add_entries(leaves, rows, settings, counters, padded),
        ],
        axis=1,
    )
    widths, slot_arrays = _add_slot_arrays(arrays, leaves)
    kernel = functools.partial(
        _add_sample_kernel,
        **_add_statics(tree_layout, widths, interpret),
        leaf_offset=tree_layout.leaf_offset,
        batch=batch,
    )
    more_shapes = [jax.ShapeDtypeStruct((1,), jnp.int32)] * 5 + _sample_shapes(
        slot_arrays[BOOKKEEPING:], padded
    )
    outputs = _aliased_call(kernel, slot_arrays, draws, more_shapes, interpret, tree_layout)
    n = len(slot_arrays) + 5
    return (*_add_results(outputs[:n], leaves), _sample_results(outputs[n:], leaves, batch))


def _update_add_sample_kernel(*refs, leaf_offset, batch, update_first, levels, **statics):
    """refs: `_add_kernel`'s slot arrays, then one [P, DRAW_COLUMNS + ADD_COLUMNS + sum(widths)
    + COLUMNS] int32 array: the draws' columns, the add's (its rows 0 and 1) and from
    ``update_first`` on the update's entries; then the outputs: the slot arrays (aliased), the
    update's max_priority, max_td_abs [1] float32 and nonfinite_td [1] int32 (its pointer is
    the add's input), the add's five counters and `_sample_kernel`'s outputs (one program).
    ``statics``: `_add_statics`."""
    arrays = BOOKKEEPING + len(statics["widths"])
    packed_ref = refs[arrays]
    slot_refs = refs[arrays + 1 : 2 * arrays + 1]
    interpret = statics["interpret"]
    update_statics = {k: statics[k] for k in ("offsets", "depth", "branching", "largest_mass")}
    max_priority, max_td_abs, nonfinite, pointer = _update(
        packed_ref,
        update_first,
        slot_refs[:4],
        levels=levels,
        interpret=interpret,
        **update_statics,
    )
    _store_scalars(refs[2 * arrays + 1 : 2 * arrays + 4], (max_priority, max_td_abs, nonfinite))
    if not interpret:
        pltriton.debug_barrier()  # the update's stores, seen by every thread of the add
    given = {
        ADD_POINTER: pointer,
        ADD_MAX_PRIORITY: _as_bits(max_priority),
        ADD_MAX_TD_ABS: _as_bits(max_td_abs),
    }
    _add_then_sample(
        packed_ref, slot_refs, refs[2 * arrays + 4 :], leaf_offset, batch, statics, given
    )


@functools.partial(jax.jit, static_argnames=("tree_layout", "interpret", "levels"))
def update_add_and_sample(
    tree_layout: TreeLayout,
    arrays: tuple[jax.Array, ...],
    leaves: tuple[jax.Array, ...],
    index: jax.Array,
    td: jax.Array,
    update_settings: tuple[jax.Array, ...],
    totals: tuple[jax.Array, jax.Array, jax.Array],
    rows: tuple[jax.Array, ...],
    settings: tuple[jax.Array, ...],
    counters: tuple[jax.Array, ...],
    offset: jax.Array,
    uniform: jax.Array,
    sample_settings: tuple[jax.Array, ...],
    interpret: bool = True,
    levels: str = "barrier",
):
    """`update_priorities`, then `add_item` and `sample_batch` of the new state, in one kernel
    (one program: at most `tree_walk.WRITE_BLOCK` entries and `tree_walk.WALK_BLOCK` draws);
    the same values as the three one after the other. A step's update of the last batch with
    the next step's add and sample: one launch and one packing kernel where there were two.

    Args:
      tree_layout, arrays, leaves: as `add_item`.
      index, td: the update's [B_update] entries, as `update_priorities`.
      update_settings: `update_priorities`' settings (apply, size, mu, alpha, eps,
        by_priority).
      totals: [] max_priority, max_td_abs (float32) and nonfinite_td (int32) before the update.
      rows: the add's rows, as `add_item`.
      settings: the add's [] scalars lifetime_pointer (bool), alpha (float32) and by_priority
        (bool); its running maxima are the update's.
      counters: [] int32 cursor, size and added before the add (its pointer is the update's).
      offset, uniform, sample_settings: as `add_and_sample`.
      interpret: the Pallas interpreter (CPU; default) or the compiled kernel (a GPU, Triton).
      levels: the update's write's ``levels`` (`tree_walk.update`).

    Returns:
      The new arrays and leaves, the update's (max_priority, max_td_abs, nonfinite_td), the
      add's (cursor, size, newest, added, pointer) and `sample_batch`'s four outputs.
    """
    batch, updates = offset.shape[0], index.shape[0]
    if _padded(batch) > WALK_BLOCK or not 1 <= updates <= WRITE_BLOCK:
        raise ValueError(
            f"update_add_and_sample takes 1 to {WRITE_BLOCK} entries and at most {WALK_BLOCK} "
            f"draws, got {updates} and {batch}"
        )
    rows_packed = max(_padded(batch), _padded(updates))
    prioritized, combined, beta = sample_settings
    lifetime_pointer, alpha, by_priority = settings
    cursor, size, added = counters
    # the add's running maxima and pointer: the update's, inside the kernel (0 here)
    add_settings = (lifetime_pointer, 0.0, 0.0, alpha, by_priority)
    packed = jnp.concatenate(
        [
            _draws(offset, uniform, (prioritized, combined, 0, 0, beta), rows_packed),
            _add_entries(leaves, rows, add_settings, (cursor, size, 0, added), rows_packed),
            _update_entries(index, td, update_settings, totals, rows_packed),
        ],
        axis=1,
    )
    widths, slot_arrays = _add_slot_arrays(arrays, leaves)
    kernel = functools.partial(
        _update_add_sample_kernel,
        **_add_statics(tree_layout, widths, interpret),
        leaf_offset=tree_layout.leaf_offset,
        batch=batch,
        update_first=DRAW_COLUMNS + ADD_COLUMNS + sum(widths),
        levels=levels,
    )
    more_shapes = (
        [jax.ShapeDtypeStruct((1,), jnp.float32)] * 2
        + [jax.ShapeDtypeStruct((1,), jnp.int32)] * 6
        + _sample_shapes(slot_arrays[BOOKKEEPING:], _padded(batch))
    )
    outputs = _aliased_call(kernel, slot_arrays, packed, more_shapes, interpret, tree_layout)
    n = len(slot_arrays)
    totals = tuple(x[0] for x in outputs[n : n + 3])
    outputs = list(outputs)
    added_arrays, written, counters = _add_results(outputs[:n] + outputs[n + 3 : n + 8], leaves)
    sampled = _sample_results(outputs[n + 8 :], leaves, batch)
    return added_arrays, written, totals, counters, sampled
