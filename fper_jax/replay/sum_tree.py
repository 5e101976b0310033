"""One flat-array K-ary segment tree for prioritized replay, with four channels per node.

Every node holds, over the leaves below it:

| channel     | reduction | leaf value (filled slot) | leaf value (empty slot) |
|-------------|-----------|--------------------------|-------------------------|
| `SUM`       | sum       | p_i^alpha                | 0                       |
| `MIN`       | min       | p_i^alpha                | +inf                    |
| `TD_MIN`    | min       | key_i                    | +inf                    |
| `TD_ARGMIN` | its slot  | i                        | 0                       |

so the root gives the sampling mass (Eq. 10), the largest IS weight's denominator (Eq. 11)
and the lifetime pointer (Section 3.4) at once. The eviction key is what the pointer evicts by:
td_abs_i (the paper's rule, hence the channel names) or the priority p_i (the buffer's
``pointer_rule``). The tree is one [size, 4] float32 array (slots
are exact in float32 up to 2^24). Its levels are stored top to bottom: level 0 is the root,
and node ``j`` of level ``l`` owns children ``j * K .. j * K + K - 1`` of level ``l + 1``.
Slots past ``capacity`` hold the identities and never change.

A leaf's mass is kept in [``MIN_MASS``, ``max_mass(layout)``] by the buffer (``mass``), so every
filled leaf has positive mass and the root's sum stays finite whatever the priorities.

A write recomputes each touched ancestor from its ``K`` children, level by level, so a node
always equals the reduction of its children: duplicates in a batch write identical values and
float32 sums never drift (flashbax #51, #52). With the static depth unrolled in Python, the
four channels moved together and ``jnp.where`` for every choice, one call is ``depth`` gathers
and scatters of ``B`` rows and no control flow — what a scanned GPU step wants:
O(B K log_K N). The wide default (K = 32) is three levels deep at N = 1e4 and four at 1e6.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from fper_jax.execution import REPLAY_WARPS

DEFAULT_BRANCHING = 32
SUM, MIN, TD_MIN, TD_ARGMIN = range(4)
IDENTITY = (0.0, math.inf, math.inf, 0.0)
MAX_CAPACITY = 2**24  # slots are stored as float32
MIN_MASS = float(jnp.finfo(jnp.float32).tiny)  # smallest normal float32, ~1.2e-38


@dataclasses.dataclass(frozen=True)
class TreeLayout:
    """Static shape of a K-ary tree over ``capacity`` leaves (hashable, never traced).

    Attributes:
      capacity: number of real leaves N.
      branching: children per internal node K (>= 2).
      level_sizes: number of stored nodes per level, root first; the last is the leaf level.
      offsets: start of each level in the flat array.
      kernels: ``"jax"`` (this module's gathers and scatters) or ``"pallas"`` (`update` and
        `find_prefix_sum` as one Pallas kernel each, `fper_jax.replay_kernels`; the Pallas
        interpreter on a CPU).
      warps: Triton's warps per program of the ``"pallas"`` kernels on a GPU.
    """

    capacity: int
    branching: int
    level_sizes: tuple[int, ...]
    offsets: tuple[int, ...]
    kernels: str = "jax"
    warps: int = REPLAY_WARPS

    @property
    def depth(self) -> int:
        """Number of parent-child steps between the root and the leaves."""
        return len(self.level_sizes) - 1

    @property
    def size(self) -> int:
        """Number of nodes (rows) of the flat array."""
        return self.offsets[-1] + self.level_sizes[-1]

    @property
    def leaf_offset(self) -> int:
        return self.offsets[-1]


KERNELS = ("jax", "pallas")


def layout(
    capacity: int,
    branching: int = DEFAULT_BRANCHING,
    kernels: str = "jax",
    warps: int = REPLAY_WARPS,
) -> TreeLayout:
    """Computes the static layout of a tree over ``capacity`` leaves.

    Args:
      capacity: number of leaves, any integer in [1, 2^24] (not only powers of ``branching``).
      branching: children per node, >= 2 (a power of two for ``kernels="pallas"``).
      kernels: how `update` and `find_prefix_sum` run, one of ``KERNELS`` (see `TreeLayout`).
      warps: Triton's warps per program of the Pallas kernels (a power of two).

    Returns:
      The ``TreeLayout``; level ``l`` stores ``K`` slots for each node of level ``l - 1`` that
      covers a real leaf.
    """
    if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 1:
        raise ValueError(f"capacity must be a positive int, got {capacity!r}")
    if capacity > MAX_CAPACITY:
        raise ValueError(f"capacity must be <= 2^24 = {MAX_CAPACITY}, got {capacity}")
    if isinstance(branching, bool) or not isinstance(branching, int) or branching < 2:
        raise ValueError(f"branching must be an int >= 2, got {branching!r}")
    if kernels not in KERNELS:
        raise ValueError(f"kernels must be one of {', '.join(KERNELS)}, got {kernels!r}")
    if kernels == "pallas" and branching & (branching - 1):
        raise ValueError(
            f"kernels='pallas' needs a power-of-two branching (Triton's tensor shapes), "
            f"got {branching}"
        )
    depth = 1
    while branching**depth < capacity:
        depth += 1
    # nodes[l]: how many nodes of level l cover a real leaf.
    nodes = [math.ceil(capacity / branching ** (depth - level)) for level in range(depth + 1)]
    level_sizes = (1,) + tuple(nodes[level - 1] * branching for level in range(1, depth + 1))
    offsets = tuple(int(sum(level_sizes[:level])) for level in range(depth + 1))
    if isinstance(warps, bool) or not isinstance(warps, int) or warps < 1 or warps & (warps - 1):
        raise ValueError(f"warps must be a power of two >= 1, got {warps!r}")
    return TreeLayout(capacity, branching, level_sizes, offsets, kernels, warps)


def run_kernel(kernel, *operands):
    """``kernel(*operands, interpret=...)``: Pallas' interpreter where the program is lowered
    for a CPU, the compiled kernel elsewhere. Chosen when lowering (not by the default
    backend), so a program lowered for a GPU, also on a machine without one, gets the kernel."""
    return jax.lax.platform_dependent(
        *operands,
        cpu=lambda *xs: kernel(*xs, interpret=True),
        default=lambda *xs: kernel(*xs, interpret=False),
    )


def max_mass(tree_layout: TreeLayout) -> float:
    """The largest leaf mass whose sum over all ``capacity`` leaves stays finite in float32.

    Half of float32's maximum over the capacity, so the rounding of the sums cannot reach inf.
    """
    return float(jnp.finfo(jnp.float32).max) / (2 * tree_layout.capacity)


def mass(tree_layout: TreeLayout, scaled: jax.Array) -> jax.Array:
    """``scaled`` (p^alpha) clipped to [``MIN_MASS``, ``max_mass``]: the value a leaf stores.

    Leaves every p^alpha of a usable range unchanged (bit for bit); an underflow to 0 (p ~ 0 or a
    large alpha) or an overflow to inf (alpha > 1) would otherwise make a filled leaf
    unsampleable or the root's sum infinite.
    """
    return jnp.clip(scaled, MIN_MASS, max_mass(tree_layout))


def init(tree_layout: TreeLayout) -> jax.Array:
    """An empty tree: every node holds the identities. Returns [size, 4] float32."""
    return jnp.broadcast_to(jnp.asarray(IDENTITY, jnp.float32), (tree_layout.size, 4))


def _children(tree_layout: TreeLayout, level: int, node: jax.Array) -> jax.Array:
    """Flat positions [B, K] of the children (at ``level + 1``) of ``node`` [B] (at ``level``)."""
    k = tree_layout.branching
    return tree_layout.offsets[level + 1] + node[:, None] * k + jnp.arange(k)


def leaves(tree: jax.Array, tree_layout: TreeLayout) -> jax.Array:
    """The N real leaves, [capacity, 4]."""
    start = tree_layout.leaf_offset
    return tree[start : start + tree_layout.capacity]


def root(tree: jax.Array) -> jax.Array:
    """The reductions over all leaves, [4]: total mass, min p^alpha, min |td|, its slot."""
    return tree[0]


def pointer(tree: jax.Array) -> jax.Array:
    """The slot of the lowest key over filled slots (lowest slot among ties), [] int32."""
    return tree[0, TD_ARGMIN].astype(jnp.int32)


def _reduce_children(children: jax.Array) -> jax.Array:
    """[B, K, 4] children -> [B, 4] parents."""
    best = jnp.argmin(children[:, :, TD_MIN], axis=-1)
    best_row = jnp.take_along_axis(children, best[:, None, None], axis=1)[:, 0]
    return jnp.stack(
        [
            jnp.sum(children[:, :, SUM], axis=-1),
            jnp.min(children[:, :, MIN], axis=-1),
            best_row[:, TD_MIN],
            best_row[:, TD_ARGMIN],
        ],
        axis=-1,
    )


def update(
    tree: jax.Array,
    tree_layout: TreeLayout,
    index: jax.Array,
    scaled: jax.Array,
    key: jax.Array,
    keep: jax.Array | None = None,
) -> jax.Array:
    """Writes leaves ``index`` and recomputes every touched ancestor from its children.

    Args:
      tree: [size, 4] float32.
      tree_layout: its static layout.
      index: [B] int slots in [0, capacity); written duplicates must carry equal values (a
        kept entry may share a slot with a written one).
      scaled: [B] p^alpha (> 0) of those slots.
      key: [B] eviction keys of those slots (|td|, or p).
      keep: optional [B] bool; where True the leaf is not written (``scaled`` and ``key``
        unused there) and only its ancestors are recomputed, which leaves them as they are: a
        masked entry changes nothing. (Dropped, not read and rewritten: a read of the tree
        that XLA fuses before another write of the step would make it copy the tree.)

    Returns:
      The new tree.
    """
    if tree_layout.kernels == "pallas":
        from fper_jax import replay_kernels

        def write(tree, index, scaled, key, interpret):
            return replay_kernels.update(
                tree, tree_layout, index, scaled, key, keep, interpret=interpret
            )

        return run_kernel(write, tree, index, scaled, key)
    if index.shape[0] == 1:
        # a one-row scatter lowers to a dynamic-update-slice, after which XLA copies the whole
        # array at every level; a duplicated row (equal values, so harmless) keeps it in place
        index, scaled, key = (jnp.concatenate([x, x]) for x in (index, scaled, key))
        keep = None if keep is None else jnp.concatenate([keep, keep])
    index = index.astype(jnp.int32)
    rows = jnp.stack([scaled, scaled, key, index.astype(jnp.float32)], axis=-1)
    leaf = tree_layout.leaf_offset + index
    if keep is not None:
        leaf = jnp.where(keep, tree.shape[0], leaf)  # past the end: dropped
    tree = tree.at[leaf].set(rows.astype(tree.dtype), mode="drop")
    node = index
    for level in range(tree_layout.depth - 1, -1, -1):
        node = node // tree_layout.branching
        parents = _reduce_children(tree[_children(tree_layout, level, node)])
        tree = tree.at[tree_layout.offsets[level] + node].set(parents)
    return tree


def update_with_rows(
    tree: jax.Array,
    tree_layout: TreeLayout,
    index: jax.Array,
    scaled: jax.Array,
    key: jax.Array,
    keep: jax.Array | None,
    arrays: tuple[jax.Array, ...],
    rows: tuple[jax.Array, ...],
) -> tuple[jax.Array, tuple[jax.Array, ...]]:
    """`update`, and ``array.at[index].set(row)`` for each of ``arrays`` [N, ...] and ``rows``
    [B, ...] where not ``keep`` (a buffer's slot arrays; ``index`` slots in [0, capacity), as
    `update`'s). With ``kernels="pallas"`` one kernel
    writes them all (arrays that `replay_kernels.writes_rows` refuses are scattered by XLA).

    Returns:
      The new tree and the new arrays.
    """
    fused = ()
    if tree_layout.kernels == "pallas":
        from fper_jax import replay_kernels

        fused = tuple(i for i, array in enumerate(arrays) if replay_kernels.writes_rows(array))

        def write(tree, index, scaled, key, keep, fused_arrays, fused_rows, interpret):
            return replay_kernels.update(
                tree,
                tree_layout,
                index,
                scaled,
                key,
                keep,
                interpret=interpret,
                arrays=fused_arrays,
                rows=fused_rows,
            )

        keep_in = jnp.zeros(index.shape, bool) if keep is None else keep
        tree, written = run_kernel(
            write,
            tree,
            index,
            scaled,
            key,
            keep_in,
            tuple(arrays[i] for i in fused),
            tuple(rows[i] for i in fused),
        )
    else:
        tree = update(tree, tree_layout, index, scaled, key, keep)
        written = ()
    # without keep every index is a slot in [0, capacity) (no bounds check to compute)
    dropped, mode = index, "promise_in_bounds"
    if keep is not None:
        dropped, mode = jnp.where(keep, tree_layout.capacity, index), "drop"
    out = list(arrays)
    for i, array in enumerate(arrays):
        if i not in fused:
            out[i] = array.at[dropped].set(rows[i].astype(array.dtype), mode=mode)
    for i, array in zip(fused, written, strict=True):
        out[i] = array
    return tree, tuple(out)


def find_prefix_sum(tree: jax.Array, tree_layout: TreeLayout, target: jax.Array) -> jax.Array:
    """Batched prefix-sum descent: for each target u, the leaf i with S(i-1) <= u < S(i).

    S(i) is the inclusive prefix sum of the ``SUM`` leaves. Each draw only enters children of
    positive mass, so a target at or past the total (float rounding) still lands on the last
    leaf of positive mass, never on an empty or zero leaf; for u uniform in [0, total) the leaf
    is i with probability leaf_i / total.

    Args:
      tree: [size, 4] with a positive total.
      tree_layout: static layout.
      target: [B] float targets in [0, total).

    Returns:
      [B] int32 leaf indices.
    """
    if tree_layout.kernels == "pallas":
        from fper_jax import replay_kernels

        def walk(tree, target, interpret):
            return replay_kernels.find_prefix_sum(tree, tree_layout, target, interpret=interpret)

        return run_kernel(walk, tree, target)
    node = jnp.zeros(target.shape, jnp.int32)
    remaining = target
    k = tree_layout.branching
    for level in range(tree_layout.depth):
        child_mass = tree[_children(tree_layout, level, node), SUM]
        inclusive = jnp.cumsum(child_mass, axis=-1)
        # first child whose inclusive prefix exceeds the target, but never one of zero mass
        below = jnp.sum(inclusive <= remaining[:, None], axis=-1)
        last_positive = k - 1 - jnp.argmax((child_mass > 0)[:, ::-1], axis=-1)
        child = jnp.minimum(below, last_positive)
        exclusive = jnp.take_along_axis(inclusive - child_mass, child[:, None], axis=-1)[:, 0]
        remaining = jnp.maximum(remaining - exclusive, 0.0)
        node = node * k + child.astype(jnp.int32)
    return node
