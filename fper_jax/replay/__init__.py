"""Functional prioritized replay: array sum-trees and the FPER buffer."""

from fper_jax.replay import sum_tree
from fper_jax.replay.buffer import (
    ReplayHParams,
    ReplayState,
    Sample,
    add,
    init,
    make_hparams,
    sample,
    update,
)

__all__ = [
    "ReplayHParams",
    "ReplayState",
    "Sample",
    "add",
    "init",
    "make_hparams",
    "sample",
    "sum_tree",
    "update",
]
