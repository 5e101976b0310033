"""Functional prioritized replay: array sum-trees and the FPER buffer."""

from fper_jax.replay import sum_tree
from fper_jax.replay.buffer import (
    POINTER_PRIORITY,
    POINTER_RULES,
    POINTER_TD,
    Freshness,
    ReplayHParams,
    ReplayState,
    Sample,
    add,
    add_and_sample,
    ages,
    freshness,
    init,
    make_hparams,
    sample,
    sampled_freshness,
    update,
    update_add_and_sample,
)

__all__ = [
    "POINTER_PRIORITY",
    "POINTER_RULES",
    "POINTER_TD",
    "Freshness",
    "ReplayHParams",
    "ReplayState",
    "Sample",
    "add",
    "add_and_sample",
    "ages",
    "freshness",
    "sampled_freshness",
    "init",
    "make_hparams",
    "sample",
    "sum_tree",
    "update",
    "update_add_and_sample",
]
