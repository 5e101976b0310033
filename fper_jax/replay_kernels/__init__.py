"""Pallas kernels for the replay buffer (issue 22, item 3): the sum tree's walk and write
(`tree_walk`) and the buffer's add, sample and update, one kernel each, and an add with the
sample after it as one (`buffer_kernels`), beside the pure-JAX reference in `fper_jax.replay`,
which stays the default path and the fallback (on a CPU the kernels run in Pallas'
interpreter)."""

from fper_jax.replay_kernels.buffer_kernels import (
    add_and_sample,
    add_item,
    sample_batch,
    update_add_and_sample,
    update_priorities,
)
from fper_jax.replay_kernels.tree_walk import (
    WALK_BLOCK,
    WRITE_BLOCK,
    find_prefix_sum,
    update,
    writes_rows,
)

__all__ = [
    "WALK_BLOCK",
    "WRITE_BLOCK",
    "add_and_sample",
    "add_item",
    "find_prefix_sum",
    "sample_batch",
    "update",
    "update_add_and_sample",
    "update_priorities",
    "writes_rows",
]
