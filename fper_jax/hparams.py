"""A run's traced hyperparameters as arrays, and the stacked inputs of a sweep.

`HParams.create(traced, variant, mu)` is the one constructor: `fper_jax.config.TracedConfig`'s
numbers plus the replay flags of the variant (`fper_jax.config.VARIANTS`). A sweep stacks one
per run along a leading runs axis and ``vmap``s the training program over it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from fper_jax.agents.base import AgentHParams
from fper_jax.config import RunSpec, TracedConfig, variant_flags, variant_mu
from fper_jax.replay import ReplayHParams, make_hparams


@struct.dataclass
class HParams:
    """Everything traced in a run: replay and agent hyperparameters and the IS schedule start.

    Every leaf is a scalar array ([R] when stacked for a sweep of R runs).
    """

    replay: ReplayHParams
    agent: AgentHParams
    beta0: jax.Array  # [] float32, IS exponent at step 0, annealed linearly to 1 (Eq. 11)
    anneal_beta: jax.Array  # [] bool, anneal beta to 1 over total_steps (else fixed at beta0)

    @classmethod
    def create(cls, traced: TracedConfig, variant: str, mu: float | None = None) -> HParams:
        """One run of ``variant`` with ``traced``'s values; ``mu`` (default ``traced.mu``) is
        used by the fresh variants only (1 for the others, so PER is exactly Eq. 9)."""
        flags = variant_flags(variant)
        if mu is not None:
            traced = dataclasses.replace(traced, mu=mu)  # checks mu
        return cls(
            replay=make_hparams(
                mu=variant_mu(variant, traced.mu),
                alpha=traced.alpha,
                eps=traced.priority_eps,
                prioritized=flags["prioritized"],
                combined=flags["combined"],
                lifetime_pointer=flags["lifetime_pointer"],
                pointer_rule=flags.get("pointer_rule", "td"),
            ),
            agent=AgentHParams.create(
                lr=traced.lr,
                gamma=traced.gamma,
                tau=traced.tau,
                eps_start=traced.eps_start,
                eps_end=traced.eps_end,
                noise=traced.noise,
                policy_noise=traced.policy_noise,
                noise_clip=traced.noise_clip,
                double=traced.double,
            ),
            beta0=jnp.asarray(traced.beta0, jnp.float32),
            anneal_beta=jnp.asarray(traced.anneal_beta, bool),
        )


def make_run_hparams(traced: TracedConfig, variant: str, mu: float | None = None) -> HParams:
    """Alias of `HParams.create`."""
    return HParams.create(traced, variant, mu)


def stack(trees: list) -> object:
    """Stacks a list of same-structure pytrees along a new leading runs axis."""
    return jax.tree.map(lambda *leaves: jnp.stack(leaves), *trees)


def sweep_inputs(traced: TracedConfig, specs: Sequence[RunSpec]) -> tuple[jax.Array, HParams]:
    """Stacked [R] keys and HParams of a sweep; run i's key depends on its seed alone.

    One `HParams` per distinct (variant, mu), gathered to the runs on the host, so a sweep of
    many seeds costs a few device arrays, not R of each leaf.
    """
    cells = list(dict.fromkeys((s.variant, s.mu) for s in specs))
    per_cell = [HParams.create(traced, variant, mu) for variant, mu in cells]
    index = np.asarray([cells.index((s.variant, s.mu)) for s in specs])
    hps = jax.tree.map(lambda *leaves: jnp.asarray(np.stack(leaves)[index]), *per_cell)
    seeds = np.asarray([s.seed for s in specs], np.uint32)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.asarray(seeds))
    return keys, hps
