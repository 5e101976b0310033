"""fper_jax: Freshness Prioritized Experience Replay in JAX."""

__version__ = "0.1.0"
