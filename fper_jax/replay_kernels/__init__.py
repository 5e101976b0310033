"""Pallas kernels for the replay buffer's sum tree (issue 22, item 3), beside the pure-JAX
reference in `fper_jax.replay.sum_tree`, which stays the path on CPU and the fallback."""

from fper_jax.replay_kernels.buffer_kernels import add_item, sample_batch, update_priorities
from fper_jax.replay_kernels.tree_walk import WRITE_BLOCK, find_prefix_sum, update, writes_rows

__all__ = [
    "WRITE_BLOCK",
    "add_item",
    "find_prefix_sum",
    "sample_batch",
    "update",
    "update_priorities",
    "writes_rows",
]
