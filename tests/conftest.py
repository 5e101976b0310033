"""Shared fixtures."""

import jax
import pytest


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
