"""Random replay batches for the agents' tests."""

import jax
import jax.numpy as jnp
import numpy as np

from fper_jax.agents.base import Transition


def random_transitions(
    key: jax.Array,
    batch: int,
    obs_shape: tuple[int, ...],
    *,
    num_actions: int | None = None,
    action_low: np.ndarray | None = None,
    action_high: np.ndarray | None = None,
    terminated_p: float = 0.0,
) -> Transition:
    """A [batch] Transition of normal observations and rewards, terminations drawn with
    probability ``terminated_p``, and actions uniform over ``num_actions`` (discrete) or over the
    box [action_low, action_high] (continuous, [batch, A])."""
    k_obs, k_act, k_rew, k_term, k_next = jax.random.split(key, 5)
    if num_actions is not None:
        action = jax.random.randint(k_act, (batch,), 0, num_actions, jnp.int32)
    else:
        action = jax.random.uniform(
            k_act, (batch, len(action_low)), minval=action_low, maxval=action_high
        )
    return Transition(
        obs=jax.random.normal(k_obs, (batch, *obs_shape)),
        action=action,
        reward=jax.random.normal(k_rew, (batch,)),
        terminated=jax.random.bernoulli(k_term, terminated_p, (batch,)),
        next_obs=jax.random.normal(k_next, (batch, *obs_shape)),
    )
