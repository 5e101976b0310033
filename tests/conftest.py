"""Shared fixtures, and ``FPER_TEST_REPLAY_WARPS``: where set, the Triton warps of the replay
kernels (`tree_walk.NUM_WARPS`) the compiled tests run with on a GPU (a setting checked before
it becomes the library's)."""

import os

import jax
import pytest

if os.environ.get("FPER_TEST_REPLAY_WARPS"):
    from fper_jax.replay_kernels import tree_walk

    tree_walk.NUM_WARPS = int(os.environ["FPER_TEST_REPLAY_WARPS"])


@pytest.fixture
def fast_compile():
    """MJX programs compile for ~25 s per env on a 2-core CPU; lower XLA optimisation halves
    that (tests whose runtime is small next to their compile time use it)."""
    try:
        previous = jax.config.read("jax_disable_most_optimizations")
    except (AttributeError, KeyError):  # the flag may go in later jax versions
        yield
        return
    jax.config.update("jax_disable_most_optimizations", True)
    try:
        yield
    finally:
        jax.config.update("jax_disable_most_optimizations", previous)
