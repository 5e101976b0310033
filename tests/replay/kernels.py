"""The tree kernels the replay contract tests run on (`sum_tree.KERNELS`): ``jax`` unless the
environment sets ``FPER_TEST_KERNELS`` (``pallas``: compiled Triton kernels on a GPU, Pallas'
interpreter on a CPU), so the same numpy-reference, chi-square and drift tests check both."""

import os

from fper_jax.replay import sum_tree

KERNELS = os.environ.get("FPER_TEST_KERNELS", "jax")
if KERNELS not in sum_tree.KERNELS:
    raise ValueError(f"FPER_TEST_KERNELS={KERNELS!r}; expected one of {sum_tree.KERNELS}")


def supported(branching: int) -> bool:
    """Whether ``KERNELS`` takes this branching (the Pallas kernels: powers of two only)."""
    return KERNELS != "pallas" or branching & (branching - 1) == 0
