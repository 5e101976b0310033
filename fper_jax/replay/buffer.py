"""The FPER replay buffer: uniform, PER, CER, FPER and FPER + lifetime pointer in one state.

Which variant runs is decided by traced ``ReplayHParams`` leaves, so a single ``vmap`` over a
stack of hyperparameters runs every variant side by side in one program:

| variant   | prioritized | combined | lifetime_pointer | mu    |
|-----------|-------------|----------|------------------|-------|
| uniform   | False       | False    | False            | 1.0   |
| per       | True        | False    | False            | 1.0   |
| cer       | True        | True     | False            | 1.0   |
| fper      | True        | False    | False            | < 1   |
| fper_lp   | True        | False    | True             | < 1   |

and ``pointer_rule`` picks what the pointer evicts by: ``"td"`` (the paper: lowest stored |delta|)
or ``"priority"`` (lowest current priority mu^C |delta| + eps, the slot least likely sampled).

Paper references (Ma et al. 2022): Eq. (9) p = |delta| + eps (PER), Eq. (12) p = mu^C |delta| + eps
(FPER), Eq. (10) P(i) = p_i^alpha / sum_k p_k^alpha, Eq. (11) w_i = (N P(i))^-beta / max_j w_j,
Section 3.4 and Algorithm 1 lines 8-11 for the lifetime pointer.

In-place writes: inside a jitted loop XLA writes ``add`` and ``update`` into the state's arrays
in place only if every earlier read of those arrays is an ancestor of the write; any other read
makes it copy the whole array at every step (O(N): ~130 steps/s at N = 1e6 on a CPU). ``sample``
reads the tree only in ops its returned indices depend on, so ``update(state, batch.indices,
...)`` stays in place whatever the caller computes delta from. A caller's own reads of the
state (``state.count[indices]`` for a diagnostic) are safe after the last write of the step.
Call ``add`` before ``sample`` in a step (Algorithm 1's order), or ``add_and_sample`` (one
kernel with ``kernels="pallas"``): a batch sampled before an ``add`` and used after it makes XLA
copy the tree and the items, since the add cannot depend on it.

Bad inputs (issue 20). The guards are traced ``jnp.where`` masks, so they hold under ``jit`` and
``vmap`` for every variant; finite, in-range inputs give the same bits as without them:

- ``sample`` never returns an unfilled slot as data: a draw that is not a filled slot (every
  draw of an empty buffer) comes back as index 0 with probability 0 and weight 0.
- ``update`` ignores an entry whose index is outside [0, size) or whose |delta| is not finite:
  its slot's count, priority and |delta| stay as they were, and it raises neither running
  maximum. Non-finite |delta| are counted in ``ReplayState.nonfinite_td``.
- A leaf's mass p^alpha is clipped to [``sum_tree.MIN_MASS``, ``sum_tree.max_mass``], so a
  filled slot is always sampleable and the total mass stays finite for any finite priority.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from fper_jax.execution import REPLAY_WARPS
from fper_jax.replay import sum_tree

ArrayLike = jax.typing.ArrayLike


@struct.dataclass
class ReplayHParams:
    """Replay hyperparameters; every leaf is a (traceable, vmappable) array.

    Attributes:
      mu: [] float, freshness discount factor in (0, 1]; 1.0 is plain PER (Eq. 12).
      alpha: [] float, priority exponent (Eq. 10); 0 samples uniformly among filled slots.
      eps: [] float, priority floor epsilon (Eq. 9, 12), > 0.
      prioritized: [] bool, sample by priority (else uniform, weights 1).
      combined: [] bool, CER: the newest transition replaces the last element of every batch.
      lifetime_pointer: [] bool, once full, write at the pointer's slot (Section 3.4).
      pointer_rule: [] int32, what the pointer evicts by: ``POINTER_TD`` (0, lowest stored
        |delta|, the paper) or ``POINTER_PRIORITY`` (1, lowest current priority p).
    """

    mu: jax.Array
    alpha: jax.Array
    eps: jax.Array
    prioritized: jax.Array
    combined: jax.Array
    lifetime_pointer: jax.Array
    pointer_rule: jax.Array


POINTER_TD, POINTER_PRIORITY = 0, 1
POINTER_RULES = {"td": POINTER_TD, "priority": POINTER_PRIORITY}


def make_hparams(
    mu: ArrayLike = 1.0,
    alpha: ArrayLike = 0.6,
    eps: ArrayLike = 1e-6,
    prioritized: ArrayLike = True,
    combined: ArrayLike = False,
    lifetime_pointer: ArrayLike = False,
    pointer_rule: str | ArrayLike = "td",
) -> ReplayHParams:
    """Builds ``ReplayHParams`` with float32 / bool / int32 leaves (any leading batch shape).

    Args:
      pointer_rule: ``"td"`` or ``"priority"``, or an int array of ``POINTER_TD`` /
        ``POINTER_PRIORITY`` (traceable, so a sweep can mix the rules).

    Raises:
      ValueError: a concrete mu outside (0, 1], alpha < 0 or eps <= 0 (eps = 0 would give a
        slot of zero |td| zero probability and every IS weight 0 / 0), an unknown rule name or
        a concrete rule not in {0, 1}. Traced values are not checked.
    """
    mu, alpha, eps = (jnp.asarray(x, jnp.float32) for x in (mu, alpha, eps))
    _check_concrete("mu", mu, (mu > 0) & (mu <= 1), "in (0, 1]")
    _check_concrete("alpha", alpha, alpha >= 0, ">= 0")
    _check_concrete("eps", eps, eps > 0, "> 0")
    if isinstance(pointer_rule, str):
        if pointer_rule not in POINTER_RULES:
            raise ValueError(
                f"pointer_rule must be one of {sorted(POINTER_RULES)}, got {pointer_rule!r}"
            )
        pointer_rule = POINTER_RULES[pointer_rule]
    pointer_rule = jnp.asarray(pointer_rule, jnp.int32)
    _check_concrete(
        "pointer_rule", pointer_rule, (pointer_rule == 0) | (pointer_rule == 1), "0 or 1"
    )
    return ReplayHParams(
        mu=mu,
        alpha=alpha,
        eps=eps,
        prioritized=jnp.asarray(prioritized, bool),
        combined=jnp.asarray(combined, bool),
        lifetime_pointer=jnp.asarray(lifetime_pointer, bool),
        pointer_rule=pointer_rule,
    )


def _check_concrete(name: str, value: jax.Array, ok: jax.Array, expected: str) -> None:
    try:
        valid = bool(jnp.all(ok))
    except jax.errors.ConcretizationTypeError:  # traced: checked by the caller, if at all
        return
    if not valid:
        raise ValueError(f"{name} must be {expected}, got {value.tolist()!r}")


@struct.dataclass
class ReplayState:
    """A replay buffer of ``capacity`` slots. Scalars are [] arrays; N = capacity.

    Slot i holds ``items`` [i], its priority p_i, its latest |delta_i|, its replay count C(i)
    and its insertion stamp. ``tree`` (see ``sum_tree``) reduces, per node, the sum and min of
    p^alpha and the min of the eviction key (td_abs or p, by ``hp.pointer_rule``) with its slot
    over filled slots. Slots [0, size) are the filled ones; unfilled leaves hold the tree's
    identities. ``nonfinite_td`` counts the TD errors ``update`` was given (with ``apply``)
    whose |delta| was NaN or inf, whatever their index; it saturates at 2^31 - 1. A training
    loop reports it as a divergence diagnostic.
    """

    items: Any  # pytree, every leaf [N, ...]
    priority: jax.Array  # [N] float32, p_i before alpha (0 on empty slots)
    td_abs: jax.Array  # [N] float32, latest |delta_i|
    count: jax.Array  # [N] int32, replays C(i) since the slot was written
    inserted: jax.Array  # [N] int32, value of ``added`` just after the slot was written (0: empty)
    tree: jax.Array  # [layout.size, 4] float32: sum p^alpha, min p^alpha, min key, its slot
    max_priority: jax.Array  # [] float32, max_{i<t} p_i ever assigned, 1.0 at start
    max_td_abs: jax.Array  # [] float32, max |delta| ever seen, 1.0 at start
    pointer: jax.Array  # [] int32, lifetime pointer: filled slot of lowest eviction key
    cursor: jax.Array  # [] int32, next cyclic write position
    size: jax.Array  # [] int32, filled slots, <= N
    newest: jax.Array  # [] int32, slot of the last added transition (CER)
    added: jax.Array  # [] int32, adds so far (one per env step in our loop)
    nonfinite_td: jax.Array  # [] int32, applied TD errors with non-finite |delta| (ignored)
    layout: sum_tree.TreeLayout = struct.field(pytree_node=False)

    @property
    def capacity(self) -> int:
        return self.layout.capacity


class Sample(NamedTuple):
    """A sampled batch.

    Attributes:
      indices: [B] int32 slots.
      items: pytree of [B, ...] transitions.
      probs: [B] float32 P(i) (Eq. 10), or 1/size when sampling uniformly; 0 for a draw that
        is not a filled slot (an empty buffer's), whose index is then 0.
      weights: [B] float32 importance weights (Eq. 11) normalised by the buffer-wide maximum;
        0 where ``probs`` is 0.
    """

    indices: jax.Array
    items: Any
    probs: jax.Array
    weights: jax.Array


def init(
    capacity: int,
    example_item: Any,
    branching: int = sum_tree.DEFAULT_BRANCHING,
    kernels: str = "jax",
    warps: int = REPLAY_WARPS,
) -> ReplayState:
    """An empty buffer.

    Args:
      capacity: number of slots N (a static Python int >= 1).
      example_item: one transition (pytree of arrays); only its shapes and dtypes are used.
      branching: children per tree node (static; 2 gives binary trees).
      kernels: ``"jax"`` (gathers and scatters) or ``"pallas"``: `add`, `sample` and `update`
        as one Pallas kernel each (`fper_jax.replay_kernels`; the interpreter on a CPU).
      warps: Triton's warps per program of those kernels on a GPU.

    Returns:
      ``ReplayState`` with zeroed storage and empty trees.
    """
    tree_layout = sum_tree.layout(capacity, branching, kernels, warps)
    items = jax.tree.map(
        lambda x: jnp.zeros((capacity, *jnp.shape(x)), jnp.asarray(x).dtype), example_item
    )
    return ReplayState(
        items=items,
        priority=jnp.zeros((capacity,), jnp.float32),
        td_abs=jnp.zeros((capacity,), jnp.float32),
        count=jnp.zeros((capacity,), jnp.int32),
        inserted=jnp.zeros((capacity,), jnp.int32),
        tree=sum_tree.init(tree_layout),
        max_priority=jnp.ones((), jnp.float32),
        max_td_abs=jnp.ones((), jnp.float32),
        pointer=jnp.zeros((), jnp.int32),
        cursor=jnp.zeros((), jnp.int32),
        size=jnp.zeros((), jnp.int32),
        newest=jnp.zeros((), jnp.int32),
        added=jnp.zeros((), jnp.int32),
        nonfinite_td=jnp.zeros((), jnp.int32),
        layout=tree_layout,
    )


def _write_slots(
    state: ReplayState,
    index: jax.Array,
    priority: jax.Array,
    td_abs: jax.Array,
    hp,
    keep: jax.Array | None = None,
    rows: dict[str, Any] | None = None,
) -> ReplayState:
    """Sets priority and td_abs at ``index`` [B] and refreshes the tree and the pointer.

    Where ``keep`` [B] is True nothing is written at that entry's slot (its ``priority`` and
    ``td_abs`` are unused); ``index`` must still be a slot in [0, capacity). ``rows``: other
    slot fields (``items``, ``count``, ``inserted``) to write at ``index`` too, [B, ...] each
    (`sum_tree.update_with_rows`: with the Pallas kernels, in the tree's kernel).
    """
    key = jnp.where(hp.pointer_rule == POINTER_PRIORITY, priority, td_abs)
    scaled = sum_tree.mass(state.layout, priority**hp.alpha)
    fields = {"priority": priority, "td_abs": td_abs, **(rows or {})}
    arrays, tree_def = jax.tree.flatten({name: getattr(state, name) for name in fields})
    tree, written = sum_tree.update_with_rows(
        state.tree,
        state.layout,
        index,
        scaled,
        key,
        keep,
        tuple(arrays),
        tuple(jax.tree.leaves(fields)),
    )
    written = jax.tree.unflatten(tree_def, written)
    return state.replace(tree=tree, pointer=sum_tree.pointer(tree), **written)


def add(state: ReplayState, item: Any, hp: ReplayHParams) -> ReplayState:
    """Stores one transition (Algorithm 1, lines 8-11).

    The slot is the cyclic cursor, or the lifetime pointer once the buffer is full and
    ``hp.lifetime_pointer`` is on. The slot gets the running maximum priority, count 0,
    td_abs = the running maximum |delta| (so the pointer does not evict it at once under
    either rule) and the insertion stamp ``added + 1``; ``added`` counts the add.

    Args:
      state: the buffer.
      item: one transition, same structure as ``example_item`` in ``init``.
      hp: replay hyperparameters (uses ``alpha``, ``lifetime_pointer``, ``pointer_rule``).

    Returns:
      The new state.
    """
    item_rows = _item_rows(state, item)
    if state.layout.kernels == "pallas":
        return _add_in_kernel(state, item_rows, hp)
    full = state.size == state.capacity
    at_pointer = full & hp.lifetime_pointer
    slot = jnp.where(at_pointer, state.pointer, state.cursor).astype(jnp.int32)
    rows = {
        "items": jax.tree.map(lambda row: row[None], item_rows),
        "count": jnp.zeros((1,), jnp.int32),
        "inserted": (state.added + 1)[None],
    }
    state = state.replace(
        added=state.added + 1,
        cursor=jnp.where(at_pointer, state.cursor, (state.cursor + 1) % state.capacity),
        size=jnp.minimum(state.size + 1, state.capacity),
        newest=slot,
    )
    return _write_slots(
        state, slot[None], state.max_priority[None], state.max_td_abs[None], hp, rows=rows
    )


def _item_rows(state: ReplayState, item: Any) -> Any:
    """``item`` as a scatter would take it: the buffer's structure, dtypes and slot shapes."""
    return jax.tree.map(
        lambda buf, x: jnp.broadcast_to(jnp.asarray(x, buf.dtype), buf.shape[1:]),
        state.items,
        item,
    )


def _kernel_leaves(items: Any) -> tuple[list[jax.Array], Any, list[int]]:
    """The item leaves [N, ...], their structure, and the positions of those that the buffer's
    kernels take (`replay_kernels.writes_rows`; XLA writes and gathers the others beside)."""
    from fper_jax import replay_kernels

    leaves, tree_def = jax.tree.flatten(items)
    return (
        leaves,
        tree_def,
        [i for i, leaf in enumerate(leaves) if replay_kernels.writes_rows(leaf)],
    )


def _merged(tree_def: Any, count: int, fused: list[int], in_kernel, beside) -> Any:
    """The items' structure with leaf ``fused[j]`` from ``in_kernel[j]`` and every other leaf
    ``i`` from ``beside(i)``."""
    leaves = [None] * count
    for i, leaf in zip(fused, in_kernel, strict=True):
        leaves[i] = leaf
    for i in set(range(count)) - set(fused):
        leaves[i] = beside(i)
    return jax.tree.unflatten(tree_def, leaves)


def _add_in_kernel(state: ReplayState, item_rows: Any, hp: ReplayHParams) -> ReplayState:
    """`add` as one Pallas kernel (`replay_kernels.add_item`), item leaves that the kernel does
    not write (`replay_kernels.writes_rows`) scattered beside it: the same state (the tree's
    sums within float32 rounding)."""
    from fper_jax import replay_kernels

    leaves, tree_def, fused = _kernel_leaves(state.items)
    rows = jax.tree.leaves(item_rows)

    def kernel(arrays, fused_leaves, fused_rows, settings, counters, interpret):
        return replay_kernels.add_item(
            state.layout, arrays, fused_leaves, fused_rows, settings, counters, interpret=interpret
        )

    arrays, written, counters = sum_tree.run_kernel(
        kernel, *_add_operands(state, hp, leaves, rows, fused)
    )
    return _added(state, leaves, tree_def, fused, rows, arrays, written, counters)


def _add_operands(state: ReplayState, hp: ReplayHParams, leaves, rows, fused) -> tuple:
    """The add kernel's operands (`replay_kernels.add_item`: arrays, the kernel's leaves and
    their new rows, settings, counters) for ``rows`` of the item leaves ``leaves``."""
    settings = (
        hp.lifetime_pointer,
        state.max_priority,
        state.max_td_abs,
        hp.alpha,
        hp.pointer_rule == POINTER_PRIORITY,
    )
    return (
        (state.tree, state.priority, state.td_abs, state.count, state.inserted),
        tuple(leaves[i] for i in fused),
        tuple(rows[i] for i in fused),
        settings,
        (state.cursor, state.size, state.pointer, state.added),
    )


def _added(state, leaves, tree_def, fused, rows, arrays, written, counters) -> ReplayState:
    """The state after the add kernel's outputs (`replay_kernels.add_item`), the item leaves
    that the kernel does not write scattered at the new slot."""
    tree, priority, td_abs, count, inserted = arrays
    cursor, size, newest, added, pointer = counters
    items = _merged(
        tree_def,
        len(leaves),
        fused,
        written,
        lambda i: leaves[i].at[newest[None]].set(rows[i][None], mode="promise_in_bounds"),
    )
    return state.replace(
        items=items,
        tree=tree,
        priority=priority,
        td_abs=td_abs,
        count=count,
        inserted=inserted,
        cursor=cursor,
        size=size,
        newest=newest,
        added=added,
        pointer=pointer,
    )


def sample(
    state: ReplayState, key: jax.Array, batch_size: int, hp: ReplayHParams, beta: ArrayLike
) -> Sample:
    """Draws a batch (Eq. 10-11): stratified by priority, or uniform over filled slots.

    With ``hp.prioritized`` the B draws are stratified: draw j is uniform in the j-th of B equal
    segments of the total mass (of B - 1 segments with ``hp.combined``, so that every slot
    stays reachable). Weights are w_i = (N P(i))^-beta / max_k w_k with N the number
    of filled slots; the maximum comes from the min-tree of p^alpha, so w_i = (p_min / p_i)^
    (alpha beta) without any O(N) work. With ``hp.combined`` the newest slot replaces the last
    draw (CER); its weight follows the same formula. A draw that is not a filled slot (all draws
    of an empty buffer, and none otherwise) is returned as index 0 with probability 0 and
    weight 0, so it adds nothing to an IS-weighted loss.
    Every read of the tree is an ancestor of the returned indices, so a later ``update`` with
    them writes the tree in place (see the module docstring).

    Args:
      state: the buffer.
      key: PRNG key.
      batch_size: B (static).
      hp: replay hyperparameters.
      beta: [] IS exponent, annealed by the caller from beta_0 to 1.

    Returns:
      ``Sample`` with [B] indices, probs, weights and the gathered items.
    """
    offsets, uniform = _draws(key, batch_size, state.size)
    if state.layout.kernels == "pallas":
        return _sample_in_kernel(state, offsets, uniform, hp, beta)
    total = sum_tree.root(state.tree)[sum_tree.SUM]
    # CER's last draw is the newest slot, so the other B - 1 draws split the whole mass
    strata = jnp.where(hp.combined, max(batch_size - 1, 1), batch_size)
    segment = total / strata
    targets = (jnp.arange(batch_size, dtype=jnp.float32) + offsets) * segment
    by_priority = sum_tree.find_prefix_sum(state.tree, state.layout, targets)
    indices = jnp.where(hp.prioritized, by_priority, uniform).astype(jnp.int32)
    indices = indices.at[-1].set(jnp.where(hp.combined, state.newest, indices[-1]))
    # One gather of the root and the sampled leaves, and the indices read back from it (a
    # filled leaf's TD_ARGMIN is its own slot): every read of the tree here is then an
    # ancestor of the indices, so XLA can write the tree in place in a later ``update``.
    # A read that ``update`` does not depend on would force a copy of the whole tree.
    rows = state.tree[
        jnp.concatenate([jnp.zeros((1,), jnp.int32), state.layout.leaf_offset + indices])
    ]
    min_scaled, scaled = rows[0, sum_tree.MIN], rows[1:, sum_tree.SUM]
    indices = rows[1:, sum_tree.TD_ARGMIN].astype(jnp.int32)

    size = jnp.maximum(state.size, 1).astype(jnp.float32)
    # at most 1 (no-ops where division rounds correctly, as on a CPU): XLA on a GPU divides
    # float32 within 2 ulps, so x / x can come out as 1.0000001
    probs = jnp.where(hp.prioritized, jnp.minimum(scaled / total, 1.0), 1.0 / size)
    weights = jnp.where(hp.prioritized, jnp.minimum((min_scaled / scaled) ** beta, 1.0), 1.0)
    filled = indices < state.size  # readback of an unfilled or padding leaf gives slot 0
    indices = jnp.where(filled, indices, 0)
    probs = jnp.where(filled, probs, 0.0)
    weights = jnp.where(filled, weights, 0.0)
    items = jax.tree.map(lambda buf: buf[indices], state.items)
    return Sample(indices=indices, items=items, probs=probs, weights=weights)


def _draws(key: jax.Array, batch_size: int, size: jax.Array) -> tuple[jax.Array, jax.Array]:
    """`sample`'s random draws from ``key``: [B] float32 offsets in [0, 1), each draw's place in
    its stratum, and [B] int32 uniform slots in [0, max(size, 1))."""
    k_prio, k_unif = jax.random.split(key)
    offsets = jax.random.uniform(k_prio, (batch_size,), jnp.float32)
    return offsets, jax.random.randint(k_unif, (batch_size,), 0, jnp.maximum(size, 1))


def _sample_in_kernel(
    state: ReplayState, offsets: jax.Array, uniform: jax.Array, hp: ReplayHParams, beta: ArrayLike
) -> Sample:
    """`sample`'s walk, reads and gathers as one Pallas kernel (`replay_kernels.sample_batch`)
    from its random draws, item leaves that the kernel does not take gathered beside it."""
    from fper_jax import replay_kernels

    leaves, tree_def, fused = _kernel_leaves(state.items)

    def kernel(tree, fused_leaves, offsets, uniform, settings, interpret):
        return replay_kernels.sample_batch(
            state.layout, tree, fused_leaves, offsets, uniform, settings, interpret=interpret
        )

    settings = (hp.prioritized, hp.combined, state.newest, state.size, jnp.asarray(beta))
    indices, probs, weights, rows = sum_tree.run_kernel(
        kernel, state.tree, tuple(leaves[i] for i in fused), offsets, uniform, settings
    )
    items = _merged(tree_def, len(leaves), fused, rows, lambda i: leaves[i][indices])
    return Sample(indices=indices, items=items, probs=probs, weights=weights)


def add_and_sample(
    state: ReplayState,
    item: Any,
    key: jax.Array,
    batch_size: int,
    hp: ReplayHParams,
    beta: ArrayLike,
) -> tuple[ReplayState, Sample]:
    """``add(state, item, hp)`` and then ``sample`` of the new state (a train step's two buffer
    operations before learning, Algorithm 1's order): the same state and batch as the two
    calls. With ``kernels="pallas"`` and at most 32 draws (`replay_kernels.WALK_BLOCK`) both
    run as one kernel (`replay_kernels.add_and_sample`); otherwise as the two calls.

    Returns:
      The new state and the ``Sample`` (see ``add`` and ``sample``).
    """
    from fper_jax import replay_kernels

    one_program = batch_size <= replay_kernels.WALK_BLOCK
    if state.layout.kernels != "pallas" or not one_program:
        state = add(state, item, hp)
        return state, sample(state, key, batch_size, hp, beta)
    # `sample`'s draws on the state after the add (one more filled slot, up to the capacity)
    offsets, uniform = _draws(key, batch_size, jnp.minimum(state.size + 1, state.capacity))
    leaves, tree_def, fused = _kernel_leaves(state.items)
    rows = jax.tree.leaves(_item_rows(state, item))

    def kernel(arrays, fused_leaves, fused_rows, settings, counters, drawn, interpret):
        return replay_kernels.add_and_sample(
            state.layout,
            arrays,
            fused_leaves,
            fused_rows,
            settings,
            counters,
            *drawn,
            interpret=interpret,
        )

    arrays, written, counters, (indices, probs, weights, sampled) = sum_tree.run_kernel(
        kernel,
        *_add_operands(state, hp, leaves, rows, fused),
        (offsets, uniform, (hp.prioritized, hp.combined, jnp.asarray(beta))),
    )
    state = _added(state, leaves, tree_def, fused, rows, arrays, written, counters)
    added_leaves = jax.tree.leaves(state.items)
    items = _merged(tree_def, len(leaves), fused, sampled, lambda i: added_leaves[i][indices])
    return state, Sample(indices=indices, items=items, probs=probs, weights=weights)


def _last_valid_occurrence(indices: jax.Array, valid: jax.Array) -> tuple[jax.Array, jax.Array]:
    """For each batch position, the last valid position with its index, [B], and whether any, [B].

    Where no valid position has the index, the first output is meaningless (B - 1).
    """
    same = (indices[:, None] == indices[None, :]) & valid[None, :]
    batch = indices.shape[0]
    return batch - 1 - jnp.argmax(same[:, ::-1], axis=1), jnp.any(same, axis=1)


def _running_totals(
    state: ReplayState, priority: jax.Array, td_abs: jax.Array, nonfinite: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The running maxima of priority and |delta| after a batch's [B] values, and
    ``nonfinite_td`` plus the [B] bool ``nonfinite`` (saturating at the int32 maximum), as one
    variadic reduction over [1 + B] (one kernel on a GPU, not one per total; exact)."""
    int32_max = jnp.iinfo(jnp.int32).max

    def combine(a, b):
        return (
            jnp.maximum(a[0], b[0]),
            jnp.maximum(a[1], b[1]),
            jnp.where(a[2] > int32_max - b[2], int32_max, a[2] + b[2]),  # both >= 0
        )

    operands = (
        jnp.concatenate([state.max_priority[None], priority]),
        jnp.concatenate([state.max_td_abs[None], td_abs]),
        jnp.concatenate([state.nonfinite_td[None], nonfinite.astype(jnp.int32)]),
    )
    lowest = jnp.array(-jnp.inf, jnp.float32)
    return jax.lax.reduce(operands, (lowest, lowest, jnp.int32(0)), combine, (0,))


def update(
    state: ReplayState,
    indices: jax.Array,
    td: jax.Array,
    hp: ReplayHParams,
    apply: ArrayLike = True,
) -> ReplayState:
    """Updates replay counts and priorities after a learning step (Algorithm 1, lines 14-16).

    ``count[j] += multiplicity of j in indices``, then p_j = mu^count[j] |delta_j| + eps
    (Eq. 12; mu = 1 is Eq. 9) and td_abs[j] = |delta_j|; the running maxima and the lifetime
    pointer are refreshed. Where an index repeats in the batch, its last (valid) delta is used.

    An entry whose index is outside [0, size) (unfilled, negative or >= capacity) or whose
    |delta| is NaN or inf is ignored, as if it were not in the batch: it adds no count, keeps
    the slot's priority and |delta| and raises no running maximum. With ``apply``, every
    non-finite |delta| adds one to ``nonfinite_td``.

    Args:
      state: the buffer.
      indices: [B] int slots from ``sample``.
      td: [B] TD errors delta (any sign).
      hp: replay hyperparameters (uses ``mu``, ``eps``, ``alpha``, ``pointer_rule``).
      apply: [] bool; where False the state comes back unchanged, at O(B log N) cost (a
        training loop's warm-up steps, without a ``lax.cond``).

    Returns:
      The new state.
    """
    indices = indices.astype(jnp.int32)
    apply = jnp.asarray(apply, bool)
    if indices.shape[0] == 0:
        return state  # no entries: nothing to count, write or refresh
    if state.layout.kernels == "pallas":
        from fper_jax import replay_kernels

        if indices.shape[0] <= replay_kernels.WRITE_BLOCK:  # one program of the write
            return _update_in_kernel(state, indices, td, hp, apply)
    td_abs_batch, finite, in_range, valid = _entries(state, indices, td, apply)
    slot = jnp.where(in_range, indices, 0)  # an ignored entry's slot only feeds dropped writes
    td_abs_batch = jnp.where(valid, td_abs_batch, 0.0)
    count = state.count.at[slot].add(valid.astype(jnp.int32))
    count_at = count[slot]
    fresh_priority = hp.mu ** count_at.astype(jnp.float32) * td_abs_batch + hp.eps
    # an entry writes the values of the last valid entry of its slot; slots without one are
    # not written (no read of the stored values: see the module docstring on in-place writes)
    last, written = _last_valid_occurrence(slot, valid)
    priority, td_abs = fresh_priority[last], td_abs_batch[last]
    new_state = _write_slots(state.replace(count=count), slot, priority, td_abs, hp, keep=~written)
    max_priority, max_td_abs, nonfinite_td = _running_totals(
        state, jnp.where(valid, priority, 0.0), td_abs_batch, apply & ~finite
    )
    return new_state.replace(
        max_priority=max_priority, max_td_abs=max_td_abs, nonfinite_td=nonfinite_td
    )


def _entries(
    state: ReplayState, indices: jax.Array, td: jax.Array, apply: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """An update's [B] entries: |delta| (float32), whether finite, whether the slot is in
    [0, size), and whether the entry counts (``apply``, in range and finite)."""
    td_abs = jnp.abs(td).astype(jnp.float32)
    finite = jnp.isfinite(td_abs)
    in_range = (indices >= 0) & (indices < state.size)
    return td_abs, finite, in_range, apply & in_range & finite


def _update_in_kernel(
    state: ReplayState, indices: jax.Array, td: jax.Array, hp: ReplayHParams, apply: jax.Array
) -> ReplayState:
    """`update` as one Pallas kernel (`replay_kernels.update_priorities`): the same state (the
    tree's sums within float32 rounding)."""
    from fper_jax import replay_kernels

    def kernel(arrays, index, td, settings, totals, interpret):
        return replay_kernels.update_priorities(
            state.layout, arrays, index, td, settings, totals, interpret=interpret
        )

    arrays = (state.tree, state.priority, state.td_abs, state.count)
    settings = (
        apply,
        state.size,
        hp.mu,
        hp.alpha,
        hp.eps,
        hp.pointer_rule == POINTER_PRIORITY,
    )
    totals = (state.max_priority, state.max_td_abs, state.nonfinite_td)
    arrays, totals, pointer = sum_tree.run_kernel(kernel, arrays, indices, td, settings, totals)
    tree, priority, td_abs, count = arrays
    max_priority, max_td_abs, nonfinite_td = totals
    return state.replace(
        tree=tree,
        priority=priority,
        td_abs=td_abs,
        count=count,
        max_priority=max_priority,
        max_td_abs=max_td_abs,
        nonfinite_td=nonfinite_td,
        pointer=pointer,
    )


def update_add_and_sample(
    state: ReplayState,
    indices: jax.Array,
    td: jax.Array,
    item: Any,
    key: jax.Array,
    batch_size: int,
    hp: ReplayHParams,
    beta: ArrayLike,
    apply: ArrayLike = True,
) -> tuple[ReplayState, Sample]:
    """``update(state, indices, td, hp, apply)`` and then ``add_and_sample`` of the new state:
    one step's update of its batch (Algorithm 1, lines 14-16) with the next step's add and
    sample (lines 8-11), the same state and batch as the calls one after the other. With
    ``kernels="pallas"``, 1 to 128 entries (`replay_kernels.WRITE_BLOCK`) and at most 32
    draws (`replay_kernels.WALK_BLOCK`) all three run as one kernel
    (`replay_kernels.update_add_and_sample`); otherwise as the calls.

    Returns:
      The new state and the ``Sample`` (see ``update`` and ``add_and_sample``).
    """
    from fper_jax import replay_kernels

    one_program = (
        batch_size <= replay_kernels.WALK_BLOCK
        and 1 <= indices.shape[0] <= replay_kernels.WRITE_BLOCK
    )
    if state.layout.kernels != "pallas" or not one_program:
        state = update(state, indices, td, hp, apply)
        return add_and_sample(state, item, key, batch_size, hp, beta)
    # `sample`'s draws on the state after the add (an update leaves the size as it is)
    offsets, uniform = _draws(key, batch_size, jnp.minimum(state.size + 1, state.capacity))
    leaves, tree_def, fused = _kernel_leaves(state.items)
    rows = jax.tree.leaves(_item_rows(state, item))
    arrays, fused_leaves, fused_rows, _, _ = _add_operands(state, hp, leaves, rows, fused)
    by_priority = hp.pointer_rule == POINTER_PRIORITY

    def kernel(arrays, fused_leaves, entries, update_settings, totals, added, drawn, interpret):
        return replay_kernels.update_add_and_sample(
            state.layout,
            arrays,
            fused_leaves,
            *entries,
            update_settings,
            totals,
            *added,
            *drawn,
            interpret=interpret,
        )

    arrays, written, totals, counters, (indices, probs, weights, sampled) = sum_tree.run_kernel(
        kernel,
        arrays,
        fused_leaves,
        (indices, td),
        (apply, state.size, hp.mu, hp.alpha, hp.eps, by_priority),
        (state.max_priority, state.max_td_abs, state.nonfinite_td),
        (
            fused_rows,
            (hp.lifetime_pointer, hp.alpha, by_priority),
            (state.cursor, state.size, state.added),
        ),
        (offsets, uniform, (hp.prioritized, hp.combined, jnp.asarray(beta))),
    )
    max_priority, max_td_abs, nonfinite_td = totals
    state = _added(state, leaves, tree_def, fused, rows, arrays, written, counters).replace(
        max_priority=max_priority, max_td_abs=max_td_abs, nonfinite_td=nonfinite_td
    )
    added_leaves = jax.tree.leaves(state.items)
    items = _merged(tree_def, len(leaves), fused, sampled, lambda i: added_leaves[i][indices])
    return state, Sample(indices=indices, items=items, probs=probs, weights=weights)


def ages(state: ReplayState, indices: jax.Array) -> jax.Array:
    """Adds since slots ``indices`` [B] were written, [B] int32 (0: written by the last add).

    In our loop one add is one env step, so this is the age in env steps. Read it from the
    state after the step's last write (see the module docstring).
    """
    return state.added - state.inserted[indices]


def sampled_freshness(state: ReplayState, indices: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Mean `ages` and mean replay count C of the slots ``indices`` [B] (a sampled batch), two
    [] float32; read them from the state after the step's updates, like `ages`."""
    age = jnp.mean(ages(state, indices).astype(jnp.float32))
    return age, jnp.mean(state.count[indices].astype(jnp.float32))


def sampled_freshness_after_update(
    state: ReplayState, indices: jax.Array, td: jax.Array, apply: ArrayLike = True
) -> tuple[jax.Array, jax.Array]:
    """`sampled_freshness` of the state ``update(state, indices, td, hp, apply)`` returns, read
    from ``state`` itself: an update changes only the counts among what it reads (count[j] plus
    the entries of slot j it does not ignore). ``indices``: [B] slots in [0, size) (a sample's),
    ``td``: [B]. For a loop whose update runs later (`update_add_and_sample`)."""
    valid = _entries(state, indices, td, jnp.asarray(apply, bool))[3]
    counted = jnp.sum((indices[:, None] == indices[None, :]) & valid[None, :], axis=1)
    age = jnp.mean(ages(state, indices).astype(jnp.float32))
    count = state.count[indices] + counted.astype(jnp.int32)
    return age, jnp.mean(count.astype(jnp.float32))


class Freshness(NamedTuple):
    """Buffer-wide freshness diagnostics; NaN where the buffer is empty.

    Attributes:
      mean_age: [] float32, mean ``ages`` over the filled slots.
      newest_share: [] float32, sampling mass on the newest ceil(size / 10) filled slots (by
        insertion stamp): sum of p^alpha there over the total (Eq. 10), or their share of the
        filled slots when sampling uniformly. CER's forced newest draw is not counted.
    """

    mean_age: jax.Array
    newest_share: jax.Array


def freshness(state: ReplayState, hp: ReplayHParams) -> Freshness:
    """``Freshness`` of the buffer: O(N log N) (a sort), for once-per-evaluation use; jit- and
    vmap-able."""
    n = state.capacity
    filled = jnp.arange(n) < state.size
    size = state.size.astype(jnp.float32)
    age = (state.added - state.inserted).astype(jnp.float32)
    mean_age = jnp.sum(jnp.where(filled, age, 0.0)) / size
    newest_count = (state.size + 9) // 10
    # filled stamps are distinct, so the newest_count largest are the newest slots
    stamps = jnp.sort(jnp.where(filled, state.inserted, -1))
    threshold = stamps[jnp.clip(n - newest_count, 0, n - 1)]
    newest = filled & (state.inserted >= threshold)
    mass = jnp.where(
        hp.prioritized, sum_tree.leaves(state.tree, state.layout)[:, sum_tree.SUM], 1.0
    )
    mass = jnp.where(filled, mass, 0.0)
    newest_share = jnp.sum(jnp.where(newest, mass, 0.0)) / jnp.sum(mass)
    empty = state.size == 0
    return Freshness(
        mean_age=jnp.where(empty, jnp.nan, mean_age),
        newest_share=jnp.where(empty, jnp.nan, newest_share),
    )
